"""Cost of the world's centralized reference against how often it is brought up to date.

    python bench/bench_centralized.py [--config launch_configs/paper_50.yaml] [--steps 400]
                                      [--every 10 50] [--converge]

The reference (world_server/scoring.py, CentralizedReference: every robot's raw
measurements with true ids in one graph, solved in batch at every checkpoint from the one
before) is scoring only; the agents never see it. For each ``run.centralized_every`` value
it steps the world alone (no agents), folds each step in as the Recorder does, and prints
the time of the checkpoints, of the final solve, and the final landmark RMSE (rigid fit),
so the cheaper schedule can be checked to reach the same optimum.

``--converge``: how exact each checkpoint is. From every checkpoint's solution (left as
it is: the run goes on from it) a Levenberg-Marquardt solve with Marquardt's scaled
damping (gtsam's ``CeresDefaults``) runs on to a relative error decrease of 1e-12, and
the bench prints both errors (0.5 chi2) and both landmark RMSEs; that extra solve's time
is not in the checkpoints' time.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import load  # noqa: E402
from world_server.scoring import CentralizedReference, landmark_rmse  # noqa: E402
from world_server.world import World  # noqa: E402


def converge(central: CentralizedReference, truth: np.ndarray) -> str:
    """The last checkpoint against a solve from it run on to convergence (the docstring)."""
    import gtsam

    params = gtsam.LevenbergMarquardtParams.CeresDefaults()
    params.setLinearSolverType("MULTIFRONTAL_CHOLESKY")
    params.setMaxIterations(200)
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    est = central.estimate
    opt = gtsam.LevenbergMarquardtOptimizer(central.graph, est, params)
    tight = opt.optimize()
    rmse = [landmark_rmse(central.landmarks(v), truth, fit=True) for v in (est, tight)]
    return (f"error {central.graph.error(est):.3f} -> {central.graph.error(tight):.3f} "
            f"({opt.iterations()} iterations), RMSE {rmse[0]:.6f} -> {rmse[1]:.6f} m")


def measure(config: str, steps: int, every: int,
            exact: bool = False) -> tuple[float, float, float]:
    """(checkpoint seconds, final solve seconds, final RMSE m) for one schedule; with
    ``exact``, prints each checkpoint against its converged solve (:func:`converge`)."""
    cfg = load(config, {"run.steps": steps})
    world = World(cfg)
    truth = np.asarray(world.scenario.landmarks, float)
    central = CentralizedReference(
        world.scenario.starts, cfg.agent.prior_sigma_xy, cfg.agent.prior_sigma_theta,
        robust_kernel=cfg.agent.robust_kernel, known_start=cfg.agent.known_start,
    )
    updates = 0.0
    for i in range(steps):
        ws = world.step()
        for r in range(cfg.robots.count):
            central.add(r, ws.step, ws.odometry[r], ws.measurements[r], ws.truth_ids[r],
                        cfg.sensing.sigma_bearing, cfg.sensing.sigma_range)
        if every and (ws.step % every == 0 or i == steps - 1):
            t = time.perf_counter()
            central.checkpoint()  # as the Recorder does
            updates += time.perf_counter() - t
            if exact:
                print(f"    step {ws.step:4d}: {converge(central, truth)}", flush=True)
    t = time.perf_counter()
    est = central.solve()
    solve = time.perf_counter() - t
    return updates, solve, landmark_rmse(central.landmarks(est), truth, fit=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="launch config (default launch_configs/paper_50.yaml)")
    ap.add_argument("--steps", type=int, default=400, help="world steps (default 400)")
    ap.add_argument("--every", type=int, nargs="+", default=[10, 50],
                    help="run.centralized_every values, steps between checkpoints, each "
                    "measured in turn (0: the final solve only; default 10 50)")
    ap.add_argument("--converge", action="store_true",
                    help="print each checkpoint against a solve from it run to convergence")
    args = ap.parse_args()
    print(f"{args.config}, {args.steps} steps")
    for every in args.every:
        updates, solve, rmse = measure(args.config, args.steps, every, args.converge)
        print(f"  centralized_every {every:4d}: checkpoints {updates:7.1f} s, "
              f"final solve {solve:6.1f} s, final RMSE {rmse:.4f} m", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
