"""The MRCLAM parser and the replay world, on the real run 6 files.

The dataset is not committed: these tests look for it at ``../shared/data/mrclam6``
relative to the repository and skip, saying where they looked, when it is absent. The
folder is parsed once per module (about 0.3 s) and shared; malformed-file tests build tiny
folders of their own and always run.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from common import config as cfgmod
from common.config import ConfigError
from common.messages import StepInput, decode, encode
from world_server.mrclam import UNKNOWN, DatasetError, load_run
from world_server.replay import (
    DeadReckoning,
    ReplayWorld,
    compose_relative,
    interpolate_poses,
)
from world_server.scenario import wrap_angle
from world_server.world import World, WorldStep

DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"
T0 = 1248444000.0  # s; run 6's times are given below relative to this

needs_data = pytest.mark.skipif(
    not (DATA / "Barcodes.dat").is_file(),
    reason=f"MRCLAM run 6 not found at {DATA} (the dataset is not committed; put the run "
    f"folder there to run these tests)",
)


@pytest.fixture(scope="module")
def run():
    if not (DATA / "Barcodes.dat").is_file():
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    return load_run(DATA)


def _cfg(**over):
    # These tests replay at 0.2 s steps, the dataset's native rhythm, which their numbers
    # are for; mrclam.yaml replays at 0.4 s for run time (docs/experiments.md, "How
    # mrclam.yaml is set").
    base = {"sensing.range": 10.0, "run.steps": 0, "replay.dt": 0.2, "motion.dt": 0.2}
    base.update(over)
    return cfgmod.load("mrclam.yaml", base)


@pytest.fixture(scope="module")
def world(run):
    return ReplayWorld(_cfg(), run)


@pytest.fixture(scope="module")
def steps(run):
    """Every step of the mrclam.yaml replay (about 2 s)."""
    w = ReplayWorld(_cfg(), run)
    return w, [w.step() for _ in range(w.steps_available)]


# --- parser ------------------------------------------------------------------------------


@needs_data
def test_record_counts_and_times(run):
    counts = {
        r.robot: (len(r.groundtruth), len(r.odometry), len(r.measurements)) for r in run.robots
    }
    assert counts == {
        1: (49241, 61785, 1942),
        2: (59705, 65005, 4031),
        3: (56977, 61158, 5627),
        4: (61714, 52916, 2399),
        5: (57467, 60567, 5378),
    }
    assert run.robot_count == 5 and run.landmarks.shape == (15, 5)
    t0, t1 = run.span()
    # Robot 4's odometry starts last; robot 1's Vicon track ends first (the known quirk).
    assert t0 - T0 == pytest.approx(191.043, abs=1e-3)
    assert t1 - T0 == pytest.approx(946.976, abs=1e-3)
    r1 = run.robots[0]
    assert r1.odometry[-1, 0] - r1.groundtruth[-1, 0] == pytest.approx(128.1, abs=0.1)
    for r in run.robots:
        for table in (r.groundtruth, r.odometry, r.measurements):
            assert np.all(np.diff(table[:, 0]) >= 0)
            assert not table.flags.writeable


@needs_data
def test_barcode_map(run):
    assert run.barcode_of(1) == 5 and run.barcode_of(5) == 23
    assert run.barcode_of(6) == 63 and run.barcode_of(7) == 81 and run.barcode_of(20) == 25
    assert run.landmark_subjects.tolist() == list(range(6, 21))
    assert run.subject_of([63, 25, 5, 43, 99]).tolist() == [6, 20, 1, UNKNOWN, UNKNOWN]
    assert run.truth_id_of([6, 20, 1, UNKNOWN]).tolist() == [0, 14, -1, -1]
    assert run.landmark_xy[0] == pytest.approx([0.58831396, -4.28264845])


@needs_data
def test_unknown_barcodes_counted(run, world):
    assert run.unknown_barcodes() == {1: {43: 1}, 2: {}, 3: {34: 2}, 4: {50: 3}, 5: {}}
    assert world.dropped["unknown_barcode"] == 6
    # Robots see each other (barcodes 5, 14, 41, 32, 23): dropped and counted.
    assert world.dropped["robot"] > 0 and world.dropped["out_of_range"] == 0
    kept = sum(d.step.size for d in world.detections)
    total = sum(len(r.measurements) for r in run.robots)
    assert kept + sum(world.dropped.values()) == total


@needs_data
def test_repeats_keep_the_detection_nearest_the_step(run, world):
    """replay.repeats: nearest leaves one detection per (robot, step, landmark), the one
    nearest the step's time; every other is counted; ``all`` keeps them."""
    every = ReplayWorld(_cfg(**{"replay.repeats": "all"}), run)
    assert every.dropped["repeat"] == 0
    kept = sum(d.step.size for d in world.detections)
    assert kept + world.dropped["repeat"] == sum(d.step.size for d in every.detections)
    assert world.dropped["repeat"] > 0
    for near, full in zip(world.detections, every.detections, strict=True):
        pairs = np.column_stack([near.step, near.truth])
        assert np.unique(pairs, axis=0).shape[0] == pairs.shape[0]
        # Brute force over the full list: the kept time is the nearest of its group.
        late = np.abs(full.time - every.times[full.step])
        best: dict[tuple[int, int], float] = {}
        for k, t, lat in zip(full.step.tolist(), full.truth.tolist(), late.tolist(),
                             strict=True):
            best[(k, t)] = min(best.get((k, t), np.inf), lat)
        got = np.abs(near.time - world.times[near.step])
        want = np.array([best[(k, t)] for k, t in zip(near.step.tolist(),
                                                       near.truth.tolist(), strict=True)])
        np.testing.assert_array_equal(got, want)
        assert len(best) == near.step.size


def _copy_run(tmp_path: Path) -> Path:
    """A tiny valid run folder: the real small files, robots cut to their first rows."""
    out = tmp_path / "run"
    out.mkdir()
    shutil.copy(DATA / "Barcodes.dat", out)
    shutil.copy(DATA / "Landmark_Groundtruth.dat", out)
    for i in range(1, 6):
        for kind in ("Groundtruth", "Odometry", "Measurement"):
            lines = (DATA / f"Robot{i}_{kind}.dat").read_text().splitlines(keepends=True)
            (out / f"Robot{i}_{kind}.dat").write_text("".join(lines[:2004]))
    return out


@needs_data
def test_malformed_files_raise_one_line_naming_the_file(tmp_path):
    root = _copy_run(tmp_path)
    assert load_run(root).robot_count == 5
    odo = root / "Robot3_Odometry.dat"
    good = odo.read_text()
    cases = {
        "garbage": good + "1248445000.0 \t abc \t 0.1\n",
        "columns": good + "1248445000.0 \t 0.1\n",
        "backwards": good + "1000.0 \t 0.0 \t 0.0\n",
        "nan": good + "1248445000.0 \t nan \t 0.0\n",
        "empty": "# header only\n",
    }
    for name, text in cases.items():
        odo.write_text(text)
        with pytest.raises(DatasetError) as exc:
            load_run(root)
        msg = str(exc.value)
        assert str(odo) in msg and "\n" not in msg, (name, msg)
        assert isinstance(exc.value, ConfigError)
    odo.write_text(good)
    (root / "Robot2_Measurement.dat").unlink()
    with pytest.raises(DatasetError, match="Robot2_Measurement.dat: missing"):
        load_run(root)


def test_missing_folder_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="not a dataset folder"):
        load_run(tmp_path / "nope")
    with pytest.raises(DatasetError, match="no RobotN_Groundtruth.dat"):
        load_run(tmp_path)


def test_duplicate_barcode_rejected(tmp_path):
    (tmp_path / "Robot1_Groundtruth.dat").write_text("1 0 0 0\n")
    (tmp_path / "Barcodes.dat").write_text("# s b\n1 5\n2 5\n")
    with pytest.raises(DatasetError, match="Barcodes.dat: barcode 5 appears twice"):
        load_run(tmp_path)


# --- trajectory math ---------------------------------------------------------------------


def test_dead_reckoning_is_an_exact_arc():
    # 1 m/s, 0.5 rad/s from t=0, a stop at t=2: a circle of radius 2, then standing still.
    dr = DeadReckoning(np.array([[0.0, 1.0, 0.5], [2.0, 0.0, 0.0]]))
    p = dr.pose_at([1.0, 2.0, 5.0])
    assert p[0] == pytest.approx([2 * np.sin(0.5), 2 * (1 - np.cos(0.5)), 0.5])
    assert p[1] == pytest.approx([2 * np.sin(1.0), 2 * (1 - np.cos(1.0)), 1.0])
    assert p[2] == pytest.approx(p[1])
    rel = dr.between([1.0], [2.0])[0]
    assert rel == pytest.approx([2 * np.sin(0.5), 2 * (1 - np.cos(0.5)), 0.5])
    # A lag shifts when records take effect.
    lagged = DeadReckoning(np.array([[0.0, 1.0, 0.0]]), lag=0.5)
    assert lagged.pose_at([1.0])[0] == pytest.approx([0.5, 0.0, 0.0])


def test_turn_calibration_scales_and_biases_the_turn_rate():
    # 1 m/s at 0.5 rad/s, integrated as 0.9 * 0.5 - 0.05 = 0.4 rad/s: a circle of radius 2.5.
    dr = DeadReckoning(np.array([[0.0, 1.0, 0.5]]), turn_scale=0.9, turn_bias=-0.05)
    p = dr.pose_at([1.0])[0]
    assert p == pytest.approx([2.5 * np.sin(0.4), 2.5 * (1 - np.cos(0.4)), 0.4])
    # The defaults integrate the command as it is.
    assert DeadReckoning(np.array([[0.0, 1.0, 0.5]])).pose_at([1.0])[0][2] == 0.5
    # A record commanding no motion gets no bias: standing still, the robot does not turn.
    stop = DeadReckoning(np.array([[0.0, 0.0, 0.0], [2.0, 1.0, 0.0]]), turn_bias=-0.05)
    assert stop.pose_at([2.0])[0] == pytest.approx([0.0, 0.0, 0.0])
    assert stop.pose_at([3.0])[0][2] == pytest.approx(-0.05)


@needs_data
def test_turn_calibration_removes_the_heading_bias(run):
    """mrclam.yaml's replay.turn_scale / turn_rate_bias are the fit ``ddfsim calibrate
    mrclam`` prints (world_server/mrclam_calibration.py), and with them the per-step heading
    error of every robot's odometry against Vicon has no systematic part left (uncalibrated:
    +0.0012 rad per 0.4 s step on average, robot 3 +0.0024: its map bent by over a
    metre)."""
    from world_server.mrclam_calibration import fit_turn, odometry_residuals

    cfg = cfgmod.load("mrclam.yaml", {"run.steps": 0})
    lag = cfg.replay.odometry_lag
    plain = ReplayWorld(cfgmod.load("mrclam.yaml", {
        "run.steps": 0, "replay.turn_scale": 1.0, "replay.turn_rate_bias": 0.0}), run)
    a, bias, before, after = fit_turn(plain, lag)
    assert a == pytest.approx(cfg.replay.turn_scale, abs=1e-4)
    assert bias == pytest.approx(cfg.replay.turn_rate_bias, abs=1e-5)
    assert after < before
    e_plain = odometry_residuals(plain, lag)[0][:, 2]
    e_cal = odometry_residuals(ReplayWorld(cfg, run), lag)[0][:, 2]
    ok_p, ok_c = np.abs(e_plain) < 0.1, np.abs(e_cal) < 0.1
    assert e_plain[ok_p].mean() > 0.001
    assert abs(e_cal[ok_c].mean()) < 0.0002
    # The config's heading sigma is the calibrated per-step std over every step, glitches
    # included.
    assert e_cal.std() == pytest.approx(cfg.motion.odometry_sigma_theta, abs=5e-4)


def test_interpolation_unwraps_heading_and_never_extrapolates():
    track = np.array([[0.0, 0.0, 0.0, 3.1], [1.0, 1.0, 2.0, -3.1]])
    p = interpolate_poses(track, [0.5])[0]
    assert p[:2] == pytest.approx([0.5, 1.0])
    assert abs(wrap_angle(p[2] - np.pi)) < 1e-9
    with pytest.raises(ValueError, match="outside the track"):
        interpolate_poses(track, [1.5])
    assert interpolate_poses(track, [1.5], hold=True)[0] == pytest.approx([1.0, 2.0, -3.1])


# --- replay ------------------------------------------------------------------------------


@needs_data
def test_steps_at_dt_over_the_common_span(run, steps):
    w, wss = steps
    assert w.steps_available == 3780 == len(wss)
    assert np.diff(w.times) == pytest.approx(np.full(3779, 0.2))
    assert w.times[0] == run.span()[0] and w.times[-1] <= run.span()[1]
    assert [ws.step for ws in wss] == list(range(3780))
    assert isinstance(w, World) and all(isinstance(ws, WorldStep) for ws in wss[:3])
    with pytest.raises(IndexError):
        w.step()
    # Truth: the Vicon track at the step times, shifted by the origin.
    k = 1234
    vicon = interpolate_poses(run.robots[2].groundtruth, w.times[k : k + 1])[0]
    assert wss[k].poses[2, :2] == pytest.approx(vicon[:2] - w.origin)
    assert wss[k].poses[2, 2] == pytest.approx(vicon[2])
    assert np.array_equal(w.scenario.starts, wss[0].poses)


@needs_data
def test_scenario_geometry(world):
    s = world.scenario
    assert s.landmarks.shape == (15, 2) and s.starts.shape == (5, 3)
    assert s.obstacles == () and s.tree is None and s.robots == 5
    pts = np.vstack([s.landmarks, world.truth[:, :, :2].reshape(-1, 2)])
    assert pts.min() >= 0.0 and pts.max() <= s.size
    assert s.landmarks[0] == pytest.approx(np.array([0.58831396, -4.28264845]) - world.origin)
    # Run 6's landmarks come in tight clusters: unlabeled association is hard here.
    assert 0.1 < s.min_landmark_separation < 0.3


@needs_data
def test_odometry_matches_vicon_over_short_windows(steps):
    w, wss = steps
    assert all(o is None for o in wss[0].odometry)
    assert wss[1].odometry[0].sigma_xy == w.cfg.motion.odometry_sigma_xy
    win = 5  # 1 s
    trans, rot = [], []
    for i in range(w.robots):
        for k0 in range(0, len(wss) - win, win):
            x = y = th = 0.0
            for k in range(k0 + 1, k0 + win + 1):
                o = wss[k].odometry[i]
                x += np.cos(th) * o.dx - np.sin(th) * o.dy
                y += np.sin(th) * o.dx + np.cos(th) * o.dy
                th += o.dtheta
            true = compose_relative(wss[k0].poses[i], wss[k0 + win].poses[i])[0]
            trans.append(np.hypot(x - true[0], y - true[1]))
            rot.append(abs(wrap_angle(th - true[2])))
    trans, rot = np.asarray(trans), np.asarray(rot)
    # Measured: median 5 mm / 0.008 rad, 99th percentile 3.7 cm / 0.12 rad, max 5 cm.
    assert np.median(trans) < 0.01 and np.percentile(trans, 99) < 0.05 and trans.max() < 0.1
    assert np.median(rot) < 0.02 and np.percentile(rot, 99) < 0.2
    # The same motion through WorldStep.true_motion (Vicon): consistent with the poses.
    assert wss[7].true_motion == pytest.approx(compose_relative(wss[6].poses, wss[7].poses))


@needs_data
def test_measurement_truth_ids_consistent(run, steps):
    w, wss = steps
    lm = np.asarray(w.scenario.landmarks)
    res_b, res_r = [], []
    for i in range(w.robots):
        det = w.detections[i]
        # Each kept detection's truth id maps back, through Barcodes.dat, to the barcode of
        # its row in the file.
        log = run.robots[i]
        barcode = {
            (t, r, b): int(c) for t, c, r, b in log.measurements.tolist()
        }
        for t, (b, r), tid in zip(det.time, det.raw, det.truth, strict=True):
            subject = int(run.landmark_subjects[tid])
            assert barcode[(t, r, b)] == run.barcode_of(subject)
        for ws in wss[::7]:
            z, t = ws.measurements[i], ws.truth_ids[i]
            assert z.shape == (t.size, 2) and t.dtype == np.int64
            assert np.all((t >= 0) & (t < 15))
            d = lm[t] - ws.poses[i, :2]
            res_r.append(z[:, 1] - np.hypot(d[:, 0], d[:, 1]))
            res_b.append(wrap_angle(z[:, 0] - np.arctan2(d[:, 1], d[:, 0]) + ws.poses[i, 2]))
    res_b, res_r = np.concatenate(res_b), np.concatenate(res_r)
    assert res_b.size > 1000
    # Measured: bearing robust std 0.009 rad, range 0.13 m, 0.1 % gross outliers.
    assert np.median(np.abs(res_b)) < 0.02 and np.median(np.abs(res_r)) < 0.15
    assert np.mean(np.abs(res_b) > 0.1) < 0.005
    # Every detection of the whole replay is in exactly one step.
    total = sum(ws.truth_ids[i].size for ws in wss for i in range(w.robots))
    assert total == sum(d.step.size for d in w.detections)


@needs_data
def test_links_symmetric_and_within_range(run):
    w = ReplayWorld(_cfg(**{"comms.range": 3.0}), run)
    seen_some = seen_missing = False
    for _ in range(0, 400):
        ws = w.step()
        lk = ws.links
        assert lk.dtype == np.int64 and lk.shape[1] == 2
        assert np.all(lk[:, 0] < lk[:, 1])
        assert len({tuple(p) for p in lk.tolist()}) == len(lk)
        d = np.linalg.norm(ws.poses[:, None, :2] - ws.poses[None, :, :2], axis=-1)
        expect = {(i, j) for i in range(5) for j in range(i + 1, 5) if d[i, j] <= 3.0}
        assert {tuple(p) for p in lk.tolist()} == expect
        for r in range(5):
            for c in ws.contacts(r):
                assert r in ws.contacts(c)
        seen_some |= len(lk) > 0
        seen_missing |= len(lk) < 10
    assert seen_some and seen_missing


@needs_data
def test_robots_as_contact_adds_sightings(run):
    w = ReplayWorld(_cfg(**{"comms.range": 0.01, "replay.robots_as": "contact"}), run)
    sightings = sum(d.robot_seen.shape[0] for d in w.detections)
    assert sightings > 0
    linked = 0
    for _ in range(w.steps_available):
        ws = w.step()
        linked += len(ws.links)
    assert 0 < linked <= sightings


@needs_data
def test_step_input_in_both_association_modes(world, run):
    w = ReplayWorld(_cfg(), run)
    ws = w.step()
    while max(m.shape[0] for m in ws.measurements) < 2:
        ws = w.step()
    i = int(np.argmax([m.shape[0] for m in ws.measurements]))
    known = w.step_input(ws, i, [], known_association=True, known_start=True)
    blind = w.step_input(ws, i, [], known_association=False, known_start=False)
    for si in (known, blind):
        back = decode(encode(si), StepInput, robot=i)
        assert back.step == ws.step and back.contacts == ws.contacts(i)
        assert np.array_equal(back.measurements.numpy(), ws.measurements[i])
        assert back.sigma_range == w.cfg.sensing.sigma_range
    assert np.array_equal(known.landmark_ids.numpy(), ws.truth_ids[i])
    assert known.start == pytest.approx(list(w.scenario.starts[i]))
    assert blind.landmark_ids is None and blind.start is None


@needs_data
def test_determinism(run):
    a, b = ReplayWorld(_cfg(), run), ReplayWorld(_cfg(), load_run(DATA))
    c = ReplayWorld(_cfg(**{"run.seed": 1}), run)
    for _ in range(300):
        wa, wb, wc = a.step(), b.step(), c.step()
        assert np.array_equal(wa.poses, wb.poses) and np.array_equal(wa.links, wb.links)
        assert wa.odometry == wb.odometry
        for i in range(5):
            assert np.array_equal(wa.measurements[i], wb.measurements[i])
            assert np.array_equal(wa.truth_ids[i], wb.truth_ids[i])
            # Another seed only reorders a step's detections (as the simulated sensor does).
            order = np.lexsort((wc.measurements[i][:, 1], wc.truth_ids[i]))
            ref = np.lexsort((wa.measurements[i][:, 1], wa.truth_ids[i]))
            assert np.array_equal(wc.measurements[i][order], wa.measurements[i][ref])


@needs_data
def test_config_limits(run):
    with pytest.raises(DatasetError, match="run.steps: 5000 steps"):
        ReplayWorld(_cfg(**{"run.steps": 5000}), run)
    with pytest.raises(DatasetError, match="robots.count: 6 robots"):
        ReplayWorld(_cfg(**{"robots.count": 6}), run)
    w = ReplayWorld(_cfg(**{"robots.count": 3}), run)
    ws = w.step()
    assert ws.poses.shape == (3, 3) and len(ws.measurements) == 3
    assert w.scenario.starts.shape == (3, 3)
    with pytest.raises(ConfigError, match="replay.robots_as"):
        _cfg(**{"replay.robots_as": "ignore"})
    with pytest.raises(ConfigError, match="replay.dt"):
        _cfg(**{"replay.dt": 0})


@needs_data
def test_until_odometry_holds_robot_1(run):
    w = ReplayWorld(_cfg(**{"replay.until": "odometry"}), run)
    assert w.steps_available == 4421
    assert w.held[:, 0].sum() > 600 and not w.held[:, 1:].any()
    last = w.held[:, 0].argmax() - 1
    assert np.array_equal(w.truth[-1, 0], w.truth[last + 1, 0])


def test_mrclam_launch_config_loads():
    cfg = cfgmod.load("mrclam.yaml")
    assert cfg.replay.dt == cfg.motion.dt == 0.4
    # Every step of the dataset (null), whatever its length.
    assert cfg.robots.count == 5 and cfg.run.steps is None
    assert cfg.agent.robust_kernel is not None
    assert not cfg.sensing.line_of_sight and not cfg.comms.line_of_sight
