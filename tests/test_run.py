"""Whole runs in memory mode: accuracy against the centralized optimum, maps travel,
the K bound, the outputs, and seeded determinism."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from common import config as cfgmod
from ddfsim.runner import run_memory
from world_server.world import World

# The tests of the shared run below are one xdist group: one worker makes the run once.
on_default_run = pytest.mark.xdist_group("default_run")


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """default.yaml as shipped: unlabeled landmarks, unknown frames, 100 steps."""
    cfg = cfgmod.load(None)
    assert cfg.association.mode == "unlabeled" and not cfg.agent.known_start
    out = tmp_path_factory.mktemp("default")
    summary = run_memory(cfg, out)
    return cfg, out, summary


@on_default_run
def test_outputs_are_complete(default_run):
    cfg, out, s = default_run
    for name in ("config.yaml", "metrics.csv", "summary.json", "final_estimates.json"):
        assert (out / name).exists(), name
    assert cfgmod.load(out / "config.yaml") == cfg
    for key in ("robots", "steps", "seed", "mode", "wall_s", "nees_neighborhood",
                "bytes_delivered", "messages_delivered", "messages_dropped",
                "messages_rejected", "dead_robots"):
        assert key in s, key
    assert set(s["landmark_rmse_m"]) >= {"local", "neighborhood", "centralized"}
    assert set(s["neighborhood_time_s"]) == {"p50", "p95", "max"}
    assert s["robots"] == 5 and s["steps"] == 100 and s["mode"] == "memory"
    with open(out / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 5 * 100
    need = ["step", "robot", "local_landmarks", "neighborhood_robots",
            "neighborhood_landmarks", "correspondences", "neighborhood_time_s",
            "local_time_s", "bytes_in", "messages_in", "rmse_local_m", "rmse_neighborhood_m"]
    assert all(c in rows[0] for c in need)
    # Bytes per robot in metrics add up to the delivered total.
    assert sum(int(r["bytes_in"]) for r in rows) == s["bytes_delivered"] > 0
    # The spread of the final neighborhood RMSEs is that of the last step's rows (metrics.csv
    # keeps 6 digits).
    final = {int(r["robot"]): float(r["rmse_neighborhood_m"]) for r in rows
             if int(r["step"]) == cfg.run.steps - 1}
    sp = s["neighborhood_rmse_spread"]
    assert sp["median_m"] == pytest.approx(float(np.median(list(final.values()))), abs=1e-6)
    assert sp["worst_m"] == pytest.approx(max(final.values()), abs=1e-6)
    assert final[sp["worst_robot"]] == pytest.approx(sp["worst_m"], abs=1e-6)
    assert sp["robots_over_1m"] == sum(v > 1.0 for v in final.values())
    assert sp["worst_m"] >= sp["median_m"] and np.mean(list(final.values())) == pytest.approx(
        s["landmark_rmse_m"]["neighborhood"], abs=1e-6)


@on_default_run
def test_accuracy_against_centralized(default_run):
    _, _, s = default_run
    rm = s["landmark_rmse_m"]
    assert rm["neighborhood"] <= 1.25 * rm["centralized"], rm
    # Fusing neighbours' maps beats the robot's own map.
    assert rm["neighborhood"] < rm["local"], rm
    assert s["correspondences"]["precision"] >= 0.95, s["correspondences"]
    assert s["correspondences"]["recall"] >= 0.8, s["correspondences"]
    assert s["local_association"]["precision"] >= 0.95, s["local_association"]


@on_default_run
def test_maps_really_travel(default_run):
    """Each robot's neighborhood holds landmarks whose truth it never measured itself."""
    cfg, out, _ = default_run
    world = World(cfg)
    seen = [set() for _ in range(cfg.robots.count)]
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in range(cfg.robots.count):
            seen[r].update(ws.truth_ids[r].tolist())
    final = json.loads((out / "final_estimates.json").read_text())["robots"]
    truth = world.scenario.landmarks
    for r in range(cfg.robots.count):
        est = final[str(r)]
        x, y, th = est["frame_to_world"]
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        foreign = [lm for lm in est["landmarks"] if all(m[0] != r for m in lm["members"])]
        assert foreign, f"robot {r} holds no landmark from another robot"
        # Those foreign landmarks sit on true landmarks robot r never measured.
        never = sorted(set(range(len(truth))) - seen[r])
        hits = 0
        for lm in foreign:
            p = rot @ np.asarray(lm["xy"]) + np.array([x, y])
            d = np.linalg.norm(truth - p, axis=1)
            if int(np.argmin(d)) in never and d.min() < 0.3:
                hits += 1
        assert hits >= 1, f"robot {r}: no foreign landmark lands on an unseen true one"


def test_neighborhood_never_exceeds_k(tmp_path):
    cfg = cfgmod.load(None, {"neighborhood.k": 2, "run.steps": 40})
    run_memory(cfg, tmp_path)
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    sizes = [int(r["neighborhood_robots"]) for r in rows]
    assert max(sizes) == 2  # the bound is reached, never passed
    final = json.loads((tmp_path / "final_estimates.json").read_text())["robots"]
    for r, est in final.items():
        robots = {m[0] for lm in est["landmarks"] for m in lm["members"]}
        assert len(robots) <= 2, (r, robots)


def test_seeded_runs_identical(tmp_path):
    cfg = cfgmod.load(None, {"run.steps": 30})
    run_memory(cfg, tmp_path / "a")
    run_memory(cfg, tmp_path / "b")
    a = (tmp_path / "a" / "final_estimates.json").read_bytes()
    b = (tmp_path / "b" / "final_estimates.json").read_bytes()
    assert a == b
    run_memory(cfg.with_overrides({"run.seed": 1}), tmp_path / "c")
    assert (tmp_path / "c" / "final_estimates.json").read_bytes() != a


def test_centralized_every_only_thins_the_reference_rows(tmp_path):
    """run.centralized_every is scoring only: the agents' estimates are byte-identical,
    the per-step centralized rows appear at its multiples (and the last step), and the
    final batch solve reaches the same optimum from either ISAM2 start."""
    cfg = cfgmod.load(None, {"run.steps": 25})
    a = run_memory(cfg, tmp_path / "a")
    b = run_memory(cfg.with_overrides({"run.centralized_every": 0}), tmp_path / "b")
    c = run_memory(cfg.with_overrides({"run.centralized_every": 7}), tmp_path / "c")
    fa = (tmp_path / "a" / "final_estimates.json").read_bytes()
    for d in ("b", "c"):
        assert (tmp_path / d / "final_estimates.json").read_bytes() == fa
    for s in (b, c):
        assert s["landmark_rmse_m"]["centralized"] == pytest.approx(
            a["landmark_rmse_m"]["centralized"], abs=1e-6)
    for d, steps in (("a", {0, 10, 20, 24}), ("b", set()), ("c", {0, 7, 14, 21, 24})):
        with open(tmp_path / d / "metrics.csv") as f:
            rows = list(csv.DictReader(f))
        assert {int(r["step"]) for r in rows if r["rmse_centralized_m"]} == steps, d


def test_known_start_and_oracle_association(tmp_path):
    """The oracle ablation: truth ids and known starts; frames need no fit."""
    cfg = cfgmod.load(None, {"run.steps": 40, "association.mode": "known",
                             "agent.known_start": True})
    s = run_memory(cfg, tmp_path)
    assert s["alignment"] == "known_start"
    assert s["correspondences"]["precision"] == 1.0
    assert s["local_association"] == {"precision": 1.0, "recall": 1.0}
    rm = s["landmark_rmse_m"]
    assert rm["neighborhood"] <= 1.25 * rm["centralized"], rm


def test_summary_sums_the_agents_cycle_drops(tmp_path, monkeypatch):
    """summary.json's cycle_drops is the sum of every agent's last reported count."""
    import robot_agent.agent as agent_mod

    init = agent_mod.Agent.__init__

    def planted(self, robot, *args, **kwargs):
        init(self, robot, *args, **kwargs)
        self.cycle_drops = 10 * (robot + 1)  # as if that many matches had been dropped

    monkeypatch.setattr(agent_mod.Agent, "__init__", planted)
    cfg = cfgmod.load(None, {"run.steps": 3})
    s = run_memory(cfg, tmp_path)
    n = cfg.robots.count
    assert s["cycle_drops"] == 10 * n * (n + 1) // 2
    from world_server.server import summary_table

    row = [ln for ln in summary_table(s).splitlines() if "cycle_check" in ln]
    assert len(row) == 1 and row[0].split()[-1] == str(s["cycle_drops"])
