"""Launch configs: YAML files in ``launch_configs/`` loaded into frozen dataclasses.

Every key carries its documentation in ``metadata["doc"]`` as ``"unit; what it does"``;
``docs/configuration.md`` is generated from it (``python3 -m common.config_reference
--write``, held equal by ``tests/test_config_reference.py``). Frames: the world frame is the square
area ``[0, size] x [0, size]`` with x east, y north, angles in radians counter-clockwise from
x. Loading rejects unknown keys (with a "did you mean" suggestion), wrong types and bad
values with a one-line :class:`ConfigError` naming the file and the key; the CLI turns that
into exit code 2 before anything starts.

Pure module: no transport, viewer or plotting imports.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common.atomic import FileTooLarge, read_capped, write_atomic
from common.faults import Fault, FaultError
from common.faults import parse as parse_faults

LAUNCH_DIR = Path(__file__).resolve().parents[1] / "launch_configs"
DEFAULT_CONFIG = LAUNCH_DIR / "default.yaml"

# Densest packing of equal discs in the plane: pi / (2 sqrt 3).
_DISC_PACKING = math.pi / (2.0 * math.sqrt(3.0))


class ConfigError(ValueError):
    """A bad launch config: the message is one line naming the file and the key."""


def _k(default: Any, doc: str) -> Any:
    """A config key with its default and its documentation, ``"unit; what it does"`` (the
    unit may be ``-`` or a type such as ``bool``; the reference generator splits at the
    first ``;`` and refuses a doc without both parts)."""
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: default, metadata={"doc": doc})
    return field(default=default, metadata={"doc": doc})


@dataclass(frozen=True)
class WorldConfig:
    """The simulated area: a square with polygonal obstacles and point landmarks.

    The landmarks are the 4 area corners, every obstacle corner and ``landmarks`` free
    ones, placed at random from ``run.seed`` at least ``min_landmark_separation`` apart;
    obstacles block sensing and links where the ``line_of_sight`` keys say so. A replay
    (``ddfsim replay``) takes its area and landmarks from the dataset and ignores this
    section.
    """

    size: float = _k(20.0, "m; side length of the square area [0, size]^2")
    obstacles: int = _k(4, "count; polygonal obstacles (triangles and rectangles)")
    rectangle_fraction: float = _k(
        0.5, "fraction in [0, 1]; share of obstacles that are rectangles"
    )
    obstacle_edge_mean: float = _k(2.0, "m; mean obstacle edge length (normal distribution)")
    obstacle_edge_std: float = _k(0.5, "m; std of obstacle edge length")
    obstacle_angle_std: float = _k(
        0.2, "rad; std of a triangle's corner angle around 60 deg (rectangles keep 90 deg)"
    )
    landmarks: int = _k(30, "count; extra free landmarks beyond area and obstacle corners")
    min_landmark_separation: float = _k(1.0, "m; minimum distance between any two landmarks")
    corner_landmarks: bool = _k(True, "bool; the 4 area corners are landmarks")
    landmark_clusters: int = _k(
        0, "count; 0 = free landmarks uniform in the free space; else the free landmarks in "
        "this many tight clusters (sizes as even as possible), as MRCLAM's room")
    cluster_spacing_min: float = _k(
        0.18, "m; clusters: a member is this far or more from every other landmark")
    cluster_spacing_max: float = _k(
        0.36, "m; clusters: a member is at most this far from another member of its cluster")
    cluster_separation: float = _k(
        1.7, "m; clusters: cluster centres at least this far apart")
    placement_tries: int = _k(
        2000, "count; random attempts per obstacle, landmark or start before the scenario is "
        "refused with an error naming the key that over-fills the area"
    )


@dataclass(frozen=True)
class RobotsConfig:
    """The team: how many robots, how fast they drive and where they start.

    Starts are drawn from ``run.seed`` in free space, within ``start_distance_max`` of the
    first start, so the robots begin near each other.
    A replay uses ``count`` only (robots 1..count of the dataset).
    """

    count: int = _k(5, "count; robots in the team")
    speed: float = _k(0.5, "m/s; constant forward speed of every robot")
    start_distance_min: float = _k(
        0.0, "m; minimum distance between any two starts (0 = may start together)"
    )
    start_distance_max: float = _k(
        3.0, "m; maximum distance of every start from the first start (0 = together)"
    )
    clearance: float = _k(0.3, "m; minimum distance of a start from any obstacle or wall")


@dataclass(frozen=True)
class MotionConfig:
    """Motion and odometry: a constant-speed unicycle steered by a random walk.

    Each step of ``dt`` s a robot's steering rate takes a normal random-walk step and is
    clipped to ``max_steering_rate``; walls and obstacles deflect it. Its odometry is the
    true motion in the body frame plus independent normal noise of the ``odometry_sigma_*``
    keys, and the agents use the same sigmas in their odometry factors (in a replay, set
    them to the real odometry's error per ``replay.dt`` step).
    """

    dt: float = _k(1.0, "s; duration of one step")
    steering_std: float = _k(0.3, "rad/s; std of the random-walk change of steering rate per step")
    max_steering_rate: float = _k(0.8, "rad/s; bound on |steering rate|")
    odometry_sigma_xy: float = _k(
        0.05, "m; std of odometry translation noise per step: forward (dx), and lateral (dy) "
        "unless odometry_sigma_y is set")
    odometry_sigma_y: float | None = _k(
        None, "m or null; std of odometry lateral (dy) noise per step (null = odometry_sigma_xy)")
    odometry_turn_scale: float = _k(
        1.0, "ratio; the odometry reports this times the true turn, unmodelled by the agents "
        "(a turn calibration error, as MRCLAM's robots: 0.90)")
    odometry_turn_bias: float = _k(
        0.0, "rad per step; added to every reported turn, unmodelled by the agents (a drift)")
    odometry_sigma_theta: float = _k(0.01, "rad; std of odometry heading noise per step")


@dataclass(frozen=True)
class ExplorationConfig:
    """How far the robots roam: the exploration bound of the paper's experiments.

    A bounded robot stays inside a disc around its own start; with ``circle_bias`` it is
    also steered along a circle of half that radius around the start. Unbounded robots
    with no bias are a plain random walk over the whole area.
    """

    radius: float | None = _k(
        None, "m or null; a robot never leaves this disc around its start (null = unbounded)"
    )
    circle_bias: float = _k(
        0.0, "1/s; steering rate added per radian of heading error toward the tangent of "
        "a circle of half exploration.radius around the start (0 = none; unbounded: the "
        "circle through the robot's current distance, a slow outward spiral)"
    )


@dataclass(frozen=True)
class SensingConfig:
    """The landmark sensor: bearing and range to every landmark in view, with normal noise.

    Detections carry no landmark identity (unless ``association.mode`` is ``known``) and
    come in a random order. The agents use ``sigma_range`` and ``sigma_bearing`` in their
    measurement factors. A replay applies ``range`` only (the dataset's camera had its own
    field of view and occlusions).
    """

    range: float = _k(5.0, "m; maximum range of landmark detection")
    fov: float | None = _k(
        None, "rad or null; full field of view centred on the heading, at most 2 pi "
        "(null = all around)"
    )
    sigma_range: float = _k(0.05, "m; std of range noise (with sigma_range_per_m: at range 0)")
    sigma_range_per_m: float | None = _k(
        None, "m per m or null; the range noise std grows with the true range r as "
        "sqrt(sigma_range^2 + (this r)^2), as a camera's does (null = sigma_range at every "
        "range; ddfsim calibrate mrclam fits both)")
    sigma_bearing: float = _k(0.02, "rad; std of bearing noise")
    line_of_sight: bool = _k(True, "bool; obstacles block detection")
    frames: int = _k(
        1, "count; sensor frames per step (a camera faster than the step, as MRCLAM's): each "
        "frame reports each landmark in view, with its own noise, at most once")
    frame_detection: float = _k(
        1.0, "probability in (0, 1]; a frame reports a landmark in view with this probability "
        "(misses as a real detector's); with detection_probability < 1 or a "
        "detection_range_50, given that the landmark is detectable in that step")
    detection_probability: float = _k(
        1.0, "probability in (0, 1]; per step, a landmark in view is detectable at short range "
        "with this probability, and only then can a frame report it (a real camera's "
        "detections come in runs: both frames of a step or neither)")
    detection_range_50: float | None = _k(
        None, "m or null; the step's detectable probability falls off with the true range "
        "as a logistic, halving at this range (null = no falloff)")
    detection_range_width: float = _k(
        0.5, "m; the width of that logistic falloff (ddfsim calibrate mrclam fits all three)")


@dataclass(frozen=True)
class CommsConfig:
    """The links between robots and what happens to a message on them.

    Two robots are linked at a step when they are within ``range`` (and, with
    ``line_of_sight``, no obstacle lies between them); only linked robots exchange maps.
    A message is checked against the link once, when sent, then may be dropped, delayed
    and held back by the byte budget (world_server/comms.py). A replay has no obstacles.
    """

    range: float = _k(10.0, "m; maximum distance of a link")
    line_of_sight: bool = _k(True, "bool; obstacles cut links")
    drop_probability: float = _k(0.0, "probability in [0, 1); each message dropped independently")
    delay_steps: int = _k(0, "steps; delivery delay of every message")
    byte_budget: int | None = _k(
        None, "bytes or null; per link and step, messages beyond it wait (null = unlimited)"
    )
    max_message_bytes: int = _k(
        16_000_000, "bytes; a transport message (agent output, report, step input) larger "
        "than this is rejected and counted when it is decoded, never stored: a guard "
        "against malformed input, not a link budget (that is byte_budget)"
    )


@dataclass(frozen=True)
class AgentConfig:
    """One robot's own estimation: local SLAM, data association, condensing and gossip.

    Each agent runs ISAM2 over its odometry and detections in its own frame (its first
    pose; the world frame only with ``known_start``), associates each detection to a
    landmark of its map or makes a new one (the gates and the re-localization and
    re-association keys), condenses its map to the landmarks' joint marginal every
    ``condense_every`` steps, and sends each robot it is linked to the condensed maps it
    holds that this robot has not sent it yet (multi-hop gossip).
    """

    known_start: bool = _k(
        False, "bool; prior of the first pose at the true start (all frames = world frame)"
    )
    condense_every: int = _k(1, "steps; rebuild the condensed map every this many steps")
    condense_lag: int | None = _k(
        None,
        "steps or null; relinearize only the last this many poses when condensing, older "
        "ones folded once into a linear marginal (null = the whole local graph, exact)",
    )
    prior_sigma_xy: float = _k(1e-3, "m; std of the prior on the first pose")
    prior_sigma_theta: float = _k(1e-3, "rad; std of the prior on the first pose")
    association_gate: float = _k(
        9.21,
        "chi2 (2 dof); a detection is associated to its nearest landmark (one detection per "
        "landmark and step) when their squared Mahalanobis distance is below this "
        "(9.21 = 99 % of true pairs)",
    )
    new_landmark_gate: float = _k(
        25.0,
        "chi2 (2 dof); an unassociated detection whose squared Mahalanobis distance to every "
        "landmark exceeds this starts a new landmark; one between association_gate and this "
        "is ambiguous and discarded",
    )
    association_max_range: float | None = _k(
        None,
        "m or null; unlabeled detections farther than this are not used (null = all): far, "
        "the range noise can exceed the spacing of landmarks",
    )
    range_sigma_per_m: float | None = _k(
        None,
        "m per m or null; unlabeled association: the range std of a detection is this times "
        "its range (at least this times 1 m), in gating and in its factor (null = "
        "sensing.sigma_range at every range)",
    )
    split_same_step: bool = _k(
        False,
        "bool; a detection whose every plausible landmark (inside new_landmark_gate) went to "
        "another detection of the same step is a new landmark (not discarded)",
    )
    relocalize_after: int | None = _k(
        None,
        "steps or null; a robot that committed no detection for this many steps is lost: "
        "its detections are matched as a constellation with the pose free before nearest "
        "neighbour is trusted again (null = never lost, plain nearest neighbour)",
    )
    relocalize_window: int = _k(
        10, "steps; while lost, the detections of this many last steps are matched together"
    )
    relocalize_margin: float = _k(
        10.0, "chi2; the best pose correction must cost this much less than any different one"
    )
    relocalize_min_landmarks: int = _k(
        3, "count; distinct landmarks the accepted pose correction must match"
    )
    relocalize_new_distance: float = _k(
        3.0, "m; while lost, a detection this far from every landmark is a new landmark"
    )
    relocalize_prior: str = _k(
        "fixed",
        "fixed or marginal; the drift prior on a re-localization's pose correction: fixed "
        "stds (0.3 rad, 1 m), or the ISAM2 marginal covariance of the predicted pose (its "
        "whole uncertainty in the own frame, grown by motion.odometry_sigma_* over the gap)",
    )
    relocalize_min_span: float | None = _k(
        None,
        "m or null; the landmarks an accepted re-localization matches must lie this far apart "
        "(null = any): one tight cluster fixes neither the heading nor which member is which",
    )
    reassociate_every: int | None = _k(
        None,
        "steps or null; unlabeled association: every this many steps every committed "
        "detection is associated again, cluster by cluster, from the smoothed trajectory "
        "and the local graph rebuilt (robot_agent/reassociate.py; null = never, an "
        "association is final; ignored with association.mode known)",
    )
    reassociate_min_detections: int = _k(
        1,
        "count; at re-association a landmark given fewer detections is dropped (its "
        "detections discarded) unless first seen within the last reassociate_every steps "
        "(1 = keep all): the copies a wrong association leaves are seen a few times only",
    )
    reassociate_radius: float = _k(
        0.6, "m; re-association clusters the landmarks by single linkage at this distance"
    )
    reassociate_discarded: bool = _k(
        False,
        "bool; re-association considers the discarded detections too (each joins the "
        "cluster of the landmark nearest its point when inside new_landmark_gate of it under "
        "the point's covariance), not only the committed ones: an ambiguous detection can be "
        "given a member later, and the most seen at once counts every detection",
    )
    reassociate_rounds: int = _k(
        1,
        "count; re-associations in a row at each reassociate_every, each from the trajectory "
        "the previous one's rebuild solved (associations and trajectory improve together)",
    )
    reassociate_more_members: int = _k(
        0,
        "count; re-association chooses a cluster's member count from the most seen at once "
        "up to that plus this, by the Bayesian information criterion (0 = the most seen at "
        "once)",
    )
    reassociate_confidence: float | None = _k(
        None,
        "probability or null; at re-association a detection whose member's posterior "
        "(mixture responsibility) is under this is discarded, ambiguous between members "
        "(null = every detection goes to its most likely member)",
    )
    joint_compatibility: bool = _k(
        False,
        "bool; unlabeled association pairs a step's detections by joint compatibility "
        "(branch and bound, shared pose error) instead of greedy nearest neighbour",
    )
    republish_shift: float = _k(
        0.01,
        "m; a fresh condensed map is published as a new version when a landmark coordinate "
        "moved more than this since the published one (or its landmarks changed, or "
        "republish_information); an unchanged map keeps its version, so nobody re-sends or "
        "re-matches it",
    )
    republish_information: float = _k(
        0.1,
        "fraction; a fresh condensed map is also a new version when a landmark's "
        "information (the diagonal of the condensed information matrix) changed by more "
        "than this fraction of the published one (0 = any change)",
    )
    relinearize_threshold: float = _k(
        0.05, "tangent-space units (m, rad); local SAM's ISAM2 relinearizes a variable whose "
        "update exceeds this (gtsam's default: 0.1; why not: docs/decisions.md)")
    relinearize_skip: int = _k(
        1, "updates; local SAM's ISAM2 checks for relinearization every this many updates "
        "(gtsam's default: 10; why not: docs/decisions.md)")
    robust_kernel: float | None = _k(
        None,
        "whitened units or null; Huber threshold k on the bearing-range factors, in "
        "standard deviations of the whitened residual: larger residuals weigh linearly, "
        "not quadratically (for real data with outliers; null = plain Gaussian)",
    )
    gate_covariance: str = _k(
        "condensed",
        "condensed | isam2; where local association takes the joint covariance of the "
        "predicted pose and the landmarks: the last condensed map's while it is of the "
        "current estimate, else ISAM2's (condensed, the cheaper), or always ISAM2's joint "
        "marginal (isam2, several times the cost, linearized where ISAM2 last "
        "relinearized each variable)",
    )
    gossip_max_maps: int | None = _k(
        None,
        "maps or null; at most this many cached maps per message to a contact and step, own "
        "first, then the newest (null = every map the contact lacks)",
    )


@dataclass(frozen=True)
class NeighborhoodConfig:
    """The neighborhood map: each robot's fusion of its own and up to k-1 others' maps.

    Every ``refresh_every`` steps a robot picks at most ``k`` condensed maps (its own
    first) among those it holds and could align with its own (see ``association``), and
    solves them together by Levenberg-Marquardt: the landmarks and the other maps' frames
    in its own frame. ``k`` bounds each robot's work whatever the team's size.
    """

    k: int = _k(
        4, "count; at most this many robots' condensed maps in a neighborhood, the own "
        "included (1 = every robot alone)"
    )
    refresh_every: int = _k(1, "steps; re-solve the neighborhood map every this many steps")
    max_iterations: int = _k(20, "count; Levenberg-Marquardt iterations per refresh")
    chain: bool = _k(
        False,
        "bool; unlabeled association: a cached map that matches no own map but a chosen "
        "neighbour's joins the neighborhood through that neighbour's frame, up to k maps "
        "in all (a map too distorted to match this robot's own still fuses; "
        "robot_agent/agent.py _chain)",
    )
    outvote: int | None = _k(
        None,
        "robots or null; unlabeled association with association.match_cluster_radius: where "
        "a cluster's largest landmark merges members of at least this many robots, the "
        "copies those robots do not share (another map's version of the cluster, a robot's "
        "extra members) are left out and the neighborhood re-solved (robot_agent/"
        "neighborhood.py outvoted; null = off)",
    )
    consistency_alpha: float | None = _k(
        None,
        "probability or null; unlabeled association: after the neighborhood solve, a "
        "neighbour's map whose residual fails the chi2 test at this significance (scaled by "
        "the neighborhood's median chi2 per dof) is left out and the rest solved again "
        "(null = every matched map is fused)",
    )
    outvote_centroid: float | None = _k(
        None,
        "m or null; with outvote: an outvoted map's copies of a cluster are not dropped but "
        "kept as their centroid, tied to the centroid of the cluster's agreed landmarks, "
        "this added in quadrature to its std (null = dropped; robot_agent/neighborhood.py "
        "resolve_outvoted)",
    )


@dataclass(frozen=True)
class AssociationConfig:
    """Map matching: which landmarks of two robots' maps are the same, and the frame between.

    In the default ``unlabeled`` mode a robot matches its own condensed map against each
    cached one by constellations of landmark triangles, fits a rigid transform and accepts
    it only past the quality and consistency guards below; failed pairs are searched again
    later with a back-off. The ``known`` mode uses the true landmark ids instead (an
    oracle for ablations: no robot could do it).
    """

    mode: str = _k(
        "unlabeled",
        "unlabeled | known; how detections and maps are associated: from the estimates "
        "alone (unlabeled, what a real robot can do) or by the world's true landmark ids "
        "(known, an oracle for ablations only)",
    )
    match_min_landmarks: int = _k(
        4, "count; correspondences needed before two robots' maps are fused"
    )
    match_tolerance: float = _k(0.3, "m; side-length tolerance of constellation triangles")
    match_chi2: float = _k(9.21, "chi2 (2 dof); per-landmark gate of a hypothesized transform")
    match_max_rms: float | None = _k(
        None,
        "m or null; a match whose inliers fit worse than this (root mean square after the "
        "rigid fit) is refused (null = no limit)",
    )
    match_max_chi2: float | None = _k(
        None,
        "chi2 per inlier or null; a match whose inliers' mean chi2 (2 dof, under the maps' "
        "covariances) is above this is refused (null = no limit)",
    )
    match_runner_ratio: float = _k(
        1.0,
        "ratio >= 1; a match is accepted only if its quality (inliers - conflicts) is at "
        "least this many times the best different hypothesis' (1 = the margin alone)",
    )
    match_min_quality: int = _k(
        6,
        "count; a match's quality (inliers - conflicts) must reach this before it is "
        "accepted: the guard against false matches between unrelated constellations",
    )
    match_conflict_radius: float = _k(
        1.0,
        "m; a landmark of the other map this close under a hypothesis but not gated in is "
        "a conflict (about the world's smallest landmark separation; 0 = no conflicts)",
    )
    match_min_side: float = _k(
        0.5, "m; constellation triangles with a shorter side are not used (too short to fix "
        "the rotation between the maps)"
    )
    match_cluster_radius: float | None = _k(
        None,
        "m or null; a match's pairs are chosen cluster by cluster (single linkage at this "
        "distance), members assigned with a free offset per cluster, ambiguous clusters "
        "left unpaired (robot_agent/cluster_pairs.py; null = each landmark gated to its "
        "nearest)",
    )
    match_cluster_tolerance: float = _k(
        0.15, "m; the largest residual RMS of a cluster's accepted member assignment"
    )
    retry_growth: int = _k(
        2, "landmarks; an unmatched pair in contact is searched again once its maps gained "
        "this many"
    )
    search_budget: int | None = _k(
        None,
        "searches or null; at most this many full map-matching searches per refresh, "
        "contacts first, then the pairs searched longest ago (null = unlimited); bounds the "
        "work per step whatever the team's size",
    )
    retry_every: int = _k(
        10, "steps; any unmatched pair is searched again after this, doubled per failure "
        "(at most 16x)"
    )
    cycle_check: bool = _k(
        False,
        "bool; two neighbours whose frame composed through the own matches fails are also "
        "searched directly (within search_budget); a direct match that contradicts the "
        "composition drops the weakest of the three matches (fewest inliers)",
    )
    track_shift: float | None = _k(
        None,
        "m or null; a verified match is kept without re-verifying it at a new map version "
        "while neither map gained or lost a landmark and no landmark of either moved this "
        "far since the verification (at most retry_every steps; null = re-verify at every "
        "new version)",
    )


@dataclass(frozen=True)
class RunConfig:
    """The run: how many steps, the seed, and how often the centralized reference is scored.

    The same config and seed give the same estimates bit for bit in every ``--mode``
    (``memory``, ``pool``, ``processes``). ``--steps`` and ``--seed`` on the command line
    set ``steps`` and ``seed``.
    """

    steps: int | None = _k(
        100, "steps or null; length of the run (a replay: at most the steps the dataset "
        "holds; null = all of them; a simulation needs a number)"
    )
    seed: int = _k(
        0, "integer >= 0; seeds every random draw (scenario, motion, noise, drops, the "
        "agents' hypothesis sampling): the same seed gives the same run"
    )
    centralized_every: int = _k(
        10,
        "steps; the world's centralized reference (scoring only, never seen by the agents) "
        "is updated and scored every this many steps (0 = only the final batch solve)",
    )


@dataclass(frozen=True)
class ReplayConfig:
    """How ``ddfsim replay`` turns a recorded dataset (UTIAS MRCLAM) into steps.

    The replay cuts the dataset's time into steps of ``dt`` s, integrates the commanded
    velocities into odometry and assigns each detection to the step whose window holds
    it (world_server/replay.py). Ignored by simulated runs.
    """

    dt: float = _k(0.2, "s; replay step: time between two steps of a dataset replay")
    robots_as: str = _k(
        "drop",
        "drop | contact; a detection of another robot is dropped (drop), or dropped and "
        "also links the two robots for that step (contact)",
    )
    compensate: bool = _k(
        True,
        "bool; re-express each detection at its step's time through the odometry between "
        "its own time and the step's (false = taken as if made at the step's time)",
    )
    odometry_lag: float = _k(
        0.0,
        "s; commanded velocities take effect this long after their time stamp (actuation "
        "lag of the robots; fit against Vicon: ddfsim calibrate mrclam PATH)",
    )
    turn_scale: float = _k(
        1.0,
        "ratio; the commanded turn rate is scaled by this before integration (a systematic "
        "turn calibration, fit against Vicon: ddfsim calibrate mrclam PATH)",
    )
    turn_rate_bias: float = _k(
        0.0,
        "rad/s; added to the commanded turn rate after turn_scale, in records commanding "
        "motion only (a robot standing still does not turn; fit with turn_scale: ddfsim "
        "calibrate mrclam PATH)",
    )
    repeats: str = _k(
        "nearest",
        "nearest | all; a landmark detected more than once in one step's window: keep only "
        "the detection nearest the step's time (the others dropped and counted as repeats), "
        "or keep them all",
    )
    until: str = _k(
        "truth",
        "truth | odometry; end where the first robot's Vicon truth ends, or where the first "
        "robot's odometry ends (a finished truth track holds its last pose; only for a robot "
        "the odometry says stands still)",
    )


@dataclass(frozen=True)
class FaultsConfig:
    """Faults injected at given steps (common/faults.py), so resilience is swept like any
    other parameter. Each key: entries separated by ``;``, ROBOTS in ``--robots`` syntax.

    A fault at step k acts before step k's inputs: a robot killed or stopped at k completes
    step k - 1 and nothing after; one restarted or continued at j steps j from the pose of
    its last completed step. ``ddfsim run --mode processes`` applies robot faults to the
    agent processes (SIGKILL and a restart with the agent's checkpoint journal, or
    without one with ``restart_from: neighbours``; SIGSTOP, SIGCONT); the memory and pool
    modes emulate them in the world (the same estimates; a kill with ``restart_from:
    neighbours`` has the agents forget the robot's state, ``Control`` ``forget``).
    Partitions are the link model's, in every mode. Agents never see this section.
    """

    kill: str | None = _k(None, "ROBOTS@STEP; ... or null; the robots' agents die at STEP")
    restart: str | None = _k(
        None, "ROBOTS@STEP; ... or null; killed robots' agents come back at STEP and resume "
        "from their last completed step")
    restart_from: str = _k(
        "checkpoint", "checkpoint | neighbours; what a restarted agent comes back with: its "
        "checkpoint journal (its state as it died), or nothing: it starts over and takes its "
        "map back from its neighbours' caches")
    stop: str | None = _k(
        None, "ROBOTS@STEP+N; ... or null; the robots' agents hang at STEP and continue N "
        "steps later")
    partition: str | None = _k(
        None, "GROUP|GROUP|...@STEP+N; ... or null; for N steps from STEP links only within "
        "each group of robots (a robot in no group is alone)")
    router_restart: str | None = _k(
        None, "STEP; ... or null; the router is killed and started again at STEP (process "
        "modes; nothing in memory mode)")


@dataclass(frozen=True)
class Config:
    world: WorldConfig = field(default_factory=WorldConfig)
    robots: RobotsConfig = field(default_factory=RobotsConfig)
    motion: MotionConfig = field(default_factory=MotionConfig)
    exploration: ExplorationConfig = field(default_factory=ExplorationConfig)
    sensing: SensingConfig = field(default_factory=SensingConfig)
    comms: CommsConfig = field(default_factory=CommsConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    neighborhood: NeighborhoodConfig = field(default_factory=NeighborhoodConfig)
    association: AssociationConfig = field(default_factory=AssociationConfig)
    run: RunConfig = field(default_factory=RunConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)

    def replace(self, **sections: Any) -> Config:
        """A copy with whole sections replaced (``cfg.replace(run=RunConfig(steps=5))``)."""
        return dataclasses.replace(self, **sections)

    def with_overrides(self, overrides: dict[str, Any], source: str = "--set") -> Config:
        """A validated copy with dotted keys (``{"neighborhood.k": 8}``) replaced."""
        raw = to_dict(self)
        _apply_overrides(raw, overrides, source)
        return from_dict(raw, source)


SECTIONS: dict[str, type] = {
    f.name: typing.get_type_hints(Config)[f.name] for f in dataclasses.fields(Config)
}


def key_doc(section: str, key: str) -> str:
    """The documentation string (unit first) of ``section.key``."""
    cls = SECTIONS[section]
    return next(f.metadata["doc"] for f in dataclasses.fields(cls) if f.name == key)


# The seed every agent holds in place of ``run.seed``: the world's seed fixes its noise,
# and an agent that knew it could rebuild the noise-free measurements (and, from the
# unshuffled order, the true landmark ids). The agents' own random draws (hypothesis
# sampling) come from this seed and the robot id, so one world seed still fixes every
# estimate.
AGENT_SEED = 0


def agent_config(cfg: Config) -> Config:
    """``cfg`` as an agent holds it: ``run.seed`` replaced by :data:`AGENT_SEED`, no
    ``faults`` (an agent is not told what will happen to it)."""
    if cfg.run.seed == AGENT_SEED and cfg.faults == FaultsConfig():
        return cfg
    return cfg.replace(run=dataclasses.replace(cfg.run, seed=AGENT_SEED),
                       faults=FaultsConfig())


def to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """Plain nested dict of a config (what ``config.yaml`` of a run holds)."""
    return dataclasses.asdict(cfg)


def dump(cfg: Config, path: Path) -> None:
    """Write the resolved config as YAML (written beside every run's outputs)."""
    write_atomic(path, yaml.safe_dump(to_dict(cfg), sort_keys=False))


# Upper bounds where a larger value would not be an experiment but a hang (start and
# landmark placement, plots): far above every shipped config and issue-33 scale (1,000
# robots), far below what stalls the world.
MAX_ROBOTS = 10_000
MAX_LANDMARKS = 100_000
MAX_OBSTACLES = 10_000
MAX_WORLD_SIZE = 100_000.0  # m

# A launch config is a few KB: anything larger is not one (and is not parsed).
MAX_CONFIG_BYTES = 1 << 20
# Sections hold keys, keys hold scalars: deeper nesting is no config (and, unchecked, a
# deep enough one exhausts the YAML composer's recursion).
MAX_CONFIG_DEPTH = 8


class _ConfigLoader(yaml.SafeLoader):
    """PyYAML's safe loader without aliases (one ``*a`` can stand for a billion nodes: the
    "billion laughs"), with a nesting bound (``MAX_CONFIG_DEPTH``) and no key given twice."""

    _depth = 0

    def compose_node(self, parent, index):  # noqa: ANN001, ANN201 - PyYAML's signature
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise yaml.YAMLError(f"line {ev.start_mark.line + 1}: a YAML alias (*{ev.anchor}); "
                                 "configs may not use aliases")
        if self._depth >= MAX_CONFIG_DEPTH:
            ev = self.peek_event()
            raise yaml.YAMLError(f"line {ev.start_mark.line + 1}: nested deeper than "
                                 f"{MAX_CONFIG_DEPTH} levels (sections hold keys, keys values)")
        self._depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):  # noqa: ANN001, ANN201 - PyYAML's
        # A key given twice would silently keep the last value: refused, with both lines.
        seen: dict[object, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                first = seen.setdefault(key, key_node.start_mark.line)
            except TypeError:  # an unhashable key: PyYAML's own error follows
                continue
            if first != key_node.start_mark.line:
                raise yaml.YAMLError(f"line {key_node.start_mark.line + 1}: key {key!r} given "
                                     f"twice (first on line {first + 1})")
        return super().construct_mapping(node, deep=deep)


def _parse_yaml(text: str, where: str) -> Any:
    """``text`` parsed by :class:`_ConfigLoader`; ConfigError naming ``where`` and the
    line when it is not YAML or is refused."""
    try:
        return yaml.load(text, Loader=_ConfigLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.MarkedYAMLError as exc:
        line = getattr(exc.problem_mark, "line", None)
        at = f" (line {line + 1})" if line is not None else ""
        raise ConfigError(f"{where}: not valid YAML{at}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(f"{where}: {exc}") from None


def _read_config(path: Path, where: str) -> Any:
    """The parsed YAML of config file ``path`` (at most ``MAX_CONFIG_BYTES``, UTF-8);
    ConfigError naming ``where`` otherwise."""
    try:
        data = read_capped(path, MAX_CONFIG_BYTES)
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read config: {exc.strerror}") from None
    except FileTooLarge:
        raise ConfigError(f"{where}: larger than {MAX_CONFIG_BYTES} bytes: not a config") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{where}: not UTF-8 text (byte {exc.start})") from None
    return _parse_yaml(text, where)


def _names(body: dict, where: str) -> None:
    """Refuse a mapping whose keys are not all strings (``1: x`` parses as an int key)."""
    for k in body:
        if not isinstance(k, str):
            raise ConfigError(f"{where}: names must be strings, got {k!r}")


def load(path: str | Path | None = None, overrides: dict[str, Any] | None = None,
         overrides_source: str = "--set") -> Config:
    """Load a launch config (default: ``launch_configs/default.yaml``), apply overrides.

    Raises ConfigError with a one-line message naming the file and the key, and
    ``overrides_source`` (the command-line flags they came from) when the overrides made
    a valid file invalid. An empty or comment-only file (or ``base:`` file) is refused: a
    file that says nothing is a mistake (a wrong or truncated file), not a request for
    every default.
    """
    path = Path(path) if path is not None else DEFAULT_CONFIG
    if not path.exists() and not path.is_absolute() and (LAUNCH_DIR / path).exists():
        path = LAUNCH_DIR / path
    raw = _read_config(path, str(path))
    if raw is None:
        # An empty (or comment-only) file is a mistake, not a request for every default.
        raise ConfigError(f"{path}: empty config (no sections, only comments or nothing)")
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections")
    _names(raw, str(path))
    raw = _resolve_base(raw, path, seen=(path.resolve(),))
    cfg = from_dict(raw, str(path))
    if overrides:
        raw = to_dict(cfg)
        # The file alone was valid: whatever fails now came from the overrides.
        _apply_overrides(raw, overrides, f"{path} {overrides_source}")
        cfg = from_dict(raw, f"{path} {overrides_source}")
    return cfg


def _resolve_base(raw: dict, path: Path, seen: tuple[Path, ...]) -> dict:
    """Merge ``base: other.yaml`` (relative to this file): this file's keys win."""
    base = raw.pop("base", None)
    if base is None:
        return raw
    if not isinstance(base, str):
        raise ConfigError(f"{path}: base: expected a file name, got {base!r}")
    bpath = (path.parent / base).resolve()
    if bpath in seen:
        raise ConfigError(f"{path}: base: {base} includes itself")
    if not bpath.is_file():
        raise ConfigError(f"{path}: base: cannot read {bpath}")
    braw = _read_config(bpath, f"{path}: base: {bpath}")
    if braw is None:
        raise ConfigError(f"{path}: base: {bpath} is an empty config (no sections)")
    if not isinstance(braw, dict):
        raise ConfigError(f"{bpath}: top level must be a mapping of sections")
    _names(braw, str(bpath))
    braw = _resolve_base(braw, bpath, seen + (bpath,))
    merged = {k: dict(v) if isinstance(v, dict) else v for k, v in braw.items()}
    for section, body in raw.items():
        if isinstance(body, dict) and isinstance(merged.get(section), dict):
            merged[section].update(body)
        else:
            merged[section] = body
    return merged


def parse_set(items: list[str] | None) -> dict[str, Any]:
    """Parse ``--set section.key=value`` items; values are YAML scalars (``null``, ``8``)."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item or "." not in item.split("=", 1)[0]:
            raise ConfigError(f"--set {item}: expected section.key=value")
        key, value = item.split("=", 1)
        try:
            out[key.strip()] = yaml.load(value, Loader=_ConfigLoader)  # noqa: S506
        except yaml.YAMLError:
            raise ConfigError(f"--set {item}: value is not a YAML scalar") from None
    return out


def _suggest(name: str, options: list[str]) -> str:
    close = difflib.get_close_matches(name, options, n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _apply_overrides(raw: dict, overrides: dict[str, Any], source: str) -> None:
    for dotted, value in overrides.items():
        section, _, key = dotted.partition(".")
        if section not in SECTIONS:
            raise ConfigError(
                f"{source}: unknown section '{section}'{_suggest(section, list(SECTIONS))}"
            )
        raw.setdefault(section, {})[key] = value


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp``; ints are accepted for floats."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)][0]
        return _coerce(value, inner, where)
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected true or false, got {value!r}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise ConfigError(f"{where}: expected an integer, got {value!r}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                raise ConfigError(f"{where}: must be finite, got {value!r}")
            return float(value)
        raise ConfigError(f"{where}: expected a number, got {value!r}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise ConfigError(f"{where}: expected a string, got {value!r}")
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover


def from_dict(raw: dict[str, Any], source: str = "<config>") -> Config:
    """Build and validate a Config from a nested dict."""
    sections: dict[str, Any] = {}
    _names(raw, source)
    for name, body in raw.items():
        if name not in SECTIONS:
            raise ConfigError(f"{source}: unknown section '{name}'{_suggest(name, list(SECTIONS))}")
        if body is None:
            body = {}
        if not isinstance(body, dict):
            raise ConfigError(f"{source}: {name}: expected a mapping of keys")
        _names(body, f"{source}: {name}")
        cls = SECTIONS[name]
        hints = typing.get_type_hints(cls)
        kwargs = {}
        for key, value in body.items():
            if key not in hints:
                raise ConfigError(
                    f"{source}: unknown key '{name}.{key}'{_suggest(key, list(hints))}"
                )
            if name == "faults" and isinstance(value, int) and not isinstance(value, bool):
                value = str(value)  # router_restart: 80 (YAML reads a lone step as a number)
            kwargs[key] = _coerce(value, hints[key], f"{source}: {name}.{key}")
        sections[name] = cls(**kwargs)
    cfg = Config(**sections)
    validate(cfg, source)
    return cfg


def _check(ok: bool, source: str, key: str, why: str) -> None:
    if not ok:
        raise ConfigError(f"{source}: {key}: {why}")


def landmark_capacity(world: WorldConfig) -> int:
    """Upper bound on landmarks the area can hold at the minimum separation (disc packing)."""
    sep = world.min_landmark_separation
    if sep <= 0:
        return 10**9
    # Each landmark owns a disc of radius sep/2; the discs fit in the area grown by sep/2.
    side = world.size + sep
    return int(_DISC_PACKING * side * side / (math.pi * (sep / 2.0) ** 2))


def planned_landmarks(world: WorldConfig) -> int:
    """Landmarks a world of this config places: 4 area corners, obstacle corners, extras.

    Obstacle corners are counted as rectangles (4 each), the larger case.
    """
    return 4 + 4 * world.obstacles + world.landmarks


def validate(cfg: Config, source: str = "<config>") -> None:
    """Reject values that cannot make a world; one line naming file and key."""
    w, r, m, e, s, c = cfg.world, cfg.robots, cfg.motion, cfg.exploration, cfg.sensing, cfg.comms
    a, n, asc, run = cfg.agent, cfg.neighborhood, cfg.association, cfg.run
    _check(0 < w.size <= MAX_WORLD_SIZE, source, "world.size",
           f"must be in (0, {MAX_WORLD_SIZE:g}] m, got {w.size}")
    _check(0 <= w.obstacles <= MAX_OBSTACLES, source, "world.obstacles",
           f"must be in [0, {MAX_OBSTACLES}], got {w.obstacles}")
    _check(0 <= w.landmarks <= MAX_LANDMARKS, source, "world.landmarks",
           f"must be in [0, {MAX_LANDMARKS}], got {w.landmarks}")
    _check(0 <= w.rectangle_fraction <= 1, source, "world.rectangle_fraction", "must be in [0, 1]")
    _check(w.obstacle_edge_mean > 0, source, "world.obstacle_edge_mean", "must be > 0 m")
    _check(w.obstacle_edge_std >= 0, source, "world.obstacle_edge_std", "must be >= 0 m")
    _check(w.obstacle_angle_std >= 0, source, "world.obstacle_angle_std", "must be >= 0 rad")
    _check(
        w.min_landmark_separation >= 0, source, "world.min_landmark_separation", "must be >= 0 m"
    )
    _check(w.placement_tries > 0, source, "world.placement_tries", "must be > 0")
    cap = landmark_capacity(w)
    need = planned_landmarks(w)
    _check(
        need <= cap,
        source,
        "world.landmarks",
        f"{need} landmarks (4 area corners + up to {4 * w.obstacles} obstacle corners + "
        f"{w.landmarks} free) cannot be placed {w.min_landmark_separation} m apart in a "
        f"{w.size} m square (at most {cap})",
    )
    _check(0 < r.count <= MAX_ROBOTS, source, "robots.count",
           f"must be in [1, {MAX_ROBOTS}], got {r.count}")
    _check(r.speed >= 0, source, "robots.speed", f"must be >= 0 m/s, got {r.speed}")
    _check(r.start_distance_min >= 0, source, "robots.start_distance_min", "must be >= 0 m")
    _check(r.start_distance_max >= 0, source, "robots.start_distance_max", "must be >= 0 m")
    _check(r.clearance >= 0, source, "robots.clearance", "must be >= 0 m")
    _check(
        r.start_distance_max >= r.start_distance_min or r.count == 1,
        source,
        "robots.start_distance_max",
        f"{r.start_distance_max} m is less than robots.start_distance_min "
        f"{r.start_distance_min} m",
    )
    if r.count > 1 and r.start_distance_min > 0:
        # Starts are discs of radius d_min/2 inside the area and inside the start disc.
        reach = min(w.size, 2 * r.start_distance_max + r.start_distance_min)
        side = min(w.size - 2 * r.clearance, reach) + r.start_distance_min
        cap_r = int(_DISC_PACKING * side * side / (math.pi * (r.start_distance_min / 2) ** 2))
        _check(
            r.count <= cap_r,
            source,
            "robots.count",
            f"{r.count} robots cannot start {r.start_distance_min} m apart within "
            f"{r.start_distance_max} m of each other in a {w.size} m square (at most {cap_r})",
        )
    _check(
        2 * r.clearance < w.size, source, "robots.clearance", "leaves no free space in the area"
    )
    _check(m.dt > 0, source, "motion.dt", f"must be > 0 s, got {m.dt}")
    _check(m.steering_std >= 0, source, "motion.steering_std", "must be >= 0 rad/s")
    _check(m.max_steering_rate >= 0, source, "motion.max_steering_rate", "must be >= 0 rad/s")
    _check(m.odometry_sigma_xy > 0, source, "motion.odometry_sigma_xy", "must be > 0 m")
    _check(m.odometry_sigma_y is None or m.odometry_sigma_y > 0, source,
           "motion.odometry_sigma_y", "must be null or > 0 m")
    wc = cfg.world
    _check(wc.landmark_clusters >= 0, source, "world.landmark_clusters", "must be >= 0")
    _check(0 < wc.cluster_spacing_min <= wc.cluster_spacing_max, source,
           "world.cluster_spacing_min", "must be > 0 and <= world.cluster_spacing_max")
    _check(wc.cluster_separation > 0, source, "world.cluster_separation", "must be > 0 m")
    _check(0 < m.odometry_turn_scale <= 10, source, "motion.odometry_turn_scale",
           "must be in (0, 10]")
    _check(abs(m.odometry_turn_bias) <= 1, source, "motion.odometry_turn_bias",
           "must be within 1 rad per step")
    _check(1 <= cfg.sensing.frames <= 100, source, "sensing.frames", "must be in 1..100")
    _check(0 < cfg.sensing.frame_detection <= 1, source, "sensing.frame_detection",
           "must be in (0, 1]")
    _check(0 < cfg.sensing.detection_probability <= 1, source, "sensing.detection_probability",
           "must be in (0, 1]")
    _check(cfg.sensing.detection_range_50 is None or cfg.sensing.detection_range_50 > 0,
           source, "sensing.detection_range_50", "must be null or > 0 m")
    _check(cfg.sensing.detection_range_width > 0, source, "sensing.detection_range_width",
           "must be > 0 m")
    ag = cfg.agent
    _check(ag.relinearize_threshold > 0, source, "agent.relinearize_threshold", "must be > 0")
    _check(ag.relinearize_skip >= 1, source, "agent.relinearize_skip", "must be >= 1")
    _check(m.odometry_sigma_theta > 0, source, "motion.odometry_sigma_theta", "must be > 0 rad")
    _check(
        e.radius is None or e.radius > 0, source, "exploration.radius", "must be > 0 m or null"
    )
    _check(e.radius is None or e.radius <= w.size * math.sqrt(2), source, "exploration.radius",
           f"must be at most the world's diagonal ({w.size * math.sqrt(2):g} m): a larger one "
           "bounds nothing (use null)")
    _check(e.circle_bias >= 0, source, "exploration.circle_bias", "must be >= 0")
    _check(s.range > 0, source, "sensing.range", f"must be > 0 m, got {s.range}")
    _check(
        s.fov is None or 0 < s.fov <= 2 * math.pi, source, "sensing.fov", "must be in (0, 2 pi]"
    )
    _check(s.sigma_range > 0, source, "sensing.sigma_range", "must be > 0 m")
    _check(s.sigma_range_per_m is None or 0 < s.sigma_range_per_m <= 1, source,
           "sensing.sigma_range_per_m", "must be null or in (0, 1] m per m")
    _check(s.sigma_bearing > 0, source, "sensing.sigma_bearing", "must be > 0 rad")
    _check(c.range > 0, source, "comms.range", f"must be > 0 m, got {c.range}")
    _check(0 <= c.drop_probability < 1, source, "comms.drop_probability", "must be in [0, 1)")
    _check(c.delay_steps >= 0, source, "comms.delay_steps", "must be >= 0")
    _check(
        c.byte_budget is None or c.byte_budget > 0, source, "comms.byte_budget", "must be > 0"
    )
    _check(c.max_message_bytes > 0, source, "comms.max_message_bytes", "must be > 0")
    _check(a.condense_every >= 1, source, "agent.condense_every", "must be >= 1 step")
    _check(a.prior_sigma_xy > 0, source, "agent.prior_sigma_xy", "must be > 0 m")
    _check(a.prior_sigma_theta > 0, source, "agent.prior_sigma_theta", "must be > 0 rad")
    _check(a.association_gate > 0, source, "agent.association_gate", "must be > 0")
    _check(
        a.relocalize_after is None or a.relocalize_after >= 1,
        source, "agent.relocalize_after", "must be null or >= 1",
    )
    _check(
        a.association_max_range is None or a.association_max_range > 0,
        source, "agent.association_max_range", "must be null or > 0 m",
    )
    _check(
        a.range_sigma_per_m is None or a.range_sigma_per_m > 0,
        source, "agent.range_sigma_per_m", "must be null or > 0",
    )
    _check(a.relocalize_window >= 1, source, "agent.relocalize_window", "must be >= 1")
    _check(a.relocalize_margin >= 0, source, "agent.relocalize_margin", "must be >= 0")
    _check(
        a.relocalize_min_landmarks >= 1, source, "agent.relocalize_min_landmarks", "must be >= 1"
    )
    _check(
        a.relocalize_new_distance > 0, source, "agent.relocalize_new_distance", "must be > 0"
    )
    _check(
        a.reassociate_every is None or a.reassociate_every >= 1,
        source, "agent.reassociate_every", f"must be null or >= 1 step, got {a.reassociate_every}",
    )
    _check(
        a.reassociate_every is None or a.condense_lag is None,
        source, "agent.reassociate_every", "needs agent.condense_lag null: a rebuilt local "
        "graph has no folded part for the lagged condenser to keep",
    )
    _check(
        a.reassociate_min_detections >= 1, source, "agent.reassociate_min_detections",
        f"must be >= 1, got {a.reassociate_min_detections}",
    )
    _check(
        a.reassociate_rounds >= 1, source, "agent.reassociate_rounds",
        f"must be >= 1, got {a.reassociate_rounds}",
    )
    _check(
        a.reassociate_more_members >= 0, source, "agent.reassociate_more_members",
        f"must be >= 0, got {a.reassociate_more_members}",
    )
    _check(
        a.reassociate_confidence is None or 0.5 <= a.reassociate_confidence < 1,
        source, "agent.reassociate_confidence",
        f"must be null or in [0.5, 1), got {a.reassociate_confidence}",
    )
    _check(
        a.reassociate_radius > 0,
        source, "agent.reassociate_radius", f"must be > 0 m, got {a.reassociate_radius}",
    )
    _check(
        a.relocalize_min_span is None or a.relocalize_min_span > 0,
        source, "agent.relocalize_min_span", "must be null or > 0 m",
    )
    _check(
        a.new_landmark_gate >= a.association_gate,
        source,
        "agent.new_landmark_gate",
        "must be >= agent.association_gate",
    )
    _check(a.republish_shift >= 0, source, "agent.republish_shift", "must be >= 0 m")
    _check(
        a.condense_lag is None or a.condense_lag >= 1,
        source,
        "agent.condense_lag",
        f"must be null or >= 1 step, got {a.condense_lag}",
    )
    _check(
        a.gossip_max_maps is None or a.gossip_max_maps >= 1,
        source,
        "agent.gossip_max_maps",
        f"must be null or >= 1, got {a.gossip_max_maps}",
    )
    _check(
        a.republish_information >= 0, source, "agent.republish_information", "must be >= 0"
    )
    _check(
        a.robust_kernel is None or a.robust_kernel > 0, source, "agent.robust_kernel",
        "must be > 0 or null",
    )
    _check(n.k >= 1, source, "neighborhood.k", f"must be >= 1, got {n.k}")
    _check(n.refresh_every >= 1, source, "neighborhood.refresh_every", "must be >= 1 step")
    _check(n.max_iterations >= 1, source, "neighborhood.max_iterations", "must be >= 1")
    _check(n.outvote is None or n.outvote >= 2, source, "neighborhood.outvote",
           "must be null or >= 2 robots")
    _check(n.outvote is None or asc.match_cluster_radius is not None, source,
           "neighborhood.outvote", "needs association.match_cluster_radius (its clusters)")
    _check(n.consistency_alpha is None or 0.0 < n.consistency_alpha < 1.0, source,
           "neighborhood.consistency_alpha", "must be null or in (0, 1)")
    _check(n.outvote_centroid is None or n.outvote_centroid >= 0, source,
           "neighborhood.outvote_centroid", "must be null or >= 0 m")
    _check(n.outvote_centroid is None or n.outvote is not None, source,
           "neighborhood.outvote_centroid", "needs neighborhood.outvote (what it keeps)")
    _check(a.relocalize_prior in ("fixed", "marginal"), source, "agent.relocalize_prior",
           f"must be 'fixed' or 'marginal', got {a.relocalize_prior!r}")
    _check(
        a.gate_covariance in ("condensed", "isam2"),
        source,
        "agent.gate_covariance",
        f"must be 'condensed' or 'isam2', got {a.gate_covariance!r}",
    )
    _check(
        asc.mode in ("unlabeled", "known"),
        source,
        "association.mode",
        f"must be 'unlabeled' or 'known', got {asc.mode!r}",
    )
    _check(asc.match_min_landmarks >= 3, source, "association.match_min_landmarks", "must be >= 3")
    _check(asc.match_tolerance > 0, source, "association.match_tolerance", "must be > 0 m")
    _check(asc.match_chi2 > 0, source, "association.match_chi2", "must be > 0")
    _check(asc.match_min_quality >= 1, source, "association.match_min_quality", "must be >= 1")
    _check(
        asc.match_conflict_radius >= 0, source, "association.match_conflict_radius",
        "must be >= 0 m",
    )
    _check(asc.match_min_side >= 0, source, "association.match_min_side", "must be >= 0 m")
    _check(asc.match_cluster_radius is None or asc.match_cluster_radius > 0, source,
           "association.match_cluster_radius", "must be null or > 0 m")
    _check(asc.match_cluster_tolerance > 0, source, "association.match_cluster_tolerance",
           "must be > 0 m")
    _check(
        asc.match_runner_ratio >= 1, source, "association.match_runner_ratio", "must be >= 1"
    )
    _check(
        asc.match_max_rms is None or asc.match_max_rms > 0,
        source,
        "association.match_max_rms",
        f"must be null or > 0 m, got {asc.match_max_rms}",
    )
    _check(
        asc.match_max_chi2 is None or asc.match_max_chi2 > 0,
        source, "association.match_max_chi2", f"must be null or > 0, got {asc.match_max_chi2}",
    )
    _check(asc.retry_growth >= 1, source, "association.retry_growth", "must be >= 1")
    _check(asc.retry_every >= 1, source, "association.retry_every", "must be >= 1 step")
    _check(
        asc.track_shift is None or asc.track_shift >= 0,
        source,
        "association.track_shift",
        f"must be null or >= 0 m, got {asc.track_shift}",
    )
    _check(
        asc.search_budget is None or asc.search_budget >= 1,
        source,
        "association.search_budget",
        f"must be null or >= 1, got {asc.search_budget}",
    )
    _check(run.steps is None or run.steps >= 0, source, "run.steps",
           f"must be null or >= 0, got {run.steps}")
    _check(run.seed >= 0, source, "run.seed", f"must be >= 0, got {run.seed}")
    _check(
        run.centralized_every >= 0, source, "run.centralized_every",
        f"must be >= 0 steps, got {run.centralized_every}",
    )
    rp = cfg.replay
    _check(rp.dt > 0, source, "replay.dt", f"must be > 0 s, got {rp.dt}")
    _check(
        rp.robots_as in ("drop", "contact"),
        source,
        "replay.robots_as",
        f"must be 'drop' or 'contact', got {rp.robots_as!r}",
    )
    _check(
        rp.repeats in ("nearest", "all"),
        source,
        "replay.repeats",
        f"must be 'nearest' or 'all', got {rp.repeats!r}",
    )
    _check(rp.odometry_lag >= 0, source, "replay.odometry_lag", "must be >= 0 s")
    _check(rp.turn_scale > 0, source, "replay.turn_scale", "must be > 0")
    _check(
        rp.until in ("truth", "odometry"),
        source,
        "replay.until",
        f"must be 'truth' or 'odometry', got {rp.until!r}",
    )
    _check(cfg.faults.restart_from in ("checkpoint", "neighbours"), source,
           "faults.restart_from",
           f"must be 'checkpoint' or 'neighbours', got {cfg.faults.restart_from!r}")
    try:
        fault_schedule(cfg)
    except FaultError as exc:
        raise ConfigError(f"{source}: {exc}") from None


def fault_schedule(cfg: Config) -> list[Fault]:
    """The ``faults`` section as events sorted by step (common/faults.py); FaultError
    naming the key and entry when impossible."""
    return parse_faults(dataclasses.asdict(cfg.faults), cfg.robots.count, cfg.run.steps)
