"""``association.cycle_check``: a chance match contradicted by the neighbours' own overlap
is dropped as the weakest link of the inconsistent cycle (own -> B, own -> C, B -> C)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scene_util import separated_points

import robot_agent.agent as agent_mod
from common import config as cfgmod
from robot_agent.association import Match, rigid_fit
from robot_agent.condense import Condensed, to_message


def _map(robot, world, pose, sigma=0.03):
    """The world points ``world`` (n, 2) in the frame of ``pose`` (x, y, theta)."""
    x, y, th = pose
    c, s = np.cos(th), np.sin(th)
    local = (world - [x, y]) @ np.array([[c, -s], [s, c]])
    n = len(world)
    return Condensed(np.arange(n, dtype=np.int64), local, np.eye(2 * n) / sigma**2,
                     np.zeros(2 * n), robot, 5)


def _agent(seed, cycle_check):
    """Robot 0 with maps of robots 1 (overlapping 0 and 2) and 2 (not overlapping 0), and a
    planted chance match 0 -> 2 of 6 wrong pairs."""
    cfg = cfgmod.load(None, {"association.cycle_check": cycle_check, "neighborhood.k": 4})
    rng = np.random.default_rng(seed)
    world = separated_points(rng, 200, 45.0, 1.5)
    xs = world[:, 0]
    own = _map(0, world[xs < 17], (1.0, 2.0, 0.3))
    b = _map(1, world[(xs > 11) & (xs < 34)], (20.0, 5.0, -1.0))
    c = _map(2, world[xs > 28], (40.0, 30.0, 2.0))
    agent = agent_mod.Agent(0, cfg)
    agent.last_step = 5
    agent.own = own
    agent.cache.set_own(to_message(0, 5, own))
    for m in (b, c):
        agent.cache.offer(to_message(m.robot, 5, m), from_contact=m.robot)
    plant_chance_match(agent, rng, 2)
    return agent


def plant_chance_match(agent, rng, r):
    """Put a chance match of 6 random pairs (all wrong) from ``agent``'s own map (version
    5) to robot ``r``'s cached map into its match table, as a search at step 5 found it."""
    own, cd = agent.own, agent.cache.decoded(r)
    pairs = np.column_stack((rng.choice(own.size, 6, replace=False),
                             rng.choice(cd.size, 6, replace=False))).astype(np.int64)
    th, t = rigid_fit(own.mean[pairs[:, 0]], cd.mean[pairs[:, 1]])
    wrong = Match(pairs, gtsam.Pose2(float(t[0]), float(t[1]), float(th)), 6, 3, 0, 0.09, 1,
                  1.5)
    agent._matches[(agent.robot, r)] = agent_mod._MatchEntry((5, 5), (own.ids, cd.ids), 5,
                                                              wrong)


@pytest.mark.parametrize("seed", range(5))
def test_cycle_check_drops_the_chance_match_the_neighbours_contradict(seed):
    agent = _agent(seed, cycle_check=True)
    nb = agent._refresh_neighborhood()
    assert 1 in nb.robots  # the true match stays
    assert 2 not in nb.robots and agent.cycle_drops == 1
    assert agent._matches[(0, 2)].match is None  # forgotten: searched again after a wait
    direct = agent._direct[(1, 2)].match
    assert direct is not None and direct.inliers > 6


@pytest.mark.parametrize("seed", range(5))
def test_without_cycle_check_the_chance_match_enters(seed):
    agent = _agent(seed, cycle_check=False)
    nb = agent._refresh_neighborhood()
    assert {1, 2} <= set(nb.robots) and agent.cycle_drops == 0


def test_frames_disagree_thresholds():
    pts = np.array([[10.0, 0.0], [12.0, 2.0]])
    base = gtsam.Pose2(1.0, 2.0, 0.5)
    assert not agent_mod.frames_disagree(base, gtsam.Pose2(1.05, 2.0, 0.52), pts)
    assert agent_mod.frames_disagree(base, gtsam.Pose2(1.0, 2.0, 0.65), pts)  # 0.15 rad
    assert agent_mod.frames_disagree(base, gtsam.Pose2(2.5, 2.0, 0.5), pts)  # 1.5 m
