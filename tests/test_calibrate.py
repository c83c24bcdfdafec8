"""``ddfsim calibrate mrclam``: bad input refused in one line, and on run 6 (skipped when the
dataset is absent, as tests/test_mrclam.py) the noise measurement reproduces the
calibration launch_configs/mrclam.yaml holds, and the centralized check solves what the
replay delivers."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from common import config as cfgmod
from ddfsim.cli import main
from world_server.mrclam import load_run
from world_server.replay import ReplayWorld

DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"

needs_data = pytest.mark.skipif(
    not (DATA / "Barcodes.dat").is_file(),
    reason=f"MRCLAM run 6 not found at {DATA} (the dataset is not committed; put the run "
    f"folder there to run these tests)",
)


def _refused(capsys, argv: list[str]) -> str:
    """Run ``ddfsim calibrate ARGV``: exit code 2, nothing on stdout, one line on stderr
    (returned)."""
    assert main(["calibrate", *argv]) == 2
    out, err = capsys.readouterr()
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    return lines[0]


def test_bad_dataset_folder_is_one_line_naming_it(tmp_path, capsys):
    missing = tmp_path / "no_such_run"
    line = _refused(capsys, ["mrclam", str(missing)])
    assert str(missing) in line and "not a dataset folder" in line
    line = _refused(capsys, ["mrclam", str(tmp_path)])  # a folder, but no robot files
    assert str(tmp_path) in line and "RobotN_Groundtruth.dat" in line
    afile = tmp_path / "Barcodes.dat"
    afile.write_text("1 5\n")
    line = _refused(capsys, ["mrclam", str(afile), "--centralized"])
    assert str(afile) in line


@pytest.mark.parametrize(("argv", "flag"), [
    (["--prior", "one"], "--prior needs --centralized"),
    (["--steps", "10"], "--steps needs --centralized"),
    (["--centralized", "--dt", "0.4"], "--dt is for the noise measurement"),
    (["--centralized", "--turn-scale", "0.9"], "--turn-scale is for the noise measurement"),
    (["--dt", "0"], "--dt 0.0: must be > 0 s"),
    (["--lag", "-0.1"], "--lag -0.1: must be >= 0 s"),
    (["--centralized", "--steps", "0"], "--steps 0: must be >= 1"),
    (["--centralized", "--huber", "-1"], "--huber -1.0: must be >= 0"),
])
def test_bad_flags_are_refused_before_the_dataset_is_read(tmp_path, capsys, argv, flag):
    # The folder does not exist: the flag, checked first, is what the line names.
    line = _refused(capsys, ["mrclam", str(tmp_path / "absent"), *argv])
    assert flag in line and "absent" not in line


def test_bad_config_of_the_centralized_check_names_the_key(tmp_path, capsys):
    line = _refused(capsys, ["mrclam", str(tmp_path), "--centralized", "--set",
                             "sensing.sigma_range=-1"])
    assert "sensing.sigma_range" in line and "config error" in line


def _number(text: str, pattern: str) -> float:
    m = re.search(pattern, text)
    assert m, f"{pattern!r} not in the output:\n{text}"
    return float(m.group(1))


@needs_data
def test_noise_measurement_reproduces_the_mrclam_calibration(capsys):
    """At mrclam.yaml's 0.4 s steps and 0.17 s lag, with its turn calibration applied, the
    command prints the values the config holds: the turn fit, the odometry sigmas per axis
    (the larger of forward and lateral for xy) and the compensated bearing std."""
    cfg = cfgmod.load("mrclam.yaml")
    rp = cfg.replay
    assert main(["calibrate", "mrclam", str(DATA), "--dt", str(rp.dt), "--lag",
                 str(rp.odometry_lag), "--turn-scale", str(rp.turn_scale), "--turn-bias",
                 str(rp.turn_rate_bias)]) == 0
    out = capsys.readouterr().out
    assert "odometry actuation lag: 0.17 s (given)" in out
    assert _number(out, r"replay\.turn_scale ([0-9.]+)") == pytest.approx(rp.turn_scale,
                                                                        abs=1e-4)
    assert _number(out, r"replay\.turn_rate_bias ([-+0-9.]+) rad/s") == pytest.approx(
        rp.turn_rate_bias, abs=1e-5)
    at_lag = out.split(f"lag {rp.odometry_lag:.2f} s:\n", 1)[1]
    dx = _number(at_lag, r"dx forward +n= *\d+ +mean=\S+ +std=([0-9.]+)")
    dy = _number(at_lag, r"dy left +n= *\d+ +mean=\S+ +std=([0-9.]+)")
    dth = _number(at_lag, r"dtheta +n= *\d+ +mean=\S+ +std=([0-9.]+)")
    assert max(dx, dy) == pytest.approx(cfg.motion.odometry_sigma_xy, abs=1e-4)
    assert dth == pytest.approx(cfg.motion.odometry_sigma_theta, abs=5e-4)
    compensated = out.split("replay.compensate: true", 1)[1]
    bearing = _number(compensated, r"without gross outliers: bearing std=([0-9.]+) rad")
    assert bearing == pytest.approx(cfg.sensing.sigma_bearing, abs=5e-4)


@needs_data
def test_lag_fit_at_the_native_step_is_the_configs(capsys):
    """Fitted at the dataset's 0.2 s steps (the command's default), the actuation lag is
    mrclam.yaml's replay.odometry_lag, and it lowers the heading error std per step."""
    assert main(["calibrate", "mrclam", str(DATA)]) == 0
    out = capsys.readouterr().out
    lag = cfgmod.load("mrclam.yaml").replay.odometry_lag
    assert f"odometry actuation lag: {lag:.2f} s (fitted)" in out
    pattern = r"dtheta +n= *\d+ +mean=\S+ +std=([0-9.]+)"
    no_lag = _number(out.split("lag 0.00 s:\n", 1)[1], pattern)
    lagged = _number(out.split(f"lag {lag:.2f} s:\n", 1)[1], pattern)
    assert lagged < 0.7 * no_lag


@needs_data
def test_centralized_check_solves_what_the_replay_delivers(capsys):
    from world_server.mrclam_calibration import HUBER_K, centralized_solve

    steps = 100
    cfg = cfgmod.load("mrclam.yaml", {"run.steps": steps})
    data = load_run(DATA)
    res = centralized_solve(cfg, data, "one", HUBER_K, steps)
    world = ReplayWorld(cfg, data)
    delivered = sum(int(np.sum(det.step < steps)) for det in world.detections)
    assert res.detections == delivered
    # A prior per robot, an odometry factor per robot and later step, one per detection.
    assert res.factors == world.robots * steps + delivered
    assert res.landmarks == len({int(t) for det in world.detections
                                 for t in det.truth[det.step < steps]})
    assert res.error_final < 0.1 * res.error_initial
    assert res.landmark_rmse_fit_m < 0.5 * res.initial_landmark_rmse_fit_m
    # The command prints the same solve.
    assert main(["calibrate", "mrclam", str(DATA), "--centralized", "--steps", str(steps),
                 "--prior", "one"]) == 0
    out = capsys.readouterr().out
    assert f"prior one: {res.landmarks} landmarks, {delivered} detections" in out
    assert f"landmark RMSE rigid fit {res.landmark_rmse_fit_m:.4f} m" in out


def test_the_sensor_model_fits_refuse_too_little_data_with_one_line():
    """ddfsim calibrate on a sparse dataset prints one line, not a traceback: the fits
    raise ValueError naming what is missing."""
    import numpy as np
    import pytest

    from world_server.mrclam_calibration import fit_detection_falloff, fit_range_noise

    with pytest.raises(ValueError, match="no detections"):
        fit_range_noise(np.zeros(0), np.zeros(0))
    with pytest.raises(ValueError, match="fewer than 2 range bands"):
        fit_range_noise(np.zeros(10), np.full(10, 2.0))
    edges = np.arange(0.0, 5.01, 0.5)
    with pytest.raises(ValueError, match="fewer than 3 range bins"):
        fit_detection_falloff(edges, np.full(10, 10.0), np.full(10, 3.0))
    # Enough of a known logistic: its parameters come back.
    mid = 0.5 * (edges[:-1] + edges[1:])
    exposure = np.full(10, 1e6)
    p0, r50, width = fit_detection_falloff(edges, exposure,
                                           exposure * 0.4 / (1 + np.exp((mid - 3.0) / 0.5)))
    assert (p0, r50, width) == pytest.approx((0.4, 3.0, 0.5), rel=1e-3)
    r = np.repeat(np.arange(0.25, 8.0, 0.5), 4000)
    rng = np.random.default_rng(0)
    s0, k = fit_range_noise(rng.normal(size=r.size) * np.hypot(0.03, 0.04 * r), r)
    assert (s0, k) == pytest.approx((0.03, 0.04), rel=0.15)
