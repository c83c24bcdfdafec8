"""One pool-mode run, timed per process: the paper_50 speed target's measure.

    python bench/bench_pool_run.py [--config launch_configs/paper_50.yaml] [--steps N]
                                   [--pools 2] [--runs 1] [--against CHECKOUT]

Runs ``ddfsim run CONFIG --mode pool`` and prints the loop's wall time (summary.json
``wall_s``, the number docs/performance.md tables against the 120 s target), the whole
run's, the CPU seconds of each process (router, world, each pool, the centralized
reference's child; sampled from psutil every 0.25 s, so a process's last quarter second
may be missed), the machine's idle share, the peak resident memory of the whole process
tree (the sum over its processes at one sample, GB of 2^30 bytes), and the loop seconds per
CPU second (the CPU of the whole run: set-up and the final solve are in it, so short runs
read low). The machine's speed swings by up to about 2 x between hours here, and the CPU
swings with it; that last ratio moves much less, so it is what tells a change in how the
cores are kept busy from a change in the machine. Every process it starts is a ``ddfsim``
process, so one BLAS thread each (ddfsim/__init__.py).

``--against CHECKOUT``: the same run from another checkout (e.g. ``git worktree add
/tmp/base COMMIT``), the two taking turns ``--runs`` times each, this tree first; each
run of the other checkout is checked to give this tree's results (metrics.csv but its
time columns, and final_estimates.json).
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import tempfile
import threading
from pathlib import Path

import psutil
from _watched import run_watched

ROOT = Path(__file__).resolve().parents[1]


def role(cmdline: list[str]) -> str:
    """What a process of the run is, from its command line."""
    line = " ".join(cmdline)
    if " router" in line:
        return "router"
    if " world " in line:
        return "world"
    if "--robots" in line:
        return "pool " + line.split("--robots ")[1].split()[0]
    if "--robot " in line:
        return "agent " + line.split("--robot ")[1].split()[0]
    if "multiprocessing" in line:
        return "child" if "spawn_main" in line else "tracker"
    return "launcher"


def sample(proc: psutil.Process, stop: threading.Event, seen: dict):
    """Every process of the run's tree: ``seen["cpu"]``: pid -> (role, CPU s), the last
    value seen; ``seen["peak_rss"]``: the largest sum of the tree's resident bytes at one
    sample."""
    cpu: dict[int, tuple[str, float]] = seen["cpu"]
    while not stop.is_set():
        try:
            procs = [proc] + proc.children(recursive=True)
        except psutil.Error:
            procs = []
        rss = 0
        for p in procs:
            try:
                rss += p.memory_info().rss
                t = p.cpu_times()
                # An exiting process (its memory gone, not yet a zombie) reads an empty
                # command line: it keeps the role it had, not the launcher's.
                cmd = p.cmdline()
                name = role(cmd) if cmd else cpu.get(p.pid, ("launcher", 0.0))[0]
                cpu[p.pid] = (name, t.user + t.system)
            except psutil.Error:
                pass
        seen["peak_rss"] = max(seen["peak_rss"], rss)
        stop.wait(0.25)


def results(out: Path) -> tuple[list[list[str]], dict]:
    """metrics.csv without its time columns, and final_estimates.json."""
    with open(out / "metrics.csv") as f:
        rows = list(csv.reader(f))
    keep = [i for i, c in enumerate(rows[0]) if not c.endswith("time_s")]
    return [[r[i] for i in keep] for r in rows], json.loads(
        (out / "final_estimates.json").read_text())


def run_once(checkout: Path, args: argparse.Namespace, out: Path) -> dict:
    """One run from ``checkout`` into ``out``: its times and CPU per role."""
    cmd = [sys.executable, "-m", "ddfsim", "run", args.config, "--mode", "pool",
           "--pools", str(args.pools), "--out", str(out), "--quiet"]
    if args.steps is not None:
        cmd += ["--steps", str(args.steps)]
    env = dict(os.environ, PYTHONPATH=str(checkout))
    idle0 = psutil.cpu_times().idle
    seen: dict = {"cpu": {}, "peak_rss": 0}
    rc, wall = run_watched(cmd, sample, seen, cwd=checkout, env=env)
    idle = psutil.cpu_times().idle - idle0
    if rc != 0:
        raise SystemExit(f"bench_pool_run: {checkout}: ddfsim run failed (exit code {rc})")
    by_role: dict[str, float] = {}
    for r, s in seen["cpu"].values():
        by_role[r] = by_role.get(r, 0.0) + s
    loop = json.loads((out / "summary.json").read_text())["wall_s"]
    return {"loop": loop, "wall": wall, "cpu": by_role, "total": sum(by_role.values()),
            "idle": idle / (psutil.cpu_count() * wall),
            "peak_gb": seen["peak_rss"] / 2**30}  # GB of 2^30 bytes, as bench_scaling


def report(name: str, r: dict) -> None:
    parts = ", ".join(f"{k} {v:.1f} s" for k, v in sorted(r["cpu"].items()) if v >= 0.05)
    print(f"{name}: loop {r['loop']:.1f} s (run {r['wall']:.1f} s), CPU {r['total']:.1f} s "
          f"({parts}); {r['loop'] / r['total']:.3f} loop s per CPU s; machine idle "
          f"{100 * r['idle']:.1f} %; peak memory {r['peak_gb']:.2f} GB", flush=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="launch config (default launch_configs/paper_50.yaml)")
    ap.add_argument("--steps", type=int, default=None, help="default: the config's")
    ap.add_argument("--pools", type=int, default=2, help="agent processes (default 2)")
    ap.add_argument("--runs", type=int, default=1, help="runs of each checkout (>= 1)")
    ap.add_argument("--against", type=Path, default=None, metavar="CHECKOUT",
                    help="another checkout to take turns with")
    args = ap.parse_args()
    if args.runs < 1:
        ap.error(f"--runs {args.runs}: must be >= 1")
    if args.against is not None and not (args.against / "ddfsim" / "cli.py").is_file():
        ap.error(f"--against {args.against}: not a ddfsim checkout (no ddfsim/cli.py)")
    sides = [("this tree", ROOT)] + ([("against", args.against.resolve())]
                                     if args.against is not None else [])
    ratios: dict[str, list[float]] = {name: [] for name, _ in sides}
    with tempfile.TemporaryDirectory() as tmp:
        reference = None
        for i in range(args.runs):
            for name, checkout in sides:
                out = Path(tmp) / f"{name.replace(' ', '_')}_{i}"
                r = run_once(checkout, args, out)
                report(f"{name} run {i + 1}", r)
                ratios[name].append(r["loop"] / r["total"])
                got = results(out)
                if reference is None:
                    reference = got
                elif got != reference:
                    print(f"  {name} run {i + 1}: results differ from the first run's")
    if len(sides) > 1:
        for name, rs in ratios.items():
            print(f"{name}: loop s per CPU s {', '.join(f'{x:.3f}' for x in rs)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
