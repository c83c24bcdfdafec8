"""Scenario generation invariants over a sweep of seeds and configs, placement errors,
determinism, and the ``ddfsim scenario`` command."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import shapely

from common.config import Config, ConfigError
from world_server.scenario import (
    AREA_CORNER,
    FREE,
    FREE_LANDMARK_MARGIN,
    MIN_START_CLEARANCE,
    OBSTACLE_CORNER,
    OBSTACLE_GAP,
    PlacementError,
    make_scenario,
    wrap_angle,
)


def _sweep_configs(n: int = 50) -> list[Config]:
    """n varied configs (sizes, densities, start layouts), each its own seed."""
    g = np.random.default_rng(12345)
    out = []
    for seed in range(n):
        size = float(g.choice([10.0, 20.0, 40.0, 100.0]))
        area = size * size
        sep = float(g.choice([0.0, 0.5, 1.0, 1.5]))
        obstacles = int(g.integers(0, max(1, int(area / 60))))
        landmarks = int(g.integers(0, max(1, int(area / 25))))
        count = int(g.integers(1, 30))
        d_min = float(g.choice([0.0, 0.3, 1.0]))
        d_max = float(g.choice([0.0, 3.0, 10.0, size])) if d_min == 0 else float(
            g.choice([3.0, 10.0, size])
        )
        over = {
            "run.seed": seed,
            "world.size": size,
            "world.obstacles": obstacles,
            "world.landmarks": landmarks,
            "world.min_landmark_separation": sep,
            "world.rectangle_fraction": float(g.uniform(0, 1)),
            "world.obstacle_edge_mean": float(g.uniform(1.0, 3.0)),
            "robots.count": count,
            "robots.start_distance_min": d_min,
            "robots.start_distance_max": d_max,
            "robots.clearance": float(g.choice([0.0, 0.3, 1.0])),
        }
        out.append(Config().with_overrides(over))
    return out


def _check_invariants(cfg: Config, sc) -> None:
    w, r = cfg.world, cfg.robots
    size = w.size
    lm = sc.landmarks
    # Counts honoured: 4 area corners + all obstacle corners + the free landmarks.
    assert len(sc.obstacles) == w.obstacles
    ncorner = sum(len(c) for c in sc.obstacle_corners)
    assert lm.shape == (4 + ncorner + w.landmarks, 2)
    assert np.sum(sc.landmark_kinds == AREA_CORNER) == 4
    assert np.sum(sc.landmark_kinds == OBSTACLE_CORNER) == ncorner
    assert np.sum(sc.landmark_kinds == FREE) == w.landmarks
    np.testing.assert_array_equal(lm[:4], [[0, 0], [size, 0], [size, size], [0, size]])
    assert np.all((lm >= 0) & (lm <= size))
    # Obstacles: triangles or rectangles, fully inside, pairwise apart.
    for j, (p, c) in enumerate(zip(sc.obstacles, sc.obstacle_corners, strict=True)):
        assert len(c) in (3, 4) and p.is_valid and p.area > 0
        assert p.exterior.is_ccw
        assert c.min() >= OBSTACLE_GAP - 1e-12 and c.max() <= size - OBSTACLE_GAP + 1e-12
        np.testing.assert_array_equal(lm[sc.landmark_obstacle == j], c)
        for k in range(j):
            assert p.distance(sc.obstacles[k]) >= OBSTACLE_GAP - 1e-9
    # No obstacle contains any landmark; only its own corners touch it.
    for j, p in enumerate(sc.obstacles):
        own = sc.landmark_obstacle == j
        assert not np.any(shapely.contains_xy(p, lm[:, 0], lm[:, 1]))
        d = shapely.distance(p, shapely.points(lm[~own]))
        assert d.min() > 0
        free = sc.landmark_kinds[~own] == FREE
        if np.any(free):
            assert d[free].min() >= FREE_LANDMARK_MARGIN - 1e-12
    # Minimum separation between every pair of landmarks.
    if w.min_landmark_separation > 0 and len(lm) > 1:
        dd = np.linalg.norm(lm[:, None] - lm[None], axis=-1)
        dd[np.diag_indices(len(lm))] = np.inf
        assert dd.min() >= w.min_landmark_separation - 1e-9
    # Starts: in free space with clearance, start-distance constraints.
    st = sc.starts
    assert st.shape == (r.count, 3)
    assert np.all((st[:, 2] >= -math.pi) & (st[:, 2] <= math.pi))
    clear = max(r.clearance, MIN_START_CLEARANCE)
    assert np.all(st[:, :2] >= clear - 1e-12) and np.all(st[:, :2] <= size - clear + 1e-12)
    if sc.obstacles:
        d = shapely.distance(sc.obstacle_union, shapely.points(st[:, :2]))
        assert d.min() >= clear - 1e-9
    dfirst = np.linalg.norm(st[:, :2] - st[0, :2], axis=1)
    assert dfirst.max() <= r.start_distance_max + 1e-9
    if r.count > 1 and r.start_distance_min > 0:
        dd = np.linalg.norm(st[:, None, :2] - st[None, :, :2], axis=-1)
        dd[np.diag_indices(r.count)] = np.inf
        assert dd.min() >= r.start_distance_min - 1e-9


def test_generation_invariants_over_seed_sweep():
    made = failed = 0
    for cfg in _sweep_configs(50):
        try:
            sc = make_scenario(cfg)
        except PlacementError as exc:
            # A crowded config may fail, but only with a one-line error naming a key.
            msg = str(exc)
            assert "\n" not in msg
            assert any(k in msg for k in ("world.obstacles", "world.landmarks", "robots."))
            failed += 1
            continue
        _check_invariants(cfg, sc)
        made += 1
    assert made >= 40, f"only {made} of 50 sweep configs could be placed ({failed} failed)"


def test_paper_scale_scenario_invariants():
    cfg = Config().with_overrides({
        "world.size": 100.0, "world.obstacles": 40, "world.landmarks": 120,
        "robots.count": 50, "robots.start_distance_min": 2.0,
        "robots.start_distance_max": 100.0, "run.seed": 3,
    })
    _check_invariants(cfg, make_scenario(cfg))


def test_start_distance_max_zero_puts_all_robots_at_one_point():
    cfg = Config().with_overrides({"robots.count": 7, "robots.start_distance_min": 0.0,
                                   "robots.start_distance_max": 0.0})
    st = make_scenario(cfg).starts
    assert np.all(st[:, :2] == st[0, :2])
    assert len(np.unique(st[:, 2])) == 7  # headings still random


def test_obstacle_shape_statistics():
    # Sparse world, no separation: acceptance hardly biases the shapes.
    cfg = Config().with_overrides({
        "world.size": 200.0, "world.obstacles": 600, "world.landmarks": 0,
        "world.min_landmark_separation": 0.0, "world.rectangle_fraction": 0.3,
        "world.obstacle_edge_mean": 2.0, "world.obstacle_edge_std": 0.3,
        "world.obstacle_angle_std": 0.15, "robots.count": 1,
    })
    sc = make_scenario(cfg)
    rects = [c for c in sc.obstacle_corners if len(c) == 4]
    tris = [c for c in sc.obstacle_corners if len(c) == 3]
    assert abs(len(rects) / 600 - 0.3) < 4 * math.sqrt(0.3 * 0.7 / 600)
    edges = np.concatenate([np.linalg.norm(np.diff(c[:3], axis=0), axis=1) for c in rects])
    assert abs(edges.mean() - 2.0) < 0.05 and abs(edges.std() - 0.3) < 0.05
    for c in rects:  # right angles
        e = np.roll(c, -1, axis=0) - c
        assert np.allclose(np.sum(e * np.roll(e, -1, axis=0), axis=1), 0, atol=1e-9)
    base = np.array([np.linalg.norm(c[1] - c[0]) for c in tris])
    assert abs(base.mean() - 2.0) < 0.05

    def angle(c, i):
        u, v = c[(i + 1) % 3] - c[i], c[(i - 1) % 3] - c[i]
        return math.acos(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v))

    ang = np.array([[angle(c, 0), angle(c, 1)] for c in tris]).ravel()
    assert abs(ang.mean() - math.pi / 3) < 0.02
    assert abs(ang.std() - 0.15) < 0.02
    assert np.allclose([sum(angle(c, i) for i in range(3)) for c in tris], math.pi)


def test_same_seed_same_scenario_other_seed_differs():
    cfg = Config().with_overrides({"run.seed": 11})
    a, b = make_scenario(cfg), make_scenario(cfg)
    assert a.to_dict() == b.to_dict()
    c = make_scenario(cfg.with_overrides({"run.seed": 12}))
    assert not np.array_equal(a.landmarks, c.landmarks)
    assert not np.array_equal(a.starts, c.starts)


def test_adding_a_robot_keeps_the_other_starts():
    cfg = Config().with_overrides({"robots.count": 6, "run.seed": 4})
    a = make_scenario(cfg)
    b = make_scenario(cfg.with_overrides({"robots.count": 7}))
    np.testing.assert_array_equal(a.starts, b.starts[:6])
    np.testing.assert_array_equal(a.landmarks, b.landmarks)


def test_arrays_are_read_only():
    sc = make_scenario(Config())
    with pytest.raises(ValueError):
        sc.landmarks[0, 0] = 1.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.size = 3.0


@pytest.mark.parametrize(
    ("over", "key"),
    [
        # Passes the packing bound, but random placement cannot reach that density.
        ({"world.size": 10.0, "world.obstacles": 0, "world.landmarks": 100,
          "world.min_landmark_separation": 1.0, "world.placement_tries": 300},
         "world.landmarks"),
        ({"world.size": 10.0, "world.obstacles": 30, "world.landmarks": 0,
          "world.placement_tries": 200}, "world.obstacles"),
        ({"robots.count": 40, "robots.start_distance_min": 1.0,
          "robots.start_distance_max": 3.0, "world.placement_tries": 300}, "robots.count"),
    ],
)
def test_placement_error_names_the_key(over, key):
    cfg = Config().with_overrides(over)
    with pytest.raises(PlacementError) as info:
        make_scenario(cfg, source="bad.yaml")
    msg = str(info.value)
    assert isinstance(info.value, ConfigError)
    assert msg.startswith(f"bad.yaml: {key}: placed ") and "\n" not in msg
    assert "tries" in msg and "lower" in msg


def test_wrap_angle_range():
    a = np.array([-3 * math.pi, -math.pi, -1e-12, 0.0, math.pi, 3 * math.pi, 7.0])
    w = wrap_angle(a)
    assert np.all((w > -math.pi) & (w <= math.pi))
    assert w[1] == pytest.approx(math.pi) and w[4] == pytest.approx(math.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))


# --- ddfsim scenario ---------------------------------------------------------------------


def _write_cfg(tmp_path, text: str):
    path = tmp_path / "cfg.yaml"
    path.write_text(text)
    return path


def test_cmd_scenario_writes_png_json_config(tmp_path):
    from ddfsim.cli import main

    cfg = _write_cfg(tmp_path, "world: {size: 20.0}\nexploration: {radius: 4.0}\n"
                     "robots: {count: 3}\nrun: {steps: 77}\n")
    out = tmp_path / "out"
    assert main(["scenario", str(cfg), "--out", str(out)]) == 0
    doc = json.loads((out / "scenario.json").read_text())
    assert set(doc) >= {"size", "obstacles", "landmarks", "min_landmark_separation",
                        "exploration_radius", "robots"}
    assert doc["size"] == 20.0 and doc["exploration_radius"] == 4.0
    assert len(doc["robots"]) == 3 and all("trajectory" not in r for r in doc["robots"])
    assert all(len(p) in (3, 4) and len(p[0]) == 2 for p in doc["obstacles"])
    assert (out / "scenario.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "steps: 77" in (out / "config.yaml").read_text()

    out2 = tmp_path / "out2"
    assert main(["scenario", str(cfg), "--out", str(out2), "--steps", "5"]) == 0
    doc2 = json.loads((out2 / "scenario.json").read_text())
    for r in doc2["robots"]:
        assert len(r["trajectory"]) == 6 and r["trajectory"][0] == r["start"]
    assert doc2["landmarks"] == doc["landmarks"]
    # --steps draws trajectories; it is not the run length written to config.yaml.
    assert "steps: 77" in (out2 / "config.yaml").read_text()


def test_cmd_scenario_placement_error_exits_2(tmp_path, capsys):
    from ddfsim.cli import main

    cfg = _write_cfg(tmp_path, "world: {size: 10.0, obstacles: 0, landmarks: 100, "
                     "placement_tries: 200}\n")
    assert main(["scenario", str(cfg), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert str(cfg) in err and "world.landmarks" in err


@pytest.mark.parametrize("mode", ["pool", "processes"])
def test_cmd_run_placement_error_exits_2_before_anything_starts(tmp_path, capsys,
                                                                monkeypatch, mode):
    # In the process modes the world draws the scenario after the router has started; the
    # launcher must find an unplaceable world first and start nothing.
    import ddfsim.cmd_run as cmd_run
    from ddfsim.cli import main

    def no_launch(*args, **kwargs):
        raise AssertionError("a process was launched for an unplaceable world")

    monkeypatch.setattr(cmd_run, "launch", no_launch)
    cfg = _write_cfg(tmp_path, "world: {size: 10.0, obstacles: 0, landmarks: 100, "
                     "placement_tries: 200}\n")
    out = tmp_path / "o"
    assert main(["run", str(cfg), "--mode", mode, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert f"{cfg} (seed 0): world.landmarks: placed" in err, err
    assert not out.exists()
    # With no file given: the default's path, the flags that made the world, the seed.
    assert main(["run", "--mode", mode, "--out", str(out), "--quiet", "--seed", "3",
                 "--set", "world.size=10", "--set", "world.obstacles=0",
                 "--set", "world.landmarks=100", "--set", "world.placement_tries=200"]) == 2
    err = capsys.readouterr().err.strip()
    assert "launch_configs/default.yaml --set/--seed (seed 3): world.landmarks" in err, err
    assert not out.exists()


@pytest.mark.parametrize("robots", [3, 10, 11, 30])
def test_scenario_figure_says_which_colour_is_which_robot(robots):
    from matplotlib.colors import to_rgba

    from ddfsim.plot_scenario import ROBOT_LEGEND_MAX, scenario_figure

    cfg = Config().with_overrides({"robots.count": robots, "world.size": 40.0})
    sc = make_scenario(cfg)
    traj = np.repeat(sc.starts[None], 4, axis=0)
    fig = scenario_figure(sc, traj)
    ax = fig.axes[0]
    # The colour of robot i's trajectory line (the lines drawn first, one per robot).
    drawn = [to_rgba(line.get_color()) for line in ax.get_lines()[:robots]]
    if robots <= ROBOT_LEGEND_MAX:
        legend = ax.get_legend()
        names = [t.get_text() for t in legend.get_texts()]
        assert names == [f"robot {i}" for i in range(robots)]
        key = [to_rgba(h.get_color()) for h in legend.legend_handles]
        assert key == drawn
        assert len(fig.axes) == 1  # no colorbar
    else:
        assert len(fig.axes) == 2, "a colorbar of robot ids"
        # The colorbar's solids: the robots' colours, one band per id.
        (solids,) = [c for c in fig.axes[1].collections if c.get_cmap().N == robots]
        cmap, norm = solids.get_cmap(), solids.norm
        for i in (0, robots // 2, robots - 1):
            assert to_rgba(cmap(norm(i))) == drawn[i], i
        assert norm(-0.5) == 0.0 and norm(robots - 0.5) == 1.0


@pytest.mark.parametrize("seed", range(8))
def test_clustered_landmarks_keep_their_spacing(seed):
    """world.landmark_clusters: the free landmarks in k clusters of even sizes, members at
    least cluster_spacing_min from every landmark and each within cluster_spacing_max of
    another of its cluster, cluster centres (first members) cluster_separation apart;
    corner_landmarks false leaves the area corners out."""
    cfg = Config().with_overrides({
        "run.seed": seed, "world.size": 11.0, "world.obstacles": 0,
        "world.corner_landmarks": False, "world.landmarks": 15, "world.landmark_clusters": 6,
        "world.cluster_spacing_min": 0.18, "world.cluster_spacing_max": 0.36,
        "world.cluster_separation": 1.7,
    })
    sc = make_scenario(cfg)
    lm = np.asarray(sc.landmarks)
    assert lm.shape == (15, 2)
    d = np.linalg.norm(lm[:, None] - lm[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert d.min() >= 0.18 - 1e-9
    sizes = [3, 3, 3, 2, 2, 2]
    start = np.cumsum([0, *sizes])
    heads = lm[start[:-1]]
    h = np.linalg.norm(heads[:, None] - heads[None], axis=-1)
    np.fill_diagonal(h, np.inf)
    assert h.min() >= 1.7
    for c in range(6):
        mem = lm[start[c]:start[c + 1]]
        if len(mem) > 1:
            dm = np.linalg.norm(mem[:, None] - mem[None], axis=-1)
            np.fill_diagonal(dm, np.inf)
            assert np.all(dm.min(axis=1) <= 0.36 + 1e-9)
    corners = np.array([[0, 0], [11, 0], [11, 11], [0, 11]], float)
    assert not np.any(np.all(np.isclose(lm[:, None], corners[None]), axis=-1))


def test_mrclam_like_config_builds_its_room():
    """launch_configs/mrclam_like.yaml: 15 landmarks in clusters no closer than run 6's
    closest pair, no corner landmarks, and StepInputs carrying each detection's frame."""
    from common.config import load
    from world_server.world import World

    cfg = load("mrclam_like.yaml")
    w = World(cfg)
    lm = np.asarray(w.scenario.landmarks)
    assert lm.shape == (15, 2)
    d = np.linalg.norm(lm[:, None] - lm[None], axis=-1)
    np.fill_diagonal(d, np.inf)
    assert 0.18 <= d.min() < 0.5  # clustered, as run 6
    framed = 0
    for _ in range(20):
        ws = w.step()
        for i in range(cfg.robots.count):
            si = w.step_input(ws, i, [], known_association=False, known_start=False)
            fr = si.frames.numpy()
            assert fr.shape == (si.measurements.shape[0],)
            framed += int(np.any(fr == 1))
    assert framed > 0
