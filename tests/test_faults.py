"""Faults as part of an experiment (the ``faults`` config section, common/faults.py).

The schedule is checked before anything starts (one line naming the key and entry); a
partition cuts every link across its groups; the summary says what was injected; and the
same faults applied to real processes (``ddfsim run --mode processes``: SIGKILL and a
restart from the checkpoint journal, SIGSTOP and SIGCONT, the router killed and started
again) give final_estimates.json byte for byte the memory mode's, which emulates them.
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import pytest
from e2e_util import LIGHT, launcher, memory_run

from common import config as cfgmod
from common.transport import MemoryBus
from robot_agent.pool import AgentPool
from world_server.recorder import Recorder
from world_server.server import ServerOptions, WorldServer
from world_server.world import World


@pytest.mark.parametrize("faults, message", [
    ({"faults.restart": "3@60"}, "faults.restart: robot 3 at step 60 is not killed then"),
    ({"faults.kill": "3@30; 3@40"}, "faults.kill: robot 3 at step 40 is already down"),
    ({"faults.kill": "9@3"}, "faults.kill: '9@3': robots 9 are not in the team (0-4)"),
    # Refused before the range is expanded (ten billion robots would not fit in memory).
    ({"faults.kill": "0-9999999999@5"}, "robots 0-9999999999 are not in the team (0-4)"),
    ({"faults.kill": "3@\u00b2"}, "step '\u00b2' is not a whole number"),
    ({"faults.kill": "\u00b2@3"}, "'\u00b2' is not a robot N or a range N-M"),
    ({"faults.kill": "3@x"}, "faults.kill: '3@x': step 'x' is not a whole number"),
    ({"faults.kill": "3"}, "faults.kill: '3': expected ROBOTS@STEP"),
    ({"faults.stop": "3@4"}, "faults.stop: '3@4': expected @STEP+STEPS"),
    ({"faults.stop": "3@4+0"}, "faults.stop: '3@4+0': lasts 0 steps; at least 1"),
    ({"faults.kill": "3@200"}, "faults.kill: step 200 is not in the run (steps 0-99)"),
    ({"faults.kill": "3@0"}, "faults.kill: step 0: faults start at step 1"),
    ({"faults.partition": "0-1|1-2@5+3"}, "a robot is in two groups"),
    ({"faults.partition": "0|1@5+10; 2|3@10+3"}, "two partitions overlap at step 10"),
    ({"faults.stop": "2@10+5", "faults.restart": "2@12"}, "robot 2 at step 12 is not killed"),
    ({"faults.kill": "2@10", "faults.restart": "2@10"}, "robot 2 at step 10 is not killed"),
    ({"faults.router_restart": "-4"}, "faults.router_restart: '-4': step '-4' is not a whole"),
])
def test_an_impossible_schedule_is_one_line_naming_the_key(faults, message):
    with pytest.raises(cfgmod.ConfigError, match=re.escape(message)):
        cfgmod.load(None, {**cfgmod.parse_set(LIGHT), **faults})


def _memory(overrides: dict, steps: int):
    cfg = cfgmod.load(None, {**cfgmod.parse_set(LIGHT), "run.steps": steps, **overrides})
    bus = MemoryBus()
    pool = AgentPool(cfg, list(range(cfg.robots.count)), bus, "r1", declare_tokens=False)
    world = World(cfg)
    rec = Recorder(cfg, Path(tempfile.mkdtemp()), world, mode="memory")
    summary = WorldServer(cfg, bus, "r1", world, rec, ServerOptions(
        wait_for_tokens=False, pump=pool.poll)).run()
    return summary, pool


@pytest.mark.parametrize("seed", range(4))
def test_a_partition_lets_no_map_across_its_groups(seed):
    """Robots 0-1 and 2-4 apart from step 1 to the end (seeds 0-3): no robot holds a map of
    the other group newer than step 0's (sent before the cut, delivered at step 1: a
    message in flight arrives); without the partition they do (or the test would prove
    nothing)."""
    groups = ({0, 1}, {2, 3, 4})
    cut, pool = _memory({"run.seed": seed, "faults.partition": "0-1|2-4@1+200"}, 60)
    for g in groups:
        for rid in g:
            other = {r: v for r, v in pool.agents[rid].cache.versions().items() if r not in g}
            assert all(v <= 0 for v in other.values()), (rid, other)
    assert cut["faults"][0] == {"step": 1, "fault": "partition", "groups": [[0, 1], [2, 3, 4]],
                                "applied": "emulated"}
    _, free = _memory({"run.seed": seed}, 60)
    assert any(v > 0 for g in groups for r in g
               for o, v in free.agents[r].cache.versions().items() if o not in g)


def test_the_summary_says_what_was_injected_and_who_came_back():
    summary, _ = _memory({"faults.kill": "3@30", "faults.restart": "3@60",
                          "faults.stop": "1@40+10", "faults.router_restart": "20"}, 80)
    assert [(f["step"], f["fault"], f.get("robots"), f["applied"]) for f in summary["faults"]] == [
        (20, "router_restart", None, "none"), (30, "kill", [3], "emulated"),
        (40, "stop", [1], "emulated"), (50, "cont", [1], "emulated"),
        (60, "restart", [3], "emulated")]
    # Both came back with their state (the emulated checkpoint): neither started over.
    kept = {"started_over": False, "map_back_at": None}
    assert summary["rejoined"] == {"1": [{"dead_from": 40, "back_from": 50, **kept}],
                                   "3": [{"dead_from": 30, "back_from": 60, **kept}]}
    assert summary["dead_robots"] == [] and summary["messages_rejected"] == 0


FAULTS = ("faults.kill=3@30", "faults.restart=3@60", "faults.stop=1@40+10",
          "faults.router_restart=80", "faults.partition=0-1|2-4@100+30")


@pytest.mark.slow
def test_faults_on_real_processes_give_the_memory_modes_estimates(tmp_path):
    """``ddfsim run --mode processes`` (access control on) with robot 3 killed at step 30
    and started again at 60 (rebuilt from its journal), robot 1 stopped from 40 to 50, the
    router killed at 80 (started again by the launcher) and a partition from 100 to 130:
    final_estimates.json byte for byte the memory mode's, where the world emulates the
    same faults."""
    overrides = [*LIGHT, *FAULTS]
    la = launcher(tmp_path, "processes", overrides, steps=200)
    try:
        summary = la.run()
    finally:
        la.stop()
    text = la.stream.text()
    assert "fault at step 30: kill agent 3" in text and "starting agent 3 again" in text
    assert "fault at step 40: stop agent 1" in text and "fault at step 50: cont agent 1" in text
    assert "fault at step 80: router_restart router" in text
    assert [f["applied"] for f in summary["faults"]] == ["emulated" if f["fault"] in (
        "partition", "heal") else "process" for f in summary["faults"]]
    assert summary["dead_robots"] == [] and summary["rejoined"]["3"] == [
        {"dead_from": 30, "back_from": 60, "started_over": False, "map_back_at": None}]
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run(tuple(overrides), steps=200) / "final_estimates.json").read_bytes()
