"""CPU time of one run in memory mode: the number to compare two commits by.

    python bench/bench_cpu.py [--config launch_configs/paper_50.yaml] [--steps 200]
                              [--set section.key=value ...] [--out DIR]

Runs the config in one process (world, agents, scoring) and prints wall seconds, the
process's CPU seconds and the landmark RMSEs (m). On a shared machine the wall time moves
with the other jobs, the CPU time much less, so an A/B of two commits compares CPU, the two
run side by side: this file from each checkout (``git worktree add /tmp/base COMMIT``, then
``cd /tmp/base && python bench/bench_cpu.py``), both at once. Two runs of one commit side
by side differ by up to about 10 % in CPU, so a smaller difference is not a result. It runs
one BLAS thread, as ``ddfsim`` does (idle BLAS workers add CPU that is not work); for a
checkout without ``bench/_one_thread.py`` set ``OPENBLAS_NUM_THREADS=1`` by hand. Numbers:
docs/performance.md.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import load, parse_set  # noqa: E402
from ddfsim.runner import run_memory  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="launch config (default launch_configs/paper_50.yaml)")
    ap.add_argument("--steps", type=int, default=200, help="steps to run (default 200)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="override a config key (repeatable)")
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temp dir)")
    args = ap.parse_args()
    overrides = parse_set(args.set)
    overrides["run.steps"] = args.steps
    cfg = load(args.config, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        wall, cpu = time.perf_counter(), time.process_time()
        summary = run_memory(cfg, out)
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    rmse = summary["landmark_rmse_m"]
    print(f"{args.config}, {cfg.robots.count} robots x {args.steps} steps, memory mode: "
          f"wall {wall:.1f} s, CPU {cpu:.1f} s")
    print("  landmark RMSE " + json.dumps({k: round(v, 5) for k, v in rmse.items()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
