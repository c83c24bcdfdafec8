"""Metrics that do not hide losses (issue 31, item 6): each map's landmark coverage, against
an oracle rebuilt from the world's own detections."""

from __future__ import annotations

import numpy as np

from common import config as cfgmod
from ddfsim.runner import run_memory
from world_server.world import World


def _observed(cfg):
    """Per robot and for the team: the true landmarks detected in the run (from a second,
    identical world: the same seed gives the same detections)."""
    world = World(cfg)
    per = {r: set() for r in range(cfg.robots.count)}
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in per:
            per[r].update(int(t) for t in np.unique(ws.truth_ids[r]) if t >= 0)
    return per, set().union(*per.values())


def test_known_association_covers_exactly_what_each_robot_saw(tmp_path):
    """With known association every landmark a robot detected is in its local map, so its
    local coverage is exactly |its detections| / |the team's|; the neighborhood covers at
    least as much; both are in [0, 1]."""
    cfg = cfgmod.load(None, {"association.mode": "known", "run.steps": 60, "robots.count": 4,
                             "run.seed": 3})
    s = run_memory(cfg, tmp_path)
    per, team = _observed(cfg)
    cov = s["landmark_coverage"]
    assert cov["observed"] == len(team) > 0
    for r, seen in per.items():
        row = cov["per_robot"][str(r)]
        assert row["local"] == len(seen) / len(team)
        assert row["local"] <= row["neighborhood"] <= 1.0
    assert cov["local"] < 1.0  # no robot alone saw everything: the measure can tell
    assert s["scored_until"] == {}
