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

import numpy as np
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


def _map(robot, version, ids, xy, sigma=0.05):
    from robot_agent.condense import Condensed

    n = len(ids)
    return Condensed(np.asarray(ids, np.int64), np.asarray(xy, float),
                     np.eye(2 * n) / sigma**2, np.zeros(2 * n), robot, version)


@pytest.mark.parametrize("shift", [None, 0.05])
def test_track_shift_reuses_a_match_only_while_nothing_changed(monkeypatch, shift):
    """``association.track_shift``: a new version of either map keeps the verified match
    without calling match_maps while the ids are the same and no mean moved by the shift;
    a new landmark, a larger move or retry_every steps re-verify it. Off (null), every
    new version is re-verified."""
    cfg = cfgmod.load(None, {"association.track_shift": shift, "association.retry_every": 10})
    agent = agent_mod.Agent(0, cfg)
    calls = []
    orig = agent_mod.match_maps
    monkeypatch.setattr(agent_mod, "match_maps",
                        lambda *a, **k: calls.append(k.get("prior")) or orig(*a, **k))
    rng = np.random.default_rng(3)
    pts = rng.uniform(0, 20, (14, 2))
    c, s = np.cos(0.4), np.sin(0.4)
    other = (pts - [2.0, 1.0]) @ np.array([[c, -s], [s, c]])  # b's frame: a rotated copy
    b = _map(1, 5, np.arange(14), other)

    def a(version, moved=0.0, ids=14):
        return _map(0, version, np.arange(ids), np.vstack([pts, [[30, 30]]])[:ids] + moved)

    agent.last_step = 10
    first = agent._match(a(10), b, None)
    assert first is not None and first.inliers == 14 and len(calls) == 1
    agent.last_step = 11
    kept = agent._match(a(11, moved=0.01), b, None)  # same ids, moved 1 cm
    if shift is None:
        assert len(calls) == 2  # re-verified
        return
    assert kept is first and len(calls) == 1  # not re-verified
    agent.last_step = 12
    agent._match(a(12, moved=0.06), b, None)  # moved past the shift: re-verified
    assert len(calls) == 2
    agent.last_step = 13
    agent._match(a(13, moved=0.06, ids=15), b, None)  # a new landmark: re-verified
    assert len(calls) == 3
    agent.last_step = 23
    agent._match(a(23, moved=0.06, ids=15), b, None)  # unchanged, but retry_every passed
    assert len(calls) == 4


def test_a_failed_pair_is_searched_again_after_its_map_is_re_associated(monkeypatch):
    """A pair whose search failed is searched again, while in contact, once its maps
    gained or lost ``retry_growth`` x the backoff landmarks since the attempt. A
    re-associated map (agent.reassociate_every) has merged ids (fewer landmarks) or fresh
    ones: it is retried at once, where counting the size alone said it shrank and it waited
    out the backoff. A new version with the same landmarks is not retried, and the
    threshold doubles with every failure, on either map's side."""
    cfg = cfgmod.load(None, {"association.retry_every": 50, "association.retry_growth": 2})
    agent = agent_mod.Agent(0, cfg)
    calls = []
    orig = agent_mod.match_maps
    monkeypatch.setattr(agent_mod, "match_maps",
                        lambda *a, **k: calls.append(1) or orig(*a, **k))
    rng = np.random.default_rng(4)
    theirs = rng.uniform(0, 20, (20, 2))
    b = _map(1, 5, np.arange(12), theirs[:12])
    mine = rng.uniform(40, 60, (12, 2))  # no overlap with b: every search fails
    agent._contacts = {1}
    steps = iter(range(10, 100))

    def attempt(a, b):
        agent.last_step = next(steps)
        assert agent._match(a, b, None) is None
        return len(calls)

    assert attempt(_map(0, 10, np.arange(12), mine), b) == 1  # failures 1: threshold 2
    assert attempt(_map(0, 11, np.arange(12), mine + 0.01), b) == 1  # same ids: no retry
    assert attempt(_map(0, 12, np.arange(10), mine[:10]), b) == 2  # two merged away: retry
    # Failures 2: threshold 4. Ids 8, 9 gone and three fresh ones: 5 changed.
    ids = np.r_[np.arange(8), [12, 13, 14]]
    assert attempt(_map(0, 13, ids, mine[:11]), b) == 3
    mine_now = _map(0, 13, ids, mine[:11])
    # Failures 3: threshold 8. Map b gains 7 landmarks: not yet; 8: retried.
    assert attempt(mine_now, _map(1, 6, np.arange(19), theirs[:19])) == 3
    assert attempt(mine_now, _map(1, 7, np.arange(20), theirs)) == 4
