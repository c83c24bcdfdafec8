"""Diagnostic: one robot's neighborhood at one step, every match in it judged against truth.

    python bench/snapshot_matches.py ROBOT STEP [--config launch_configs/paper_50.yaml]
                                     [--set section.key=value ...]

Runs the config in memory mode up to STEP and, at that step, prints for ROBOT:

- every match it holds with its chosen neighbours (inliers, runner-up, RMS, mean chi2,
  conflicts), how many of the matched pairs join one true landmark, and how many true
  landmarks the two maps share at all (0 shared: a chance alignment);
- for each pair of neighbours, how many true landmarks they share, whether the frame
  composed through ROBOT's own matches verifies, and what a direct search between the two
  maps finds and how far its frame is from the composed one: the evidence
  ``association.cycle_check`` acts on.

The world's truth labels are the scorer's (the agents never see them). Costs a run of STEP
steps. How the breaks of the exploration-bound runs were traced (README).
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import config as cfgmod  # noqa: E402
from robot_agent.association import match_maps  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling diagnostic
from trace_matches import judge_pairs, run_hooked  # noqa: E402


def shared_truth(scorer, maps: dict, a: int, b: int) -> int:
    """True landmarks both maps hold (by the scorer's labels)."""
    ta = {scorer.truth_of(a, int(i)) for i in maps[a].ids.tolist()} - {None}
    tb = {scorer.truth_of(b, int(i)) for i in maps[b].ids.tolist()} - {None}
    return len(ta & tb)


def report(agent, scorer) -> None:
    chosen = sorted(agent._chosen)
    maps = {agent.robot: agent.own} | {r: agent.cache.decoded(r) for r in chosen}
    print(f"robot {agent.robot}, neighborhood {chosen}, map sizes "
          f"{ {r: m.size for r, m in maps.items()} }")
    own = {}
    for r in chosen:
        e = agent._matches.get((agent.robot, r))
        if e is None or e.match is None:
            continue
        m = own[r] = e.match
        ok, bad, unk = judge_pairs(scorer, agent, agent.robot, r, m)
        print(f"  {agent.robot}->{r} versions {e.key} (attempt at step {e.step}): {m.inliers} "
              f"inliers, runner-up {m.runner_up}, rms {m.rms:.3f} m, mean chi2 {m.chi2:.2f}, "
              f"{m.conflicts} conflicts; pairs ok/bad/unlabelled {ok}/{bad}/{unk}; "
              f"true landmarks shared {shared_truth(scorer, maps, agent.robot, r)}")
    rng = np.random.default_rng(0)
    for i, ra in enumerate(chosen):
        for rb in chosen[i + 1:]:
            if ra not in own or rb not in own:
                continue
            a, b = maps[ra], maps[rb]
            prior = own[ra].transform.inverse().compose(own[rb].transform)
            composed = match_maps(a.mean, a.covariance_blocks, b.mean, b.covariance_blocks,
                                  agent.params, rng, prior=prior, search=False)
            direct = match_maps(a.mean, a.covariance_blocks, b.mean, b.covariance_blocks,
                                agent.params, rng)
            line = (f"  {ra}<->{rb}: true landmarks shared {shared_truth(scorer, maps, ra, rb)}; "
                    f"composed frame {'verifies' if composed is not None else 'fails'}; ")
            if direct is None:
                line += "direct search: no match"
            else:
                c = b.mean.mean(0)
                gap = np.hypot(*(np.asarray(direct.transform.transformFrom(c))
                                 - np.asarray(prior.transformFrom(c))))
                dth = np.arctan2(np.sin(direct.transform.theta() - prior.theta()),
                                 np.cos(direct.transform.theta() - prior.theta()))
                line += (f"direct search: {direct.inliers} inliers, rms {direct.rms:.3f} m, "
                         f"{gap:.2f} m and {abs(dth):.2f} rad from the composed frame")
            print(line)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robot", type=int)
    ap.add_argument("step", type=int)
    ap.add_argument("--config", default="launch_configs/paper_50.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args()
    over = cfgmod.parse_set(args.set)
    over["run.steps"] = args.step + 1  # steps 0 .. STEP
    cfg = cfgmod.load(args.config, over)

    def hook(agent, si, _report, scorer) -> None:
        if agent.robot == args.robot and si.step == args.step:
            report(agent, scorer)

    run_hooked(cfg, hook, "snapshot")
    return 0


if __name__ == "__main__":
    sys.exit(main())
