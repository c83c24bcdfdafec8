"""Scaling: robot-steps per second as the team grows at the density of paper_50.

    python bench/bench_scaling.py [--robots 25 50 100 200] [--steps 200] [--mode pool]
                                  [--pools 2] [--config launch_configs/paper_50.yaml]
                                  [--no-warm-up]

For each team size N the area side is scaled by sqrt(N / 50) and the obstacle and landmark
counts by N / 50, so robots, landmarks and obstacles keep the density of paper_50.yaml.
Each size runs ``--steps`` steps (pool mode by default: every message over Zenoh) and
prints wall time, robot-steps per second, the per-robot-step cost relative to the smallest
team, and the peak resident memory of the whole process tree (psutil, sampled).

Before the first size, one run of it is made and not counted (``--no-warm-up`` skips it):
the first run of a sweep costs more per robot-step than the same run right after (7.8
against 6.2 ms on 2026-12-22, dearer than that sweep's 50-robot run), and every ratio is to
that first size. The machine's speed drifts by 10-40 % within an hour, so the rows of one
sweep compare only roughly. Targets: the per-robot-step cost at 200 robots within 1.5 x
of the 25-robot cost, peak memory under 8 GB (GB of 2^30 bytes).
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import json
import math
import sys
import tempfile
import threading
from pathlib import Path

import psutil
from _watched import run_watched

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common.config import load  # noqa: E402


def scaled(config: str, n: int) -> list[str]:
    base = load(config)
    f = n / base.robots.count
    return [
        f"robots.count={n}",
        f"world.size={base.world.size * math.sqrt(f):.3f}",
        f"world.obstacles={round(base.world.obstacles * f)}",
        f"world.landmarks={round(base.world.landmarks * f)}",
        f"robots.start_distance_max={base.robots.start_distance_max * math.sqrt(f):.3f}",
    ]


def peak_rss(proc: psutil.Process, stop: threading.Event, out: list[int]) -> None:
    peak = 0
    while not stop.is_set():
        try:
            procs = [proc] + proc.children(recursive=True)
            peak = max(peak, sum(p.memory_info().rss for p in procs if p.is_running()))
        except psutil.Error:
            pass
        stop.wait(0.5)
    out.append(peak)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[25, 50, 100, 200],
                    help="team sizes, in order (default 25 50 100 200)")
    ap.add_argument("--steps", type=int, default=200, help="steps per run (default 200)")
    ap.add_argument("--mode", default="pool", choices=("pool", "memory", "processes"),
                    help="run mode (default pool)")
    ap.add_argument("--pools", type=int, default=2, help="agent processes in pool mode "
                    "(default 2)")
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="base config whose density is kept (default "
                    "launch_configs/paper_50.yaml)")
    ap.add_argument("--warm-up", action=argparse.BooleanOptionalAction, default=True,
                    help="first one uncounted run of the first size (default: on)")
    args = ap.parse_args()
    rows = []
    if args.warm_up and args.robots:
        print(f"warm-up: {args.robots[0]} robots, not counted", flush=True)
        if run(args, args.robots[0]) is None:
            return 1
    for n in args.robots:
        got = run(args, n)
        if got is None:
            continue
        wall, s, peak = got
        cost = s["wall_s"] / (n * args.steps)
        rows.append((n, wall, s["wall_s"], n * args.steps / s["wall_s"], cost, peak))
        base = rows[0][4]
        print(f"{n:5d} robots: wall {wall:7.1f} s (loop {s['wall_s']:7.1f} s), "
              f"{n * args.steps / s['wall_s']:7.1f} robot-steps/s, per robot-step "
              f"{1e3 * cost:6.1f} ms = {cost / base:4.2f} x the {rows[0][0]}-robot cost, "
              f"peak memory {peak / 2**30:5.2f} GB", flush=True)
    return 0


def run(args: argparse.Namespace, n: int) -> tuple[float, dict, int] | None:
    """One run of ``n`` robots: (wall s, its summary.json, peak memory bytes), or None
    (printed) when it failed."""
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [sys.executable, "-m", "ddfsim", "run", args.config, "--mode", args.mode,
               "--steps", str(args.steps), "--out", tmp, "--quiet"]
        if args.mode == "pool":
            cmd += ["--pools", str(args.pools)]
        for s in scaled(args.config, n):
            cmd += ["--set", s]
        peak: list[int] = []
        rc, wall = run_watched(cmd, peak_rss, peak, cwd=ROOT)
        if rc != 0:
            print(f"{n} robots: run failed with exit code {rc}")
            return None
        return wall, json.loads((Path(tmp) / "summary.json").read_text()), peak[0]


if __name__ == "__main__":
    sys.exit(main())
