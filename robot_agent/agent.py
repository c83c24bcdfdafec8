"""One robot's DDF-SAM agent: ``Agent.step(StepInput) -> (Outgoing, StepReport)``.

A step (DESIGN.md, "One step", point 3):

1. apply the delivered maps to the cache, in (sender, step) order, so arrival order
   never matters;
2. associate this step's measurements (nearest neighbour with a Mahalanobis gate, or truth
   ids in the ``association: known`` oracle mode) and update local SAM (ISAM2);
3. every ``agent.condense_every`` steps: condense the local map (every pose eliminated)
   into the robot's own cache entry, version = step;
4. every ``neighborhood.refresh_every`` steps: match the own map against cached maps
   (constellations; re-matched only when either map changed), pick at most K-1 others
   (:func:`~robot_agent.neighborhood.select_neighbors`), match the chosen others among
   themselves (so landmarks two neighbours share but this robot never saw are fused too),
   and solve the neighborhood graph warm-started from the previous solution;
5. send each contact the cache entries it has not yet been sent (multi-hop gossip) and
   report metrics, associations, the local map and the neighborhood map.

A robot that comes back without its state (it rejoined without a checkpoint: its first
input is a resume input, ``StepInput.resume_from``) starts over: a new local map from its
pose then (the frame's origin, ``StepReport.frame_step``), new landmark ids numbered from
:func:`started_over_first_id` (apart from those of its old map), and every message it sends
says so (``Outgoing.started_over``). Its contacts send their caches again, its own last
map from before among them (robot_agent/cache.py); once that map matches its new one
(a map match, as with any neighbour's), it takes it back (:meth:`Agent._take_back`):
the new graph moves into the old map's frame with the old map as a prior on its
landmarks (:meth:`~robot_agent.local_sam.LocalSAM.adopt`), the matched landmarks take
the old ids (``StepReport.relabels``), and it maps on as if it had never gone.

Everything is a function of the inputs and the seed: ``run.seed`` and the robot id seed
the one generator (hypothesis subsampling of map matching). The agent never sees truth
except truth ids in the oracle mode and its true start with ``agent.known_start``.

Pure module (``time.perf_counter`` only measures the reported times).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace

import gtsam
import msgspec
import numpy as np

from common.config import Config, agent_config
from common.messages import (
    EMPTY_NEIGHBORHOOD,
    MAX_LANDMARK_ID,
    SCHEMA_VERSION,
    Array,
    CondensedMap,
    MapMessage,
    Metrics,
    NeighborhoodMap,
    Outgoing,
    StepInput,
    StepReport,
)
from common.rng import generator
from robot_agent.association import (
    FrameLink,
    KnownAssociator,
    Match,
    MatchParams,
    match_known,
    match_maps,
)
from robot_agent.cache import MapCache
from robot_agent.condense import (
    Condensed,
    LaggedCondenser,
    condense,
    from_message,
    to_message,
)
from robot_agent.decoded_maps import DecodedMaps
from robot_agent.local_sam import LocalSAM, default_isam2_params, pose_key, pose_step
from robot_agent.neighborhood import (
    NeighborhoodResult,
    inconsistent_map,
    resolve_outvoted,
    select_neighbors,
    solve_neighborhood,
)
from robot_agent.reassociate import DetectionLog, last_relabels, reassociate
from robot_agent.relocalize import LocalAssociator


def _implausible(
    cm: CondensedMap, step: int, robots: int,
    decode: Callable[[CondensedMap], Condensed] = from_message,
) -> tuple[str | None, Condensed | None]:
    """Why ``cm`` cannot be a robot's condensed map at ``step`` (or None), and its numpy
    form when it can (decoded by ``decode`` and factored once: the cache keeps it)."""
    if not 0 <= cm.robot < robots:
        return f"origin robot {cm.robot} not in the team", None
    if cm.version > step:
        return f"version {cm.version} is after step {step}", None
    ids = cm.landmark_ids.numpy(check=False)
    if ids.size and (int(ids.min()) < 0 or int(ids.max()) > MAX_LANDMARK_ID):
        return "landmark id out of range", None
    decoded = decode(cm)
    if decoded.size and decoded.cholesky is None:
        return "information matrix not positive definite", None
    return None, decoded


# Two frames of one map "disagree" when its centroid lands this far apart under them, or
# they differ by this angle: far above the few cm and hundredths of a radian between two true
# matches of one pair, far below what a chance alignment is off by (metres, tenths of rad).
CYCLE_SHIFT = 1.0  # m
CYCLE_ANGLE = 0.1  # rad


def frames_disagree(t1: gtsam.Pose2, t2: gtsam.Pose2, points: np.ndarray) -> bool:
    """Whether two poses of one map's frame disagree (``CYCLE_SHIFT``, ``CYCLE_ANGLE``),
    judged at the centroid of ``points`` (n, 2) m in that map's frame."""
    c = np.asarray(points, float).reshape(-1, 2).mean(0) if len(points) else np.zeros(2)
    shift = np.linalg.norm(np.asarray(t1.transformFrom(c)) - np.asarray(t2.transformFrom(c)))
    return bool(shift > CYCLE_SHIFT or abs(t1.between(t2).theta()) > CYCLE_ANGLE)


@dataclass
class _MatchEntry:
    """The last match attempt of two maps: versions and landmarks it used, and its result."""

    key: tuple[int, int]  # (version of map a, version of map b)
    ids: tuple[np.ndarray, np.ndarray]  # landmark ids of map a and b then
    step: int  # the step of the attempt
    match: Match | None
    failures: int = 0  # full searches in a row that found no match
    # The maps' ids and means when ``match`` was verified (association.track_shift).
    verified: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None


def _changed_landmarks(before: np.ndarray, now: np.ndarray) -> int:
    """How many landmark ids are in only one of ``before`` and ``now`` (gained or lost)."""
    if before.shape == now.shape and np.array_equal(before, now):
        return 0
    return int(np.setxor1d(before, now).size)


def started_over_first_id(step: int) -> int:
    """The first landmark id of a robot that started over at ``step``: 2**31 + 4096 step
    (steps modulo 2**18, leaving 2**30 ids below ``MAX_LANDMARK_ID``), above every id of
    a map begun at step 0 (ids count up from 0 and stay below 2**31) and apart from the
    ids of an incarnation begun at another step while each step adds fewer than 4096
    landmarks. An id the map taken back also uses
    for another landmark is renamed then (:meth:`Agent._take_back`)."""
    return 2**31 + 4096 * (int(step) % 2**18)


class Agent:
    """The DDF-SAM agent of robot ``robot`` under config ``cfg``.

    ``maps``: received maps' numpy forms shared with the other agents of this process (a
    pool's :class:`DecodedMaps`), or None to decode every received map itself.
    """

    def __init__(self, robot: int, cfg: Config, maps: DecodedMaps | None = None) -> None:
        self.robot = int(robot)
        # Never the world's seed (common.config.agent_config): it would be a truth channel.
        cfg = agent_config(cfg)
        self.cfg = cfg
        self._decode = maps.get if maps is not None else from_message
        self.known_association = cfg.association.mode == "known"
        self.known_frames = cfg.agent.known_start
        self.sam: LocalSAM | None = None
        self.cache = MapCache(self.robot, self._decode)
        self.known = KnownAssociator() if self.known_association else None
        self.local_association = LocalAssociator.from_config(cfg)
        # Committed detections, kept for re-association (agent.reassociate_every).
        every = cfg.agent.reassociate_every
        self.reassociate_every = None if self.known_association else every
        self.detections = DetectionLog() if self.reassociate_every else None
        self.reassociations = 0  # rebuilds of the local graph so far
        self.params = MatchParams.from_config(cfg.association)
        self.rng = generator(cfg.run.seed, "agent_match", self.robot)
        self.own: Condensed | None = None
        lag = cfg.agent.condense_lag
        self.condenser = LaggedCondenser(lag) if lag is not None else None
        self.neighborhood: NeighborhoodResult | None = None
        self._matches: dict[tuple[int, int], _MatchEntry] = {}
        # Direct searches between two neighbours (association.cycle_check).
        self._direct: dict[tuple[int, int], _MatchEntry] = {}
        self.cycle_drops = 0  # own matches dropped as the weakest of an inconsistent cycle
        self.inconsistent_drops = 0  # neighbours left out by neighborhood.consistency_alpha
        self._contacts: set[int] = set()  # robots linked to us this step
        self._nb_signature: tuple | None = None  # the maps (versions) of the last solve
        self._nb_reused = False  # the last refresh kept the previous solution
        self._searches_left: int | None = None  # full map searches left this refresh
        self._chosen: set[int] = set()  # the robots of the last neighborhood
        self.rejected = 0  # delivered maps dropped as implausible (see _screen)
        self.neighborhood_failures = 0  # refreshes gtsam could not solve
        self.last_step = -1
        # Starting over (module docstring): the step it started at (None: it began at step
        # 0), the step whose pose is its frame's origin, and, until it took its old map
        # back, every step's associations as they are now (step -> ids), for the relabel
        # rows; and the returned map, screened and decoded once.
        self.started_over: int | None = None
        self.frame_step = 0
        self._since: dict[int, np.ndarray] | None = None
        self._returned: Condensed | None = None
        self._take_backs: dict[tuple[int, int], _MatchEntry] = {}
        self.took_back: tuple[int, int] | None = None  # (version of the map, step)

    # --- map matching --------------------------------------------------------------

    def _match(
        self,
        a: Condensed,
        b: Condensed,
        prior: gtsam.Pose2 | None,
        table: dict[tuple[int, int], _MatchEntry] | None = None,
        params: MatchParams | None = None,
    ) -> Match | None:
        """Match map b into map a (a's frame), cached by the two maps' versions.

        ``prior``: b's frame in a's composed through this robot's own matches (two
        neighbours): only that transform is verified, never searched around (at paper
        scale a search where the composed frame failed found chance alignments, e.g.
        paper_50.yaml robot 2 at step 198: 6 inliers, all wrong). ``table``: the cache
        of attempts (default the agent's matches; the cycle check keeps its direct
        searches between neighbours apart from their composed verifications).
        ``params``: the acceptance thresholds (default the agent's)."""
        table = self._matches if table is None else table
        p = self.params if params is None else params
        key = (int(a.robot), int(b.robot))
        entry = table.get(key)
        versions = (int(a.version), int(b.version))
        if entry is not None and entry.key == versions:
            return entry.match
        if prior is None and self._unchanged(entry, a, b):
            # Incremental tracking: the same landmarks on both sides, barely moved since the
            # verification, give the same pairs; at paper scale most new versions only
            # refine the means, and re-verifying each would be most of the tracking time.
            entry.key = versions
            return entry.match
        failures = 0
        if entry is not None and entry.match is None and prior is None:
            # A full search that failed is only worth repeating when an overlap became
            # likely: the other robot is in contact now (robots in comms range see the
            # same landmarks) and the maps gained landmarks; otherwise after a wait. Both
            # the growth and the wait double with every failure: at paper scale most pairs
            # in range have maps that do not overlap, and re-trying their searches at every
            # new landmark would be most of the agents' time.
            failures = entry.failures
            asc = self.cfg.association
            backoff = 2 ** min(failures - 1, 4)
            wait = asc.retry_every * backoff
            growth = asc.retry_growth * backoff
            near = (
                int(b.robot) in self._contacts
                if int(a.robot) == self.robot
                else bool({int(a.robot), int(b.robot)} & self._contacts)
            )
            if int(a.robot) == int(b.robot):
                # Its own old map (taking it back): one pair, searched again at every
                # landmark gained (the overlap grows as it drives back over the old map).
                near, growth, wait = True, 1, asc.retry_every
            # The maps' change counts the landmarks gained or lost since the attempt, not
            # the change in size: a re-associated map (agent.reassociate_every) has fresh
            # ids or merged ones and is often smaller, and is a new map to match all the
            # same. Without re-association ids only grow, and the two counts are equal.
            if (
                not (near and _changed_landmarks(entry.ids[0], a.ids)
                     + _changed_landmarks(entry.ids[1], b.ids) >= growth)
                and self.last_step - entry.step < wait
            ):
                return None
        if prior is None and (entry is None or entry.match is None) and not (
            self.known_association or self.known_frames
        ):
            # A full search: within this step's budget (association.search_budget).
            if self._searches_left is not None:
                if self._searches_left <= 0:
                    return None
                self._searches_left -= 1
        if self.known_association:
            m = match_known(
                a.ids, a.mean, a.covariance_blocks, b.ids, b.mean, b.covariance_blocks,
                min_landmarks=p.min_landmarks,
            )
        elif self.known_frames:
            m = match_maps(
                a.mean, a.covariance_blocks, b.mean, b.covariance_blocks, p,
                self.rng, known_transform=gtsam.Pose2(),
            )
        else:
            composed = prior is not None
            if prior is None and entry is not None and entry.match is not None:
                prior = entry.match.transform
            m = match_maps(
                a.mean, a.covariance_blocks, b.mean, b.covariance_blocks, p,
                self.rng, prior=prior, search=not composed,
            )
        if m is not None and m.inliers < p.min_landmarks:
            m = None
        verified = None
        if m is not None and self.cfg.association.track_shift is not None:
            verified = (a.ids, b.ids, a.mean, b.mean)
        table[key] = _MatchEntry(
            versions, (a.ids, b.ids), self.last_step, m, 0 if m is not None else failures + 1,
            verified,
        )
        return m

    def _unchanged(self, entry: _MatchEntry | None, a: Condensed, b: Condensed) -> bool:
        """Whether ``entry``'s verified match still holds for maps ``a`` and ``b`` without
        re-verifying it (``association.track_shift``): the same landmark ids in both, no
        mean moved by ``track_shift`` m since the verification, and that verification at
        most ``retry_every`` steps ago."""
        shift = self.cfg.association.track_shift
        if shift is None or entry is None or entry.match is None or entry.verified is None:
            return False
        if self.last_step - entry.step >= self.cfg.association.retry_every:
            return False
        ids_a, ids_b, mean_a, mean_b = entry.verified
        return (
            np.array_equal(ids_a, a.ids)
            and np.array_equal(ids_b, b.ids)
            and float(np.max(np.abs(a.mean - mean_a), initial=0.0)) < shift
            and float(np.max(np.abs(b.mean - mean_b), initial=0.0)) < shift
        )

    def _refresh_neighborhood(self) -> NeighborhoodResult:
        own = self.own
        assert own is not None
        cache = self.cache
        matches: dict[int, Match] = {}
        budget = self.cfg.association.search_budget
        self._searches_left = None if budget is None else int(budget)

        def waited(r: int) -> tuple[bool, int, int]:
            # Contacts first (an overlap is likeliest), then the pairs searched longest ago
            # (never: first), so a budget reaches every cached map in turn.
            e = self._matches.get((self.robot, r))
            return (r not in self._contacts, -1 if e is None else e.step, r)

        stale: set[int] = set()
        every = self.cfg.association.retry_every
        for r in sorted(cache.others(), key=waited):
            cm = cache.decoded(r)
            if cm is None or cm.size == 0:
                continue
            e = self._matches.get((self.robot, r))
            if (
                e is not None
                and e.match is not None
                and e.key != (int(own.version), int(cm.version))
                and r not in self._chosen
                and self.last_step - e.step < every
            ):
                # A match of older versions, to robots outside the neighborhood: good
                # enough to rank them (re-tracking every matched robot at every new
                # version would cost a large share of the matching time); re-tracked once
                # chosen.
                matches[r] = e.match
                stale.add(r)
                continue
            m = self._match(own, cm, None)
            if m is not None:
                matches[r] = m
        versions = {r: v for r, v in cache.versions().items() if r != self.robot}
        inliers = {r: m.inliers for r, m in matches.items()}
        chosen = select_neighbors(
            self.robot, versions, inliers, self.cfg.neighborhood.k,
            known_frames=self.known_frames,
        )
        for r in [r for r in chosen if r in stale]:
            m = self._match(own, cache.decoded(r), None)
            if m is None:
                matches.pop(r)
                inliers.pop(r)
            else:
                matches[r] = m
                inliers[r] = m.inliers
        if stale & set(chosen):
            chosen = select_neighbors(
                self.robot, versions, inliers, self.cfg.neighborhood.k,
                known_frames=self.known_frames,
            )
            # Only robots whose match is of the maps at hand enter (a stale one that the
            # re-selection brought in waits for the next refresh).
            now = int(own.version)
            chosen = [r for r in chosen if r not in stale or (
                r in matches and self._matches[(self.robot, r)].key == (now, versions[r]))]
        if self.cfg.association.cycle_check and not (self.known_association or self.known_frames):
            chosen = self._check_cycles(chosen, matches)
        frame_of = {r: matches[r].transform for r in chosen if r in matches}
        if self.cfg.neighborhood.chain and not (self.known_association or self.known_frames):
            chained = self._chain(chosen, frame_of, set(matches))
            frame_of.update(chained)
            chosen = chosen + sorted(chained)
        self._chosen = set(chosen)
        others = [cache.decoded(r) for r in chosen]
        # The same maps (by version) as the last solve give the same links and the same
        # optimum: keep that solution instead of re-solving it.
        signature = (int(own.version), tuple((r, int(cm.version)) for r, cm in zip(
            chosen, others, strict=True)))
        if self.neighborhood is not None and signature == self._nb_signature:
            self._nb_reused = True
            return self.neighborhood
        # Set once the solve succeeded: a failed one keeps the previous solution, which is
        # not the solution of these maps.
        self._nb_signature = None
        self._nb_reused = False
        links: list[FrameLink] = [
            matches[r].link(self.robot, own.ids, r, cm.ids)
            for r, cm in zip(chosen, others, strict=True)
            if r in matches
        ]
        # Neighbours matched among themselves, from the frames composed through us.
        for ia in range(len(chosen)):
            for ib in range(ia + 1, len(chosen)):
                ra, rb = chosen[ia], chosen[ib]
                prior = None
                if ra in frame_of and rb in frame_of:
                    prior = frame_of[ra].inverse().compose(frame_of[rb])
                m = self._match(others[ia], others[ib], prior)
                if m is not None:
                    links.append(m.link(ra, others[ia].ids, rb, others[ib].ids))
        fixed = {r: gtsam.Pose2() for r in chosen} if self.known_frames else None
        kw = {"k": self.cfg.neighborhood.k, "fixed": fixed,
              "max_iterations": self.cfg.neighborhood.max_iterations}
        result = solve_neighborhood(own, others, links, initial=self.neighborhood, **kw)
        alpha = self.cfg.neighborhood.consistency_alpha
        if alpha is not None and not self.known_association:
            result, others, links = self._drop_inconsistent(result, own, others, links,
                                                            float(alpha), kw)
        vote, radius = self.cfg.neighborhood.outvote, self.cfg.association.match_cluster_radius
        if vote is not None and radius is not None and not self.known_association:
            # (Known ids merge by truth: nothing to outvote.)
            result = resolve_outvoted(result, own, others, links, float(radius), int(vote),
                                      self.cfg.neighborhood.outvote_centroid, **kw)
        self._nb_signature = signature
        return result

    def _drop_inconsistent(
        self, result: NeighborhoodResult, own: Condensed, others: list[Condensed],
        links: list[FrameLink], alpha: float, kw: dict,
    ) -> tuple[NeighborhoodResult, list[Condensed], list[FrameLink]]:
        """Solve again without each map the fused solution contradicts
        (:func:`robot_agent.neighborhood.inconsistent_map`, ``neighborhood.
        consistency_alpha``), one at a time, worst first: a fusion that undoes the matches
        of a distorted map instead of bending every neighbour's map to it. Counted in
        ``inconsistent_drops``. The owner's own map is never left out: when it is the
        distorted one, its neighbours fail the test against it and go one by one (its
        neighborhood is then little more than its own map, which is what it has)."""
        while True:
            maps = {int(own.robot): own, **{int(cm.robot): cm for cm in others}}
            bad = inconsistent_map(result, maps, alpha)
            if bad is None:
                return result, others, links
            self.inconsistent_drops += 1
            others = [cm for cm in others if int(cm.robot) != bad]
            links = [ln for ln in links if bad not in (int(ln.robot_a), int(ln.robot_b))]
            result = solve_neighborhood(own, others, links, initial=self.neighborhood, **kw)

    def _chain(
        self, chosen: list[int], frame_of: dict[int, gtsam.Pose2], matched: set[int]
    ) -> dict[int, gtsam.Pose2]:
        """Cached maps that did not match the own map but match a chosen neighbour's, up to
        ``neighborhood.k`` in all (``neighborhood.chain``): robot -> its frame in this
        robot's frame, composed through the first neighbour (in ``chosen`` order) whose
        map it matches. Searched like any pair (cached by version, the failed ones backed
        off, within the search budget), robots in ascending order. Robots in ``matched``
        (an own match this refresh, even one the selection, the staleness rule or the
        cycle check left out) are never chained: their own match stands for them.

        Why: a map too distorted to match this robot's own (MRCLAM run 6: robot 0's,
        bent by a wrong re-localization, matched two robots of four) still matches a
        neighbour's, and the more maps agree on a cluster, the more its outvoting
        (``neighborhood.outvote``) and its fusion have to go on."""
        room = int(self.cfg.neighborhood.k) - 1 - len(chosen)
        via = [n for n in chosen if n in frame_of]
        out: dict[int, gtsam.Pose2] = {}
        for r in sorted(self.cache.others()):
            if len(out) >= room:
                break
            cm = self.cache.decoded(r)
            if r in frame_of or r in matched or r == self.robot or cm is None or cm.size == 0:
                continue
            for n in via:
                m = self._match(self.cache.decoded(n), cm, None)
                if m is not None:
                    out[r] = frame_of[n].compose(m.transform)
                    break
        return out

    def _check_cycles(self, chosen: list[int], matches: dict[int, Match]) -> list[int]:
        """Drop from ``chosen`` every robot whose own match is the weakest link of an
        inconsistent cycle (``association.cycle_check``).

        For two chosen neighbours whose frame composed through this robot's matches fails
        to verify, their maps are also searched directly (within the search budget, with
        the backoff of any failed search). A direct match whose frame disagrees with the
        composed one means one of the three matches is wrong: the one with the fewest
        inliers goes. An own match that goes is forgotten (searched again after the
        backoff); a direct one that goes changes nothing. Seen at paper scale: robot 2 of
        paper_bound_unbiased.yaml took a chance alignment with robot 26 (6 inliers, none
        right) at step 252 while its neighbour 12 matched 26 directly with 13 inliers.
        """
        cache = self.cache
        dropped: set[int] = set()
        for ia in range(len(chosen)):
            for ib in range(ia + 1, len(chosen)):
                ra, rb = chosen[ia], chosen[ib]
                if ra in dropped or rb in dropped or ra not in matches or rb not in matches:
                    continue
                ma, mb = cache.decoded(ra), cache.decoded(rb)
                prior = matches[ra].transform.inverse().compose(matches[rb].transform)
                if self._match(ma, mb, prior) is not None:
                    continue
                direct = self._match(ma, mb, None, table=self._direct)
                if direct is None or not frames_disagree(direct.transform, prior, mb.mean):
                    continue
                weakest = min(
                    (matches[ra].inliers, 0, ra), (matches[rb].inliers, 0, rb),
                    (direct.inliers, 1, -1),
                )
                if weakest[2] >= 0:
                    dropped.add(weakest[2])
        for r in sorted(dropped):
            e = self._matches[(self.robot, r)]
            self._matches[(self.robot, r)] = _MatchEntry(
                e.key, e.ids, self.last_step, None, e.failures + 1
            )
            self.cycle_drops += 1
        return [r for r in chosen if r not in dropped]

    # --- one step ------------------------------------------------------------------

    def step(self, si: StepInput) -> tuple[Outgoing, StepReport]:
        """Run step ``si.step`` and return the messages to send and the report."""
        cfg = self.cfg
        if si.step <= self.last_step:
            raise ValueError(f"robot {self.robot}: step {si.step} after {self.last_step}")
        self.last_step = si.step
        self._contacts = {int(c) for c in si.contacts}
        delivered, decoded = self._screen(si.delivered, si.step)
        self.cache.receive_all(delivered)
        for d in decoded:
            self.cache.prime(d)  # the cache keeps those still newest
        z = si.measurements.numpy("measurements")
        frames = None if si.frames is None else si.frames.numpy("frames")

        t0 = time.perf_counter()
        if self.sam is None:
            first_id = 0
            if si.resume_from is not None:
                # Back without its state: it starts over here (module docstring).
                self.started_over = self.frame_step = si.step
                self.cache.started_over = si.step
                self._since = {}
                if not self.known_association:  # (known ids are truth ids)
                    first_id = started_over_first_id(si.step)
            self.sam = LocalSAM(
                cfg.agent.prior_sigma_xy,
                cfg.agent.prior_sigma_theta,
                start=si.start if self.known_frames else None,
                params=default_isam2_params(cfg.agent.relinearize_threshold,
                                            cfg.agent.relinearize_skip),
                robust_kernel=cfg.agent.robust_kernel,
                first_id=first_id,
            )
        sam = self.sam
        relabels = None
        if self.known is not None:
            if si.landmark_ids is None:
                raise ValueError("association.mode known: the input carries no landmark ids")
            ids = self.known(si.landmark_ids.numpy("landmark_ids")).ids
            sam.update(si.step, si.odometry, z, ids, si.sigma_bearing, si.sigma_range)
        else:
            # associate_local then sam.update (plus re-localization when configured).
            ids = self.local_association.step(
                sam, si.step, si.odometry, z, si.sigma_bearing, si.sigma_range, frames
            ).ids
            relabels = self._reassociate(si, z, ids, frames)
        back = None
        if self._since is not None:
            self._since[si.step] = np.asarray(ids, np.int64).copy()
            for st, j, new in ([] if relabels is None else relabels.tolist()):
                if st in self._since:  # (a re-association's rows: the ids as they are now)
                    self._since[st][j] = new
            back = self._take_back(si.step)
            if back is not None:
                relabels = back if relabels is None else np.vstack((relabels, back))
        if self.condenser is not None:
            if back is None:
                self.condenser.observe(sam.graph, si.step)
            else:  # the graph was rebuilt as a whole
                self.condenser.reseed(sam.graph, pose_step)
        local_time = time.perf_counter() - t0

        condense_time = 0.0
        # A rebuilt graph is condensed at once: its ids may have changed.
        if si.step % cfg.agent.condense_every == 0 or self.own is None or relabels is not None:
            t1 = time.perf_counter()
            # The newest pose is eliminated last: its joint with the landmarks is what the
            # next step's association gates with (LocalSAM.predicted_joint_covariance).
            newest = pose_key(si.step) if cfg.agent.gate_covariance == "condensed" else None
            if self.condenser is not None:
                fresh = self.condenser.condense(
                    sam.graph, sam.estimate, sam.landmark_keys, pose_key,
                    ids=sam.landmark_ids, robot=self.robot, version=si.step, keep_pose=newest,
                )
            else:
                fresh = condense(
                    sam.graph, sam.estimate, sam.landmark_keys, sam.pose_keys,
                    ids=sam.landmark_ids, robot=self.robot, version=si.step, keep_pose=newest,
                )
            sam.set_pose_joint(fresh.pose_joint)
            if self.own is None or self._changed(self.own, fresh):
                self.own = fresh
                self.cache.set_own(to_message(self.robot, si.step, fresh))
            condense_time = time.perf_counter() - t1

        nb_time = 0.0
        iterations = 0
        # After a rebuild at once, too: the last neighborhood names the old ids.
        refresh = si.step % cfg.neighborhood.refresh_every == 0 or relabels is not None
        if refresh and self.own.size > 0:
            t2 = time.perf_counter()
            try:
                self.neighborhood = self._refresh_neighborhood()
                iterations = 0 if self._nb_reused else self.neighborhood.iterations
            except (np.linalg.LinAlgError, RuntimeError, ValueError):
                # An ill-posed neighborhood (gtsam's IndeterminateSystem is a RuntimeError)
                # keeps the previous solution; the robot goes on mapping.
                self.neighborhood_failures += 1
            # A kept solution (nothing changed) reports no solve time, as a step without
            # refresh: the neighborhood time statistics are of solves.
            nb_time = 0.0 if self._nb_reused else time.perf_counter() - t2

        per_contact = []
        for contact in si.contacts:
            maps = self.cache.outgoing_for(contact, limit=cfg.agent.gossip_max_maps)
            if maps:
                per_contact.append((int(contact), maps))
        out = Outgoing.of(self.robot, si.step, per_contact, started_over=self.started_over)

        nb = self.neighborhood
        if nb is not None:
            nb_report = nb.report()
            transforms = nb.report_transforms()
        else:
            nb_report, transforms = self._own_as_neighborhood(), []
        pose = sam.pose()
        metrics = Metrics(
            local_landmarks=int(sam.landmark_ids.shape[0]),
            neighborhood_robots=len(nb.robots) if nb is not None else 1,
            neighborhood_landmarks=nb.landmarks if nb is not None else len(nb_report),
            correspondences=nb.correspondences if nb is not None else 0,
            neighborhood_iterations=int(iterations),
            neighborhood_time_s=nb_time,
            local_time_s=local_time,
            condense_time_s=condense_time,
            bytes_in=0,  # bytes are counted by the world, which sees the wire
            messages_in=len(si.delivered),
            cache_size=len(self.cache),
            rejected=self.rejected,
            cycle_drops=self.cycle_drops,
        )
        report = StepReport(
            v=SCHEMA_VERSION,
            robot=self.robot,
            step=si.step,
            metrics=metrics,
            associations=Array.of(ids, "<i8"),
            local_ids=Array.of(sam.landmark_ids, "<i8"),
            local_xy=Array.of(sam.landmark_xy().reshape(-1, 2)),
            neighborhood=nb_report,
            transforms=transforms,
            pose=(float(pose.x()), float(pose.y()), float(pose.theta())),
            relabels=None if relabels is None else Array.of(relabels, "<i8"),
            frame_step=self.frame_step,
        )
        return out, report

    def _take_back(self, step: int) -> np.ndarray | None:
        """Take back the map of its own a contact returned (robot_agent/cache.py) once it
        matches the map made since starting over; returns the relabel rows ``[step,
        index, id]`` of every measurement since then whose landmark took an old id (or a
        new one), or None while there is nothing to take back or no match yet.

        The returned map is screened like any received map (once per version); the match
        is a full search like a neighbour's (cached by the two versions, searched again at
        every landmark gained or every ``association.retry_every`` steps), within no
        budget; ``association: known`` matches by id, ``agent.known_start`` in the
        world frame both maps share. A match takes the map back: the local graph moves
        into its frame with it as a prior (:meth:`LocalSAM.adopt`); the matched landmarks
        take its ids, and any other of the new map's ids that it also uses is renamed
        above both. Matches and the neighborhood solution of the new frame are dropped."""
        cm = self.cache.returned
        sam = self.sam
        now = self.own  # the last condensed map since starting over (this step's is next)
        if cm is None or sam is None or now is None or now.size == 0:
            return None
        old = self._returned
        if old is None or old.version != cm.version:
            why, old = _implausible(cm, step, self.cfg.robots.count, self._decode)
            if why is not None or old is None or old.size == 0:
                self.cache.returned = None
                self.rejected += why is not None
                return None
            self._returned = old
        self._searches_left = None
        # A small old map (a robot that died early) cannot reach the quality that guards
        # against chance alignments among many maps: for its own map the quality (inliers
        # minus conflicts) of all its landmarks but one will do, never below
        # match_min_landmarks (margin and conflict ratio as ever).
        p = self.params
        need = max(p.min_landmarks, min(p.min_quality, old.size - 1))
        m = self._match(old, now, None, table=self._take_backs,
                        params=replace(p, min_quality=need))
        if m is None:
            return None
        taken = set(old.ids.tolist())
        if self.known_association:
            # Truth ids: one id is one landmark in both maps (and ids to come are truth's).
            rename = {lid: lid for lid in sam.landmark_ids.tolist() if lid in taken}
        else:
            # (A re-association this step may have dropped an id of the last map.)
            rename = {int(now.ids[j]): int(old.ids[i]) for i, j in m.pairs.tolist()
                      if sam.has_landmark(int(now.ids[j]))}
            fresh = max(max(taken), int(sam.next_landmark_id()) - 1) + 1
            for lid in sam.landmark_ids.tolist():
                if lid not in rename and lid in taken:
                    rename[lid], fresh = fresh, fresh + 1
        sam.adopt(old, m.transform, rename)
        rows = [(st, j, rename[a]) for st, ids in sorted(self._since.items())
                for j, a in enumerate(ids.tolist()) if a in rename and rename[a] != a]
        if self.detections is not None:
            for _, _, ids, _ in self.detections.rows:
                for j, a in enumerate(ids.tolist()):
                    if a in rename:
                        ids[j] = rename[a]
        if self.condenser is not None:
            self.condenser = LaggedCondenser(self.condenser.lag)  # reseeded by the step
        self.took_back = (int(cm.version), int(step))
        self.frame_step = 0
        self._since = None
        self._returned = None
        self.cache.returned = None
        self._matches.clear()
        self._direct.clear()
        self._chosen = set()
        self.neighborhood = None
        self._nb_signature = None
        self.own = None  # condensed again this step, in the old frame
        return np.asarray(rows, np.int64).reshape(-1, 3)

    def _reassociate(self, si: StepInput, z: np.ndarray, ids: np.ndarray,
                     frames: np.ndarray | None) -> np.ndarray | None:
        """Log this step's detections and their ids and, every ``agent.reassociate_every``
        steps, associate them again and rebuild the local graph, ``agent.reassociate_rounds``
        times in a row (:func:`robot_agent.reassociate.reassociate`); returns the relabel
        rows (the last per detection), or None when nothing was rebuilt."""
        if self.detections is None:
            return None
        sam = self.sam
        assert sam is not None
        self.detections.record(
            si.step, z, ids, self.local_association.range_sigma(z, si.sigma_range), frames)
        if si.step == 0 or si.step % self.reassociate_every or not sam.landmark_ids.size:
            return None
        a = self.cfg.agent
        rows = []
        for _ in range(a.reassociate_rounds):
            if rows and not sam.landmark_ids.size:
                break  # (the last round kept no landmark)
            done = reassociate(
                sam, self.detections, si.sigma_bearing, a.reassociate_radius,
                min_detections=a.reassociate_min_detections,
                grace=self.reassociate_every, now=si.step,
                join_gate=a.new_landmark_gate if a.reassociate_discarded else None,
                more=a.reassociate_more_members, confidence=a.reassociate_confidence,
                max_range=a.association_max_range)
            rows.append(done.relabels)
        self.reassociations += 1
        return last_relabels(np.vstack(rows))

    def _screen(
        self, delivered: list[MapMessage], step: int
    ) -> tuple[list[MapMessage], list[Condensed]]:
        """Drop (and count in ``rejected``) delivered maps the cache would take but that
        cannot be a real robot's condensed map: an unknown origin, a version from the
        future (it would shadow that robot's real maps forever), landmark ids outside the
        key range, or an information matrix that is not positive definite (it would break
        every neighborhood it enters). Decode has already checked types and shapes.
        Returns the messages kept and the numpy form of each map it checked and kept (decoded
        and factored by the check, for the cache: :meth:`MapCache.prime`)."""
        out = []
        screened: list[Condensed] = []
        for mm in delivered:
            keep = []
            for cm in mm.maps:
                cached = self.cache.version(cm.robot)
                if cached is not None and cm.version <= cached:
                    keep.append(cm)  # the cache ignores it anyway
                    continue
                why, decoded = _implausible(cm, step, self.cfg.robots.count, self._decode)
                if why is None:
                    keep.append(cm)
                    screened.append(decoded)
                else:
                    self.rejected += 1
            out.append(mm if len(keep) == len(mm.maps) else msgspec.structs.replace(
                mm, maps=keep))
        return out, screened

    def _changed(self, old: Condensed, new: Condensed) -> bool:
        """Whether a fresh condensed map differs enough from the published one to be a new
        version: other landmarks, a landmark moved by ``agent.republish_shift``, or
        information grown by ``agent.republish_information`` (relative, on the diagonal).
        An unchanged map keeps its version, so nobody re-sends, re-decodes or re-matches it.
        """
        a = self.cfg.agent
        if old.size != new.size or not np.array_equal(old.ids, new.ids):
            return True
        if new.size == 0:
            return False
        if np.max(np.abs(new.mean - old.mean)) > a.republish_shift:
            return True
        d_old, d_new = np.diag(old.information), np.diag(new.information)
        return bool(np.max(np.abs(d_new - d_old) / np.maximum(d_old, 1e-12))
                    > a.republish_information)

    def _own_as_neighborhood(self) -> NeighborhoodMap:
        """Before any neighborhood solve: the own condensed map, as the neighborhood."""
        own = self.own
        if own is None or own.size == 0:
            return EMPTY_NEIGHBORHOOD
        n = own.size
        members = np.column_stack((np.arange(n), np.full(n, self.robot), own.ids))
        return NeighborhoodMap.of_arrays(own.mean, own.covariance_blocks, members)
