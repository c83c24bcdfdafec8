"""Run modes: memory, pool and processes give the same estimates for one seed.

In pool and processes mode every message crosses Zenoh between OS processes (router,
world, agents started by ddfsim.launcher); the world's lockstep barrier makes the layout
irrelevant to the estimates, which this file holds byte for byte. The end-to-end tests
run a lightened default.yaml (e2e_util.LIGHT) of 5 robots x 100 steps.
"""

from __future__ import annotations

import csv
import json

import pytest
from e2e_util import LIGHT, ddfsim, load_cfg, memory_run, set_args, summary

from common.config import LAUNCH_DIR
from ddfsim.cli import build_parser
from ddfsim.cmd_agent import format_robots, parse_robots
from ddfsim.launcher import Launcher, config_path, split_robots

# Columns of metrics.csv that are measured times, hence differ run to run.
TIME_COLUMNS = {"neighborhood_time_s", "local_time_s", "condense_time_s"}
# Summary keys that differ between two runs of one seed, or between layouts by design.
RUN_KEYS = {"wall_s", "setup_s", "mode", "run_id", "processes", "neighborhood_time_s"}


def _metrics(path) -> list[dict]:
    with open(path / "metrics.csv", newline="") as f:
        return [{k: v for k, v in row.items() if k not in TIME_COLUMNS}
                for row in csv.DictReader(f)]


# --- the plan (fast) -------------------------------------------------------------------


def test_run_without_arguments_is_default_config_in_pool_mode():
    args = build_parser("run").parse_args(["run"])
    assert args.mode == "pool" and args.config is None and args.pools == 2
    assert config_path(None) == "default.yaml"  # found from any working directory
    assert config_path(LAUNCH_DIR / "paper_50.yaml") == "paper_50.yaml"
    assert config_path("paper_50.yaml") == "paper_50.yaml"


def test_split_robots_contiguous_and_balanced():
    assert split_robots(range(5), 2) == [[0, 1, 2], [3, 4]]
    assert split_robots(range(5), 3) == [[0, 1], [2, 3], [4]]
    assert split_robots(range(3), 8) == [[0], [1], [2]]
    chunks = split_robots(range(50), 4)
    assert [len(c) for c in chunks] == [13, 13, 12, 12]
    assert sum(chunks, []) == list(range(50))
    with pytest.raises(ValueError):
        split_robots(range(5), 0)


def test_robot_specs_round_trip():
    assert parse_robots("0-24") == list(range(25))
    assert parse_robots("0-2,4") == [0, 1, 2, 4]
    assert parse_robots("7") == [7]
    assert format_robots([4, 0, 1, 2]) == "0-2,4"
    for bad in ("", "a", "3-1", "1-", "-2", "1,,2"):
        with pytest.raises(ValueError):
            parse_robots(bad)


def test_launcher_commands(tmp_path):
    cfg = load_cfg(LIGHT, steps=7)
    la = Launcher(cfg=cfg, mode="pool", out=tmp_path, run_id="r1", overrides=LIGHT, steps=7,
                  pools=2, detach_robot=3)
    la.endpoint = "tcp/127.0.0.1:1234"
    # The detached robot is left out of the pools, the rest stay in robot order.
    assert la.agent_groups() == [[0, 1], [2, 4]]
    world = la.world_command()
    assert world[world.index("--join-timeout") + 1] == "600.0"
    assert world[world.index("--report-timeout") + 1] == "600.0"
    cmd = la.detached_command()
    assert cmd.startswith("ddfsim agent ") and cmd.endswith(
        "--robot 3 --connect tcp/127.0.0.1:1234 --run-id r1 --credentials "
        f"{tmp_path.resolve() / 'credentials' / 'agent-3.json'} --debug")
    for item in LIGHT:
        assert f"--set {item}" in cmd
    # Every command parses with the real CLI parser.
    for argv in (world[3:], la.agent_command([2, 4])[3:], cmd.split()[1:]):
        build_parser(argv[0]).parse_args(argv)
    with pytest.raises(ValueError):
        Launcher(cfg=cfg, mode="pool", out=tmp_path, run_id="r1", detach_robot=5)


# --- end to end ------------------------------------------------------------------------


@pytest.mark.slow
def test_same_estimates_in_memory_pool_and_processes_mode(tmp_path):
    """One seed, 5 robots, 100 steps: final_estimates.json byte-identical in all modes;
    metrics.csv (times aside) and the summary's results identical too."""
    mem = memory_run()
    ref = (mem / "final_estimates.json").read_bytes()
    ref_summary = {k: v for k, v in summary(mem).items() if k not in RUN_KEYS}
    for mode in ("pool", "processes"):
        out = tmp_path / mode
        res = ddfsim("run", "--mode", mode, "--quiet", "--steps", "100", *set_args(LIGHT),
                     "--out", str(out))
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        assert (out / "final_estimates.json").read_bytes() == ref, f"{mode} estimates differ"
        assert _metrics(out) == _metrics(mem), f"{mode} metrics.csv differs"
        s = summary(out)
        assert {k: v for k, v in s.items() if k not in RUN_KEYS} == ref_summary
        assert s["mode"] == mode
        for name in ("config.yaml", "metrics.csv", "recording.rrd"):
            assert (out / name).stat().st_size > 0
        roles = [p["role"] for p in s["processes"]]
        agents = (["pool 0-2", "pool 3-4"] if mode == "pool"
                  else [f"agent {i}" for i in range(5)])
        assert roles == ["router", "world", *agents]
        assert all(p["exit_code"] == 0 for p in s["processes"])
        assert "[world]" in res.stdout and f"[{agents[0]}]" in res.stdout
        assert "processes" in res.stdout.split("ddfsim run:")[-1]  # the summary table


# Member pairs, outvoting and chaining on the same dense world: in 60 steps they outvote
# 26 copies and chain 3 maps (measured when added), so the layout is tested with them at work.
CLUSTERED = ["association.match_cluster_radius=0.6", "neighborhood.outvote=2",
             "neighborhood.outvote_centroid=0.0",
             "neighborhood.chain=true", "neighborhood.k=4"]


@pytest.mark.slow
@pytest.mark.parametrize("extra", [[], CLUSTERED], ids=["reassociation", "outvote_chain"])
def test_reassociation_is_the_same_in_memory_and_pool_mode(tmp_path, extra):
    """With agent.reassociate_every (relabels in the reports, rebuilt maps gossiped), and
    with the clustered-landmark fusion keys on top, the layout still changes nothing:
    estimates, metrics and results byte for byte."""
    from test_reassociate import DENSE

    runs = {}
    for mode in ("memory", "pool"):
        out = tmp_path / mode
        res = ddfsim("run", "--mode", mode, "--quiet", "--steps", "60",
                     *set_args(DENSE + extra), "--out", str(out))
        assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
        runs[mode] = out
    mem, pool = runs["memory"], runs["pool"]
    assert (pool / "final_estimates.json").read_bytes() == (
        mem / "final_estimates.json").read_bytes()
    assert _metrics(pool) == _metrics(mem)
    drop = RUN_KEYS | {"processes"}
    assert ({k: v for k, v in summary(pool).items() if k not in drop}
            == {k: v for k, v in summary(mem).items() if k not in drop})
    assert summary(mem)["bad_relabels"] == 0


@pytest.mark.slow
def test_processes_mode_ten_robots(tmp_path):
    out = tmp_path / "run"
    res = ddfsim("run", "--mode", "processes", "--steps", "30",
                 *set_args([*LIGHT, "robots.count=10"]), "--out", str(out))
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    s = summary(out)
    assert (s["mode"], s["robots"], s["steps"], s["dead_robots"]) == ("processes", 10, 30, [])
    procs = s["processes"]
    assert [p["role"] for p in procs] == ["router", "world", *(f"agent {i}" for i in range(10))]
    assert all(p["exit_code"] == 0 for p in procs)
    assert len({p["pid"] for p in procs}) == 12
    final = json.loads((out / "final_estimates.json").read_text())
    assert sorted(final["robots"], key=int) == [str(i) for i in range(10)]
    assert all(r["step"] == 29 for r in final["robots"].values())
