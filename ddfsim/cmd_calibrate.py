"""``ddfsim calibrate mrclam PATH [--dt S] [--until truth|odometry] [--lag S] [--turn-scale A]
[--turn-bias B]``, or ``ddfsim calibrate mrclam PATH --centralized [--config C] [--set K=V]
[--steps N] [--prior one|all|both] [--huber K]``.

Measures one UTIAS MRCLAM run folder against its Vicon truth (the numbers behind
``launch_configs/mrclam.yaml``'s ``sensing.sigma_*``, ``motion.odometry_sigma_*`` and
``replay.odometry_lag`` / ``turn_scale`` / ``turn_rate_bias``); the math is
:mod:`world_server.mrclam_calibration`. Pure numpy, a few seconds for run 6.

Without ``--centralized`` it prints, each as mean (bias), std, robust std (1.4826 x median
absolute deviation) and the share of gross outliers:

- the odometry actuation lag (s, fitted on a 10 ms grid unless ``--lag`` gives it) and the
  turn calibration at that lag (``replay.turn_scale``, ``replay.turn_rate_bias`` rad/s) with
  the per-step heading error std without and with it;
- raw detections against Vicon at each detection's time: bearing (rad) and range (m), per
  range band and per robot;
- step detections (as the agents get them, without and with ``replay.compensate``) against
  Vicon at the step's time: bearing and range, and their stds without gross outliers;
- odometry per ``--dt`` s step against the Vicon motion, per axis (dx forward m, dy left m,
  dtheta rad), without lag and at the lag, all steps and steps commanded to move;
- odometry over windows of W steps scaled by 1/sqrt(W) (the per-step std a long run sees).

The replay for these is the default config with ``replay.dt`` = ``--dt`` (default 0.2 s, the
dataset's native rhythm), ``--until`` (``replay.until``), every detection kept, the odometry
integrated with ``--turn-scale`` / ``--turn-bias`` (rad/s; default 1 and 0: as commanded).

``--centralized`` instead solves every robot's replayed steps in one batch gtsam graph (known
association, the config's sigmas, Huber kernel of ``--huber`` sigmas on the detections, 0 for
none) and prints, per gauge (``--prior one``: a tight prior at robot 1's start only, as the
scorer's centralized reference; ``all``: at every robot's start; ``both``, the default):
sizes, the graph error before and after, the landmark RMSE after a rigid fit and without
one, the trajectory RMSE (m, world frame, no fit), the dead-reckoned initial landmarks' RMSE
and the CPU time. Config: ``mrclam.yaml`` unless ``--config``; ``--set`` and ``--steps``
(default ``run.steps``; null: every step of the dataset) as for ``ddfsim replay``.

Exit codes: 0 done; 2 a bad flag, config, or dataset folder (one line naming it).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

KINDS = ("mrclam",)
DEFAULT_CONFIG = "mrclam.yaml"
NOISE_FLAGS = ("dt", "until", "lag", "turn_scale", "turn_bias")
CENTRAL_FLAGS = ("config", "set", "steps", "prior", "huber")
RANGE_BANDS_M = (0, 2, 3, 4, 5, 6, 10)
WINDOWS = (1, 5, 25, 50, 150)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", choices=KINDS, help="dataset kind: mrclam (UTIAS MRCLAM, one run "
                   "folder)")
    p.add_argument("path", type=Path, help="the dataset folder (e.g. an MRCLAM run folder)")
    g = p.add_argument_group("noise measurement (the default)")
    g.add_argument("--dt", type=float, default=None, help="replay step, s (default 0.2)")
    g.add_argument("--until", default=None, choices=("truth", "odometry"),
                   help="replay.until (default truth)")
    g.add_argument("--lag", type=float, default=None,
                   help="odometry actuation lag, s (default: fitted)")
    g.add_argument("--turn-scale", type=float, default=None,
                   help="replay.turn_scale applied to the odometry measured (default 1)")
    g.add_argument("--turn-bias", type=float, default=None,
                   help="replay.turn_rate_bias, rad/s, applied likewise (default 0)")
    c = p.add_argument_group("centralized check")
    c.add_argument("--centralized", action="store_true",
                   help="solve every robot in one batch graph under the config's sigmas "
                   "and print its errors against Vicon instead")
    c.add_argument("--config", default=None, metavar="CONFIG",
                   help=f"launch config YAML (default {DEFAULT_CONFIG})")
    c.add_argument("--set", action="append", default=None, metavar="SECTION.KEY=VALUE",
                   help="override a config key (repeatable)")
    c.add_argument("--steps", type=int, default=None, help="replay steps (default run.steps)")
    c.add_argument("--prior", choices=("one", "all", "both"), default=None,
                   help="gauge: a tight prior at robot 1's start (one), at every robot's "
                   "(all), or both in turn (default)")
    c.add_argument("--huber", type=float, default=None,
                   help="Huber threshold of the detection factors, sigmas (default 1.345; "
                   "0 = none)")


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_arguments(args: argparse.Namespace) -> str | None:
    """The one-line problem with the flags, or None: flags of the other mode, values out of
    range."""
    given = lambda names: [n for n in names if getattr(args, n) is not None]  # noqa: E731
    if args.centralized and given(NOISE_FLAGS):
        return f"{_flag(given(NOISE_FLAGS)[0])} is for the noise measurement, not --centralized"
    if not args.centralized and given(CENTRAL_FLAGS):
        return f"{_flag(given(CENTRAL_FLAGS)[0])} needs --centralized"
    for name, ok, why in (
        ("dt", args.dt is None or args.dt > 0, "must be > 0 s"),
        ("lag", args.lag is None or args.lag >= 0, "must be >= 0 s"),
        ("turn_scale", args.turn_scale is None or args.turn_scale > 0, "must be > 0"),
        ("steps", args.steps is None or args.steps >= 1, "must be >= 1"),
        ("huber", args.huber is None or args.huber >= 0, "must be >= 0 (0: no kernel)"),
    ):
        if not ok:
            return f"{_flag(name)} {getattr(args, name)}: {why}"
    return None


def run(args: argparse.Namespace) -> int:
    from world_server.mrclam import DatasetError, load_run

    problem = check_arguments(args)
    if problem:
        print(f"ddfsim calibrate: {problem}", file=sys.stderr)
        return 2
    try:
        if args.centralized:
            cfg = _central_config(args)  # a bad config fails before the dataset is parsed
        data = load_run(args.path)
        if args.centralized:
            from world_server.replay import ReplayWorld

            ReplayWorld(cfg, data)  # a step count the dataset lacks fails here, before output
        print(f"dataset {args.path}: {data.robot_count} robots, {len(data.landmarks)} "
              f"landmarks")
        if args.centralized:
            return _centralized(args, cfg, data)
        return _noise(args, data)
    except DatasetError as exc:
        print(f"ddfsim calibrate: dataset error: {exc}", file=sys.stderr)
        return 2


def _stats(name: str, x, unit: str, outlier: float) -> str:
    import numpy as np

    from world_server.mrclam_calibration import robust_std

    x = np.asarray(x, float)
    return (
        f"  {name:<22} n={x.size:6d}  mean={x.mean():+.4f}  std={x.std():.4f}  "
        f"robust={robust_std(x):.4f} {unit}  >|{outlier}|: {np.mean(np.abs(x) > outlier):.2%}"
    )


def _detection_model(w, dt: float, frames: int = 2) -> None:
    """The camera's detection model at step ``dt`` for ``frames`` frames per step: how
    often both frames report a landmark reported at all (the replay's repeats) gives the
    per-frame probability of a detectable landmark (``sensing.frame_detection``: 2 frames,
    P(both | any) = f / (2 - f)); the per-step detection rate by true range, over the
    (robot, landmark in the field of view, step) triples, fitted with a logistic, gives
    ``sensing.detection_probability`` (its short-range rate over P(any | detectable)),
    ``detection_range_50`` and ``detection_range_width``."""
    import numpy as np

    from world_server import mrclam_calibration as cal

    det = [d.measurement[d.truth >= 0] for d in w.detections]
    if not sum(len(z) for z in det):
        print("detections by range: none to fit")
        return
    half_fov = float(np.abs(np.concatenate([z[:, 0] for z in det])).max())
    unique = sum(int((d.truth >= 0).sum()) for d in w.detections)
    q = w.dropped["repeat"] / max(unique, 1)
    f = 2 * q / (1 + q)
    edges = np.arange(0.0, 12.01, 0.5)
    exposure, detected = cal.detection_by_range(w, half_fov, edges)
    try:
        p0, r50, width = cal.fit_detection_falloff(edges, exposure, detected)
    except ValueError as exc:
        print(f"detections by range: {exc}")
        return
    either = 1 - (1 - f) ** frames
    print(f"detections by range (field of view +-{half_fov:.3f} rad, {frames} frames per "
          f"{dt} s step): {q:.1%} of the landmarks reported in a step are reported twice ->"
          f" sensing.frame_detection {f:.3f}; per-step rate {p0:.3f} / (1 + exp((r - "
          f"{r50:.2f}) / {width:.2f})) -> sensing.detection_probability "
          f"{min(1.0, p0 / either):.3f}, detection_range_50 {r50:.2f} m, "
          f"detection_range_width {width:.2f} m")
    for lo, hi, x, d in zip(edges[:-1], edges[1:], exposure, detected, strict=True):
        if x >= 50:
            print(f"    range {lo:4.1f}-{hi:4.1f} m: in view {int(x):6d}, detected "
                  f"{int(d):5d} ({d / x:.3f} per step)")


def _noise(args: argparse.Namespace, data) -> int:
    import numpy as np

    from world_server import mrclam_calibration as cal
    from world_server.mrclam_calibration import robust_std

    dt = 0.2 if args.dt is None else args.dt
    until = args.until or "truth"
    turn = (1.0 if args.turn_scale is None else args.turn_scale,
            0.0 if args.turn_bias is None else args.turn_bias)

    def world(comp: bool, lag: float, calibration=turn):
        return cal.replay_world(data, dt=dt, compensate=comp, until=until, lag=lag,
                                turn_scale=calibration[0], turn_rate_bias=calibration[1])

    # The lag first: compensation integrates the odometry too.
    lag = cal.fit_lag(world(False, 0.0, (1.0, 0.0))) if args.lag is None else args.lag
    print(f"odometry actuation lag: {lag:.2f} s ({'fitted' if args.lag is None else 'given'})")
    a, bias, before, after = cal.fit_turn(world(False, lag, (1.0, 0.0)), lag)
    print(f"turn calibration at that lag (fit over every robot's steps): replay.turn_scale "
          f"{a:.4f}, replay.turn_rate_bias {bias:+.5f} rad/s; heading error std per step "
          f"{before:.4f} without, {after:.4f} rad with it (applied below: --turn-scale "
          f"{turn[0]}, --turn-bias {turn[1]})")
    for comp in (False, True):
        w = world(comp, lag)
        if not comp:
            print(f"replay: {w.steps_available} steps of {dt} s, dropped {w.dropped}")
            _detection_model(w, dt)
            b, r, rng = cal.detection_residuals(w, "raw")
            print("raw detections vs Vicon at the detection time:")
            print(_stats("bearing", b, "rad", 0.1))
            print(_stats("range", r, "m", 1.0))
            for lo, hi in zip(RANGE_BANDS_M[:-1], RANGE_BANDS_M[1:], strict=True):
                s = (rng >= lo) & (rng < hi)
                print(
                    f"    range {lo}-{hi} m: n={s.sum():5d} range robust={robust_std(r[s]):.4f}"
                    f" m median={np.median(r[s]):+.4f} m, bearing robust="
                    f"{robust_std(b[s]):.4f} rad"
                )
            try:
                s0, k = cal.fit_range_noise(r, rng)
                print(f"  range noise by range (robust std per 0.5 m band, least squares on "
                      f"its relative error): sensing.sigma_range {s0:.4f} m, "
                      f"sensing.sigma_range_per_m {k:.4f} (std sqrt(s0^2 + (k r)^2))")
            except ValueError as exc:
                print(f"  range noise by range: {exc}")
            for i, det in enumerate(w.detections):
                bi, ri, _ = cal.raw_residuals_of_robot(w, i)
                print(
                    f"    robot {i + 1}: n={det.step.size:5d} bearing robust={robust_std(bi):.4f}"
                    f" rad std={bi.std():.4f}; range robust={robust_std(ri):.4f} m "
                    f"std={ri.std():.4f} median={np.median(ri):+.4f}"
                )
        b, r, _ = cal.detection_residuals(w, "step")
        print(f"step detections (replay.compensate: {str(comp).lower()}) vs Vicon at the step:")
        print(_stats("bearing", b, "rad", 0.1))
        print(_stats("range", r, "m", 1.0))
        clip_b, clip_r = np.abs(b) < 0.1, np.abs(r) < 1.0
        print(
            f"  without gross outliers: bearing std={b[clip_b].std():.4f} rad, "
            f"range std={r[clip_r].std():.4f} m"
        )
    for lg in sorted({0.0, lag}):
        err, moving = cal.odometry_residuals(w, lg)
        print(f"odometry per {dt} s step vs Vicon motion, lag {lg:.2f} s:")
        for name, j, unit in (("dx forward", 0, "m"), ("dy left", 1, "m"), ("dtheta", 2, "rad")):
            print(_stats(name, err[:, j], unit, 0.05 if j < 2 else 0.1))
            print(_stats(f"  {name} moving", err[moving, j], unit, 0.05 if j < 2 else 0.1))
    print(f"odometry over W steps / sqrt(W) (per-step equivalent std), lag {lag:.2f} s:")
    for win in WINDOWS:
        err, _ = cal.odometry_residuals(w, lag, win)
        sc = 1.0 / np.sqrt(win)
        ok = np.abs(err[:, 2]) < 0.1 * np.sqrt(win)
        print(
            f"  W={win:4d} ({win * dt:5.1f} s, n={err.shape[0]:6d}): "
            f"dx {err[:, 0].std() * sc:.4f} m, dy {err[:, 1].std() * sc:.4f} m, "
            f"dtheta {err[:, 2].std() * sc:.4f} rad "
            f"(clipped {err[ok, 2].std() * sc:.4f}); dx mean {err[:, 0].mean() / win:+.5f} m/step"
        )
    return 0


def _central_config(args: argparse.Namespace):
    from common import config as cfgmod

    overrides = cfgmod.parse_set(args.set)
    if args.steps is not None:
        overrides["run.steps"] = args.steps
    flags = "/".join(f for f, on in (("--set", bool(args.set)),
                                     ("--steps", args.steps is not None)) if on)
    return cfgmod.load(args.config or DEFAULT_CONFIG, overrides, flags)


def _centralized(args: argparse.Namespace, cfg, data) -> int:
    from world_server.mrclam_calibration import HUBER_K, centralized_solve

    steps = cfg.run.steps
    if steps is None:  # every step of the dataset
        from world_server.replay import ReplayWorld

        steps = ReplayWorld(cfg.with_overrides({"run.steps": 0}), data).steps_available
    huber = HUBER_K if args.huber is None else (args.huber or None)
    mo = cfg.motion
    sy = mo.odometry_sigma_xy if mo.odometry_sigma_y is None else mo.odometry_sigma_y
    print(
        f"config {' '.join([args.config or DEFAULT_CONFIG, *(args.set or [])])}: odometry sigma "
        f"{mo.odometry_sigma_xy} m (dy {sy} m) / {mo.odometry_sigma_theta} rad, sensing "
        f"sigma {cfg.sensing.sigma_range} m / {cfg.sensing.sigma_bearing} rad, Huber k={huber},"
        f" {steps} steps of {cfg.replay.dt} s, lag {cfg.replay.odometry_lag} s, compensate "
        f"{cfg.replay.compensate}, until {cfg.replay.until}"
    )
    prior = args.prior or "both"
    for gauge in ("one", "all") if prior == "both" else (prior,):
        cpu0 = time.process_time()
        res = centralized_solve(cfg, data, gauge, huber, steps)
        print(
            f"prior {gauge}: {res.landmarks} landmarks, {res.detections} detections, "
            f"{res.factors} factors, error {res.error_initial:.1f} -> {res.error_final:.1f} in "
            f"{res.iterations} iterations, {time.process_time() - cpu0:.1f} s CPU"
        )
        print(
            f"  landmark RMSE rigid fit {res.landmark_rmse_fit_m:.4f} m, "
            f"no fit {res.landmark_rmse_m:.4f} m; "
            f"trajectory RMSE no fit {res.trajectory_rmse_m:.4f} m; "
            f"dead-reckoning initial landmarks (fit) {res.initial_landmark_rmse_fit_m:.3f} m"
        )
    return 0
