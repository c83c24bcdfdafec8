"""Centralized sanity check of the MRCLAM replay: one batch gtsam solve of every robot.

    python bench/mrclam_centralized.py [DATASET_DIR] [--config mrclam.yaml] [--prior one|all]
        [--huber K] [--set section.key=value ...]

Builds one graph from exactly what :class:`world_server.replay.ReplayWorld` hands the
agents: a Pose2 per robot and replay step (0.2 s keyframes), a BetweenFactorPose2 per
odometry record of a step with the config's odometry sigmas, a BearingRangeFactor2D per
landmark detection with the config's sensing sigmas under a Huber kernel
(``gtsam.noiseModel.Robust.Create(mEstimator.Huber.Create(k), base)``), known association
(the truth ids). Gauge: ``--prior one`` puts a tight prior (agent.prior_sigma_*) at robot 1's
Vicon start and 1 km / pi priors at the others' (what the scorer's centralized reference
does); ``--prior all`` puts the tight prior at every robot's Vicon start. Initial values:
dead reckoning from the Vicon starts, each landmark at its first detection. Solved with
Levenberg-Marquardt; the landmark RMSE is after a least-squares rigid 2D fit to truth
(and, for reference, without any fit in the world frame), plus the trajectory RMSE.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import time
from pathlib import Path

import gtsam
import numpy as np

from common import config as cfgmod
from world_server.replay import ReplayWorld
from world_server.scoring import landmark_rmse

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"


def X(robot: int, step: int) -> int:  # noqa: N802 - gtsam's symbol style
    return gtsam.symbol("x", robot * 10_000_000 + step)


def L(truth: int) -> int:  # noqa: N802
    return gtsam.symbol("l", truth)


def build(world: ReplayWorld, cfg, prior: str, huber: float | None, steps: int):
    """Graph and initial values of the first ``steps`` steps of the replay."""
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
    last: list[gtsam.Pose2 | None] = [None] * n
    seen: set[int] = set()
    count = 0
    for _ in range(steps):
        ws = world.step()
        k = ws.step
        for r in range(n):
            key = X(r, k)
            if k == 0:
                start = gtsam.Pose2(*world.scenario.starts[r])
                noise = tight if r == 0 or prior == "all" else loose
                graph.add(gtsam.PriorFactorPose2(key, start, noise))
                pose = start
            else:
                o = ws.odometry[r]
                odo = gtsam.Pose2(o.dx, o.dy, o.dtheta)
                nm = gtsam.noiseModel.Diagonal.Sigmas(
                    np.array([o.sigma_xy, o.sigma_xy, o.sigma_theta])
                )
                graph.add(gtsam.BetweenFactorPose2(X(r, k - 1), key, odo, nm))
                pose = last[r].compose(odo)
            init.insert(key, pose)
            last[r] = pose
            for (b, rng), t in zip(ws.measurements[r], ws.truth_ids[r], strict=True):
                t = int(t)
                if t not in seen:
                    seen.add(t)
                    seen_at = gtsam.Point2(rng * np.cos(b), rng * np.sin(b))
                    init.insert(L(t), pose.transformFrom(seen_at))
                graph.add(gtsam.BearingRangeFactor2D(key, L(t), gtsam.Rot2(b), rng, meas_noise))
                count += 1
    return graph, init, sorted(seen), count


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--config", default="mrclam.yaml")
    ap.add_argument("--prior", choices=("one", "all", "both"), default="both")
    ap.add_argument("--huber", type=float, default=1.345, help="Huber k (sigmas); 0 = none")
    ap.add_argument("--steps", type=int, default=None, help="default: run.steps")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args()
    cfg = cfgmod.load(args.config, cfgmod.parse_set(args.set))
    steps = cfg.run.steps if args.steps is None else args.steps
    huber = args.huber if args.huber > 0 else None
    print(
        f"config {args.config} {' '.join(args.set)}: odometry sigma {cfg.motion.odometry_sigma_xy}"
        f" m / {cfg.motion.odometry_sigma_theta} rad, sensing sigma {cfg.sensing.sigma_range} m"
        f" / {cfg.sensing.sigma_bearing} rad, Huber k={huber}, {steps} steps of "
        f"{cfg.replay.dt} s, lag {cfg.replay.odometry_lag} s, compensate "
        f"{cfg.replay.compensate}, until {cfg.replay.until}"
    )
    for prior in ("one", "all") if args.prior == "both" else (args.prior,):
        t0 = time.perf_counter()
        world = ReplayWorld(cfg, args.data)
        graph, init, seen, count = build(world, cfg, prior, huber, steps)
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(100)
        params.setRelativeErrorTol(1e-8)
        params.setAbsoluteErrorTol(1e-8)
        opt = gtsam.LevenbergMarquardtOptimizer(graph, init, params)
        est = opt.optimize()
        wall = time.perf_counter() - t0
        truth = np.asarray(world.scenario.landmarks)
        lms = {t: np.asarray(est.atPoint2(L(t))) for t in seen}
        dr = {t: np.asarray(init.atPoint2(L(t))) for t in seen}
        traj = []
        for r in range(world.robots):
            xy = np.array([est.atPose2(X(r, k)).translation() for k in range(steps)])
            traj.append(np.sum((xy - world.truth[:steps, r, :2]) ** 2, axis=1))
        print(
            f"prior {prior}: {len(seen)} landmarks, {count} detections, {graph.size()} factors,"
            f" error {graph.error(init):.1f} -> {graph.error(est):.1f} in {opt.iterations()} "
            f"iterations, {wall:.1f} s"
        )
        print(
            f"  landmark RMSE rigid fit {landmark_rmse(lms, truth, fit=True):.4f} m, "
            f"no fit {landmark_rmse(lms, truth, fit=False):.4f} m; "
            f"trajectory RMSE no fit {np.sqrt(np.mean(np.concatenate(traj))):.4f} m; "
            f"dead-reckoning initial landmarks (fit) {landmark_rmse(dr, truth, fit=True):.3f} m"
        )


if __name__ == "__main__":
    main()
