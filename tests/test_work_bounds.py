"""The bounds that keep an agent's work per step independent of the team's size.

- ``association.search_budget``: no refresh runs more full map-matching searches than the
  budget (counted at ``match_maps`` itself), and a budget only delays matches: the run
  still fuses other robots' maps.
- ``agent.gossip_max_maps``: no message carries more maps than the limit, and robots still
  fuse other robots' maps.
"""

from __future__ import annotations

import collections
import json

import pytest

import robot_agent.agent as agent_mod
from common import config as cfgmod
from ddfsim.runner import run_memory
from robot_agent.cache import MapCache


def _cfg(**over):
    base = {"run.steps": 40, "neighborhood.k": 3, "robots.count": 6}
    base.update(over)
    return cfgmod.load(None, base)


@pytest.fixture
def full_searches(monkeypatch):
    """(robot, step) -> full searches (no prior, unknown frames) run by match_maps."""
    counts: collections.Counter = collections.Counter()
    orig = agent_mod.match_maps
    current: dict[str, tuple[int, int]] = {}
    orig_step = agent_mod.Agent.step

    def step(self, si):
        current["at"] = (self.robot, si.step)
        return orig_step(self, si)

    def match_maps(*args, **kwargs):
        if kwargs.get("prior") is None and kwargs.get("known_transform") is None:
            counts[current["at"]] += 1
        return orig(*args, **kwargs)

    monkeypatch.setattr(agent_mod.Agent, "step", step)
    monkeypatch.setattr(agent_mod, "match_maps", match_maps)
    return counts


def test_search_budget_bounds_every_refresh(tmp_path, full_searches):
    summary = run_memory(_cfg(**{"association.search_budget": 1}), tmp_path)
    assert full_searches, "no full search ran at all"
    assert max(full_searches.values()) == 1
    assert summary["correspondences"]["recall"] > 0.5  # matches were found, only later


def test_unbounded_search_runs_more_per_step(tmp_path, full_searches):
    run_memory(_cfg(), tmp_path)
    assert max(full_searches.values()) > 1  # the budget above did bind


def test_gossip_limit_bounds_every_message(tmp_path, monkeypatch):
    sizes: list[int] = []
    orig = MapCache.outgoing_for

    def outgoing_for(self, contact, limit=None):
        out = orig(self, contact, limit)
        sizes.append(len(out))
        return out

    monkeypatch.setattr(MapCache, "outgoing_for", outgoing_for)
    cfg = _cfg(**{"agent.gossip_max_maps": 1})
    run_memory(cfg, tmp_path)
    assert sizes and max(sizes) == 1
    robots = json.loads((tmp_path / "final_estimates.json").read_text())["robots"]
    # Maps still spread: some robot's neighborhood holds another robot's landmarks.
    assert any(
        any(m[0] != int(r) for lm in v["landmarks"] for m in lm["members"])
        for r, v in robots.items()
    )
