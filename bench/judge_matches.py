"""Every map match a full search accepted in a run, judged against truth.

    python bench/judge_matches.py [--config launch_configs/paper_50.yaml] [--steps N]
                                  [--set section.key=value ...] [--csv OUT] [--tracked]

Runs the config in memory mode and, after every agent step, records each match that step's
full searches accepted (tracked matches are not new evidence; ``--tracked`` records the
re-verified ones too, runner-up -1, to see what the gates do to them as the maps
tighten): the robots, inliers,
conflicts, runner-up, fit RMS, mean chi2 per inlier and how many of its pairs join two
robots' landmarks of the same true landmark (from the world's scorer; the agents never see
it). A match with most pairs wrong is a chance alignment. Prints the chance alignments, the
spread of each statistic over true matches and chance ones, and what gates on them would
have refused. Costs a run of N steps.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import config as cfgmod  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling diagnostic
from trace_matches import judge_pairs, run_hooked  # noqa: E402

FIELDS = ["step", "robot", "a", "b", "inliers", "conflicts", "runner_up", "rms", "chi2",
          "ok", "bad", "unlabelled"]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/paper_50.yaml")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--csv", type=Path, default=None)
    ap.add_argument("--tracked", action="store_true",
                    help="also record matches re-verified from a prior (runner_up -1): the "
                         "gates apply to those too, as the maps tighten")
    args = ap.parse_args()
    over = cfgmod.parse_set(args.set)
    if args.steps is not None:
        over["run.steps"] = args.steps
    cfg = cfgmod.load(args.config, over)
    rows: list[dict] = []

    def hook(agent, si, report, scorer) -> None:
        for (a, b), e in sorted(agent._matches.items()):
            m = e.match
            if m is None or e.step != si.step:
                continue  # no match, or not this step's
            if m.runner_up < 0 and not args.tracked:
                continue  # tracked from a prior (not new evidence)
            ok, bad, unk = judge_pairs(scorer, agent, a, b, m)
            rows.append(dict(step=si.step, robot=agent.robot, a=a, b=b, inliers=m.inliers,
                             conflicts=m.conflicts, runner_up=m.runner_up, rms=m.rms,
                             chi2=m.chi2, ok=ok, bad=bad, unlabelled=unk))

    summary = run_hooked(cfg, hook, "judge")
    if args.csv:
        with args.csv.open("w", newline="") as f:
            w = csv.DictWriter(f, FIELDS)
            w.writeheader()
            w.writerows(rows)
    chance = [r for r in rows if r["bad"] > r["ok"]]
    true = [r for r in rows if r["bad"] <= r["ok"]]
    print(f"{args.config}, {cfg.run.steps} steps: {len(rows)} matches from full searches, "
          f"{len(chance)} chance alignments (most pairs wrong); landmark RMSE "
          f"{summary['landmark_rmse_m']}")
    for r in chance:
        print("  chance:", {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()})
    for key in ("inliers", "conflicts", "runner_up", "rms", "chi2"):
        for name, rs in (("true", true), ("chance", chance)):
            if rs:
                v = np.array([r[key] for r in rs], float)
                q = np.percentile(v, [0, 5, 50, 95, 100])
                print(f"  {key:9s} {name:6s} n={len(rs):5d} min/5%/50%/95%/max "
                      + " ".join(f"{x:.3f}" for x in q))
    for cut in (1.0, 1.5, 2.0, 2.5, 3.0):
        rt = sum(r["chi2"] > cut for r in true)
        rc = sum(r["chi2"] > cut for r in chance)
        print(f"  gate mean chi2 <= {cut}: refuses {rt}/{len(true)} true, "
              f"{rc}/{len(chance)} chance")
    return 0


if __name__ == "__main__":
    sys.exit(main())
