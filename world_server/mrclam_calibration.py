"""Calibration of an MRCLAM replay against Vicon: sensor noise, odometry noise, actuation lag,
turn calibration, and a centralized solve that checks the result.

The measurements behind ``ddfsim calibrate mrclam PATH`` (ddfsim/cmd_calibrate.py), all on
the replay's steps (:class:`world_server.replay.ReplayWorld`):

1. *Raw detections* (:func:`detection_residuals` ``"raw"``): every landmark detection
   against the bearing and range from the Vicon pose interpolated at the detection's own
   time to the surveyed landmark: the sensor alone.
2. *Step detections* (``"step"``): what an agent gets: each detection as the replay delivers
   it (at its step's time, compensated through odometry, or not) against truth from the
   Vicon pose at the step's time. This is the noise the config's ``sensing.sigma_*`` must
   describe.
3. *Odometry* (:func:`odometry_residuals`): the replay's per-step odometry (integrated
   commanded velocities) against the Vicon motion between the same two step times, in the
   body frame at the first of them. The actuation lag ``replay.odometry_lag`` is fitted
   first (:func:`fit_lag`), then the systematic turn error (:func:`fit_turn`:
   ``replay.turn_scale``, ``replay.turn_rate_bias``); the errors are measured per step and
   over windows of W steps scaled by 1/sqrt(W): odometry errors are correlated in time (a
   speed bias, a slipping turn), so the per-step std alone would claim too much for a long
   run.

:func:`centralized_solve`: one batch gtsam solve of every robot from exactly what the
replay hands the agents, under the config's sigmas, with known association; its landmark
RMSE is what a calibrated config lets a centralized estimator reach.

Frames: the replay's world frame (the Vicon frame shifted by ``ReplayWorld.origin``, metres),
body frames x forward / y left, angles in radians counter-clockwise. Residuals are
measurement minus truth. Pure module: numpy (gtsam for the centralized solve).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common import config as cfgmod
from world_server.mrclam import Run
from world_server.replay import (
    DeadReckoning,
    ReplayWorld,
    compose_relative,
    interpolate_poses,
)
from world_server.scenario import wrap_angle

GLITCH_RAD = 0.1
"""rad; a per-step heading error above this is a Vicon glitch, left out of the lag and turn
fits (and of the clipped stds)."""

LAG_GRID_S = np.arange(0.0, 0.501, 0.01)
"""s; the actuation lags :func:`fit_lag` tries (10 ms apart, 0 to 0.5 s)."""

MOVING = 1e-6
"""m or rad per step; odometry above this in forward motion or turn counts as commanded
motion."""


def robust_std(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of ``x``: the std of a Gaussian, blind to a few
    gross outliers; nan for no values."""
    x = np.asarray(x, float)
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else float("nan")


def replay_world(run: Run, *, dt: float, compensate: bool, until: str, lag: float,
                 turn_scale: float = 1.0, turn_rate_bias: float = 0.0) -> ReplayWorld:
    """The replay world the noise measurements use: the default config with every detection
    kept (``sensing.range`` 100 m), steps of ``dt`` s, ``replay.compensate``,
    ``replay.until``, the odometry lag ``lag`` s and the turn calibration given
    (``turn_rate_bias`` rad/s). Raises ConfigError for a value the config refuses."""
    over = {
        "sensing.range": 100.0,
        "replay.dt": dt,
        "replay.compensate": compensate,
        "replay.until": until,
        "replay.odometry_lag": lag,
        "replay.turn_scale": turn_scale,
        "replay.turn_rate_bias": turn_rate_bias,
        "run.steps": 0,
    }
    return ReplayWorld(cfgmod.load(overrides=over), run)


def expected(poses: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """(m, 2) true ``[bearing rad, range m]`` of landmarks (m, 2) from poses (m, 3), both in
    the same frame."""
    d = landmarks - poses[:, :2]
    return np.column_stack(
        [wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2]), np.hypot(d[:, 0], d[:, 1])]
    )


def raw_residuals_of_robot(world: ReplayWorld,
                           i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Robot ``i``'s (0-based) raw detections against the Vicon pose at each detection's
    time: (bearing residuals rad, range residuals m, true ranges m)."""
    det = world.detections[i]
    ok = det.truth >= 0  # a misread barcode names no landmark to compare with
    vicon = interpolate_poses(world.run.robots[i].groundtruth, det.time[ok], hold=True)
    poses = np.column_stack([vicon[:, :2] - world.origin, vicon[:, 2]])
    e = expected(poses, np.asarray(world.scenario.landmarks)[det.truth[ok]])
    raw = det.raw[ok]
    return wrap_angle(raw[:, 0] - e[:, 0]), raw[:, 1] - e[:, 1], e[:, 1]


def detection_residuals(world: ReplayWorld,
                        which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bearing residuals rad, range residuals m, true ranges m) over all robots.

    ``which``: ``"raw"``, each detection as the sensor gave it against the Vicon pose at its
    own time; ``"step"``, as the replay delivers it against the Vicon pose at its step's
    time.
    """
    if which not in ("raw", "step"):
        raise ValueError(f"which: 'raw' or 'step', got {which!r}")
    if which == "raw":
        parts = [raw_residuals_of_robot(world, i) for i in range(len(world.detections))]
    else:
        lm = np.asarray(world.scenario.landmarks)
        parts = []
        for i, det in enumerate(world.detections):
            ok = det.truth >= 0
            e = expected(world.truth[det.step[ok], i], lm[det.truth[ok]])
            z = det.measurement[ok]
            parts.append((wrap_angle(z[:, 0] - e[:, 0]), z[:, 1] - e[:, 1], e[:, 1]))
    return tuple(np.concatenate([p[j] for p in parts]) for j in range(3))


def odometry_residuals(
    world: ReplayWorld, lag: float, window: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) odometry minus Vicon motion ``[dx m, dy m, dtheta rad]`` over ``window`` steps
    (in the body frame at the window's first step), the odometry integrated with actuation
    ``lag`` s and the turn calibration ``world`` was built with; and (M,) whether the robot
    was commanded to move. Windows ending where a robot holds a finished truth track are
    left out."""
    n = world.robots
    idx = np.arange(0, world.steps_available - window, window)
    err = np.empty((idx.size, n, 3))
    moving = np.empty((idx.size, n), dtype=bool)
    rp = world.cfg.replay
    for i in range(n):
        true = compose_relative(world.truth[idx, i], world.truth[idx + window, i])
        dr = DeadReckoning(world.run.robots[i].odometry, lag, rp.turn_scale, rp.turn_rate_bias)
        odo = dr.between(world.times[idx], world.times[idx + window])
        err[:, i, :2] = odo[:, :2] - true[:, :2]
        err[:, i, 2] = wrap_angle(odo[:, 2] - true[:, 2])
        # Commanded motion at all: the robot was told to move or turn in this window.
        moving[:, i] = (np.abs(odo[:, 0]) > MOVING) | (np.abs(odo[:, 2]) > MOVING)
    keep = ~world.held[idx + window]
    return err[keep], moving[keep]


def fit_lag(world: ReplayWorld) -> float:
    """The actuation lag (s, on :data:`LAG_GRID_S`, rounded to 10 ms) minimizing the per-step
    heading error std (errors over :data:`GLITCH_RAD` left out, so a few Vicon glitches do
    not decide it)."""
    best, best_s = 0.0, np.inf
    for lag in LAG_GRID_S:
        e = odometry_residuals(world, lag)[0][:, 2]
        s = e[np.abs(e) < GLITCH_RAD].std()
        if s < best_s:
            best, best_s = float(lag), s
    return round(best, 2)


def fit_turn(world: ReplayWorld, lag: float) -> tuple[float, float, float, float]:
    """Systematic turn error: the least-squares fit, over every robot's steps that moved, of
    the Vicon heading change on the odometry's, ``true = a * odometry + b``.

    Returns ``(a, b / dt, std before, std after)``: ``a`` and ``b / dt`` (rad/s) are the
    values of ``replay.turn_scale`` and ``replay.turn_rate_bias`` that remove it; the stds
    are of the per-step heading error (rad) without and with the fit. Steps with an error
    over :data:`GLITCH_RAD` (Vicon glitches) are left out of the fit and the stds. The
    odometry is integrated here as commanded, whatever calibration ``world`` was built with.
    The intercept takes the bias over the whole step, while ``DeadReckoning`` applies it
    only to records commanding motion: on run 6 about 1,700 of 9,148 steps moved for part
    of the step only (0.965 of it on average), so the fitted rate is about 3.5 % (7e-5
    rad/s) short, far below what the rest of the calibration resolves.
    """
    true_d, odo_d = [], []
    idx = np.arange(0, world.steps_available - 1)
    for i in range(world.robots):
        true = compose_relative(world.truth[idx, i], world.truth[idx + 1, i])
        odo = DeadReckoning(world.run.robots[i].odometry, lag).between(
            world.times[idx], world.times[idx + 1]
        )
        # Steps commanded to move only: the bias applies to those (DeadReckoning).
        keep = ~world.held[idx + 1, i] & (
            (np.abs(odo[:, 0]) > MOVING) | (np.abs(odo[:, 2]) > MOVING))
        true_d.append(true[keep, 2])
        odo_d.append(odo[keep, 2])
    t, o = np.concatenate(true_d), np.concatenate(odo_d)
    ok = np.abs(wrap_angle(o - t)) < GLITCH_RAD
    a, b = np.linalg.lstsq(np.column_stack([o[ok], np.ones(ok.sum())]), t[ok], rcond=None)[0]
    after = t[ok] - (a * o[ok] + b)
    return float(a), float(b / world.dt), float((o - t)[ok].std()), float(after.std())


# --- the centralized check ---------------------------------------------------------------

HUBER_K = 1.345
"""Huber threshold of the centralized solve's detection factors, in sigmas (95 % efficiency
on Gaussian noise)."""


@dataclass(frozen=True)
class CentralizedResult:
    """One centralized solve: sizes, the graph's error at the initial values and at the
    optimum, and the errors against Vicon (m)."""

    prior: str
    landmarks: int
    detections: int
    factors: int
    error_initial: float
    error_final: float
    iterations: int
    landmark_rmse_fit_m: float
    """After a least-squares rigid 2D fit of the estimated landmarks to truth."""
    landmark_rmse_m: float
    """In the world frame, no fit."""
    trajectory_rmse_m: float
    """Every robot pose of every step against Vicon, world frame, no fit."""
    initial_landmark_rmse_fit_m: float
    """The dead-reckoned initial landmarks, rigid fit: what the solve started from."""


def _x(robot: int, step: int) -> int:
    import gtsam

    return gtsam.symbol("x", robot * 10_000_000 + step)


def _l(truth: int) -> int:
    import gtsam

    return gtsam.symbol("l", truth)


def centralized_graph(world: ReplayWorld, prior: str, huber: float | None, steps: int):
    """``(graph, initial values, landmark truth ids seen, detection count)`` of the first
    ``steps`` steps of ``world`` (consumed).

    A Pose2 per robot and replay step, a BetweenFactorPose2 per step's odometry with the
    config's odometry sigmas, a BearingRangeFactor2D per landmark detection with the
    config's sensing sigmas (under a Huber kernel of ``huber`` sigmas, none for None), known
    association (the truth ids). Gauge: ``prior`` ``"one"`` puts a tight prior
    (``agent.prior_sigma_*``) at robot 1's Vicon start and 1 km / pi rad priors at the
    others' (as the scorer's centralized reference); ``"all"`` the tight prior at every
    robot's start. Initial values: dead reckoning from the Vicon starts, each landmark at its
    first detection.
    """
    import gtsam

    if prior not in ("one", "all"):
        raise ValueError(f"prior: 'one' or 'all', got {prior!r}")
    cfg = world.cfg
    graph = gtsam.NonlinearFactorGraph()
    init = gtsam.Values()
    a, s = cfg.agent, cfg.sensing
    tight = gtsam.noiseModel.Diagonal.Sigmas(
        np.array([a.prior_sigma_xy, a.prior_sigma_xy, a.prior_sigma_theta])
    )
    loose = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e3, 1e3, np.pi]))
    base = gtsam.noiseModel.Diagonal.Sigmas(np.array([s.sigma_bearing, s.sigma_range]))
    meas_noise = (
        base
        if huber is None
        else gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(huber), base)
    )
    n = world.robots
    last: list = [None] * n
    seen: set[int] = set()
    count = 0
    for _ in range(steps):
        ws = world.step()
        k = ws.step
        for r in range(n):
            key = _x(r, k)
            if k == 0:
                start = gtsam.Pose2(*world.scenario.starts[r])
                noise = tight if r == 0 or prior == "all" else loose
                graph.add(gtsam.PriorFactorPose2(key, start, noise))
                pose = start
            else:
                o = ws.odometry[r]
                odo = gtsam.Pose2(o.dx, o.dy, o.dtheta)
                nm = gtsam.noiseModel.Diagonal.Sigmas(
                    np.array(o.sigmas())
                )
                graph.add(gtsam.BetweenFactorPose2(_x(r, k - 1), key, odo, nm))
                pose = last[r].compose(odo)
            init.insert(key, pose)
            last[r] = pose
            for (b, rng), t in zip(ws.measurements[r], ws.truth_ids[r], strict=True):
                t = int(t)
                if t < 0:
                    continue  # a misread barcode: no landmark to attach it to
                if t not in seen:
                    seen.add(t)
                    seen_at = gtsam.Point2(rng * np.cos(b), rng * np.sin(b))
                    init.insert(_l(t), pose.transformFrom(seen_at))
                graph.add(gtsam.BearingRangeFactor2D(key, _l(t), gtsam.Rot2(b), rng, meas_noise))
                count += 1
    return graph, init, sorted(seen), count


def centralized_solve(cfg, run: Run, prior: str, huber: float | None,
                      steps: int) -> CentralizedResult:
    """Build (:func:`centralized_graph`) and solve (Levenberg-Marquardt, at most 100
    iterations, relative and absolute error tolerance 1e-8) the first ``steps`` steps of the
    replay of ``run`` under ``cfg``; score it against Vicon."""
    import gtsam

    from world_server.scoring import landmark_rmse

    world = ReplayWorld(cfg, run)
    graph, init, seen, count = centralized_graph(world, prior, huber, steps)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(100)
    params.setRelativeErrorTol(1e-8)
    params.setAbsoluteErrorTol(1e-8)
    opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
    est = opt.optimize()
    truth = np.asarray(world.scenario.landmarks)
    lms = {t: np.asarray(est.atPoint2(_l(t))) for t in seen}
    dr = {t: np.asarray(init.atPoint2(_l(t))) for t in seen}
    traj = []
    for r in range(world.robots):
        xy = np.array([est.atPose2(_x(r, k)).translation() for k in range(steps)])
        traj.append(np.sum((xy - world.truth[:steps, r, :2]) ** 2, axis=1))
    return CentralizedResult(
        prior=prior,
        landmarks=len(seen),
        detections=count,
        factors=int(graph.size()),
        error_initial=float(graph.error(init)),
        error_final=float(graph.error(est)),
        iterations=int(opt.iterations()),
        landmark_rmse_fit_m=float(landmark_rmse(lms, truth, fit=True)),
        landmark_rmse_m=float(landmark_rmse(lms, truth, fit=False)),
        trajectory_rmse_m=float(np.sqrt(np.mean(np.concatenate(traj)))),
        initial_landmark_rmse_fit_m=float(landmark_rmse(dr, truth, fit=True)),
    )


def detection_by_range(world: ReplayWorld, half_fov: float,
                       edges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """How often the camera reports a landmark in view, by true range: per range bin of
    ``edges`` (m), the (landmark, robot, step) triples in view (|bearing| <= ``half_fov``
    rad from the Vicon pose at the step; the exposure) and the step detections of them
    (after the replay's repeat rule: at most one per landmark and step). Their ratio is the
    per-step detection probability at that range."""
    lm = np.asarray(world.scenario.landmarks, float)
    exposure = np.zeros(len(edges) - 1)
    detected = np.zeros(len(edges) - 1)
    steps = world.truth.shape[0]
    for i in range(world.truth.shape[1]):
        poses = world.truth[:, i]
        e = expected(np.repeat(poses, len(lm), axis=0), np.tile(lm, (steps, 1))).reshape(
            steps, len(lm), 2)
        in_view = np.abs(e[:, :, 0]) <= half_fov
        exposure += np.histogram(e[:, :, 1][in_view], edges)[0]
        det = world.detections[i]
        ok = det.truth >= 0
        detected += np.histogram(e[det.step[ok], det.truth[ok], 1], edges)[0]
    return exposure, detected


def fit_detection_falloff(edges: np.ndarray, exposure: np.ndarray,
                          detected: np.ndarray) -> tuple[float, float, float]:
    """``(p0, r50 m, width m)`` of the logistic ``p(r) = p0 / (1 + exp((r - r50) / width))``
    fitted to the per-step detection rates of :func:`detection_by_range` by weighted least
    squares (binomial weights: bins with more exposure count more; bins with fewer than 50
    exposures are left out)."""
    from scipy.optimize import curve_fit

    mid = 0.5 * (edges[:-1] + edges[1:])
    keep = exposure >= 50
    if keep.sum() < 3:
        raise ValueError("too few landmarks in view to fit a detection falloff (fewer than "
                         "3 range bins with 50 exposures)")
    rate = detected[keep] / exposure[keep]
    sigma = np.sqrt(np.clip(rate * (1 - rate), 1e-4, None) / exposure[keep])

    def logistic(r, p0, r50, width):
        return p0 / (1.0 + np.exp((r - r50) / width))

    (p0, r50, width), _ = curve_fit(logistic, mid[keep], rate, p0=(rate.max(), mid[keep].mean(),
                                                                   1.0), sigma=sigma,
                                    bounds=([0.0, 0.0, 0.05], [1.0, 50.0, 20.0]))
    return float(p0), float(r50), float(width)


def fit_range_noise(residuals: np.ndarray, ranges: np.ndarray,
                    width: float = 0.5, min_count: int = 50) -> tuple[float, float]:
    """``(s0 m, k m per m)`` of the range noise model ``std(r) = sqrt(s0^2 + (k r)^2)``:
    the robust std (1.4826 x MAD) of the range residuals in each ``width`` m band of true
    range with at least ``min_count`` detections, fitted by least squares on the relative
    error of the std (each band weighted by its count; gross outliers do not move a robust
    std)."""
    from scipy.optimize import least_squares

    if len(ranges) == 0:
        raise ValueError("no detections to fit a range noise model")
    edges = np.arange(0.0, float(np.max(ranges)) + width, width)
    mid, std, n = [], [], []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        s = (ranges >= lo) & (ranges < hi)
        if s.sum() >= min_count:
            mid.append(0.5 * (lo + hi))
            std.append(robust_std(residuals[s]))
            n.append(float(s.sum()))
    if len(mid) < 2:
        raise ValueError("too few detections to fit a range noise model (fewer than 2 "
                         f"range bands with {min_count})")
    mid, std, wt = np.asarray(mid), np.asarray(std), np.sqrt(np.asarray(n))

    def rel(p):
        return wt * (np.hypot(p[0], p[1] * mid) / std - 1.0)

    fit = least_squares(rel, x0=[float(std.min()), 0.03], bounds=([1e-4, 0.0], [10.0, 1.0]))
    return float(fit.x[0]), float(fit.x[1])
