"""Starting over: a robot that comes back without its state (no checkpoint) maps from
scratch in a new frame, gets its own last map back from its neighbours' caches, and takes
it back into its local map (robot_agent/agent.py, robot_agent/cache.py,
LocalSAM.adopt). Oracles: the batch solve of both graphs (gtsam LM and Marginals), the
undisturbed run, and the memory mode's emulation against real processes."""

from __future__ import annotations

import csv
import json

import gtsam
import numpy as np
import pytest
from e2e_util import LIGHT, launcher, memory_run

from common.messages import (
    EMPTY_NEIGHBORHOOD,
    MAX_LANDMARK_ID,
    SCHEMA_VERSION,
    Array,
    CondensedMap,
    MapMessage,
    MessageError,
    Metrics,
    Odometry,
    Outgoing,
    StepReport,
    decode,
    encode,
)
from robot_agent.agent import started_over_first_id
from robot_agent.cache import MapCache
from robot_agent.local_sam import LocalSAM, landmark_key, pose_key
from world_server.scoring import Scorer

# --- LocalSAM.adopt against the batch solve ------------------------------------------


def _bearing_range(pose: np.ndarray, points: np.ndarray, rng, sb: float, sr: float):
    d = points - pose[:2]
    b = np.arctan2(d[:, 1], d[:, 0]) - pose[2]
    b = (b + np.pi) % (2 * np.pi) - np.pi
    return np.column_stack((b + rng.normal(0, sb, len(b)),
                            np.hypot(d[:, 0], d[:, 1]) + rng.normal(0, sr, len(b))))


@pytest.mark.parametrize("seed", range(5))
def test_a_map_taken_back_is_the_batch_solve_of_both_graphs(seed):
    """A robot maps steps 0-4, its condensed map is kept, and it starts over at step 7 (no
    odometry across the gap) with new ids; adopting the old map (landmarks renamed to the
    old ids, frame from a rough guess) gives the landmarks and marginal covariances of one
    batch Levenberg-Marquardt solve of both graphs' factors (no prior on step 7): within
    1 mm and 1 % of the variances (the old map is a linearization)."""
    rng = np.random.default_rng(seed)
    land = rng.uniform([-1, 1], [7, 5], (7, 2))
    poses = np.array([[0.4 * k, -0.5 - 0.1 * k, 0.05 * k] for k in range(12)])
    sb, sr, so, st = 0.01, 0.05, 0.01, 0.005

    def odo(k):
        u = gtsam.Pose2(*poses[k - 1]).between(gtsam.Pose2(*poses[k]))
        return Odometry(dx=u.x() + rng.normal(0, so), dy=u.y() + rng.normal(0, so),
                        dtheta=u.theta() + rng.normal(0, st), sigma_xy=so, sigma_theta=st)

    z = {k: _bearing_range(poses[k], land, rng, sb, sr) for k in range(12)}
    odos = {k: odo(k) for k in range(1, 12)}
    ids = np.arange(len(land))
    old = LocalSAM(0.01, 0.01)
    for k in range(5):
        old.update(k, odos.get(k), z[k], ids, sb, sr)
    prior = old.condense(robot=0, version=4)
    base = started_over_first_id(7)
    new = LocalSAM(0.01, 0.01, first_id=base)
    for k in range(7, 12):
        new.update(k, odos[k] if k > 7 else None, z[k], base + ids, sb, sr)
    assert new.landmark_ids.min() == base
    guess = gtsam.Pose2(*poses[7]).compose(gtsam.Pose2(0.05, -0.03, 0.02))
    batch = gtsam.NonlinearFactorGraph()
    for g in (old.graph, new.graph):
        for i in range(g.size()):
            f = g.at(i)
            if g is new.graph and isinstance(f, gtsam.PriorFactorPose2):
                continue
            if isinstance(f, gtsam.BearingRangeFactor2D) and g is new.graph:
                xk, lk = f.keys()
                m = f.measured()
                f = gtsam.BearingRangeFactor2D(
                    xk, landmark_key(gtsam.Symbol(lk).index() - base), m.bearing(), m.range(),
                    f.noiseModel())
            batch.add(f)
    init = gtsam.Values()
    for k in [*range(5), *range(7, 12)]:
        init.insert(pose_key(k), gtsam.Pose2(*poses[k]))
    for i, p in enumerate(land):
        init.insert(landmark_key(i), gtsam.Point2(*p))
    result = gtsam.LevenbergMarquardtOptimizer(batch, init).optimize()
    marginals = gtsam.Marginals(batch, result)

    new.adopt(prior, guess, {int(base + i): int(i) for i in ids})
    np.testing.assert_array_equal(new.landmark_ids, ids)
    want = np.array([result.atPoint2(landmark_key(i)) for i in ids])
    assert np.abs(new.landmark_xy() - want).max() < 1e-3
    got = new.condense(robot=0, version=11)
    for i in ids:
        ref = marginals.marginalCovariance(landmark_key(int(i)))
        np.testing.assert_allclose(got.covariance_blocks[i], ref, rtol=0.01,
                                   atol=0.01 * float(np.diag(ref).max()))
    # It maps on: the next step extends the adopted graph in the old frame.
    new.update(12, odos[11], z[11], ids, sb, sr)
    assert new.last_step == 12 and new.next_landmark_id() > base


def test_a_rebuild_after_a_take_back_keeps_the_landmarks_only_the_old_map_holds():
    """A re-association rebuilds the graph from the detections since starting over; the
    old map's landmarks those never saw stay, held by the taken-back prior (before, the
    rebuild asked for their values and raised)."""
    rng = np.random.default_rng(3)
    land = np.array([[2.0, 1.0], [3.0, -1.0], [5.0, 2.0], [1.0, 3.0], [4.0, 4.0]])
    old = LocalSAM(0.01, 0.01)
    old.update(0, None, _bearing_range(np.zeros(3), land, rng, 0.01, 0.05), np.arange(5),
               0.01, 0.05)
    new = LocalSAM(0.01, 0.01, first_id=100)
    z = _bearing_range(np.zeros(3), land[:3], rng, 0.01, 0.05)
    new.update(4, None, z, [100, 101, 102], 0.01, 0.05)
    new.adopt(old.condense(robot=0, version=0), gtsam.Pose2(), {100: 0, 101: 1, 102: 2})
    before = new.landmark_xy()
    new.rebuild([(4, z, np.array([0, 1, 2]))], {i: before[i] for i in range(3)}, 0.01, 0.05)
    np.testing.assert_array_equal(new.landmark_ids, np.arange(5))
    assert np.abs(new.landmark_xy() - before).max() < 1e-6


def test_an_id_both_maps_use_for_different_landmarks_must_be_renamed():
    prior = LocalSAM(0.01, 0.01)
    prior.update(0, None, np.array([[0.1, 2.0], [0.5, 3.0]]), np.array([0, 1]), 0.01, 0.05)
    new = LocalSAM(0.01, 0.01)
    new.update(3, None, np.array([[0.2, 2.5]]), np.array([1]), 0.01, 0.05)
    with pytest.raises(ValueError, match="landmark id 1 is in both maps"):
        new.adopt(prior.condense(robot=0, version=0), gtsam.Pose2(), {})


# --- the caches' side ------------------------------------------------------------------


def _cm(robot: int, version: int, n: int = 2) -> CondensedMap:
    m = 2 * n
    iu = np.triu_indices(m)
    return CondensedMap(robot=robot, version=version,
                        landmark_ids=Array.of(np.arange(n), "<i8"),
                        lin_point=Array.of(np.full((n, 2), float(version))),
                        information_upper=Array.of(np.eye(m)[iu]),
                        information_vector=Array.of(np.zeros(m)))


def test_a_contact_sends_a_robot_that_started_over_its_own_old_map_first():
    """Robot 0 cached robot 3's map of step 25 and robot 2's; robot 3 starts over at 60
    (its message says so, with its new map of step 60, which replaces the old one in the
    cache): robot 0 sends it the old map first (three times), then everything again; robot 3
    keeps the newest of its own old maps apart and ignores any of its new life."""
    c0 = MapCache(owner=0)
    c0.set_own(_cm(0, 58))
    c0.receive(MapMessage(sender=3, to=0, step=25, maps=[_cm(3, 25)]))
    c0.receive(MapMessage(sender=2, to=0, step=57, maps=[_cm(2, 57)]))
    assert [(m.robot, m.version) for m in c0.outgoing_for(3)] == [(0, 58), (2, 57)]
    assert c0.outgoing_for(3) == []
    c0.receive(MapMessage(sender=3, to=0, step=60, maps=[_cm(3, 60)], started_over=60))
    assert c0.version(3) == 60
    assert [(m.robot, m.version) for m in c0.outgoing_for(3, limit=2)] == [(3, 25), (0, 58)]
    assert [(m.robot, m.version) for m in c0.outgoing_for(3, limit=2)] == [(3, 25), (2, 57)]
    # The same news again changes nothing; the old map goes OWED_SENDS = 3 times in all
    # (a dropped copy is not the only one), then never again.
    c0.receive(MapMessage(sender=3, to=0, step=61, maps=[], started_over=60))
    assert [(m.robot, m.version) for m in c0.outgoing_for(3)] == [(3, 25)]
    assert c0.outgoing_for(3) == []

    c3 = MapCache(owner=3)
    c3.started_over = 60
    c3.set_own(_cm(3, 60))
    c3.receive(MapMessage(sender=0, to=3, step=61, maps=[_cm(3, 20), _cm(0, 58)]))
    c3.receive(MapMessage(sender=1, to=3, step=61, maps=[_cm(3, 25), _cm(3, 60)]))
    c3.receive(MapMessage(sender=2, to=3, step=62, maps=[_cm(3, 22)]))
    assert c3.returned.version == 25 and c3.version(3) == 60 and c3.others() == [0]


def test_a_robot_cached_from_after_it_started_over_is_owed_nothing():
    c = MapCache(owner=0)
    c.receive(MapMessage(sender=1, to=0, step=70, maps=[_cm(3, 65)]))  # relayed, new life
    c.receive(MapMessage(sender=3, to=0, step=71, maps=[], started_over=60))
    assert [(m.robot, m.version) for m in c.outgoing_for(3)] == []


def test_a_started_over_step_after_the_message_step_is_refused():
    out = Outgoing.of(3, 10, [(0, [_cm(3, 10)])], started_over=11)
    with pytest.raises(MessageError, match="started_over"):
        decode(encode(out), Outgoing, robot=3)


# --- the world's side: sparse ids, frames ------------------------------------------


def test_reports_with_ids_past_the_key_range_are_refused_and_sparse_ids_cost_nothing():
    def report(local_ids):
        return StepReport(v=SCHEMA_VERSION, robot=0, step=5, metrics=Metrics(),
                          associations=Array.of(np.zeros(0, np.int64), "<i8"),
                          local_ids=Array.of(np.asarray(local_ids, np.int64), "<i8"),
                          local_xy=Array.of(np.zeros((len(local_ids), 2))),
                          neighborhood=EMPTY_NEIGHBORHOOD)

    assert decode(encode(report([0, MAX_LANDMARK_ID])), StepReport, robot=0).step == 5
    with pytest.raises(MessageError, match="local_ids"):
        decode(encode(report([2**40])), StepReport, robot=0)
    sc = Scorer(landmarks=np.zeros((3, 2)), known_start=False)
    big = started_over_first_id(10**5)
    sc.set_label(0, big, 2)
    sc.set_label(0, 4, 1)
    np.testing.assert_array_equal(sc._truths(0, np.array([big, 4, 5, big + 1, 0])),
                                  [2, 1, -1, -1, -1])
    sc.set_label(0, big, None)
    np.testing.assert_array_equal(sc._truths(0, np.array([big, 4])), [-1, 1])


# --- whole runs ------------------------------------------------------------------------

START_OVER = ("faults.kill=3@30", "faults.restart=3@60", "faults.restart_from=neighbours")


def _robot_rows(run_dir, robot: int) -> dict[int, dict]:
    with open(run_dir / "metrics.csv") as f:
        return {int(r["step"]): r for r in csv.DictReader(f) if int(r["robot"]) == robot}


def test_a_robot_that_started_over_takes_its_map_back_and_maps_as_well():
    """Memory mode, the light world, 400 steps: robot 3 is killed at step 30 and comes
    back at 60 with nothing. It starts over (a new frame and ids), a neighbour returns
    its map of before, it takes it back once the two match (its frame is the old one
    again, the matched landmarks' measurements relabelled, none refused), and its final
    local and neighborhood RMSE are within 1.5 x of the undisturbed run's."""
    run = memory_run((*LIGHT, *START_OVER), steps=400)
    base = memory_run(tuple(LIGHT), steps=400)
    summary = json.loads((run / "summary.json").read_text())
    (ev,) = summary["rejoined"]["3"]
    assert ev["dead_from"] == 30 and ev["back_from"] == 60 and ev["started_over"] is True
    assert 60 < ev["map_back_at"] < 300, ev
    assert summary["relabels"] > 0 and summary["bad_relabels"] == 0
    assert summary["dead_robots"] == [] and summary["messages_rejected"] == 0
    got, ref = _robot_rows(run, 3), _robot_rows(base, 3)
    assert set(got) == set(range(30)) | set(range(60, 400))
    for col in ("rmse_local_m", "rmse_neighborhood_m"):
        assert float(got[399][col]) <= 1.5 * float(ref[399][col]), (col, got[399], ref[399])
    # Its covariances are of its frame again: after the take-back the scorer reads NEES
    # in the start frame, as undisturbed (a wrong frame: metres of error, centimetre sigmas).
    assert float(got[399]["nees_neighborhood"]) < 3 * max(2.0, float(ref[399]["nees_neighborhood"]))
    # Starting over lost nothing the others had: every other robot ends as well mapped.
    for r in (0, 1, 2, 4):
        a, b = _robot_rows(run, r)[399], _robot_rows(base, r)[399]
        assert float(a["rmse_neighborhood_m"]) <= 1.5 * float(b["rmse_neighborhood_m"]), r


@pytest.mark.parametrize("variant", [
    ("agent.reassociate_every=20",),  # a rebuild of the graph after the take-back
    ("agent.condense_lag=5",),  # the lagged condenser reseeded from the adopted graph
    ("association.mode=known",),  # truth ids: the take-back renames nothing
], ids=["reassociate", "condense_lag", "known"])
def test_taking_a_map_back_holds_under_every_agent_mode(variant):
    """150 steps, robot 3 killed at 30 and back from nothing at 60, with re-association,
    with a lagged condenser, and in the oracle mode: it takes its map back, no robot dies
    or is refused, no relabel is bad, and robot 3 ends within 1.5 x of the undisturbed
    run's RMSEs with a NEES of the same order."""
    run = memory_run((*LIGHT, *variant, *START_OVER), steps=150)
    base = memory_run((*LIGHT, *variant), steps=150)
    summary = json.loads((run / "summary.json").read_text())
    (ev,) = summary["rejoined"]["3"]
    assert ev["started_over"] is True and ev["map_back_at"] is not None, ev
    assert summary["dead_robots"] == [] and summary["bad_relabels"] == 0
    assert summary["messages_rejected"] == summary["agent_messages_rejected"] == 0
    got, ref = _robot_rows(run, 3)[149], _robot_rows(base, 3)[149]
    for col in ("rmse_local_m", "rmse_neighborhood_m"):
        assert float(got[col]) <= 1.5 * float(ref[col]), (col, got, ref)
    assert float(got["nees_neighborhood"]) < 3 * max(2.0, float(ref["nees_neighborhood"]))


def test_without_its_old_map_a_robot_that_started_over_maps_on_in_its_new_frame():
    """No links at all (comms.range 1 mm): nobody holds robot 3's map when it comes back
    at step 20 with nothing, so it maps on in its new frame to the end (summary: started
    over, no map back). The scorer reads its covariances in that frame (its true pose at
    step 20, ``frame_step``): its NEES stays near the consistent 2 (in its start's frame,
    20 steps away, the error would be metres against centimetre sigmas)."""
    run = memory_run((*LIGHT, "comms.range=0.001", "faults.kill=3@1", "faults.restart=3@20",
                      "faults.restart_from=neighbours"), steps=150)
    summary = json.loads((run / "summary.json").read_text())
    (ev,) = summary["rejoined"]["3"]
    assert ev["started_over"] is True and ev["map_back_at"] is None, ev
    rows = _robot_rows(run, 3)
    assert float(rows[149]["rmse_local_m"]) < 0.2
    for k in (20, 60, 149):
        assert 0.5 < float(rows[k]["nees_neighborhood"]) < 6.0, rows[k]


@pytest.mark.slow
def test_a_killed_agent_started_again_without_a_checkpoint_gives_the_memory_emulation(
        tmp_path):
    """``ddfsim run --mode processes`` (access control on), no checkpoints: robot 3's
    process is SIGKILLed at step 30 and started again at 60 with nothing; it starts over
    and takes its map back from its neighbours, and final_estimates.json is byte for byte
    the memory mode's, where the world's ``forget`` control emulates the lost state."""
    overrides = [*LIGHT, *START_OVER]
    la = launcher(tmp_path, "processes", overrides, steps=200)
    try:
        summary = la.run()
    finally:
        la.stop()
    text = la.stream.text()
    assert "starting agent 3 again without its checkpoint" in text
    assert "robot 3: starts over at step 60" in text
    (ev,) = summary["rejoined"]["3"]
    assert ev["started_over"] is True and ev["map_back_at"] is not None, ev
    assert not (la.out / "checkpoints").exists()
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run(tuple(overrides), steps=200) / "final_estimates.json").read_bytes()


@pytest.mark.slow
def test_pool_mode_forgets_over_the_mesh_as_the_memory_mode_does(tmp_path):
    """``ddfsim run --mode pool`` with journals on: the world's ``forget`` control crosses
    Zenoh (access control on) to the pool holding robot 3, which drops its state and its
    journal, so it starts over at 60 exactly as in memory mode: final_estimates.json byte
    for byte the same."""
    overrides = [*LIGHT, *START_OVER]
    la = launcher(tmp_path, "pool", overrides, steps=200, checkpoint_every=5)
    try:
        summary = la.run()
    finally:
        la.stop()
    assert "robot 3: forgets its state" in la.stream.text()
    (ev,) = summary["rejoined"]["3"]
    assert ev["started_over"] is True, ev
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run(tuple(overrides), steps=200) / "final_estimates.json").read_bytes()


@pytest.mark.slow
def test_a_killed_robot_restarted_by_hand_without_a_checkpoint_rejoins_and_maps_as_well(
        tmp_path):
    """Issue 31's rejoin test without a checkpoint: ``ddfsim run`` (processes, access
    control on, no journals), robot 3's process SIGKILLed once it reported step 30 of 400
    and started again by hand with the same command: the world re-admits it, it starts
    over, takes its map back from its neighbours' caches, and its final local and
    neighborhood RMSE are within 1.5 x of the undisturbed run's."""
    from test_rejoin import _metrics, kill_robot_3_at_30

    la, summary = kill_robot_3_at_30(tmp_path / "killed", kill=True)
    assert summary["dead_robots"] == [] and summary["steps"] == 400
    (back,) = summary["rejoined"]["3"]
    assert back["started_over"] is True and back["map_back_at"] is not None, back
    assert "robot 3: starts over at step" in la.stream.text()
    base, _ = kill_robot_3_at_30(tmp_path / "undisturbed", kill=False)
    got, ref = _metrics(la.out, 3, 399), _metrics(base.out, 3, 399)
    for col in ("rmse_local_m", "rmse_neighborhood_m"):
        assert float(got[col]) <= 1.5 * float(ref[col]), (col, got[col], ref[col])
