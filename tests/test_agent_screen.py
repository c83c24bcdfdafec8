"""An agent drops, counts and survives delivered maps no real robot could have made."""

import numpy as np

from common import config as cfgmod
from common.messages import SCHEMA_VERSION, Array, CondensedMap, MapMessage, StepInput, pack_upper
from robot_agent.agent import Agent


def _map(robot, version, h, ids=(0, 1)):
    n = len(ids)
    return CondensedMap(
        robot=robot, version=version, landmark_ids=Array.of(list(ids), "<i8"),
        lin_point=Array.of(np.zeros((n, 2))), information_upper=Array.of(pack_upper(h)),
        information_vector=Array.of(np.zeros(2 * n)),
    )


def _input(step, delivered):
    z = np.array([[0.1, 2.0], [-0.5, 3.0], [1.0, 2.5]])
    return StepInput(
        v=SCHEMA_VERSION, robot=0, step=step, odometry=None,
        measurements=Array.of(z), sigma_bearing=0.02, sigma_range=0.05, contacts=[1],
        delivered=delivered,
    )


def test_implausible_maps_are_dropped_and_counted():
    cfg = cfgmod.load(None)
    agent = Agent(0, cfg)
    good = _map(1, 0, np.eye(4) * 100)
    bad = [
        _map(99, 0, np.eye(4) * 100),          # no such robot
        _map(2, 10**12, np.eye(4) * 100),      # version from the future
        _map(3, 0, np.zeros((4, 4))),          # information not positive definite
        _map(4, 0, np.eye(4), ids=(0, 2**40)),  # landmark id out of range
    ]
    mm = MapMessage(sender=1, to=0, step=0, maps=[good, *bad])
    out, report = agent.step(_input(0, [mm]))
    assert agent.cache.robots() == [0, 1]
    assert report.metrics.rejected == len(bad)
    # Nothing poisoned robot 2's version: its genuine maps will still be taken.
    assert agent.cache.version(2) is None
