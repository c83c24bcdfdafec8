"""Received maps decoded once per process: shared only between identical messages."""

import numpy as np
import pytest

from common import config as cfgmod
from common.messages import (
    SCHEMA_VERSION,
    Array,
    CondensedMap,
    MapMessage,
    StepInput,
    decode,
    encode,
    pack_upper,
)
from robot_agent.agent import Agent
from robot_agent.condense import from_message
from robot_agent.decoded_maps import DecodedMaps


def _map(robot, version, seed):
    rng = np.random.default_rng(seed)
    n = 3
    a = rng.normal(size=(2 * n, 2 * n))
    h = a @ a.T + 2 * n * np.eye(2 * n)
    return CondensedMap(
        robot=robot, version=version, landmark_ids=Array.of([0, 1, 2], "<i8"),
        lin_point=Array.of(rng.normal(size=(n, 2)) * 5), information_upper=Array.of(pack_upper(h)),
        information_vector=Array.of(rng.normal(size=2 * n)),
    )


def _copy(cm):
    """The same map as another object, as each agent's own decoded input holds it."""
    mm = MapMessage(sender=cm.robot, to=0, step=cm.version, maps=[cm])
    si = StepInput(v=SCHEMA_VERSION, robot=0, step=cm.version + 1, odometry=None,
                   measurements=Array.of(np.zeros((0, 2))), sigma_bearing=0.02,
                   sigma_range=0.05, contacts=[], delivered=[mm])
    return decode(encode(si), StepInput).delivered[0].maps[0]


def test_one_object_per_identical_message_with_the_plain_decode_numbers():
    maps = DecodedMaps()
    cm = _map(1, 5, 0)
    a, b = maps.get(cm), maps.get(_copy(cm))
    assert a is b and (maps.hits, maps.misses) == (1, 1)
    plain = from_message(cm)
    for x, y in zip(a, plain, strict=True):
        assert np.array_equal(x, y)
    assert np.array_equal(a.mean, plain.mean)
    assert np.array_equal(a.covariance_blocks, plain.covariance_blocks)


def test_a_different_message_under_the_same_key_is_decoded_on_its_own():
    maps = DecodedMaps()
    genuine, forged = _map(1, 5, 0), _map(1, 5, 1)
    g = maps.get(genuine)
    f = maps.get(forged)
    assert f is not g
    assert not np.allclose(f.mean, g.mean)
    assert np.array_equal(f.mean, from_message(forged).mean)
    # The forged copy took nothing from, and left nothing in, the genuine entry.
    assert maps.get(_copy(genuine)) is g
    assert maps.get(_copy(forged)) is not g


def test_only_the_newest_versions_of_a_robot_are_kept():
    maps = DecodedMaps(versions=2)
    first = [maps.get(_map(1, v, v)) for v in (1, 2, 3)]
    assert len(maps) == 2
    assert maps.get(_copy(_map(1, 3, 3))) is first[2]
    assert maps.get(_copy(_map(1, 1, 1))) is not first[0]  # dropped: decoded again
    with pytest.raises(ValueError, match="versions"):
        DecodedMaps(versions=0)


def test_shared_numbers_cannot_be_edited():
    cm = DecodedMaps().get(_map(1, 5, 0))
    for derived in (cm.mean, cm.covariance, cm.covariance_blocks, cm.cholesky,
                    *cm.sqrt_information):
        with pytest.raises(ValueError, match="read-only"):
            derived[0] = 0.0


def test_agents_of_one_process_share_a_delivered_map():
    cfg = cfgmod.load(None)
    maps = DecodedMaps()
    agents = [Agent(r, cfg, maps) for r in (0, 2)]
    cm = _map(1, 0, 0)
    z = np.array([[0.1, 2.0], [-0.5, 3.0], [1.0, 2.5]])
    for agent in agents:
        si = StepInput(v=SCHEMA_VERSION, robot=agent.robot, step=0, odometry=None,
                       measurements=Array.of(z), sigma_bearing=0.02, sigma_range=0.05,
                       contacts=[1], delivered=[MapMessage(sender=1, to=agent.robot, step=0,
                                                           maps=[_copy(cm)])])
        agent.step(si)
    assert agents[0].cache.decoded(1) is agents[1].cache.decoded(1)
    assert maps.misses == 1 and maps.hits == 1
