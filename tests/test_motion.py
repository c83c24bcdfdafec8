"""Motion: the unicycle random walk keeps out of obstacles, inside the area and inside the
exploration disc, circles with a bias, deflects, and is deterministic."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely

from common.config import Config
from world_server.motion import MotionModel, relative_motion
from world_server.scenario import MOTION_MARGIN, make_scenario, wrap_angle


def paper_like(**over) -> Config:
    """A paper_50-like config: 50 robots, 100 m square, many obstacles."""
    base = {
        "world.size": 100.0, "world.obstacles": 40, "world.landmarks": 120,
        "world.obstacle_edge_mean": 3.0, "world.obstacle_edge_std": 1.0,
        "robots.count": 50, "robots.start_distance_min": 2.0,
        "robots.start_distance_max": 100.0, "sensing.range": 8.0, "comms.range": 20.0,
        "run.steps": 400,
    }
    base.update(over)
    return Config().with_overrides(base)


def _run(cfg: Config, steps: int, scenario=None):
    sc = scenario if scenario is not None else make_scenario(cfg)
    m = MotionModel(cfg, sc)
    poses = [np.array(sc.starts, dtype=float)]
    stuck = 0
    for _ in range(steps):
        poses.append(m.step(poses[-1]))
        stuck += int(m.last_stuck.sum())
    return sc, np.stack(poses), stuck


def _check_constraints(cfg: Config, sc, traj: np.ndarray) -> None:
    size = sc.size
    xy = traj[:, :, :2]
    assert np.all(np.isfinite(traj))
    assert np.all(xy >= MOTION_MARGIN - 1e-12) and np.all(xy <= size - MOTION_MARGIN + 1e-12)
    flat = xy.reshape(-1, 2)
    d = shapely.distance(sc.obstacle_union, shapely.points(flat))
    # Never inside an obstacle; the margin holds up to the buffer's polygonal rounding.
    assert d.min() >= 0.9 * MOTION_MARGIN
    # No step cuts through an obstacle between two step poses either.
    a, b = xy[:-1].reshape(-1, 2), xy[1:].reshape(-1, 2)
    moved = np.any(a != b, axis=1)
    segs = shapely.linestrings(np.stack([a[moved], b[moved]], axis=1))
    assert not np.any(shapely.intersects(segs, sc.obstacle_union))
    # Step lengths: speed * dt, or 0 when a robot had to stay put.
    step = np.linalg.norm(np.diff(xy, axis=0), axis=-1)
    assert step.max() <= cfg.robots.speed * cfg.motion.dt + 1e-9
    if cfg.exploration.radius is not None:
        r = np.linalg.norm(xy - sc.starts[None, :, :2], axis=-1)
        assert r.max() <= cfg.exploration.radius + 1e-9


@pytest.mark.parametrize(
    "over",
    [
        {"exploration.radius": 10.0, "exploration.circle_bias": 0.5},
        {"exploration.radius": 5.0, "exploration.circle_bias": 0.3, "run.seed": 2},
        {"exploration.radius": 10.0, "exploration.circle_bias": 0.0, "run.seed": 5},
        {"exploration.radius": None, "exploration.circle_bias": 0.0, "run.seed": 1},
        {"exploration.radius": None, "exploration.circle_bias": 0.5, "run.seed": 3,
         "world.obstacles": 80},
    ],
)
def test_paper_scale_400_steps_respect_every_constraint(over):
    cfg = paper_like(**over)
    sc, traj, stuck = _run(cfg, 400)
    _check_constraints(cfg, sc, traj)
    # Deflection works: robots almost never have to stay put.
    assert stuck <= 0.01 * 400 * 50


def test_unbounded_robots_explore_far_and_bounded_ones_do_not():
    _, free, _ = _run(paper_like(), 400)
    _, bound, _ = _run(paper_like(**{"exploration.radius": 10.0}), 400)
    far = np.linalg.norm(free[:, :, :2] - free[0, None, :, :2], axis=-1).max(axis=0)
    near = np.linalg.norm(bound[:, :, :2] - bound[0, None, :, :2], axis=-1).max(axis=0)
    assert np.median(far) > 15.0
    assert near.max() <= 10.0 + 1e-9


def test_dense_obstacles_small_area():
    cfg = Config().with_overrides({
        "world.size": 15.0, "world.obstacles": 25, "world.landmarks": 10,
        "world.min_landmark_separation": 0.5, "robots.count": 10,
        "robots.start_distance_max": 15.0, "robots.clearance": 0.0,
        "motion.steering_std": 0.6, "run.seed": 9,
    })
    sc, traj, _ = _run(cfg, 300)
    _check_constraints(cfg, sc, traj)


def test_circle_bias_circles_the_start():
    over = {"world.obstacles": 0, "robots.count": 30, "exploration.radius": 10.0}
    sweeps = {}
    for bias in (0.0, 1.0):
        cfg = paper_like(**over, **{"exploration.circle_bias": bias})
        sc, traj, _ = _run(cfg, 400)
        m = MotionModel(cfg, sc)  # same seed: the same circling directions
        rel = traj[1:, :, :2] - sc.starts[None, :, :2]
        phi = np.unwrap(np.arctan2(rel[..., 1], rel[..., 0]), axis=0)
        sweeps[bias] = (phi[-1] - phi[0]) * m.circle_dir / (2 * math.pi)
        dist = np.linalg.norm(rel[100:], axis=-1)
        if bias > 0:
            # Around the circle of radius 5 m (half the bound), not at the bound.
            assert 4.0 < dist.mean() < 6.5
    # 400 steps of 0.5 m on a 5 m circle is about 6.4 turns.
    assert np.median(sweeps[1.0]) > 4.0 and np.mean(sweeps[1.0] > 1.0) > 0.9
    assert abs(np.median(sweeps[0.0])) < 1.5


def test_relative_motion_composes_back():
    g = np.random.default_rng(0)
    prev = np.column_stack([g.uniform(-5, 5, (100, 2)), g.uniform(-math.pi, math.pi, 100)])
    new = np.column_stack([g.uniform(-5, 5, (100, 2)), g.uniform(-math.pi, math.pi, 100)])
    rel = relative_motion(prev, new)
    c, s = np.cos(prev[:, 2]), np.sin(prev[:, 2])
    x = prev[:, 0] + c * rel[:, 0] - s * rel[:, 1]
    y = prev[:, 1] + s * rel[:, 0] + c * rel[:, 1]
    np.testing.assert_allclose(np.column_stack([x, y]), new[:, :2], atol=1e-12)
    np.testing.assert_allclose(wrap_angle(prev[:, 2] + rel[:, 2] - new[:, 2]), 0, atol=1e-12)
    assert np.all(np.abs(rel[:, 2]) <= math.pi)


def test_free_motion_is_a_unicycle_at_constant_speed():
    cfg = Config().with_overrides({"world.size": 1000.0, "world.obstacles": 0,
                                   "world.landmarks": 0, "robots.count": 4})
    sc = make_scenario(cfg)
    sc = dataclasses.replace(sc, starts=np.array([[500.0, 500.0, 0.3]] * 4))
    _, traj, _ = _run(cfg, 50, sc)
    rel = np.stack([relative_motion(traj[k], traj[k + 1]) for k in range(50)])
    # Arc of length v dt with turn w dt: chord (2 v / w) sin(w dt / 2) at half the turn.
    w = rel[..., 2]
    chord = np.hypot(rel[..., 0], rel[..., 1])
    np.testing.assert_allclose(chord, 0.5 * np.sinc(w / (2 * math.pi)), atol=1e-12)
    np.testing.assert_allclose(np.arctan2(rel[..., 1], rel[..., 0]), w / 2, atol=1e-12)
    assert np.abs(w).max() <= cfg.motion.max_steering_rate * cfg.motion.dt + 1e-12
    # The steering rate is a random walk: consecutive turns are correlated.
    dw = np.diff(w, axis=0)
    assert dw.std() < w.std()


def test_deflects_off_a_wall():
    cfg = Config().with_overrides({"world.obstacles": 0, "world.landmarks": 0,
                                   "robots.count": 1, "motion.steering_std": 0.0})
    sc = make_scenario(cfg)
    sc = dataclasses.replace(sc, starts=np.array([[19.7, 10.0, 0.0]]))
    _, traj, _ = _run(cfg, 3, sc)
    # Head-on into the east wall: reflected straight back west.
    assert traj[1, 0, 2] == pytest.approx(math.pi)
    assert traj[1, 0, 0] == pytest.approx(19.2)
    assert traj[3, 0, 0] == pytest.approx(18.2)


def test_deflects_off_an_obstacle_edge():
    cfg = Config().with_overrides({"world.obstacles": 1, "world.landmarks": 0,
                                   "robots.count": 1, "motion.steering_std": 0.0})
    sc = make_scenario(cfg)
    box = shapely.box(10.0, 5.0, 12.0, 15.0)
    corners = np.array(box.exterior.coords[:-1])
    sc = dataclasses.replace(sc, obstacles=(box,), obstacle_corners=(corners,),
                             starts=np.array([[9.7, 10.0, math.radians(30.0)]]))
    _, traj, _ = _run(cfg, 1, sc)
    # Heading 30 deg into the west face (normal -x) reflects to 150 deg.
    assert traj[1, 0, 2] == pytest.approx(math.radians(150.0))
    assert traj[1, 0, 0] < 9.7


def test_last_resort_stays_put_and_turns():
    # An exploration disc smaller than one step: no direction is valid.
    cfg = Config().with_overrides({"world.obstacles": 0, "robots.count": 2,
                                   "exploration.radius": 0.1})
    sc, traj, stuck = _run(cfg, 20)
    assert stuck == 40
    np.testing.assert_array_equal(traj[:, :, :2], np.broadcast_to(sc.starts[:, :2], (21, 2, 2)))
    assert np.all(np.abs(np.diff(traj[:, :, 2], axis=0)) > 0)


def test_zero_speed_only_turns():
    cfg = Config().with_overrides({"robots.speed": 0.0, "robots.count": 3})
    sc, traj, _ = _run(cfg, 10)
    np.testing.assert_array_equal(traj[:, :, :2], np.broadcast_to(sc.starts[:, :2], (11, 3, 2)))


def test_motion_is_deterministic_per_seed():
    cfg = paper_like(**{"exploration.radius": 10.0, "exploration.circle_bias": 0.5})
    _, a, _ = _run(cfg, 100)
    _, b, _ = _run(cfg, 100)
    np.testing.assert_array_equal(a, b)
    _, c, _ = _run(cfg.with_overrides({"run.seed": 1}), 100)
    assert not np.array_equal(a, c)


def test_adding_a_robot_keeps_the_others_paths_without_obstacles():
    cfg = Config().with_overrides({"world.size": 200.0, "world.obstacles": 0,
                                   "robots.count": 4, "robots.start_distance_max": 5.0})
    _, a, _ = _run(cfg, 60)
    _, b, _ = _run(cfg.with_overrides({"robots.count": 5}), 60)
    np.testing.assert_array_equal(a, b[:, :4])


@pytest.mark.parametrize(
    "name", ["paper_50.yaml", "paper_bound_r5.yaml", "paper_bound_r10.yaml", "paper_bound_r20.yaml"]
)
def test_shipped_paper_configs_400_steps_respect_every_constraint(name):
    """The shipped launch configs themselves, over their 400 steps."""
    from common.config import load

    cfg = load(name)
    assert cfg.robots.count == 50 and cfg.world.size == 100.0 and cfg.run.steps == 400
    sc, traj, stuck = _run(cfg, cfg.run.steps)
    _check_constraints(cfg, sc, traj)
    assert stuck <= 0.01 * 400 * 50
