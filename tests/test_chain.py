"""``neighborhood.chain``: a cached map that matches no own map but a chosen neighbour's joins
the neighborhood through that neighbour, in the right frame."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scene_util import separated_points
from test_cycle_check import _map, plant_chance_match

import robot_agent.agent as agent_mod
from common import config as cfgmod
from robot_agent.condense import to_message

POSES = {0: (1.0, 2.0, 0.3), 1: (20.0, 5.0, -1.0), 2: (40.0, 30.0, 2.0)}


def _agent(seed, chain, k=4):
    """Robot 0 with the maps of robot 1 (overlapping 0 and 2) and robot 2 (overlapping 1
    only), exact up to 3 cm of stated noise; returns the agent and the world's points of
    robot 2's map."""
    cfg = cfgmod.load(None, {"neighborhood.chain": chain, "neighborhood.k": k})
    world = separated_points(np.random.default_rng(seed), 200, 45.0, 1.5)
    xs = world[:, 0]
    parts = {0: world[xs < 17], 1: world[(xs > 11) & (xs < 34)], 2: world[xs > 28]}
    maps = {r: _map(r, parts[r], POSES[r]) for r in parts}
    agent = agent_mod.Agent(0, cfg)
    agent.last_step = 5
    agent.own = maps[0]
    agent.cache.set_own(to_message(0, 5, maps[0]))
    for r in (1, 2):
        agent.cache.offer(to_message(r, 5, maps[r]), from_contact=r)
    return agent, parts[2]


@pytest.mark.parametrize("seed", range(4))
def test_a_map_matching_only_a_neighbour_joins_through_it(seed):
    agent, pts2 = _agent(seed, chain=True)
    nb = agent._refresh_neighborhood()
    assert agent._matches[(0, 2)].match is None  # no overlap with the own map
    assert nb.robots == [0, 1, 2]
    # Robot 2's frame and landmarks where they are: the true relative frame, the world's
    # points in robot 0's frame (the maps are exact; the fusion moves nothing much).
    truth = gtsam.Pose2(*POSES[0]).between(gtsam.Pose2(*POSES[2]))
    assert nb.transforms[2].equals(truth, 1e-3)
    own = gtsam.Pose2(*POSES[0])
    for lid in range(len(pts2)):
        expect = own.transformTo(pts2[lid])
        np.testing.assert_allclose(nb.position(2, lid), expect, atol=5e-3)


@pytest.mark.parametrize("seed", range(2))
def test_without_chain_or_room_the_map_stays_out(seed):
    agent, _ = _agent(seed, chain=False)
    assert agent._refresh_neighborhood().robots == [0, 1]
    agent, _ = _agent(seed, chain=True, k=2)  # room for one other map only
    assert agent._refresh_neighborhood().robots == [0, 1]


@pytest.mark.parametrize("seed", range(3))
def test_a_robot_the_cycle_check_dropped_is_not_chained_back(seed):
    """Robots 1 and 3 overlap the own map and robot 2's; robot 2 does not overlap the own
    map, but a planted chance match says it does. The cycle check drops robot 2 (and with
    it the pair 3-2); a robot with an own match, even a dropped one, is never chained, so
    neither robot 2 nor the chance match's pairs come back through neighbour 3."""
    cfg = cfgmod.load(None, {"association.cycle_check": True, "neighborhood.k": 5,
                             "neighborhood.chain": True})
    rng = np.random.default_rng(seed)
    world = separated_points(rng, 200, 45.0, 1.5)
    xs = world[:, 0]
    poses = {**POSES, 3: (15.0, 25.0, 0.7)}
    parts = {0: world[xs < 17], 1: world[(xs > 11) & (xs < 34)], 3: world[(xs > 10) & (xs < 36)],
             2: world[xs > 28]}
    maps = {r: _map(r, parts[r], poses[r]) for r in parts}
    agent = agent_mod.Agent(0, cfg)
    agent.last_step = 5
    agent.own = maps[0]
    agent.cache.set_own(to_message(0, 5, maps[0]))
    for r in (1, 3, 2):
        agent.cache.offer(to_message(r, 5, maps[r]), from_contact=r)
    plant_chance_match(agent, rng, 2)
    nb = agent._refresh_neighborhood()
    assert agent.cycle_drops == 1
    assert nb.robots == [0, 1, 3]
