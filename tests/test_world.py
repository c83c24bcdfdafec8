"""World: step 0 semantics, determinism per seed, consistency of odometry, measurements and
links, and StepInput building."""

from __future__ import annotations

import numpy as np
import pytest

from common.config import Config
from common.messages import SCHEMA_VERSION, MapMessage, StepInput, decode, encode
from world_server.comms import links
from world_server.motion import relative_motion
from world_server.scenario import wrap_angle
from world_server.sensing import Sensor
from world_server.world import World, WorldStep


def paper_like(**over) -> Config:
    base = {
        "world.size": 100.0, "world.obstacles": 40, "world.landmarks": 120,
        "robots.count": 50, "robots.start_distance_min": 2.0,
        "robots.start_distance_max": 100.0, "sensing.range": 8.0, "comms.range": 20.0,
        "exploration.radius": 10.0, "exploration.circle_bias": 0.5,
    }
    base.update(over)
    return Config().with_overrides(base)


def _steps(world: World, n: int) -> list[WorldStep]:
    return [world.step() for _ in range(n)]


def test_step_zero_is_the_start():
    cfg = Config()
    w = World(cfg)
    ws = w.step()
    assert ws.step == 0
    np.testing.assert_array_equal(ws.poses, w.scenario.starts)
    assert ws.odometry == (None,) * cfg.robots.count and ws.true_motion is None
    assert len(ws.measurements) == len(ws.truth_ids) == cfg.robots.count
    r_idx, _, _ = w.sensor.visible(w.scenario.starts)
    assert sum(len(m) for m in ws.measurements) == len(r_idx) > 0
    ws1 = w.step()
    assert ws1.step == 1 and all(o is not None for o in ws1.odometry)
    assert not np.array_equal(ws1.poses, ws.poses)


def _assert_same(a: WorldStep, b: WorldStep) -> None:
    assert a.step == b.step
    np.testing.assert_array_equal(a.poses, b.poses)
    assert a.odometry == b.odometry
    np.testing.assert_array_equal(a.links, b.links)
    for x, y in zip(a.measurements + a.truth_ids, b.measurements + b.truth_ids, strict=True):
        np.testing.assert_array_equal(x, y)


def test_same_seed_identical_worlds_other_seed_differs():
    cfg = paper_like(**{"comms.drop_probability": 0.1})
    a, b = World(cfg), World(cfg)
    assert a.scenario.to_dict() == b.scenario.to_dict()
    sa, sb = _steps(a, 60), _steps(b, 60)
    for x, y in zip(sa, sb, strict=True):
        _assert_same(x, y)
    c = World(cfg.with_overrides({"run.seed": 1}))
    sc = _steps(c, 60)
    assert not np.array_equal(sa[-1].poses, sc[-1].poses)
    assert a.scenario.to_dict() != c.scenario.to_dict()


def test_measurements_are_truth_plus_noise():
    cfg = Config()
    a = World(cfg)
    ws = a.step()
    # A fresh sensor of the same seed draws the same order: the noise-free twin.
    z, ids = Sensor(cfg, a.scenario).measure(ws.poses, noise=False)
    for zi, ii, mi, ti in zip(z, ids, ws.measurements, ws.truth_ids, strict=True):
        np.testing.assert_array_equal(ii, ti)
        assert np.all(np.abs(wrap_angle(mi[:, 0] - zi[:, 0])) < 6 * cfg.sensing.sigma_bearing)
        assert np.all(np.abs(mi[:, 1] - zi[:, 1]) < 6 * cfg.sensing.sigma_range)


def test_odometry_measurements_links_are_consistent():
    cfg = paper_like()
    w = World(cfg)
    prev = w.step()
    sig = np.array([cfg.motion.odometry_sigma_xy] * 2 + [cfg.motion.odometry_sigma_theta])
    for _ in range(40):
        ws = w.step()
        np.testing.assert_allclose(ws.true_motion, relative_motion(prev.poses, ws.poses))
        odo = np.array([[o.dx, o.dy, o.dtheta] for o in ws.odometry])
        err = odo - ws.true_motion
        err[:, 2] = wrap_angle(err[:, 2])
        assert np.all(np.abs(err) < 6 * sig)
        want = links(ws.poses[:, :2], list(w.scenario.obstacles), cfg.comms.range, True)
        np.testing.assert_array_equal(ws.links, want)
        for r in range(w.robots):
            c = ws.contacts(r)
            assert c == sorted(c) and r not in c
            for o in c:
                assert r in ws.contacts(o)
            assert np.all(ws.truth_ids[r] < len(w.scenario.landmarks))
        prev = ws
    assert len(ws.links) > 0


def test_world_step_arrays_are_read_only():
    ws = World(Config()).step()
    with pytest.raises(ValueError):
        ws.poses[0, 0] = 1.0
    with pytest.raises(ValueError):
        ws.links[...] = 0


def _map_message(sender: int, to: int) -> MapMessage:
    return MapMessage(sender=sender, to=to, step=0, maps=[])


@pytest.mark.parametrize("known_association", [False, True])
@pytest.mark.parametrize("known_start", [False, True])
def test_step_input(known_association, known_start):
    cfg = Config().with_overrides({"sensing.sigma_bearing": 0.03, "sensing.sigma_range": 0.09})
    w = World(cfg)
    w.step()
    ws = w.step()
    r = int(np.argmax([len(m) for m in ws.measurements]))
    delivered = [_map_message(s, r) for s in ws.contacts(r)]
    si = w.step_input(ws, r, delivered, known_association=known_association,
                      known_start=known_start)
    back = decode(encode(si), StepInput, robot=r)
    assert back == si
    assert si.v == SCHEMA_VERSION and si.robot == r and si.step == 1
    assert si.odometry == ws.odometry[r]
    np.testing.assert_array_equal(si.measurements.numpy(), ws.measurements[r])
    assert si.sigma_bearing == 0.03 and si.sigma_range == 0.09
    assert si.contacts == ws.contacts(r)
    assert si.delivered == delivered
    if known_association:
        np.testing.assert_array_equal(si.landmark_ids.numpy(), ws.truth_ids[r])
    else:
        assert si.landmark_ids is None
    if known_start:
        assert si.start == w.scenario.starts[r].tolist()
    else:
        assert si.start is None


def test_step_zero_input_has_no_odometry():
    w = World(Config())
    ws = w.step()
    si = w.step_input(ws, 0, [], known_association=False, known_start=False)
    assert si.odometry is None and si.step == 0
    decode(encode(si), StepInput)


def test_paper_scale_world_400_steps_sensing_invariants():
    cfg = paper_like(**{"sensing.fov": 2.5})
    w = World(cfg)
    half = cfg.sensing.fov / 2
    n_meas = 0
    for _ in range(401):
        ws = w.step()
        for r in range(w.robots):
            ids = ws.truth_ids[r]
            d = w.scenario.landmarks[ids] - ws.poses[r, :2]
            assert np.all(np.hypot(d[:, 0], d[:, 1]) <= cfg.sensing.range + 1e-9)
            b = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - ws.poses[r, 2])
            assert np.all(np.abs(b) <= half + 1e-12)
            assert len(np.unique(ids)) == len(ids)
            n_meas += len(ids)
    assert ws.step == 400
    assert n_meas > 400 * 50
