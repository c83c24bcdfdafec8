"""The Rerun recording (common/viz.py) and ``ddfsim view``.

A synthetic run (below: robots circling their starts, maps fused by truth id, so every
entity has content) checks the sink entity by entity without gtsam or agents; a real tiny
run (3 robots, 15 steps, ``run_memory`` with the sink) checks the wiring end to end. Both
recordings are read back with ``rerun.chunk.RrdReader`` and checked by ``rerun rrd verify``.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
from dataclasses import dataclass
from types import SimpleNamespace

import numpy as np
import pytest
import rerun.chunk as rc

from common.messages import (
    SCHEMA_VERSION,
    Array,
    Metrics,
    NeighborhoodLandmark,
    NeighborhoodMap,
    StepReport,
)
from common.viz import (
    RECORDING_FILE,
    AgentDebugStream,
    RerunSink,
    covariance_ellipses,
    se2_apply,
    se2_compose,
    viewer_reachable,
)
from world_server.recorder import METRIC_COLUMNS
from world_server.scoring import RobotScore

# --- a synthetic run ---------------------------------------------------------------------
# Robots circle their starts and "map" every landmark within range, in their own start
# frame with a little noise; each neighborhood fuses the robot's own landmarks with those of
# up to K-1 linked robots by truth id (local id = truth id), so correspondences are right by
# construction. Robot 1 is unaligned at step 0 (alignment "none").


@dataclass
class FakeStep:
    step: int
    poses: np.ndarray
    links: np.ndarray
    measurements: tuple
    truth_ids: tuple


def synthetic_scenario(
    size: float = 20.0, n_robots: int = 3, seed: int = 0, radius: float | None = 6.0
):
    """A square area with two obstacles, corner and free landmarks, robots near the middle."""
    g = np.random.default_rng(seed)
    obstacles = (
        np.array([[5.0, 5.0], [8.0, 5.0], [8.0, 7.0], [5.0, 7.0]]),
        np.array([[12.0, 12.0], [15.0, 12.5], [13.0, 15.0]]),
    )
    lm = np.vstack([[0, 0], [size, 0], [size, size], [0, size], *obstacles,
                    g.uniform(1, size - 1, (20, 2))])
    starts = np.column_stack([g.uniform(6, 14, (n_robots, 2)), g.uniform(-3, 3, n_robots)])
    return SimpleNamespace(size=size, obstacle_corners=obstacles, landmarks=lm, starts=starts,
                           exploration_radius=radius)


def _to_frame(start: np.ndarray, xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(start[2]), np.sin(start[2])
    d = xy - start[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], axis=1)


def synthetic_steps(scen, n_steps: int, k: int = 3, sensing_range: float = 6.0, seed: int = 0):
    """Yield (ws, reports, scores, rows) per step, the arguments of Sink.record_step."""
    g = np.random.default_rng(seed)
    n = len(scen.starts)
    starts = np.asarray(scen.starts)
    lm = np.asarray(scen.landmarks)
    seen: list[set[int]] = [set() for _ in range(n)]
    for step in range(n_steps):
        ang = 0.15 * step + np.arange(n)
        poses = np.column_stack([starts[:, 0] + 3 * np.cos(ang) - 3 * np.cos(np.arange(n)),
                                 starts[:, 1] + 3 * np.sin(ang) - 3 * np.sin(np.arange(n)),
                                 ang + np.pi / 2])
        d = np.linalg.norm(poses[:, None, :2] - poses[None, :, :2], axis=2)
        links = np.array([(i, j) for i in range(n) for j in range(i + 1, n) if d[i, j] < 8.0],
                         dtype=np.int64).reshape(-1, 2)
        meas, tids = [], []
        for r in range(n):
            dl = lm - poses[r, :2]
            rng = np.linalg.norm(dl, axis=1)
            sel = np.flatnonzero(rng < sensing_range)
            seen[r] |= set(sel.tolist())
            bearing = np.arctan2(dl[sel, 1], dl[sel, 0]) - poses[r, 2]
            meas.append(np.column_stack([bearing, rng[sel]]))
            tids.append(sel.astype(np.int64))
        ws = FakeStep(step, poses, links, tuple(meas), tuple(tids))
        reports, scores, rows = {}, {}, []
        local = {}
        for r in range(n):
            ids = np.array(sorted(seen[r]), dtype=np.int64)
            xy = _to_frame(starts[r], lm[ids]) + g.normal(0, 0.05, (len(ids), 2))
            local[r] = (ids, xy)
        for r in range(n):
            contacts = sorted({int(b) for a, b in links if a == r} | {int(a) for a, b in links
                                                                      if b == r})[: k - 1]
            members: dict[int, list] = {}
            for j in [r, *contacts]:
                for t in local[j][0].tolist():
                    members.setdefault(t, []).append((j, t))  # local id = truth id here
            nb = []
            for t, mem in sorted(members.items()):
                xy = _to_frame(starts[r], lm[t : t + 1])[0] + g.normal(0, 0.03, 2)
                nb.append(NeighborhoodLandmark(members=mem, xy=tuple(xy),
                                               cov=(0.01, 0.002, 0.002, 0.02)))
            ids, xy = local[r]
            transforms = []
            for j in contacts:
                # Pose of j's frame in r's frame.
                rel = _to_frame(starts[r], starts[j : j + 1, :2])[0]
                transforms.append((j, float(rel[0]), float(rel[1]),
                                   float(starts[j, 2] - starts[r, 2]), 0.0))
            own_pose = _to_frame(starts[r], poses[r : r + 1, :2])[0]
            m = Metrics(local_landmarks=len(ids), neighborhood_robots=1 + len(contacts),
                        neighborhood_landmarks=len(nb),
                        correspondences=sum(len(x) - 1 for x in members.values()),
                        neighborhood_time_s=0.001 * (1 + len(nb)), cache_size=len(contacts))
            reports[r] = StepReport(
                v=SCHEMA_VERSION, robot=r, step=step, metrics=m,
                associations=Array.of(tids[r], "<i8"), local_ids=Array.of(ids, "<i8"),
                local_xy=Array.of(xy.reshape(-1, 2)), neighborhood=NeighborhoodMap.of(nb),
                transforms=transforms,
                pose=(float(own_pose[0]), float(own_pose[1]),
                      float(poses[r, 2] - starts[r, 2])),
            )
            scores[r] = RobotScore(rmse_local_m=0.05, rmse_neighborhood_m=0.03,
                                   nees_neighborhood=2.1, transform=tuple(starts[r]),
                                   alignment="rigid_fit" if step > 0 or r != 1 else "none")
            row = {c: "" for c in METRIC_COLUMNS}
            row.update(step=step, robot=r, local_landmarks=m.local_landmarks,
                       neighborhood_robots=m.neighborhood_robots,
                       neighborhood_landmarks=m.neighborhood_landmarks,
                       correspondences=m.correspondences, neighborhood_iterations=3,
                       neighborhood_time_s=f"{m.neighborhood_time_s:.6f}", local_time_s="0.001",
                       condense_time_s="0.0005", bytes_in=1000 * len(contacts),
                       messages_in=len(contacts), cache_size=len(contacts),
                       rmse_local_m="0.05", rmse_neighborhood_m=f"{0.03 + 0.001 * step:.6f}",
                       nees_neighborhood="2.1",
                       rmse_centralized_m="0.02" if step % 5 == 0 else "")
            rows.append([row[c] for c in METRIC_COLUMNS])
        yield ws, reports, scores, rows


def synthetic_summary() -> dict:
    return {"robots": 3, "steps": 10, "landmark_rmse_m": {"local": 0.05, "neighborhood": 0.03}}


# --- reading a recording back ------------------------------------------------------------


def read_recording(path) -> dict[str, dict]:
    """Entity path (no leading /) -> {static, steps, components} of the recording store."""
    out: dict[str, dict] = {}
    reader = rc.RrdReader(path)
    for ch in reader.store().stream():
        e = out.setdefault(ch.entity_path.lstrip("/"),
                           {"static": False, "steps": set(), "components": set()})
        e["static"] |= ch.is_static
        rb = ch.to_record_batch()
        e["components"] |= {n for n in rb.schema.names if ":" in n}
        if "step" in rb.schema.names:
            e["steps"] |= {int(s) for s in rb.column("step").to_pylist() if s is not None}
    return out


def rrd_verify(path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "rerun", "rrd", "verify", str(path)],
                          capture_output=True, text=True, timeout=120)


def expected_entities(n_robots: int) -> list[str]:
    names = ["world/bounds", "world/obstacles", "world/landmarks", "network/links",
             "metrics/rmse_centralized_m", "summary"]
    for r in range(n_robots):
        names += [f"world/robots/{r}", f"world/robots/{r}/trail",
                  f"world/robots/{r}/measurements", f"robots/{r}/local_map",
                  f"robots/{r}/neighborhood", f"robots/{r}/neighborhood/covariance",
                  f"robots/{r}/correspondences", f"metrics/rmse_neighborhood_m/{r}",
                  f"metrics/rmse_local_m/{r}", f"metrics/neighborhood_time_s/{r}",
                  f"metrics/neighborhood_landmarks/{r}", f"metrics/correspondences/{r}",
                  f"metrics/bytes_in/{r}"]
    return names


# --- tests -------------------------------------------------------------------------------


def test_synthetic_recording_has_every_entity(tmp_path):
    scen = synthetic_scenario(n_robots=3)
    n_steps = 12
    sink = RerunSink(tmp_path, None, columns=METRIC_COLUMNS, scenario=scen)
    for args in synthetic_steps(scen, n_steps):
        sink.record_step(*args)
    sink.finish(synthetic_summary())
    path = tmp_path / RECORDING_FILE
    assert path.exists()
    assert rrd_verify(path).returncode == 0
    rec = read_recording(path)
    missing = [e for e in expected_entities(3) if e not in rec]
    assert not missing, missing
    for e in ("world/bounds", "world/obstacles", "world/landmarks", "summary"):
        assert rec[e]["static"], e
    assert rec["world/obstacles"]["components"] >= {"LineStrips2D:strips"}
    assert rec["world/landmarks"]["components"] >= {"Points2D:positions"}
    assert rec["world/robots/0"]["components"] >= {"Points2D:positions", "Arrows2D:vectors"}
    # Truth styles (colour, size, label) are static; the positions come every step.
    assert rec["world/robots/0"]["static"]
    assert rec["world/robots/0"]["components"] >= {"Points2D:colors", "Points2D:labels",
                                                   "Arrows2D:colors"}
    assert rec["world/robots/0/trail"]["components"] >= {"LineStrips2D:strips",
                                                         "LineStrips2D:colors"}
    # The step timeline spans the run.
    assert rec["world/robots/0"]["steps"] == set(range(n_steps))
    assert rec["network/links"]["steps"] == set(range(n_steps))
    assert "LineStrips2D:strips" in rec["robots/0/correspondences"]["components"]
    assert "LineStrips2D:strips" in rec["robots/2/neighborhood/covariance"]["components"]
    assert "Scalars:scalars" in rec["metrics/rmse_neighborhood_m/1"]["components"]
    assert rec["metrics/rmse_neighborhood_m/1"]["steps"] == set(range(n_steps))
    # The centralized RMSE is sparse (every 5 steps here): only its defined points.
    assert rec["metrics/rmse_centralized_m"]["steps"] == {0, 5, 10}
    # Robot 1 was not aligned at step 0: its estimates start at step 1.
    assert min(rec["robots/1/local_map"]["steps"]) == 1
    # Static series styling, and a default blueprint in the file.
    assert "SeriesLines:names" in rec["metrics/neighborhood_time_s/0"]["components"]
    assert rc.RrdReader(path).blueprints()


def _store_rows(path) -> list[tuple]:
    """Every (entity, step, static, component, value) of a recording, sorted; the
    recording's own properties (name, start time) left out."""
    rows = []
    for ch in rc.RrdReader(path).store().stream():
        if ch.entity_path.startswith("/__properties"):
            continue
        rb = ch.to_record_batch()
        steps = (rb.column("step").to_pylist() if "step" in rb.schema.names
                 else [-1] * rb.num_rows)
        for name in (n for n in rb.schema.names if ":" in n):
            for i, v in enumerate(rb.column(name).to_pylist()):
                if v is not None:
                    rows.append((ch.entity_path, steps[i], ch.is_static, name, repr(v)))
    return sorted(rows)


class _LogEachRow:
    """The oracle of the row buffer: every row logged at once, one ``log`` call each."""

    def __init__(self, sink: RerunSink) -> None:
        self.sink, self.steps = sink, 0

    def at(self, step: int) -> None:
        pass  # record_step has set the time

    def add(self, entity: str, archetype: type, **fields) -> None:
        self.sink.rec.log(entity, archetype.from_fields(**fields))

    def flush(self, rec) -> None:
        pass


@pytest.mark.parametrize("n_steps", [4, 12])
def test_rows_sent_as_columns_equal_one_log_call_per_row(tmp_path, n_steps):
    """The buffered estimate and truth rows (several steps per send_columns call, robot 1
    cleared at step 0) give the recording that logging each row at its step gives; with
    4 rows a column of 4 colours is not read as one RGBA colour."""
    scen = synthetic_scenario(n_robots=3)
    dumps = []
    for name, direct in (("columns", False), ("log", True)):
        sink = RerunSink(tmp_path / name, None, columns=METRIC_COLUMNS, scenario=scen,
                         recording_id="same")
        for args in synthetic_steps(scen, n_steps):
            if direct and not isinstance(sink._rows, _LogEachRow):
                sink._start(len(args[0].poses))
                sink._rows = _LogEachRow(sink)
            sink.record_step(*args)
        sink.finish(synthetic_summary())
        dumps.append(_store_rows(tmp_path / name / RECORDING_FILE))
    assert len(dumps[0]) > 100 * n_steps
    assert dumps[0] == dumps[1]


def test_estimates_are_drawn_through_the_scoring_alignment(tmp_path):
    """Local maps land on the true landmarks after RobotScore.transform (frame -> world)."""
    scen = synthetic_scenario(n_robots=2)
    steps = list(synthetic_steps(scen, 3))
    ws, reports, scores, _ = steps[-1]
    for r, rep in reports.items():
        world = se2_apply(scores[r].transform, rep.local_xy.numpy())
        truth = scen.landmarks[rep.local_ids.numpy()]
        assert np.abs(world - truth).max() < 0.3


def test_covariance_ellipses_are_two_sigma_contours():
    rng = np.random.default_rng(1)
    a = rng.normal(size=(5, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 0.01 * np.eye(2)
    centers = rng.normal(size=(5, 2))
    theta = 0.7
    pts = covariance_ellipses(centers, covs.reshape(5, 4), rotation=theta, k=2.0, n=16)
    assert pts.shape == (5, 17, 2)
    rot = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    for c, p, cov in zip(centers, pts, covs, strict=True):
        cw = rot @ cov @ rot.T
        d = p - c
        maha = np.einsum("ti,ij,tj->t", d, np.linalg.inv(cw), d)
        np.testing.assert_allclose(maha, 4.0, rtol=1e-9)
        np.testing.assert_allclose(p[0], p[-1])  # closed


def test_se2_helpers():
    t = (1.0, 2.0, math.pi / 2)
    np.testing.assert_allclose(se2_apply(t, [[1.0, 0.0]]), [[1.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(se2_compose(t, (1.0, 0.0, math.pi / 2)), (1.0, 3.0, math.pi),
                               atol=1e-12)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_connect_without_viewer_falls_back_to_the_file(tmp_path):
    url = f"rerun+http://127.0.0.1:{_free_port()}/proxy"
    assert not viewer_reachable(url)
    scen = synthetic_scenario(n_robots=2)
    sink = RerunSink(tmp_path, None, columns=METRIC_COLUMNS, scenario=scen, viewer="connect",
                     url=url)
    for args in synthetic_steps(scen, 3):
        sink.record_step(*args)
    sink.finish({})
    assert rrd_verify(tmp_path / RECORDING_FILE).returncode == 0


def test_agent_debug_stream(tmp_path):
    scen = synthetic_scenario(n_robots=3)
    path = tmp_path / "agent0.rrd"
    dbg = AgentDebugStream(None, 0, save=path)
    for ws, reports, _, _ in synthetic_steps(scen, 6):
        rep = reports[0]
        cache = {}
        for j, *_ in rep.transforms:
            rj = reports[j]
            cache[j] = {"version": ws.step - 1, "landmark_ids": rj.local_ids.numpy(),
                        "lin_point": rj.local_xy.numpy()}
        cache[0] = {"version": ws.step, "landmarks": len(rep.local_ids.numpy())}
        dbg.log_agent(ws.step, rep, cache)
    dbg.close()
    assert rrd_verify(path).returncode == 0
    rec = read_recording(path)
    for e in ("agents/0/pose", "agents/0/trajectory", "agents/0/local_map",
              "agents/0/neighborhood/landmarks", "agents/0/neighborhood/covariance",
              "agents/0/neighborhood/correspondences", "agents/0/cache",
              "agents/0/metrics/neighborhood_time_s"):
        assert e in rec, e
    assert rec["agents/0/local_map"]["steps"] == set(range(6))
    frames = [e for e in rec if e.startswith("agents/0/neighborhood/frames/")]
    versions = [e for e in rec if e.startswith("agents/0/cache/version/")]
    assert frames and versions
    assert "LineStrips2D:strips" in rec["agents/0/neighborhood/correspondences"]["components"]


def test_view_missing_recording(tmp_path, capsys):
    from ddfsim.cli import main

    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "no recording at" in err and RECORDING_FILE in err
    assert main(["view", str(tmp_path / "nope")]) == 2
    (tmp_path / RECORDING_FILE).write_bytes(b"")
    assert main(["view", str(tmp_path), "--print"]) == 0
    out = capsys.readouterr().out
    assert "-m rerun" in out and str(tmp_path / RECORDING_FILE) in out


def test_real_tiny_run_recording(tmp_path):
    """3 robots, 15 steps through run_memory with the sink: every entity, verify passes."""
    pytest.importorskip("robot_agent.agent", reason="robot agents not implemented yet")
    from common import config as cfgmod
    from ddfsim.runner import run_memory
    from world_server.scenario import make_scenario

    cfg = cfgmod.load(None, {"robots.count": 3, "run.steps": 15})
    sink = RerunSink(tmp_path, cfg, columns=METRIC_COLUMNS, scenario=make_scenario(cfg))
    summary = run_memory(cfg, tmp_path, sinks=[sink])
    path = tmp_path / RECORDING_FILE
    assert rrd_verify(path).returncode == 0
    rec = read_recording(path)
    missing = [e for e in expected_entities(3) if e not in rec]
    assert not missing, missing
    assert rec["world/robots/0"]["steps"] == set(range(15))
    assert rec["metrics/neighborhood_time_s/0"]["steps"] == set(range(15))
    assert summary["steps"] == 15
    # Real content, not only clears: every robot's maps; fused landmarks somewhere.
    for r in range(3):
        assert "Points2D:positions" in rec[f"robots/{r}/local_map"]["components"]
        assert "Points2D:positions" in rec[f"robots/{r}/neighborhood"]["components"]
        assert "LineStrips2D:strips" in rec[f"robots/{r}/neighborhood/covariance"]["components"]
    assert any("LineStrips2D:strips" in rec[f"robots/{r}/correspondences"]["components"]
               for r in range(3))
