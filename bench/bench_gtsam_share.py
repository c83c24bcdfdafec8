"""Share of a run's time spent inside gtsam (C++), from a cProfile of memory mode.

    python bench/bench_gtsam_share.py [--config launch_configs/paper_50.yaml] [--steps 40]

Profiles the run in one process and adds up the own time of every gtsam builtin (ISAM2
updates, linearization, elimination, Levenberg-Marquardt, marginals) against the total,
then prints the ten largest Python-side costs, so it shows where optimisation pays.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import cProfile
import pstats
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import load  # noqa: E402
from ddfsim.runner import run_memory  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="launch config (default launch_configs/paper_50.yaml)")
    ap.add_argument("--steps", type=int, default=40, help="steps profiled (default 40)")
    args = ap.parse_args()
    cfg = load(args.config, {"run.steps": args.steps})
    prof = cProfile.Profile()
    with tempfile.TemporaryDirectory() as tmp:
        prof.enable()
        run_memory(cfg, Path(tmp))
        prof.disable()
    st = pstats.Stats(prof)
    total = sum(v[2] for v in st.stats.values())  # own time of every function
    in_gtsam = sum(v[2] for k, v in st.stats.items() if "gtsam" in k[2] or "gtsam" in k[0])
    print(f"{args.config}, {cfg.robots.count} robots x {args.steps} steps: "
          f"{total:.1f} s profiled, {in_gtsam:.1f} s inside gtsam = {100 * in_gtsam / total:.0f} %")
    print("largest own times outside gtsam:")
    rows = sorted(((v[2], k) for k, v in st.stats.items()
                   if "gtsam" not in k[2] and "gtsam" not in k[0]), reverse=True)[:10]
    for t, (f, line, name) in rows:
        print(f"  {t:7.2f} s  {Path(f).name}:{line} {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
