"""Diagnostic: one robot's map matches, checked against truth, over a window of steps.

    python bench/trace_matches.py ROBOT FROM UNTIL [--config launch_configs/paper_50.yaml]
                                  [--set section.key=value ...]

Runs the config in memory mode for UNTIL steps and, at every step from FROM on, prints
ROBOT's neighborhood robots and every match it holds with them (its own with each
neighbour, and between neighbours): inliers, conflicts, fit RMS, runner-up (-1: tracked
from a prior) and how many matched pairs join landmarks of the same true landmark
(ok / bad / unlabelled, from the world's scorer: the agent never sees these). A chance
alignment shows as a match with every pair "bad". Costs a run of UNTIL steps.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import config as cfgmod  # noqa: E402
from common.transport import MemoryBus  # noqa: E402
from robot_agent.pool import AgentPool  # noqa: E402
from world_server.recorder import Recorder  # noqa: E402
from world_server.server import ServerOptions, WorldServer  # noqa: E402
from world_server.world import World  # noqa: E402


def judge_pairs(scorer, agent, a: int, b: int, match) -> tuple[int, int, int]:
    """(ok, bad, unlabelled): of ``match``'s pairs between the maps of robots ``a`` and
    ``b`` as ``agent`` holds them, how many join landmarks of one true landmark, of two,
    or one without a truth label (the world's scorer; the agents never see it)."""
    ma = agent.own if a == agent.robot else agent.cache.decoded(a)
    mb = agent.cache.decoded(b)
    ok = bad = unk = 0
    for ia, ib in match.pairs.tolist():
        ta = scorer.truth_of(a, int(ma.ids[ia])) if ma and ia < ma.size else None
        tb = scorer.truth_of(b, int(mb.ids[ib])) if mb and ib < mb.size else None
        if ta is None or tb is None:
            unk += 1
        elif ta == tb:
            ok += 1
        else:
            bad += 1
    return ok, bad, unk


def run_hooked(cfg, hook, run_id: str = "trace") -> dict:
    """Run ``cfg`` in memory mode, calling ``hook(agent, step_input, report, scorer)`` after
    every agent step (``scorer``: the world's, with the truth labels the agents never see);
    returns the run's summary. The harness of this file's diagnostics and its siblings."""
    world, bus = World(cfg), MemoryBus()
    rec = Recorder(cfg, Path(tempfile.mkdtemp()), world, mode="memory")
    pool = AgentPool(cfg, list(range(cfg.robots.count)), bus, run_id, declare_tokens=False,
                     on_step=lambda agent, si, report: hook(agent, si, report, rec.scorer))
    server = WorldServer(cfg, bus, run_id, world, rec,
                         ServerOptions(wait_for_tokens=False, pump=pool.poll))
    return server.run()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("robot", type=int)
    ap.add_argument("first", type=int, metavar="FROM")
    ap.add_argument("until", type=int, metavar="UNTIL")
    ap.add_argument("--config", default="launch_configs/paper_50.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args()
    over = cfgmod.parse_set(args.set)
    over["run.steps"] = args.until
    cfg = cfgmod.load(args.config, over)

    def hook(agent, si, report, scorer) -> None:
        if agent.robot != args.robot or si.step < args.first:
            return
        nb = agent.neighborhood
        print(f"step {si.step}: neighborhood {nb.robots if nb else None}")
        for (a, b), e in sorted(agent._matches.items()):
            inside = a in agent._chosen and b in agent._chosen
            if e.match is None or (args.robot not in (a, b) and not inside):
                continue
            ok, bad, unk = judge_pairs(scorer, agent, a, b, e.match)
            m = e.match
            print(f"  {a}->{b} versions {e.key} matched at {e.step}: {m.inliers} inliers, "
                  f"{m.conflicts} conflicts, rms {m.rms:.3f} m, runner-up {m.runner_up}; "
                  f"truth ok/bad/unlabelled {ok}/{bad}/{unk}")

    print(run_hooked(cfg, hook)["landmark_rmse_m"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
