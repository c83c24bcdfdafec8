"""Bad launch configs: each gives a one-line error naming the file and the key, and
``ddfsim scenario BAD.yaml --out d`` exits with code 2 before writing anything."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from common import config as cfgmod
from ddfsim.cli import EXIT_CONFIG, main
from world_server.scenario import make_scenario

ROOT = Path(__file__).resolve().parents[1]

# (yaml text, key the message must name, extra text the message must hold, caught where)
BAD = {
    "outvote_of_one_robot": (
        "association: {match_cluster_radius: 0.6}\nneighborhood: {outvote: 1}\n",
        "neighborhood.outvote", ">= 2", "load",
    ),
    "outvote_without_clusters": (
        "neighborhood: {outvote: 2}\n", "neighborhood.outvote", "match_cluster_radius", "load",
    ),
    "negative_outvote_centroid": (
        "association: {match_cluster_radius: 0.6}\nneighborhood: {outvote: 2, "
        "outvote_centroid: -0.1}\n", "neighborhood.outvote_centroid", ">= 0", "load",
    ),
    "outvote_centroid_without_outvote": (
        "neighborhood: {outvote_centroid: 0.0}\n", "neighborhood.outvote_centroid",
        "needs neighborhood.outvote", "load",
    ),
    "zero_match_cluster_radius": (
        "association: {match_cluster_radius: 0}\n", "association.match_cluster_radius", "> 0",
        "load",
    ),
    "negative_match_cluster_tolerance": (
        "association: {match_cluster_tolerance: -0.1}\n",
        "association.match_cluster_tolerance", "> 0", "load",
    ),
    "zero_reassociate_every": (
        "agent: {reassociate_every: 0}\n", "agent.reassociate_every", ">= 1", "load",
    ),
    "reassociate_with_condense_lag": (
        "agent: {reassociate_every: 50, condense_lag: 20}\n", "agent.reassociate_every",
        "condense_lag", "load",
    ),
    "zero_reassociate_min_detections": (
        "agent: {reassociate_min_detections: 0}\n", "agent.reassociate_min_detections", ">= 1",
        "load",
    ),
    "zero_reassociate_radius": (
        "agent: {reassociate_radius: 0}\n", "agent.reassociate_radius", "> 0", "load",
    ),
    "negative_track_shift": (
        "association: {track_shift: -0.1}\n", "association.track_shift", ">= 0", "load",
    ),
    "zero_match_max_chi2": (
        "association: {match_max_chi2: 0}\n", "association.match_max_chi2", "> 0", "load",
    ),
    "negative_obstacles": ("world: {obstacles: -1}\n", "world.obstacles", "be in [0, ", "load"),
    "negative_landmarks": ("world: {landmarks: -5}\n", "world.landmarks", "be in [0, ", "load"),
    "negative_robots": ("robots: {count: -3}\n", "robots.count", "must be in [1, ", "load"),
    "zero_sensing_range": ("sensing: {range: 0}\n", "sensing.range", "> 0", "load"),
    "negative_comms_range": ("comms: {range: -2.5}\n", "comms.range", "> 0", "load"),
    "landmarks_over_capacity": (
        "world: {size: 5.0, landmarks: 500, min_landmark_separation: 1.0}\n",
        "world.landmarks", "cannot be placed", "load",
    ),
    "landmarks_not_placeable": (
        # Under the packing bound, beyond what random placement reaches.
        "world: {size: 10.0, obstacles: 0, landmarks: 100, placement_tries: 300}\n",
        "world.landmarks", "placed", "scenario",
    ),
    "robots_over_capacity": (
        "robots: {count: 1000, start_distance_min: 2.0, start_distance_max: 10.0}\n",
        "robots.count", "cannot start", "load",
    ),
    "robots_not_placeable": (
        "robots: {count: 40, start_distance_min: 1.0, start_distance_max: 3.0}\n"
        "world: {placement_tries: 300}\n",
        "robots.count", "placed", "scenario",
    ),
    "unknown_key": ("world: {landmark: 5}\n", "world.landmark", "did you mean 'landmarks'",
                    "load"),
    "unknown_section": ("sensign: {range: 5}\n", "sensign", "did you mean 'sensing'", "load"),
    "wrong_type": ("sensing: {range: far}\n", "sensing.range", "expected a number", "load"),
    "negative_centralized_every": (
        "run: {centralized_every: -1}\n", "run.centralized_every", ">= 0", "load",
    ),
    "relocalize_after_zero": (
        "agent: {relocalize_after: 0}\n", "agent.relocalize_after", ">= 1", "load"
    ),
    "relocalize_min_span_zero": (
        "agent: {relocalize_min_span: 0}\n", "agent.relocalize_min_span", "> 0", "load"
    ),
    "joint_compatibility_not_bool": (
        "agent: {joint_compatibility: 3}\n", "agent.joint_compatibility", "bool", "load"
    ),
    "relocalize_window_zero": (
        "agent: {relocalize_window: 0}\n", "agent.relocalize_window", ">= 1", "load"
    ),
    "match_min_quality_zero": (
        "association: {match_min_quality: 0}\n", "association.match_min_quality", ">= 1",
        "load",
    ),
    "negative_match_conflict_radius": (
        "association: {match_conflict_radius: -0.1}\n", "association.match_conflict_radius",
        ">= 0", "load",
    ),
    "negative_match_min_side": (
        "association: {match_min_side: -1}\n", "association.match_min_side", ">= 0", "load"
    ),
    "zero_range_sigma_per_m": (
        "agent: {range_sigma_per_m: 0}\n", "agent.range_sigma_per_m", "> 0", "load"
    ),
    "negative_association_max_range": (
        "agent: {association_max_range: -1.0}\n", "agent.association_max_range", "> 0",
        "load",
    ),
}


def _write(tmp_path: Path, name: str) -> Path:
    path = tmp_path / f"{name}.yaml"
    path.write_text(BAD[name][0])
    return path


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_config_one_line_error_names_file_and_key(tmp_path, name):
    _, key, extra, where = BAD[name]
    path = _write(tmp_path, name)
    with pytest.raises(cfgmod.ConfigError) as info:
        cfg = cfgmod.load(path)
        assert where == "scenario", "load accepted a config it should reject"
        make_scenario(cfg, source=str(path))
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(str(path)), msg
    assert key in msg and extra in msg, msg


@pytest.mark.parametrize("name", sorted(BAD))
def test_cli_scenario_exits_2_on_bad_config(tmp_path, capsys, name):
    _, key, _, _ = BAD[name]
    path = _write(tmp_path, name)
    out = tmp_path / "out"
    assert main(["scenario", str(path), "--out", str(out)]) == EXIT_CONFIG
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(path) in err[0] and key in err[0]
    assert not (out / "scenario.png").exists()


def test_bad_set_override_exits_2(tmp_path, capsys):
    path = tmp_path / "ok.yaml"
    path.write_text("robots: {count: 2}\n")
    rc = main(["scenario", str(path), "--out", str(tmp_path / "o"), "--set",
               "sensing.rnage=3"])
    assert rc == EXIT_CONFIG
    err = capsys.readouterr().err
    assert "sensing.rnage" in err and "did you mean 'range'" in err


@pytest.mark.parametrize(
    ("over", "key"),
    [({"neighborhood.kk": 3}, "neighborhood.kk"), ({"neighborhood.k": 0}, "neighborhood.k")],
)
def test_set_override_error_names_set_not_only_the_file(tmp_path, over, key):
    # The file is valid; the override is not: the message must say it came from --set.
    path = tmp_path / "ok.yaml"
    path.write_text("robots: {count: 2}\n")
    with pytest.raises(cfgmod.ConfigError) as info:
        cfgmod.load(path, over)
    msg = str(info.value)
    assert msg.startswith(f"{path} --set: ") and key in msg and "\n" not in msg, msg


def test_bad_seed_names_seed_not_set(tmp_path, capsys):
    path = tmp_path / "ok.yaml"
    path.write_text("robots: {count: 2}\n")
    assert main(["scenario", str(path), "--out", str(tmp_path / "o"), "--seed", "-1"]) == 2
    err = capsys.readouterr().err.strip()
    assert f"{path} --seed: run.seed" in err and "--set" not in err, err


def test_python_m_ddfsim_scenario_exit_code_2(tmp_path):
    path = _write(tmp_path, "unknown_key")
    proc = subprocess.run(
        [sys.executable, "-m", "ddfsim", "scenario", str(path), "--out", str(tmp_path / "d")],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "world.landmark" in lines[0]
