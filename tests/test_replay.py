"""``ddfsim replay``: UTIAS MRCLAM run 6 through the same agents, end to end.

The dataset is not committed: the tests that need it look for it at
``../shared/data/mrclam6`` relative to the repository and skip, saying where they looked,
when it is absent. Each association mode is replayed once, in full (every step of
``launch_configs/mrclam.yaml``: 1890 steps of 0.4 s x 5 robots, about a minute each here),
by a module-scoped fixture that the tests of that mode share; those runs are what makes
these tests slow.

What is held (DESIGN.md "Real data"; the frames are the robots' own, so every map is
scored after the scorer's rigid 2D fit onto the surveyed landmarks):

- known association (barcodes as truth ids): the centralized reference within 0.08 m and
  the mean neighborhood RMSE within 1.3 x the centralized one;
- unlabeled association (the barcodes hidden): within 2 x the centralized one;
- maps travel: a robot holds, in its neighborhood map, landmarks it has never measured
  (checked at checkpoints during the run: by the end of run 6 every robot has measured
  every landmark itself).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from common import config as cfgmod
from common.config import ConfigError
from common.messages import Odometry
from ddfsim import cli
from ddfsim.cmd_replay import EveryNth, build_world, replay_world
from world_server.trajectory import TrajectoryLog, se2_apply, trajectory_rmse

DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"
HAVE_DATA = (DATA / "Barcodes.dat").is_file()
needs_data = pytest.mark.skipif(
    not HAVE_DATA,
    reason=f"MRCLAM run 6 not found at {DATA} (the dataset is not committed; put the run "
    f"folder there to run these tests)",
)

CHECK_EVERY = 100  # steps between the map-travel checkpoints
NEAR_M = 0.3  # m; a neighborhood landmark this close to a true one "is" that landmark
TRAVEL_STEPS = 100  # steps another robot must have held a landmark before we expect it


class TravelProbe:
    """A recorder sink: at every ``CHECK_EVERY``-th step, which landmarks each robot's
    neighborhood holds (nearest true landmark within ``NEAR_M`` after the robot's scoring
    transform) that the robot itself has never measured.

    ``cases``: list of ``(step, robot, truth id, held)`` for every landmark the robot has
    never measured and some other robot had measured at least ``TRAVEL_STEPS`` earlier.
    """

    def __init__(self, landmarks: np.ndarray, robots: int) -> None:
        self.landmarks = np.asarray(landmarks, float)
        self.first_seen = np.full((robots, len(self.landmarks)), -1, dtype=np.int64)
        self.cases: list[tuple[int, int, int, bool]] = []

    def record_step(self, ws, reports, scores, rows) -> None:
        k = int(ws.step)
        for r, ids in enumerate(ws.truth_ids):
            for t in np.unique(np.asarray(ids, dtype=np.int64)).tolist():
                if self.first_seen[r, t] < 0:
                    self.first_seen[r, t] = k
        if k % CHECK_EVERY or k == 0:
            return
        for r, rep in sorted(reports.items()):
            sc = scores.get(r)
            if sc is None or sc.alignment == "none" or not rep.neighborhood:
                continue
            xy = se2_apply(sc.transform, rep.neighborhood.xy.numpy())
            d = np.linalg.norm(xy[:, None, :] - self.landmarks[None], axis=-1)
            nearest = d.argmin(axis=1)
            held = {int(t) for t, dm in zip(nearest, d.min(axis=1), strict=True) if dm <= NEAR_M}
            others = np.delete(self.first_seen, r, axis=0)
            for t in range(len(self.landmarks)):
                if self.first_seen[r, t] >= 0:
                    continue
                seen = others[:, t][others[:, t] >= 0]
                if seen.size and k - seen.min() >= TRAVEL_STEPS:
                    self.cases.append((k, r, t, t in held))

    def finish(self, summary) -> None:
        pass


def _replay(mode: str, tmp_path_factory):
    if not HAVE_DATA:
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    cfg = cfgmod.load("mrclam.yaml", {"association.mode": mode})
    out = tmp_path_factory.mktemp(f"replay_{mode}")
    cfg, world = build_world("mrclam", cfg, DATA)
    probe = TravelProbe(world.scenario.landmarks, cfg.robots.count)
    # The recording is written but drawn every 25th step: drawing costs ~5 ms per robot
    # and step, 20 s of each run at the command's default (every 2nd step).
    summary = replay_world("mrclam", DATA, cfg, world, out, sinks=[probe], rerun_every=25)
    return summary, out, probe


@pytest.fixture(scope="module")
def known(tmp_path_factory):
    """The full replay with known association (the barcodes given to the agents)."""
    return _replay("known", tmp_path_factory)


@pytest.fixture(scope="module")
def unlabeled(tmp_path_factory):
    """The full replay with unlabeled association (the barcodes hidden)."""
    return _replay("unlabeled", tmp_path_factory)


# --- the full replays (slow) ---------------------------------------------------------------


# Each full replay is one xdist group, so one worker runs it once for all its tests (and
# tests/conftest.py starts the groups first: they are the suite's longest).
on_known = pytest.mark.xdist_group("mrclam_known")
on_unlabeled = pytest.mark.xdist_group("mrclam_unlabeled")


@needs_data
@pytest.mark.slow
@on_known
def test_replay_completes_with_every_output(known):
    summary, out, _ = known
    for name in ("config.yaml", "summary.json", "metrics.csv", "final_estimates.json",
                 "recording.rrd"):
        assert (out / name).is_file(), name
    on_disk = json.loads((out / "summary.json").read_text())
    # run.steps: null, every step of the dataset: run 6 at replay.dt is 1890 steps.
    assert cfgmod.load("mrclam.yaml").run.steps is None
    steps = 1890
    assert on_disk["steps"] == on_disk["dataset"]["steps_available"] == steps
    assert on_disk["robots"] == 5
    assert on_disk["mode"] == "memory" and on_disk["dead_robots"] == []
    # Frames are the robots' own: every map is scored after a rigid fit.
    assert on_disk["alignment"] == "rigid_fit"
    assert on_disk["dataset"]["kind"] == "mrclam"
    assert on_disk["dataset"]["kept_detections"] > 10_000
    assert math.isfinite(on_disk["trajectory_rmse_m"])
    assert set(on_disk["trajectory_rmse_m_per_robot"]) == {str(r) for r in range(5)}
    assert (out / "metrics.csv").read_text().count("\n") == 1 + steps * 5
    final = json.loads((out / "final_estimates.json").read_text())
    assert all(r["alignment"] == "rigid_fit" for r in final["robots"].values())


@needs_data
@pytest.mark.slow
@on_known
def test_known_association_accuracy(known):
    summary, _, _ = known
    rm = summary["landmark_rmse_m"]
    assert rm["centralized"] <= 0.08, rm
    assert rm["neighborhood"] <= 1.3 * rm["centralized"], rm
    assert summary["correspondences"]["precision"] == 1.0


@needs_data
@pytest.mark.slow
@on_unlabeled
def test_unlabeled_association_accuracy(unlabeled):
    """With mrclam.yaml's agents (relocalization, re-association every 100 steps dropping
    rarely seen members, cluster-by-cluster member pairs, outvoted copies kept as their
    centroids, chained neighbours) the neighborhood is within 2 x the centralized RMSE: it
    reaches 0.035 m against 0.033 m, 1.05 x (docs/experiments.md; what each of those
    settings contributes is in docs/decisions.md, "Fusion")."""
    summary, _, _ = unlabeled
    rm = summary["landmark_rmse_m"]
    assert rm["centralized"] <= 0.08, rm
    assert rm["neighborhood"] <= 2.0 * rm["centralized"], rm


@needs_data
@pytest.mark.slow
@pytest.mark.parametrize("mode", [pytest.param("known", marks=on_known), pytest.param(
    "unlabeled", marks=[on_unlabeled, pytest.mark.xfail(strict=True,
    reason="unlabeled: 1 of 94 (checkpoint, robot, landmark it never measured) held within "
    "0.3 m (robot 3); no unlabeled map matches another before step 640 (every neighborhood is "
    "the own map alone until then), robot 0's not before step 970, robot 3's not before 1330")])])
def test_landmarks_a_robot_never_saw_reach_its_map(mode, request):
    """Robots 0 and 3 first measure landmarks 0-7 140 to 540 s into the run: before that,
    the robots that did map them must have put them in their neighborhood maps."""
    summary, out, probe = request.getfixturevalue(mode)
    assert probe.cases, "no robot lacked a landmark another robot had mapped"
    held = [c for c in probe.cases if c[3]]
    robots = {c[1] for c in held}
    print(f"{mode}: {len(held)} of {len(probe.cases)} (checkpoint, robot, landmark never "
          f"measured by it) held within {NEAR_M} m, robots {sorted(robots)}")
    assert len(robots) >= 2, probe.cases
    assert len(held) >= 0.5 * len(probe.cases), (len(held), len(probe.cases))


# --- fast: the command line and the trajectory error ----------------------------------------


def test_trajectory_rmse_aligns_through_the_frame():
    th = 0.3
    tf = (2.0, -1.0, th)
    own = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    world = se2_apply(tf, own)
    assert trajectory_rmse(own, world, tf) == pytest.approx(0.0, abs=1e-12)
    assert trajectory_rmse(own, world + [0.3, 0.4], tf) == pytest.approx(0.5)
    # Steps a robot did not report are skipped.
    est = np.vstack([own, [np.nan, np.nan]])
    assert trajectory_rmse(est, np.vstack([world, [0, 0]]), tf) == pytest.approx(0.0, abs=1e-12)


def test_trajectory_log_summary():
    from types import SimpleNamespace as NS

    log = TrajectoryLog()
    for k in range(3):
        ws = NS(step=k, poses=np.array([[k, 0.0, 0.0], [0.0, k, 0.0]]))
        reports = {0: NS(pose=(k + 0.1, 0.0, 0.0)), 1: NS(pose=None)}
        scores = {0: NS(alignment="rigid_fit", transform=(0.0, 0.0, 0.0)),
                  1: NS(alignment="none", transform=(0.0, 0.0, 0.0))}
        log.record_step(ws, reports, scores)
    s = log.summary()
    assert s["trajectory_rmse_m"] == pytest.approx(0.1)
    assert s["trajectory_rmse_m_per_robot"] == {"0": pytest.approx(0.1)}
    # Fitted itself, the trajectory's constant 0.1 m offset is gone.
    assert s["trajectory_rmse_fit_m"] == pytest.approx(0.0, abs=1e-9)
    summary = {"trajectory_rmse_m": 1.0}
    log.finish(summary)
    assert summary == {"trajectory_rmse_m": 1.0}  # the recorder's own number wins


def test_every_nth_sink_forwards_the_last_step():
    from types import SimpleNamespace as NS

    seen = []
    inner = NS(record_step=lambda ws, *a: seen.append(ws.step), finish=lambda s: None)
    sink = EveryNth(inner, 5, last_step=12)
    for k in range(13):
        sink.record_step(NS(step=k), {}, {}, [])
    assert seen == [0, 5, 10, 12]


def _main(argv, capsys):
    code = cli.main(argv)
    return code, capsys.readouterr().err


def test_missing_dataset_is_exit_2_naming_the_folder(tmp_path, capsys):
    code, err = _main(["replay", "mrclam", str(tmp_path / "nope"), "--out",
                       str(tmp_path / "o")], capsys)
    assert code == 2
    assert str(tmp_path / "nope") in err and len(err.strip().splitlines()) == 1


def test_malformed_dataset_file_is_exit_2_naming_it(tmp_path, capsys):
    if not HAVE_DATA:
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    import shutil

    d = tmp_path / "run"
    shutil.copytree(DATA, d, ignore=shutil.ignore_patterns("README*"))
    (d / "Robot3_Odometry.dat").write_text("# header\n1.0 oops 0.1\n")
    code, err = _main(["replay", "mrclam", str(d), "--out", str(tmp_path / "o")], capsys)
    assert code == 2
    assert "Robot3_Odometry.dat" in err and len(err.strip().splitlines()) == 1


@pytest.mark.slow
@needs_data
@pytest.mark.parametrize("association", ["known", "unlabeled"])
def test_pool_mode_replay_equals_memory_mode(tmp_path, association):
    """``ddfsim replay --mode pool``: router, world (``--replay mrclam PATH``) and two agent
    processes over Zenoh give byte-identical estimates to memory mode, and the replay's
    summary entries (trajectory error, dataset) are there."""
    import subprocess
    import sys

    common = ["replay", "mrclam", str(DATA), "--steps", "40", "--quiet",
              "--set", f"association.mode={association}"]
    mem, pool = tmp_path / "memory", tmp_path / "pool"
    assert cli.main([*common, "--out", str(mem), "--rerun-every", "2"]) == 0
    res = subprocess.run([sys.executable, "-m", "ddfsim", *common, "--mode", "pool",
                          "--out", str(pool)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert (pool / "final_estimates.json").read_bytes() == (
        mem / "final_estimates.json").read_bytes()
    sm, sp = (json.loads((d / "summary.json").read_text()) for d in (mem, pool))
    assert sp["mode"] == "pool" and sp["landmark_rmse_m"] == sm["landmark_rmse_m"]
    assert sp["trajectory_rmse_m"] == sm["trajectory_rmse_m"]
    assert sp["dataset"]["dropped_detections"] == sm["dataset"]["dropped_detections"]
    assert [p["role"] for p in sp["processes"]] == ["router", "world", "pool 0-2", "pool 3-4"]
    assert "trajectory RMSE (online)" in res.stdout


def test_bad_steps_is_exit_2(tmp_path, capsys):
    code, err = _main(["replay", "mrclam", str(tmp_path), "--steps", "many"], capsys)
    assert code == 2 and "--steps" in err


@needs_data
def test_short_replay_from_the_command_line(tmp_path, capsys):
    """A few seconds of run 6 through ``ddfsim replay``: every output, both association
    modes accepted, the replay's summary entries present."""
    out = tmp_path / "run"
    code = cli.main(["replay", "mrclam", str(DATA), "--steps", "60", "--out", str(out),
                     "--quiet", "--set", "association.mode=known", "--rerun-every", "10"])
    text = capsys.readouterr().out
    assert code == 0
    assert "trajectory RMSE (online)" in text and "landmark RMSE centralized" in text
    for name in ("config.yaml", "summary.json", "metrics.csv", "final_estimates.json",
                 "recording.rrd"):
        assert (out / name).is_file(), name
    s = json.loads((out / "summary.json").read_text())
    assert s["steps"] == 60 and s["association"] == "known"
    assert s["dataset"]["steps_available"] == 1890  # run 6 at 0.4 s
    assert s["trajectory_rmse_m"] is not None and s["cpu_s"] > 0
    assert cfgmod.load(out / "config.yaml").association.mode == "known"


def test_replay_length_defaults_to_the_dataset(tmp_path):
    """mrclam.yaml's ``run.steps: null`` is every step of the dataset given, not run 6's
    count: a copy of run 6 whose files end 300 s in replays to its own end; a simulation
    refuses a null step count with one line naming the key."""
    if not HAVE_DATA:
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    from ddfsim.cli import require_steps
    from ddfsim.cmd_replay import load_replay_config

    short = tmp_path / "run6_short"
    short.mkdir()
    from world_server.mrclam import load_run

    t0 = load_run(DATA).span()[0]
    for p in DATA.iterdir():
        if not p.name.startswith("Robot"):
            (short / p.name).write_text(p.read_text())
            continue
        keep = [ln for ln in p.read_text().splitlines()
                if ln.startswith("#") or not ln.strip() or float(ln.split()[0]) < t0 + 300.0]
        (short / p.name).write_text("\n".join(keep) + "\n")
    args = argparse.Namespace(set=[], seed=None, steps=None, config=None)
    cfg = load_replay_config(args)
    assert cfg.run.steps is None
    full_cfg, full = build_world("mrclam", cfg, DATA)
    short_cfg, part = build_world("mrclam", cfg, short)
    assert full_cfg.run.steps == full.steps_available == 1890
    assert short_cfg.run.steps == part.steps_available <= 751  # 300 s at 0.4 s
    sim = argparse.Namespace(config="mrclam.yaml", set=[], seed=None, steps=None)
    with pytest.raises(ConfigError, match="run.steps: null"):
        require_steps(sim, cfg)


def test_steps_all_resolves_against_the_dataset(monkeypatch):
    """``--steps all`` sets run.steps to every step the dataset has at replay.dt."""
    if not HAVE_DATA:
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    from ddfsim.cmd_replay import load_replay_config

    args = argparse.Namespace(set=["replay.dt=0.2", "motion.dt=0.2"], seed=None,
                              steps="all", config=None)
    cfg, world = build_world("mrclam", load_replay_config(args), DATA, all_steps=True)
    assert cfg.run.steps == world.steps_available == 3780
    assert isinstance(world.step().odometry[0], type(None))
    assert isinstance(world.step().odometry[0], Odometry)
