"""Agent cost: per-step local SAM, condense and neighborhood times against landmark count.

    python bench/bench_agent.py [--config launch_configs/default.yaml] [--steps N] [--set k=v]

Runs the config in memory mode (world, agents and scoring in one process), then bins the
metrics rows by landmark count and prints median times per bin, and the whole run's
robot-steps per second. Times are wall clock, measured by the agents with perf_counter.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import csv
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import load, parse_set  # noqa: E402
from ddfsim.runner import run_memory  # noqa: E402


def table(rows, count_col: str, time_cols: list[str], bins: int = 6) -> None:
    n = np.array([float(r[count_col]) for r in rows])
    edges = np.unique(np.quantile(n, np.linspace(0, 1, bins + 1)).round())
    print(f"\n{count_col:>24} " + " ".join(f"{c + ' [ms]':>22}" for c in time_cols))
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        sel = (n >= lo) & (n <= hi)
        if not sel.any():
            continue
        cells = []
        for c in time_cols:
            t = 1e3 * np.array([float(rows[i][c]) for i in np.flatnonzero(sel)])
            cells.append(f"{np.median(t):9.2f} (p95 {np.percentile(t, 95):7.2f})")
        print(f"{f'{lo:.0f}-{hi:.0f}':>24} " + " ".join(f"{c:>22}" for c in cells))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/default.yaml",
                    help="launch config (default launch_configs/default.yaml)")
    ap.add_argument("--steps", type=int, default=None, help="steps (default: the config's)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config key (repeatable)")
    args = ap.parse_args()
    over = parse_set(args.set)
    if args.steps is not None:
        over["run.steps"] = args.steps
    cfg = load(args.config, over)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = run_memory(cfg, Path(tmp))
        wall = time.perf_counter() - t0
        with open(Path(tmp) / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
    robot_steps = cfg.robots.count * cfg.run.steps
    print(f"{args.config}: {cfg.robots.count} robots x {cfg.run.steps} steps, K = "
          f"{cfg.neighborhood.k}, association {cfg.association.mode}")
    table(rows, "local_landmarks", ["local_time_s", "condense_time_s"])
    table(rows, "neighborhood_landmarks", ["neighborhood_time_s"])
    agent = sum(float(r[c]) for r in rows
                for c in ("local_time_s", "condense_time_s", "neighborhood_time_s"))
    print(f"\nwall {wall:.1f} s (run loop {summary['wall_s']:.1f} s); "
          f"{robot_steps / wall:.1f} robot-steps/s; local+condense+neighborhood "
          f"{agent:.1f} s = {100 * agent / wall:.0f} % of wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())
