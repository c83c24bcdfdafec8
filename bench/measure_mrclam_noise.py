"""Measure the MRCLAM run's sensor and odometry noise against Vicon truth; print the fit.

    python bench/measure_mrclam_noise.py [DATASET_DIR] [--dt 0.2] [--until truth]

Three measurements, all on the replay's steps (``world_server.replay``):

1. *Raw detections*: every landmark detection against the bearing and range from the Vicon
   pose interpolated at the detection's own time to the surveyed landmark: the sensor alone.
2. *Step detections*: what an agent gets: each detection as the replay delivers it (at its
   step's time, compensated through odometry, or not) against truth from the Vicon pose at
   the step's time. This is the noise the config's ``sensing.sigma_*`` must describe.
3. *Odometry*: the replay's per-step odometry (integrated commanded velocities) against the
   Vicon motion between the same two step times, in the earlier body frame. First the
   actuation lag ``replay.odometry_lag`` is fitted (grid search, 10 ms, minimizing the
   heading error's std), then the errors are measured at that lag, per step and over windows
   of W steps scaled by 1/sqrt(W): odometry errors are correlated in time (a speed bias, a
   slipping turn), so the per-step std alone would claim too much for the long run.

For each: mean (bias), standard deviation, robust standard deviation (1.4826 x median
absolute deviation, blind to the few gross outliers) and the outlier share. Pure numpy;
takes a few seconds.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
from pathlib import Path

import numpy as np

from common import config as cfgmod
from world_server.mrclam import load_run
from world_server.replay import (
    DeadReckoning,
    ReplayWorld,
    compose_relative,
    interpolate_poses,
)
from world_server.scenario import wrap_angle

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"


def robust_std(x: np.ndarray) -> float:
    x = np.asarray(x, float)
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if x.size else float("nan")


def stats(name: str, x: np.ndarray, unit: str, outlier: float) -> str:
    x = np.asarray(x, float)
    return (
        f"  {name:<22} n={x.size:6d}  mean={x.mean():+.4f}  std={x.std():.4f}  "
        f"robust={robust_std(x):.4f} {unit}  >|{outlier}|: {np.mean(np.abs(x) > outlier):.2%}"
    )


def expected(poses: np.ndarray, landmarks: np.ndarray) -> np.ndarray:
    """(m, 2) true ``[bearing, range]`` of landmarks (m, 2) from poses (m, 3)."""
    d = landmarks - poses[:, :2]
    return np.column_stack(
        [wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses[:, 2]), np.hypot(d[:, 0], d[:, 1])]
    )


def residuals(world: ReplayWorld, which: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(bearing residuals rad, range residuals m, true ranges m) over all robots."""
    lm = np.asarray(world.scenario.landmarks)
    out_b, out_r, rng = [], [], []
    for i, det in enumerate(world.detections):
        if which == "raw":
            vicon = interpolate_poses(world.run.robots[i].groundtruth, det.time, hold=True)
            poses = np.column_stack([vicon[:, :2] - world.origin, vicon[:, 2]])
            z = det.raw
        else:
            poses = world.truth[det.step, i]
            z = det.measurement
        e = expected(poses, lm[det.truth])
        out_b.append(wrap_angle(z[:, 0] - e[:, 0]))
        out_r.append(z[:, 1] - e[:, 1])
        rng.append(e[:, 1])
    return np.concatenate(out_b), np.concatenate(out_r), np.concatenate(rng)


def odometry_residuals(
    world: ReplayWorld, lag: float, window: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) odometry minus Vicon motion over ``window`` steps (in the body frame at the
    window's first step), odometry integrated with actuation ``lag`` s; and (M,) whether the
    robot was commanded to move. Robots holding a finished truth track are left out."""
    n = world.robots
    idx = np.arange(0, world.steps_available - window, window)
    k = idx.size + 1
    err = np.empty((k - 1, n, 3))
    moving = np.empty((k - 1, n), dtype=bool)
    for i in range(n):
        tr = world.truth[idx, i], world.truth[idx + window, i]
        true = compose_relative(*tr)
        rp = world.cfg.replay  # the turn calibration the world was built with
        dr = DeadReckoning(world.run.robots[i].odometry, lag, rp.turn_scale, rp.turn_rate_bias)
        odo = dr.between(world.times[idx], world.times[idx + window])
        err[:, i, :2] = odo[:, :2] - true[:, :2]
        err[:, i, 2] = wrap_angle(odo[:, 2] - true[:, 2])
        # Commanded motion at all: the robot was told to move or turn in this step.
        moving[:, i] = (np.abs(odo[:, 0]) > 1e-6) | (np.abs(odo[:, 2]) > 1e-6)
    keep = ~world.held[idx + window]
    return err[keep], moving[keep]


def fit_lag(world: ReplayWorld) -> float:
    """The actuation lag (s, 10 ms grid over 0..0.5 s) minimizing the per-step heading
    error std (clipped at 0.1 rad, so a few Vicon glitches do not decide it)."""
    best, best_s = 0.0, np.inf
    for lag in np.arange(0.0, 0.501, 0.01):
        e = odometry_residuals(world, lag)[0][:, 2]
        s = e[np.abs(e) < 0.1].std()
        if s < best_s:
            best, best_s = float(lag), s
    return round(best, 2)


def fit_turn(world: ReplayWorld, lag: float) -> tuple[float, float, float, float]:
    """Systematic turn error: the least-squares fit, over every robot's steps that moved, of
    the Vicon heading change on the odometry's, ``true = a * odometry + b``.

    Returns ``(a, b / dt, std before, std after)``: ``a`` and ``b / dt`` (rad/s) are the
    values of ``replay.turn_scale`` and ``replay.turn_rate_bias`` that remove it; the stds
    are of the per-step heading error (rad). Steps with an error over 0.1 rad (Vicon
    glitches) are left out of the fit and the stds. The odometry is integrated here as
    commanded, whatever calibration ``world`` was built with. The intercept takes the bias
    over the whole step, while ``DeadReckoning`` applies it only to records commanding
    motion: on run 6 about 1,700 of 9,148 steps moved for part of the step only (0.965 of
    it on average), so the fitted rate is about 3.5 % (7e-5 rad/s) short, far below what
    the rest of the calibration resolves.
    """
    true_d, odo_d = [], []
    idx = np.arange(0, world.steps_available - 1)
    for i in range(world.robots):
        true = compose_relative(world.truth[idx, i], world.truth[idx + 1, i])
        odo = DeadReckoning(world.run.robots[i].odometry, lag).between(
            world.times[idx], world.times[idx + 1]
        )
        # Steps commanded to move only: the bias applies to those (DeadReckoning).
        keep = ~world.held[idx + 1, i] & ((np.abs(odo[:, 0]) > 1e-6) | (np.abs(odo[:, 2]) > 1e-6))
        true_d.append(true[keep, 2])
        odo_d.append(odo[keep, 2])
    t, o = np.concatenate(true_d), np.concatenate(odo_d)
    ok = np.abs(wrap_angle(o - t)) < 0.1
    a, b = np.linalg.lstsq(np.column_stack([o[ok], np.ones(ok.sum())]), t[ok], rcond=None)[0]
    after = t[ok] - (a * o[ok] + b)
    return float(a), float(b / world.dt), float((o - t)[ok].std()), float(after.std())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--dt", type=float, default=0.2, help="s; replay step")
    ap.add_argument("--until", default="truth", choices=("truth", "odometry"))
    ap.add_argument("--lag", type=float, default=None, help="s; odometry lag (default: fit)")
    ap.add_argument("--turn-scale", type=float, default=1.0,
                    help="replay.turn_scale applied to the odometry measured (default 1)")
    ap.add_argument("--turn-bias", type=float, default=0.0,
                    help="replay.turn_rate_bias (rad/s) applied likewise (default 0)")
    args = ap.parse_args()
    run = load_run(args.data)
    print(f"dataset {args.data}: {run.robot_count} robots, {len(run.landmarks)} landmarks")

    def world(comp: bool, lag: float, turn=(args.turn_scale, args.turn_bias)) -> ReplayWorld:
        over = {
            "sensing.range": 100.0,
            "replay.dt": args.dt,
            "replay.compensate": comp,
            "replay.until": args.until,
            "replay.odometry_lag": lag,
            "replay.turn_scale": turn[0],
            "replay.turn_rate_bias": turn[1],
            "run.steps": 0,
        }
        return ReplayWorld(cfgmod.load(overrides=over), run)

    # The lag first: compensation integrates the odometry too.
    lag = fit_lag(world(False, 0.0, (1.0, 0.0))) if args.lag is None else args.lag
    print(f"odometry actuation lag: {lag:.2f} s ({'fitted' if args.lag is None else 'given'})")
    a, bias, before, after = fit_turn(world(False, lag, (1.0, 0.0)), lag)
    print(f"turn calibration at that lag (fit over every robot's steps): replay.turn_scale "
          f"{a:.4f}, replay.turn_rate_bias {bias:+.5f} rad/s; heading error std per step "
          f"{before:.4f} -> {after:.4f} rad (applied here: --turn-scale {args.turn_scale}, "
          f"--turn-bias {args.turn_bias})")
    for comp in (False, True):
        w = world(comp, lag)
        if not comp:
            print(f"replay: {w.steps_available} steps of {args.dt} s, dropped {w.dropped}")
            b, r, rng = residuals(w, "raw")
            print("raw detections vs Vicon at the detection time:")
            print(stats("bearing", b, "rad", 0.1))
            print(stats("range", r, "m", 1.0))
            bins = [0, 2, 3, 4, 5, 6, 10]
            for lo, hi in zip(bins[:-1], bins[1:], strict=True):
                s = (rng >= lo) & (rng < hi)
                print(
                    f"    range {lo}-{hi} m: n={s.sum():5d} range robust={robust_std(r[s]):.4f}"
                    f" m mean={np.median(r[s]):+.4f} m, bearing robust="
                    f"{robust_std(b[s]):.4f} rad"
                )
            for i, det in enumerate(w.detections):
                bi, ri, _ = residuals_one(w, i)
                print(
                    f"    robot {i + 1}: n={det.step.size:5d} bearing robust={robust_std(bi):.4f}"
                    f" rad std={bi.std():.4f}; range robust={robust_std(ri):.4f} m "
                    f"std={ri.std():.4f} median={np.median(ri):+.4f}"
                )
        b, r, _ = residuals(w, "step")
        print(f"step detections (replay.compensate: {str(comp).lower()}) vs Vicon at the step:")
        print(stats("bearing", b, "rad", 0.1))
        print(stats("range", r, "m", 1.0))
        clip_b, clip_r = np.abs(b) < 0.1, np.abs(r) < 1.0
        print(
            f"  without gross outliers: bearing std={b[clip_b].std():.4f} rad, "
            f"range std={r[clip_r].std():.4f} m"
        )
    for lg in sorted({0.0, lag}):
        err, moving = odometry_residuals(w, lg)
        print(f"odometry per {args.dt} s step vs Vicon motion, lag {lg:.2f} s:")
        for name, j, unit in (("dx forward", 0, "m"), ("dy left", 1, "m"), ("dtheta", 2, "rad")):
            print(stats(name, err[:, j], unit, 0.05 if j < 2 else 0.1))
            print(stats(f"  {name} moving", err[moving, j], unit, 0.05 if j < 2 else 0.1))
    print(f"odometry over W steps / sqrt(W) (per-step equivalent std), lag {lag:.2f} s:")
    for win in (1, 5, 25, 50, 150):
        err, _ = odometry_residuals(w, lag, win)
        sc = 1.0 / np.sqrt(win)
        ok = np.abs(err[:, 2]) < 0.1 * np.sqrt(win)
        print(
            f"  W={win:4d} ({win * args.dt:5.1f} s, n={err.shape[0]:6d}): "
            f"dx {err[:, 0].std() * sc:.4f} m, dy {err[:, 1].std() * sc:.4f} m, "
            f"dtheta {err[:, 2].std() * sc:.4f} rad "
            f"(clipped {err[ok, 2].std() * sc:.4f}); dx mean {err[:, 0].mean() / win:+.5f} m/step"
        )


def residuals_one(w: ReplayWorld, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    det = w.detections[i]
    vicon = interpolate_poses(w.run.robots[i].groundtruth, det.time, hold=True)
    poses = np.column_stack([vicon[:, :2] - w.origin, vicon[:, 2]])
    e = expected(poses, np.asarray(w.scenario.landmarks)[det.truth])
    return wrap_angle(det.raw[:, 0] - e[:, 0]), det.raw[:, 1] - e[:, 1], e[:, 1]


if __name__ == "__main__":
    main()
