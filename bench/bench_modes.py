"""Benchmark of the run modes: wall time per step of pool and processes vs memory mode.

    python bench/bench_modes.py [--config paper_50.yaml] [--robots 10 50]
                                [--steps 30 20] [--pools 2] [--modes memory pool processes]

For each robot count (same seed, same config, ``--steps`` each) it runs ``ddfsim run
--mode M`` for every mode as a child process, reads the tick-loop wall time
(summary.json ``wall_s``: after every agent has joined, so process start-up is not in it)
and prints seconds per step, the ratio to memory mode, the start-up time (process start to
step 0) and whether final_estimates.json is byte-identical to memory mode's.
Target: pool <= 1.3 x memory.

Memory mode runs world and agents one after the other in one process; pool and processes
mode run the agents in parallel with the world, which records step k while the agents
compute k+1 (the server's pipelined loop), so on a multi-core machine they can beat it.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_mode(config: str, mode: str, robots: int, steps: int, pools: int, out: Path) -> dict:
    cmd = [sys.executable, "-m", "ddfsim", "run", config, "--mode", mode, "--quiet",
           "--steps", str(steps), "--set", f"robots.count={robots}", "--out", str(out)]
    if mode == "pool":
        cmd += ["--pools", str(pools)]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    total = time.perf_counter() - t0
    if res.returncode != 0:
        sys.exit(f"{mode} x {robots} failed:\n{res.stdout[-2000:]}\n{res.stderr[-2000:]}")
    summary = json.loads((out / "summary.json").read_text())
    return {"wall_s": summary["wall_s"], "total_s": total,
            "estimates": (out / "final_estimates.json").read_bytes()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="paper_50.yaml",
                    help="launch config (default paper_50.yaml)")
    ap.add_argument("--robots", type=int, nargs="+", default=[10, 50],
                    help="robot counts (robots.count), in order (default 10 50)")
    ap.add_argument("--steps", type=int, nargs="+", default=[30, 20],
                    help="steps per robot count (one value: the same for all)")
    ap.add_argument("--pools", type=int, default=2,
                    help="agent processes in pool mode (default 2)")
    ap.add_argument("--modes", nargs="+", default=["memory", "pool", "processes"],
                    help="modes to run; memory always runs first, as the reference "
                    "(default memory pool processes)")
    args = ap.parse_args(argv)
    steps = args.steps * len(args.robots) if len(args.steps) == 1 else args.steps
    if len(steps) != len(args.robots):
        ap.error("--steps: one value, or one per --robots value")
    modes = ["memory", *[m for m in args.modes if m != "memory"]]
    print(f"{args.config}, pools {args.pools}; s/step = tick loop wall time / steps")
    print(f"{'robots':>6} {'steps':>5} {'mode':>10} {'s/step':>8} {'x memory':>9} "
          f"{'startup s':>9} {'same estimates':>15}")
    with tempfile.TemporaryDirectory(prefix="bench_modes_") as tmp:
        for robots, n in zip(args.robots, steps, strict=True):
            ref = None
            for mode in modes:
                r = run_mode(args.config, mode, robots, n, args.pools,
                             Path(tmp) / f"{mode}_{robots}")
                per_step = r["wall_s"] / n
                if ref is None:
                    ref = r
                ratio = per_step / (ref["wall_s"] / n)
                startup = r["total_s"] - r["wall_s"]
                same = "yes" if r["estimates"] == ref["estimates"] else "NO"
                print(f"{robots:>6} {n:>5} {mode:>10} {per_step:>8.3f} {ratio:>9.2f} "
                      f"{startup:>9.1f} {same:>15}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
