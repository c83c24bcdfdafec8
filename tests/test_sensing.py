"""Sensing: detections equal a brute-force per-pair shapely check (range, field of view,
line of sight), corner landmarks stay visible from outside, noise matches the sigmas, order
is shuffled but seeded."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import Config
from world_server.motion import MotionModel
from world_server.scenario import LineOfSight, make_scenario, wrap_angle
from world_server.sensing import Sensor


def _free_poses(sc, n: int, seed: int) -> np.ndarray:
    """n random poses outside every obstacle (world frame)."""
    g = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        p = g.uniform(0, sc.size, 2)
        if sc.obstacle_union is None or not shapely.contains_xy(sc.obstacle_union, *p):
            if sc.obstacle_union is None or shapely.distance(
                sc.obstacle_union, shapely.Point(p)
            ) > 0.01:
                out.append([p[0], p[1], g.uniform(-math.pi, math.pi)])
    return np.array(out)


def _brute_force(cfg: Config, sc, poses: np.ndarray) -> set[tuple[int, int]]:
    """(robot, landmark) pairs visible, one shapely relate per pair and obstacle."""
    s = cfg.sensing
    out = set()
    for i, (x, y, th) in enumerate(poses):
        for lid, (lx, ly) in enumerate(sc.landmarks):
            r = math.hypot(lx - x, ly - y)
            if r > s.range:
                continue
            b = wrap_angle(math.atan2(ly - y, lx - x) - th)
            if s.fov is not None and abs(b) > s.fov / 2:
                continue
            if s.line_of_sight and r > 0:
                seg = shapely.LineString([(x, y), (lx, ly)])
                # Blocked iff the open segment meets an obstacle's interior.
                if any(shapely.relate_pattern(seg, p, "T********") for p in sc.obstacles):
                    continue
            out.add((i, lid))
    return out


@pytest.mark.parametrize(
    "over",
    [
        {},
        {"sensing.fov": 1.5, "run.seed": 1},
        {"sensing.line_of_sight": False, "run.seed": 2},
        {"world.obstacles": 12, "world.obstacle_edge_mean": 3.0, "sensing.range": 9.0,
         "run.seed": 3},
        {"world.obstacles": 0, "sensing.fov": 2 * math.pi, "run.seed": 4},
    ],
)
def test_visibility_equals_brute_force(over):
    cfg = Config().with_overrides({"robots.count": 40, "robots.start_distance_max": 20.0,
                                   **over})
    sc = make_scenario(cfg)
    sensor = Sensor(cfg, sc)
    poses = _free_poses(sc, 40, seed=cfg.run.seed)
    r, lid, br = sensor.visible(poses)
    got = set(zip(r.tolist(), lid.tolist(), strict=True))
    want = _brute_force(cfg, sc, poses)
    assert got == want
    assert len(got) > 40  # the case is not vacuous
    if sc.obstacles and cfg.sensing.line_of_sight:
        # Line of sight removed something that range and fov alone would keep.
        nolos = Sensor(cfg.with_overrides({"sensing.line_of_sight": False}), sc)
        assert len(nolos.visible(poses)[0]) > len(got)


def _square_scenario(cfg: Config):
    """The default scenario with its obstacles replaced by one 2 m square at (10, 10)."""
    sc = make_scenario(cfg)
    box = shapely.box(10.0, 10.0, 12.0, 12.0)
    corners = np.array(box.exterior.coords[:-1])
    lm = np.vstack([sc.landmarks[:4], corners])
    kinds = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.int8)
    return dataclasses.replace(
        sc, obstacles=(box,), obstacle_corners=(corners,), landmarks=lm,
        landmark_kinds=kinds, landmark_obstacle=np.array([-1] * 4 + [0] * 4),
    )


def test_obstacle_corner_visible_from_outside_and_blocked_through_the_obstacle():
    cfg = Config().with_overrides({"sensing.range": 30.0})
    sc = _square_scenario(cfg)
    sensor = Sensor(cfg, sc)
    # Corner (12, 12) is landmark id 6 (shapely.box runs (12,10) (12,12) (10,12) (10,10)).
    cid = int(np.flatnonzero(np.all(sc.landmarks == [12.0, 12.0], axis=1))[0])
    cases = {
        (14.0, 14.0): True,  # in the corner's outside quadrant
        (14.0, 11.0): True,  # beside the east face: the ray touches only the corner
        (8.0, 12.0): True,  # along the north edge: grazing the boundary is no block
        (12.0, 16.0): True,  # along the east edge's extension
        (8.0, 8.0): False,  # diagonally opposite: through the interior
        (8.0, 11.0): False,  # west of the square: through the interior
        (11.0, 9.0): False,  # south: through the interior
    }
    poses = np.array([[x, y, 0.0] for x, y in cases])
    r, lid, _ = sensor.visible(poses)
    seen = {int(i) for i, l_ in zip(r, lid, strict=True) if l_ == cid}
    for i, ((x, y), vis) in enumerate(cases.items()):
        assert (i in seen) == vis, f"robot at ({x}, {y}) sees corner: {i in seen}"
    # Each robot outside the square sees at least one of its corners.
    owners = {int(i) for i, l_ in zip(r, lid, strict=True) if l_ >= 4}
    assert owners == set(range(len(cases)))


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5), st.floats(-5, 5),
    st.integers(0, 3), st.booleans(),
)
def test_line_of_sight_matches_exact_relate(ax, ay, bx, by, corner, to_corner):
    # A triangle with irrational-ish corners; segments sometimes end at its corners.
    tri = shapely.Polygon([(0.3, -1.1), (1.7, 0.4), (-0.9, 1.3)])
    los = LineOfSight([tri])
    if to_corner:
        bx, by = tri.exterior.coords[corner % 3]
    a = np.array([[ax, ay]])
    b = np.array([[bx, by]])
    if shapely.contains_xy(tri, ax, ay) or (not to_corner and shapely.contains_xy(tri, bx, by)):
        return  # ends inside an obstacle never happen in the world
    if ax == bx and ay == by:
        return
    exact = shapely.relate_pattern(shapely.LineString([(ax, ay), (bx, by)]), tri, "T********")
    depth = 0.0
    if exact:
        inside = shapely.intersection(shapely.LineString([(ax, ay), (bx, by)]), tri)
        depth = inside.length
    if depth > 1e-5 or not exact:
        assert bool(los.blocked(a, b)[0]) == bool(exact)


def _noise_run(cfg: Config, steps: int):
    """Errors of noisy vs noise-free measurements and odometry along a trajectory."""
    sc = make_scenario(cfg)
    motion = MotionModel(cfg, sc)
    noisy = Sensor(cfg, sc)
    clean = Sensor(cfg, sc)  # same seed: same order, noise drawn but not added
    poses = np.array(sc.starts, dtype=float)
    db, dr, odo = [], [], []
    for _ in range(steps):
        zn, idn = noisy.measure(poses)
        zc, idc = clean.measure(poses, noise=False)
        for a, b, ia, ib in zip(zn, zc, idn, idc, strict=True):
            np.testing.assert_array_equal(ia, ib)
            db.append(wrap_angle(a[:, 0] - b[:, 0]))
            dr.append(a[:, 1] - b[:, 1])
        new = motion.step(poses)
        true = np.array([[0.3, -0.02, 0.1]] * len(poses))
        for o, t in zip(noisy.odometry(true), true, strict=True):
            odo.append([o.dx - t[0], o.dy - t[1], wrap_angle(o.dtheta - t[2])])
            assert o.sigma_xy == cfg.motion.odometry_sigma_xy
        poses = new
    return np.concatenate(db), np.concatenate(dr), np.array(odo)


def test_noise_matches_configured_sigmas():
    cfg = Config().with_overrides({
        "robots.count": 20, "robots.start_distance_max": 20.0, "sensing.range": 8.0,
        "sensing.sigma_range": 0.07, "sensing.sigma_bearing": 0.03,
        "motion.odometry_sigma_xy": 0.04, "motion.odometry_sigma_theta": 0.015,
    })
    db, dr, odo = _noise_run(cfg, 100)
    n = len(db)
    assert n > 5000
    for err, sigma in ((db, 0.03), (dr, 0.07)):
        assert abs(err.std() / sigma - 1) < 0.05
        assert abs(err.mean()) < 4 * sigma / math.sqrt(n)
    assert len(odo) == 2000
    for col, sigma in ((0, 0.04), (1, 0.04), (2, 0.015)):
        assert abs(odo[:, col].std() / sigma - 1) < 0.08
        assert abs(odo[:, col].mean()) < 4 * sigma / math.sqrt(len(odo))


def test_measurements_are_bearing_range_in_body_frame():
    cfg = Config().with_overrides({"sensing.fov": 2.0, "robots.count": 30,
                                   "robots.start_distance_max": 20.0})
    sc = make_scenario(cfg)
    sensor = Sensor(cfg, sc)
    poses = _free_poses(sc, 30, seed=7)
    z, ids = sensor.measure(poses, noise=False)
    total = 0
    for (x, y, th), zi, ii in zip(poses, z, ids, strict=True):
        assert zi.shape == (len(ii), 2) and zi.dtype == np.float64 and ii.dtype == np.int64
        lm = sc.landmarks[ii]
        # Reconstruct the landmark from the body-frame bearing and range.
        rec = np.column_stack([x + zi[:, 1] * np.cos(th + zi[:, 0]),
                               y + zi[:, 1] * np.sin(th + zi[:, 0])])
        np.testing.assert_allclose(rec, lm, atol=1e-9)
        assert np.all(np.abs(zi[:, 0]) <= 1.0 + 1e-12)  # inside the 2 rad field of view
        assert np.all(zi[:, 1] <= cfg.sensing.range)
        total += len(ii)
    assert total > 30
    # Landmarks in range but outside the field of view exist (the check is not vacuous).
    wide = Sensor(cfg.with_overrides({"sensing.fov": None}), sc)
    assert len(wide.visible(poses)[0]) > total
    zn, _ = sensor.measure(poses)
    assert all(np.all((zi[:, 0] > -math.pi) & (zi[:, 0] <= math.pi)) for zi in zn)


def test_order_is_shuffled_and_seeded():
    cfg = Config().with_overrides({"robots.count": 10, "sensing.range": 10.0})
    sc = make_scenario(cfg)
    poses = np.array(sc.starts)
    a = Sensor(cfg, sc).measure(poses)
    b = Sensor(cfg, sc).measure(poses)
    for x, y in zip(a[0] + a[1], b[0] + b[1], strict=True):
        np.testing.assert_array_equal(x, y)
    unsorted = sum(int(np.any(np.diff(ids) < 0)) for ids in a[1])
    assert unsorted >= 5  # sorted ids would leak identity through order
    c = Sensor(cfg.with_overrides({"run.seed": 1}), sc).measure(poses)
    assert any(not np.array_equal(x, y) for x, y in zip(a[1], c[1], strict=True))
    assert any(len(x) and not np.array_equal(x, y) for x, y in zip(a[0], c[0], strict=True))


def test_no_landmarks_in_range_gives_empty_arrays():
    cfg = Config().with_overrides({"sensing.range": 1e-3, "robots.count": 3})
    sc = make_scenario(cfg)
    z, ids = Sensor(cfg, sc).measure(np.array(sc.starts))
    assert all(zi.shape == (0, 2) for zi in z) and all(ii.shape == (0,) for ii in ids)


def test_per_axis_odometry_noise_and_turn_errors():
    """motion.odometry_sigma_y sets dy's std apart from dx's, and the message says so;
    odometry_turn_scale / turn_bias shift the reported turn by (scale - 1) x true + bias
    (drawn noise unchanged), unmodelled: the sigmas stay the configured ones."""
    cfg = Config().with_overrides({
        "robots.count": 20, "motion.odometry_sigma_xy": 0.04, "motion.odometry_sigma_y": 0.01,
        "motion.odometry_sigma_theta": 0.015,
    })
    _, _, odo = _noise_run(cfg, 100)
    for col, sigma in ((0, 0.04), (1, 0.01), (2, 0.015)):
        assert abs(odo[:, col].std() / sigma - 1) < 0.08
    sc = make_scenario(cfg)
    true = np.array([[0.3, -0.02, 0.1]] * cfg.robots.count)
    plain = Sensor(cfg, sc).odometry(true)
    assert plain[0].sigmas() == (0.04, 0.01, 0.015)
    biased = Sensor(cfg.with_overrides({"motion.odometry_turn_scale": 1.1,
                                        "motion.odometry_turn_bias": 0.002}), sc).odometry(true)
    for a, b in zip(plain, biased, strict=True):
        assert b.dtheta - a.dtheta == pytest.approx(0.1 * 0.1 + 0.002, abs=1e-12)
        assert (b.dx, b.dy, b.sigmas()) == (a.dx, a.dy, a.sigmas())


def test_frames_report_each_landmark_at_most_once_per_frame():
    """sensing.frames / frame_detection: every report is of a landmark in view, each frame
    reports a landmark at most once, a landmark is reported by about frames x detection of
    the frames, each report with its own noise of the configured sigmas; one frame that
    always detects is exactly the plain sweep (same numbers, frames None)."""
    cfg = Config().with_overrides({"robots.count": 20, "robots.start_distance_max": 20.0,
                                   "sensing.range": 8.0, "sensing.frames": 3,
                                   "sensing.frame_detection": 0.5})
    sc = make_scenario(cfg)
    sensor = Sensor(cfg, sc)
    poses = _free_poses(sc, 20, seed=3)
    truth_pairs = _brute_force(cfg, sc, poses)
    _, l_idx, br = sensor.visible(poses)
    reports = 0
    errs = []
    for _ in range(30):
        z, ids, frames = sensor.measure_frames(poses)
        for i, (zi, ii, fi) in enumerate(zip(z, ids, frames, strict=True)):
            assert all((i, int(lid)) in truth_pairs for lid in ii)
            for f in np.unique(fi).tolist():
                assert np.unique(ii[fi == f]).size == int((fi == f).sum())
            assert fi.min(initial=0) >= 0 and fi.max(initial=0) < 3
            q = poses[i]
            d = sc.landmarks[ii] - q[:2]
            errs.append(wrap_angle(zi[:, 0] - (np.arctan2(d[:, 1], d[:, 0]) - q[2])))
            reports += ii.size
    errs = np.concatenate(errs)
    visible = len(truth_pairs)
    assert abs(reports / (30 * visible) / 1.5 - 1) < 0.05  # 3 frames x 0.5
    assert abs(errs.std() / cfg.sensing.sigma_bearing - 1) < 0.05
    assert errs.size == reports
    one = cfg.with_overrides({"sensing.frames": 1, "sensing.frame_detection": 1.0})
    za, ia = Sensor(one, sc).measure(poses)
    zb, ib, fb = Sensor(one, sc).measure_frames(poses)
    assert fb is None
    for a, b in zip(za + ia, zb + ib, strict=True):
        np.testing.assert_array_equal(a, b)


def test_step_detection_falls_off_with_range_and_comes_in_runs():
    """sensing.detection_probability / detection_range_50 / width: the fraction of (robot,
    landmark in view, step) triples reported by some frame, per range bin over 400 steps
    of 20 robots, equals detection_probability / (1 + exp((r - r50) / w)) times the chance
    that a detectable landmark is reported by one of the 2 frames (within 4 binomial
    standard errors in every bin with 300+ exposures); among those reported, both frames
    report it with frame_detection / (2 - frame_detection) (runs: independent frames at the
    same overall rate would give far fewer doubles); and the thinning only removes: with
    the same seed, every (frame, landmark) reported is one frame_detection alone reports."""
    over = {"robots.count": 20, "robots.start_distance_max": 20.0, "sensing.range": 9.0,
            "sensing.frames": 2, "sensing.frame_detection": 0.45}
    cfg = Config().with_overrides({**over, "sensing.detection_probability": 0.5,
                                   "sensing.detection_range_50": 5.0,
                                   "sensing.detection_range_width": 0.8})
    sc = make_scenario(cfg)
    sensor = Sensor(cfg, sc)
    poses = _free_poses(sc, 20, seed=5)
    r_idx, l_idx, br = sensor.visible(poses)
    key = {(int(r), int(lm)): float(d) for r, lm, d in zip(r_idx, l_idx, br[:, 1], strict=True)}
    edges = np.arange(0.0, 9.01, 1.0)
    seen = np.zeros(len(edges) - 1)
    doubles = singles_or_more = 0
    steps = 400
    for _ in range(steps):
        _, ids, frames = sensor.measure_frames(poses)
        for i, ii in enumerate(ids):
            uniq, counts = np.unique(ii, return_counts=True)
            seen += np.histogram([key[(i, int(u))] for u in uniq], edges)[0]
            doubles += int((counts == 2).sum())
            singles_or_more += uniq.size
    exposure = np.histogram(list(key.values()), edges)[0] * steps
    mid = 0.5 * (edges[:-1] + edges[1:])
    either = 1 - (1 - 0.45) ** 2
    assert (exposure >= 300).sum() >= 5  # the falloff is checked across its range
    for b in np.nonzero(exposure >= 300)[0]:
        # The bin's mean of the falloff over its exposures (not at the bin's centre).
        rs = np.array([d for d in key.values() if edges[b] <= d < edges[b + 1]])
        p = either * float(np.mean(sensor.detectable(rs)))
        se = math.sqrt(p * (1 - p) / exposure[b])
        assert abs(seen[b] / exposure[b] - p) < 4 * se + 1e-9, (mid[b], seen[b] / exposure[b], p)
    assert abs(doubles / singles_or_more - 0.45 / (2 - 0.45)) < 0.02
    # The thinning has its own random streams: it removes reports, it never moves one.
    plain = Config().with_overrides(over)
    thin_sensor, plain_sensor = Sensor(cfg, sc), Sensor(plain, sc)
    removed = 0
    for _ in range(20):
        _, ti, tf = thin_sensor.measure_frames(poses)
        _, pi, pf = plain_sensor.measure_frames(poses)
        for a_ids, a_fr, b_ids, b_fr in zip(ti, tf, pi, pf, strict=True):
            thin_set = set(zip(a_fr.tolist(), a_ids.tolist(), strict=True))
            plain_set = set(zip(b_fr.tolist(), b_ids.tolist(), strict=True))
            assert thin_set <= plain_set
            removed += len(plain_set - thin_set)
    assert removed > 0


@pytest.mark.parametrize("frames", [1, 2])
def test_range_noise_grows_with_range_as_configured(frames):
    """sensing.sigma_range_per_m: the range errors of measurements at true range r, per 1 m
    band, have the std sqrt(sigma_range^2 + (k r)^2) at the band's mean range (within 6 %),
    and the bearing noise is unchanged; with one frame and with two."""
    cfg = Config().with_overrides({
        "robots.count": 20, "robots.start_distance_max": 20.0, "sensing.range": 8.0,
        "sensing.sigma_range": 0.03, "sensing.sigma_range_per_m": 0.04,
        "sensing.frames": frames, "sensing.frame_detection": 1.0 if frames == 1 else 0.7,
    })
    sc = make_scenario(cfg)
    sensor = Sensor(cfg, sc)
    poses = _free_poses(sc, 20, seed=7)
    lm = np.asarray(sc.landmarks)
    dr, true_r, db = [], [], []
    for _ in range(150):
        z, ids, _ = sensor.measure_frames(poses)
        for i, (zi, ii) in enumerate(zip(z, ids, strict=True)):
            d = lm[ii] - poses[i, :2]
            r = np.hypot(d[:, 0], d[:, 1])
            dr.append(zi[:, 1] - r)
            true_r.append(r)
            db.append(wrap_angle(zi[:, 0] - (np.arctan2(d[:, 1], d[:, 0]) - poses[i, 2])))
    dr, true_r, db = map(np.concatenate, (dr, true_r, db))
    checked = 0
    for lo in range(0, 8):
        s = (true_r >= lo) & (true_r < lo + 1)
        if s.sum() < 500:
            continue
        checked += 1
        want = math.sqrt(np.mean(0.03 ** 2 + (0.04 * true_r[s]) ** 2))
        assert abs(dr[s].std() / want - 1) < 0.06, (lo, dr[s].std(), want)
    assert checked >= 5  # from near to far, where the model's two terms each dominate
    assert abs(db.std() / cfg.sensing.sigma_bearing - 1) < 0.05
