"""A replay world: the UTIAS MRCLAM dataset served through the simulated World's interface.

``ReplayWorld(cfg, path)`` is a :class:`~world_server.world.World` (same :meth:`step`
returning a :class:`~world_server.world.WorldStep`, same :meth:`step_input`, a
:class:`~world_server.scenario.Scenario` in ``scenario``), so the server, recorder, scorer
and the unchanged agents run on real data. What it does with the dataset:

- *Steps*: step k is at time ``t_k = t_0 + k * replay.dt``, ``t_0`` the first time every
  robot has both odometry and Vicon truth (:func:`replay_span`). The end: in run 6 robot
  1's Vicon track stops about 128 s before its odometry. ``replay.until: truth`` (default)
  ends the replay where the first truth track ends, so every step has every robot's truth
  and nothing is extrapolated (756 s, 3780 steps of 0.2 s). ``replay.until: odometry``
  goes on until the first odometry ends (884 s), a finished truth track holding its last
  pose; that is refused (DatasetError) unless the robot's own odometry moves less than
  :data:`HOLD_TOLERANCE` after its truth ended (run 6's robot 1 stands still then).
  :attr:`ReplayWorld.held` says which (step, robot) truth is held.
- *World frame*: the Vicon frame translated by :attr:`ReplayWorld.origin` so every landmark
  and every true pose of the replay lies in ``[0, size]^2`` (the simulator's convention)
  with :data:`MARGIN` to spare; no rotation. ``world = vicon - origin``.
- *Truth*: landmarks from ``Landmark_Groundtruth.dat`` in subject order (subjects 6..20 are
  truth ids 0..14 in run 6); poses from each robot's Vicon track, linearly interpolated at
  ``t_k`` (heading unwrapped first). Robot starts are the poses at step 0.
- *Odometry*: the commanded ``(v, omega)`` records integrated exactly as unicycle arcs, each
  record holding until the next one and taking effect ``replay.odometry_lag`` s after its
  time stamp (the robots' actuation lag: fitted against Vicon it is 0.17 s, which halves
  the per-step heading error); see :class:`DeadReckoning`. The odometry of step k is the
  motion from ``t_{k-1}`` to ``t_k`` in the body frame at ``t_{k-1}``. Its sigmas are
  ``motion.odometry_sigma_xy`` (``odometry_sigma_y``) / ``odometry_sigma_theta``, per step:
  fit them for ``replay.dt`` (``ddfsim calibrate mrclam PATH --dt S``).
- *Measurements*: a detection at time t belongs to the step whose window
  ``[t_k - dt/2, t_k + dt/2)`` holds t. With ``replay.compensate`` it is re-expressed in
  the body frame at ``t_k`` through the dead-reckoned motion between t and ``t_k`` (the
  agents would otherwise attach a bearing up to ``omega * dt / 2`` = 0.06 rad off to the
  step's pose; in run 6 it changes little, the robots mostly detect while driving
  straight). Barcodes are mapped to subjects through the run's own ``Barcodes.dat``.
  Dropped, and counted in :attr:`ReplayWorld.dropped`: barcodes in no row of
  ``Barcodes.dat`` (``unknown_barcode``), detections of robots (``robot``: the agents map
  point landmarks only; with ``replay.robots_as: contact`` such a detection also links the
  two robots for that step), detections farther than ``sensing.range`` (``out_of_range``)
  detections outside every step's window (``outside_span``) and, with ``replay.repeats:
  nearest`` (default), every detection of a landmark but the one nearest the step's time
  when the camera saw it more than once in the window (``repeat``: 22 % of run 6's
  detections at 0.4 s steps). A simulated step has at most one measurement per landmark and
  the unlabeled association relies on it (two measurements of one step are two landmarks);
  ``replay.repeats: all`` keeps them. Each step's detections are
  shuffled with ``rng.generator(seed, "sensing_order", i)`` as the simulated sensor does, so
  the order carries no identity. ``sensing.fov`` and ``sensing.line_of_sight`` are not
  applied: the real camera had its own.
- *Links*: :func:`world_server.comms.links` on the true positions with ``comms.range`` and
  no obstacles (the room has none that the dataset describes).

Robots: ``robots.count`` may be smaller than the run's robot count (robots 1..count are
replayed, robot subject ``i + 1`` is robot index ``i``); detections of the others count as
robot detections. ``run.steps`` must not exceed :attr:`ReplayWorld.steps_available`
(null: :func:`ddfsim.cmd_replay.build_world` sets it to that).

Pure module: numpy (and the world's modules).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common import rng as rngmod
from common.config import Config
from common.messages import Odometry
from world_server.comms import links as compute_links
from world_server.mrclam import UNKNOWN, DatasetError, Run, load_run
from world_server.scenario import FREE, Scenario, wrap_angle
from world_server.world import World, WorldStep

MARGIN = 0.5
"""m; free space kept around the replay's landmarks and true poses inside ``[0, size]^2``."""

HOLD_TOLERANCE = (0.05, 0.05)
"""(m, rad); with ``replay.until: odometry`` a robot whose truth ended may move at most this
much by its own odometry until the replay's end, else its held last pose would be wrong."""

DROP_REASONS = ("unknown_barcode", "robot", "out_of_range", "outside_span", "repeat")


# --- trajectory math (pure numpy) --------------------------------------------------------


def compose_relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Motion from poses ``a`` to ``b`` ((n, 3) ``[x, y, theta]``, one frame) in a's body
    frame: (n, 3) ``[dx forward m, dy left m, dtheta rad]``, dtheta wrapped to (-pi, pi]."""
    a = np.asarray(a, float).reshape(-1, 3)
    b = np.asarray(b, float).reshape(-1, 3)
    d = b[:, :2] - a[:, :2]
    c, s = np.cos(a[:, 2]), np.sin(a[:, 2])
    return np.column_stack(
        [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle(b[:, 2] - a[:, 2])]
    )


def _arc(theta: np.ndarray, v: np.ndarray, w: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Displacement (n, 2) of unicycle arcs from heading ``theta`` at speed v (m/s), turn
    rate w (rad/s) for h s. Exact; the straight-line limit is used for |w h| < 1e-9."""
    dth = w * h
    small = np.abs(dth) < 1e-9
    ws = np.where(small, 1.0, w)
    s0, c0 = np.sin(theta), np.cos(theta)
    s1, c1 = np.sin(theta + dth), np.cos(theta + dth)
    dx = np.where(small, v * h * c0, v / ws * (s1 - s0))
    dy = np.where(small, v * h * s0, -v / ws * (c1 - c0))
    return np.column_stack([dx, dy])


class DeadReckoning:
    """The pose obtained by integrating commanded velocities, at any time.

    ``odometry``: (n, 3) ``[t s, v m/s, omega rad/s]`` sorted by time; record i holds on
    ``[t_i, t_{i+1})`` and the last one forever after. The integration starts at the
    identity at ``t_0`` in an arbitrary "odometry frame"; only relative motion
    (:meth:`between`) means anything. Heading is kept unwrapped. Before ``t_0`` the robot
    is taken as standing still. ``lag`` (s): every record takes effect this much after its
    time stamp (the robots' actuation lag). ``turn_scale`` (ratio) and ``turn_bias``
    (rad/s): the turn rate integrated is ``turn_scale * omega + turn_bias``, the bias only
    in records commanding motion (a systematic turn calibration; 1 and 0 = as commanded).
    """

    def __init__(
        self, odometry: np.ndarray, lag: float = 0.0, turn_scale: float = 1.0,
        turn_bias: float = 0.0,
    ) -> None:
        o = np.asarray(odometry, float)
        self.t = o[:, 0] + float(lag)
        self.v = o[:, 1].copy()
        # The bias only while commanded to move: a robot standing still does not turn.
        moving = (o[:, 1] != 0.0) | (o[:, 2] != 0.0)
        self.w = o[:, 2] * float(turn_scale) + float(turn_bias) * moving
        h = np.diff(self.t)
        theta = np.concatenate([[0.0], np.cumsum(self.w[:-1] * h)])
        disp = _arc(theta[:-1], self.v[:-1], self.w[:-1], h)
        xy = np.vstack([[0.0, 0.0], np.cumsum(disp, axis=0)])
        self._knots = np.column_stack([xy, theta])  # pose at each record time

    def pose_at(self, times: np.ndarray) -> np.ndarray:
        """(m, 3) dead-reckoned ``[x, y, theta]`` (theta unwrapped) at ``times`` (s)."""
        times = np.asarray(times, float).reshape(-1)
        i = np.clip(np.searchsorted(self.t, times, side="right") - 1, 0, len(self.t) - 1)
        h = np.maximum(times - self.t[i], 0.0)
        base = self._knots[i]
        disp = _arc(base[:, 2], self.v[i], self.w[i], h)
        return np.column_stack([base[:, :2] + disp, base[:, 2] + self.w[i] * h])

    def between(self, ta: np.ndarray, tb: np.ndarray) -> np.ndarray:
        """(m, 3) motion from time ``ta`` to ``tb`` in the body frame at ``ta``."""
        return compose_relative(self.pose_at(ta), self.pose_at(tb))


def interpolate_poses(track: np.ndarray, times: np.ndarray, hold: bool = False) -> np.ndarray:
    """(m, 3) poses ``[x, y, theta]`` of a ``[t, x, y, theta]`` track at ``times`` (s).

    Linear in x, y and in the unwrapped heading (then wrapped to (-pi, pi]). Times outside
    the track raise ValueError (truth is never extrapolated), except, with ``hold``, times
    after its end, which get its last pose.
    """
    track = np.asarray(track, float)
    times = np.asarray(times, float).reshape(-1)
    late = times.size and not hold and times.max() > track[-1, 0]
    if times.size and (times.min() < track[0, 0] or late):
        raise ValueError(
            f"times [{times.min():.3f}, {times.max():.3f}] s outside the track "
            f"[{track[0, 0]:.3f}, {track[-1, 0]:.3f}] s"
        )
    th = np.unwrap(track[:, 3])
    # np.interp holds the end values beyond the last sample.
    return np.column_stack(
        [
            np.interp(times, track[:, 0], track[:, 1]),
            np.interp(times, track[:, 0], track[:, 2]),
            wrap_angle(np.interp(times, track[:, 0], th)),
        ]
    )


def bearing_range_in(rel: np.ndarray, bearing: np.ndarray, rng: np.ndarray) -> np.ndarray:
    """Re-express detections ``(bearing rad, range m)`` made in body frame A in body frame B,
    where ``rel`` (m, 3) is A's pose in B ``[dx, dy, dtheta]``. Returns (m, 2)
    ``[bearing, range]``."""
    px = rng * np.cos(bearing)
    py = rng * np.sin(bearing)
    c, s = np.cos(rel[:, 2]), np.sin(rel[:, 2])
    qx = rel[:, 0] + c * px - s * py
    qy = rel[:, 1] + s * px + c * py
    return np.column_stack([np.arctan2(qy, qx), np.hypot(qx, qy)])


# --- the replay world --------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class ReplayDetections:
    """All kept landmark detections of one robot over the replay, sorted by step.

    ``step`` (m,) int64; ``time`` (m,) Unix s of the detection; ``measurement`` (m, 2)
    ``[bearing rad, range m]`` at the step's time (compensated or not, per config);
    ``raw`` (m, 2) ``[bearing rad, range m]`` as in the file (whose column order is range,
    bearing), at ``time``; ``truth`` (m,) int64 landmark truth id;
    ``robot_seen``: (k, 2) int64 ``[step, robot index]`` detections of other robots.
    """

    step: np.ndarray
    time: np.ndarray
    measurement: np.ndarray
    raw: np.ndarray
    truth: np.ndarray
    robot_seen: np.ndarray


class ReplayWorld(World):
    """The MRCLAM run at ``path`` (a folder, or an already parsed :class:`mrclam.Run`)
    replayed under ``cfg`` (see the module doc).

    Attributes: ``scenario`` (landmarks (L, 2) world frame, starts (N, 3), size, no
    obstacles), ``origin`` ((2,) m, Vicon coordinates of the world origin), ``times`` (K,)
    Unix s of every step, ``truth`` (K, N, 3) true poses (world frame), ``dropped``
    (reason -> count, over the whole replay), ``steps_available`` (K), ``detections`` (per
    robot :class:`ReplayDetections`), ``increments`` (K-1, N, 3) every step's odometry
    ``[dx, dy, dtheta]``, ``held`` (K, N) bool, truth held at a finished track's last pose
    (``replay.until: odometry`` only). Raises DatasetError (a ConfigError) for a bad folder,
    ``robots.count`` above the run's robots or ``run.steps`` above ``steps_available``.
    """

    def __init__(self, cfg: Config, path: str | Path | Run) -> None:
        # World.__init__ would draw a random scenario: this world's comes from the dataset.
        self.cfg = cfg
        self.run = path if isinstance(path, Run) else load_run(path)
        run = self.run
        n = cfg.robots.count
        if n > run.robot_count:
            raise DatasetError(
                f"robots.count: {n} robots, but {run.path} has {run.robot_count}"
            )
        dt = float(cfg.replay.dt)
        t_start, t_end = replay_span(run, cfg.replay.until)
        k = int(math.floor((t_end - t_start) / dt + 1e-9)) + 1
        self.steps_available = k
        if cfg.run.steps is not None and cfg.run.steps > k:
            raise DatasetError(
                f"run.steps: {cfg.run.steps} steps of {dt} s exceed the {k} of {run.path} "
                f"({t_end - t_start:.1f} s with replay.until: {cfg.replay.until})"
            )
        self.dt = dt
        self.times = t_start + dt * np.arange(k)
        logs = run.robots[:n]
        rp = cfg.replay
        self._reckon = [
            DeadReckoning(r.odometry, rp.odometry_lag, rp.turn_scale, rp.turn_rate_bias)
            for r in logs
        ]
        held = np.zeros((k, n), dtype=bool)
        for i, r in enumerate(logs):
            t_gt = r.groundtruth[-1, 0]
            held[:, i] = self.times > t_gt
            if held[-1, i]:
                dx, dy, dth = self._reckon[i].between([t_gt], self.times[-1:])[0]
                if math.hypot(dx, dy) > HOLD_TOLERANCE[0] or abs(dth) > HOLD_TOLERANCE[1]:
                    raise DatasetError(
                        f"replay.until: robot {r.robot}'s truth ends at {t_gt - t_start:.1f} s "
                        f"but its odometry moves {math.hypot(dx, dy):.3f} m / {dth:.3f} rad "
                        f"after it: use replay.until: truth"
                    )
        self.held = _ro(held)
        vicon = np.stack(
            [interpolate_poses(r.groundtruth, self.times, hold=True) for r in logs], axis=1
        )
        lo = np.minimum(vicon[:, :, :2].reshape(-1, 2).min(axis=0), run.landmark_xy.min(axis=0))
        hi = np.maximum(vicon[:, :, :2].reshape(-1, 2).max(axis=0), run.landmark_xy.max(axis=0))
        self.origin = lo - MARGIN
        size = float(np.max(hi - lo) + 2 * MARGIN)
        self.truth = _ro(np.concatenate([vicon[:, :, :2] - self.origin, vicon[:, :, 2:]], axis=2))
        landmarks = run.landmark_xy - self.origin
        nl = landmarks.shape[0]
        d = np.linalg.norm(landmarks[:, None] - landmarks[None], axis=-1)
        d[np.diag_indices(nl)] = np.inf
        self.scenario = Scenario(
            size=size,
            obstacles=(),
            obstacle_corners=(),
            landmarks=_ro(landmarks),
            landmark_kinds=_ro(np.full(nl, FREE, dtype=np.int8)),
            landmark_obstacle=_ro(np.full(nl, -1, dtype=np.int64)),
            starts=_ro(self.truth[0].copy()),
            min_landmark_separation=float(d.min()) if nl > 1 else 0.0,
            exploration_radius=None,
        )
        # (K-1, N, 3): every step's odometry at once (vectorized; step() only looks it up).
        self.increments = _ro(
            np.stack([r.between(self.times[:-1], self.times[1:]) for r in self._reckon], axis=1)
        )
        self.dropped = dict.fromkeys(DROP_REASONS, 0)
        self.detections = [self._detections(i, log) for i, log in enumerate(logs)]
        self._bounds = [np.searchsorted(det.step, np.arange(k + 1)) for det in self.detections]
        self._order = [rngmod.generator(cfg.run.seed, "sensing_order", i) for i in range(n)]
        self.k = -1
        self.poses = None

    @property
    def robots(self) -> int:
        return int(self.cfg.robots.count)

    def _detections(self, i: int, log) -> ReplayDetections:
        """Window, map and filter robot i's detections (counting what is dropped)."""
        run, dt, n = self.run, self.dt, self.cfg.robots.count
        m = log.measurements
        t = m[:, 0]
        step = np.floor((t - self.times[0]) / dt + 0.5).astype(np.int64)
        inside = (step >= 0) & (step < self.steps_available)
        subject = run.subject_of(log.barcodes)
        truth = run.truth_id_of(subject)
        is_robot = (subject >= 1) & (subject <= run.robot_count)
        # A subject that is neither a robot nor a landmark with truth is as good as unknown.
        unknown = (subject == UNKNOWN) | (~is_robot & (truth < 0))
        far = m[:, 2] > self.cfg.sensing.range
        # Each detection is counted under its first reason, in DROP_REASONS order.
        self.dropped["unknown_barcode"] += int(unknown.sum())
        self.dropped["robot"] += int((~unknown & is_robot).sum())
        rest = ~unknown & ~is_robot
        self.dropped["out_of_range"] += int((rest & far).sum())
        self.dropped["outside_span"] += int((rest & ~far & ~inside).sum())
        keep = rest & ~far & inside
        if self.cfg.replay.repeats == "nearest":
            repeat = keep & ~_nearest_per_step(step, subject, np.abs(t - self.times[
                np.clip(step, 0, self.steps_available - 1)]), keep)
            self.dropped["repeat"] += int(repeat.sum())
            keep &= ~repeat
        seen = inside & ~unknown & is_robot & (subject <= n) & (subject != i + 1)
        robot_seen = np.column_stack([step[seen], subject[seen] - 1]).astype(np.int64)
        bearing = m[keep, 3]
        # Wrap only what needs it: wrap_angle moves in-range values by an ulp.
        bearing = np.where(np.abs(bearing) > np.pi, wrap_angle(bearing), bearing)
        raw = np.column_stack([bearing, m[keep, 2]])
        tk = self.times[step[keep]]
        if self.cfg.replay.compensate:
            # Pose at the detection's time in the body frame at the step's time.
            rel = self._reckon[i].between(tk, t[keep])
            meas = bearing_range_in(rel, raw[:, 0], raw[:, 1])
        else:
            meas = raw.copy()
        return ReplayDetections(
            step=_ro(step[keep]),
            time=_ro(t[keep]),
            measurement=_ro(meas),
            raw=_ro(raw),
            truth=_ro(truth[keep].astype(np.int64)),
            robot_seen=_ro(robot_seen.reshape(-1, 2)),
        )

    def odometry_at(self, k: int) -> np.ndarray:
        """(N, 3) dead-reckoned motion ``[dx, dy, dtheta]`` from step k-1 to step k (k >= 1)."""
        return self.increments[k - 1]

    def step(self) -> WorldStep:
        """Step 0 on the first call, then the next step of the dataset."""
        k = self.k + 1
        if k >= self.steps_available:
            raise IndexError(f"the replay has {self.steps_available} steps")
        n = self.robots
        poses = np.array(self.truth[k])
        if k == 0:
            odo: tuple[Odometry | None, ...] = (None,) * n
            true_motion = None
        else:
            m = self.cfg.motion
            inc = self.odometry_at(k)
            odo = tuple(
                Odometry(
                    dx=float(dx),
                    dy=float(dy),
                    dtheta=float(dth),
                    sigma_xy=float(m.odometry_sigma_xy),
                    sigma_y=None if m.odometry_sigma_y is None else float(m.odometry_sigma_y),
                    sigma_theta=float(m.odometry_sigma_theta),
                )
                for dx, dy, dth in inc
            )
            true_motion = _ro(compose_relative(self.truth[k - 1], self.truth[k]))
        meas, ids = [], []
        for i, det in enumerate(self.detections):
            lo, hi = self._bounds[i][k], self._bounds[i][k + 1]
            perm = self._order[i].permutation(hi - lo)
            meas.append(_ro(det.measurement[lo:hi][perm]))
            ids.append(_ro(det.truth[lo:hi][perm]))
        c = self.cfg.comms
        lk = compute_links(poses[:, :2], None, c.range, False)
        if self.cfg.replay.robots_as == "contact":
            lk = _with_sightings(lk, self.detections, k)
        self.k = k
        self.poses = poses
        return WorldStep(
            step=k,
            poses=_ro(poses),
            odometry=odo,
            measurements=tuple(meas),
            truth_ids=tuple(ids),
            links=_ro(lk),
            true_motion=true_motion,
            deflected=_ro(np.zeros(n, dtype=bool)),
        )


def replay_span(run: Run, until: str = "truth") -> tuple[float, float]:
    """(start, end) Unix s of a replay of ``run``: from where every robot has odometry and
    truth to where the first robot's truth (``until="truth"``) or odometry ends."""
    t0, t1 = run.span()
    if until == "odometry":
        t1 = min(float(r.odometry[-1, 0]) for r in run.robots)
    return t0, t1


def _with_sightings(lk: np.ndarray, detections: list[ReplayDetections], k: int) -> np.ndarray:
    """Links plus the pairs where one robot detected the other at step k, sorted, unique."""
    pairs = {(int(a), int(b)) for a, b in lk}
    for i, det in enumerate(detections):
        for j in det.robot_seen[det.robot_seen[:, 0] == k, 1].tolist():
            pairs.add((min(i, j), max(i, j)))
    return np.array(sorted(pairs), dtype=np.int64).reshape(-1, 2)


def _nearest_per_step(
    step: np.ndarray, subject: np.ndarray, lateness: np.ndarray, keep: np.ndarray
) -> np.ndarray:
    """Mask of the detections that are, among the kept ones of the same (step, subject),
    the one with the smallest ``lateness`` (|t - t_k|; the first of equals). False where
    ``keep`` is."""
    idx = np.flatnonzero(keep)
    out = np.zeros(keep.shape, dtype=bool)
    if idx.size == 0:
        return out
    # Sort by (step, subject, lateness, index): the first of each (step, subject) run wins.
    order = np.lexsort((idx, lateness[idx], subject[idx], step[idx]))
    s, b = step[idx][order], subject[idx][order]
    first = np.ones(order.size, dtype=bool)
    first[1:] = (s[1:] != s[:-1]) | (b[1:] != b[:-1])
    out[idx[order[first]]] = True
    return out


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a
