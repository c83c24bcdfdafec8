"""In-run re-association (robot_agent/reassociate.py, agent.reassociate_every) and the
scorer following its relabels: against brute force, truth on synthetic scenes, a batch
solve, and a scorer fed the final associations from scratch."""

from __future__ import annotations

import gtsam
import msgspec
import numpy as np
import pytest

from common import config as cfgmod
from common.messages import (
    EMPTY_NEIGHBORHOOD,
    SCHEMA_VERSION,
    Array,
    MessageError,
    Metrics,
    Odometry,
    StepReport,
    decode,
    encode,
)
from robot_agent.local_sam import LocalSAM, landmark_key
from robot_agent.members import clusters
from robot_agent.reassociate import DetectionLog, last_relabels, reassociate
from world_server.scoring import Scorer, association_pair_counts

SB, SR = 0.01, 0.05


@pytest.mark.parametrize("seed", range(20))
def test_clusters_are_single_linkage(seed):
    """The same partition as brute-force single linkage (merge every pair closer than the
    radius until nothing changes), numbered by first point."""
    rng = np.random.default_rng(seed)
    xy = rng.uniform(0, 5, (int(rng.integers(1, 40)), 2))
    r = 0.6
    lab = list(range(len(xy)))
    changed = True
    while changed:
        changed = False
        for i in range(len(xy)):
            for j in range(len(xy)):
                if np.hypot(*(xy[i] - xy[j])) <= r and lab[i] != lab[j]:
                    lo = min(lab[i], lab[j])
                    lab = [lo if v in (lab[i], lab[j]) else v for v in lab]
                    changed = True
    got = clusters(xy, r)
    assert all((got[i] == got[j]) == (lab[i] == lab[j])
               for i in range(len(xy)) for j in range(len(xy)))
    assert got[0] == 0 and all(got[i] <= got[:i].max(initial=-1) + 1 for i in range(len(xy)))
    assert clusters(np.zeros((0, 2)), r).shape == (0,)


# Two pairs of landmarks 0.3 m apart (6 range sigmas) and one alone.
LMS = np.array([[2.0, 0.0], [2.3, 0.1], [-2.0, 0.5], [-2.0, 0.2], [0.0, -2.5]])


def _scene(rng, steps: int = 60, blend: float = 0.0, sb: float = SB, sr: float = SR):
    """A robot circling ``LMS``, every landmark seen every step; detections committed to
    their true id except that a fraction ``blend`` of each pair's are swapped to the
    other member (nearest neighbour's mistakes). Returns the SAM, the log, the truth of
    each logged detection and the odometry used."""
    sam = LocalSAM(1e-3, 1e-3)
    log = DetectionLog()
    truth = []
    pose = gtsam.Pose2()
    for k in range(steps):
        odo = None
        if k:
            pose = pose.compose(gtsam.Pose2(0.2, 0.0, 0.1))
            odo = Odometry(dx=0.2 + rng.normal(0, 0.005), dy=rng.normal(0, 0.005),
                           dtheta=0.1 + rng.normal(0, 0.002), sigma_xy=0.005, sigma_theta=0.002)
        d = np.array([pose.transformTo(gtsam.Point2(*m)) for m in LMS])
        z = np.column_stack([np.arctan2(d[:, 1], d[:, 0]), np.hypot(*d.T)])
        z += rng.normal(0, [sb, sr], z.shape)
        ids = np.arange(len(LMS))
        if blend and k:
            for a, b in ((0, 1), (2, 3)):
                if rng.random() < blend:
                    ids[[a, b]] = ids[[b, a]]
        sam.update(k, odo, z, ids, sb, sr)
        log.record(k, z, ids, sr)
        truth.append(np.arange(len(LMS)))
    return sam, log, truth


def _relabelled(log_before: list[np.ndarray], relabels: np.ndarray, steps: list[int]):
    out = [ids.copy() for ids in log_before]
    row = {s: i for i, s in enumerate(steps)}
    for s, i, new in relabels.tolist():
        out[row[s]][i] = new
    return out


@pytest.mark.parametrize("seed", range(5))
def test_a_right_map_is_left_alone(seed):
    """Right associations: nothing is relabelled, every id is kept, and the rebuilt map is
    the batch optimum of the same graph (Levenberg-Marquardt as the oracle)."""
    sam, log, _ = _scene(np.random.default_rng(seed))
    oracle = gtsam.LevenbergMarquardtOptimizer(sam.graph, sam.estimate).optimize()
    done = reassociate(sam, log, SB, radius=0.6)
    assert done.relabels.shape == (0, 3)
    assert sam.landmark_ids.tolist() == list(range(len(LMS)))
    for i in range(len(LMS)):
        np.testing.assert_allclose(sam.estimate.atPoint2(landmark_key(i)),
                                   oracle.atPoint2(landmark_key(i)), atol=1e-5)


@pytest.mark.parametrize("seed", range(5))
def test_blended_members_are_separated_again(seed):
    """A quarter of each pair's detections went to the other member: re-association puts
    every detection back on one id per true landmark (ids kept where most detections
    were), the relabel rows turn the old log into the new one, and the map is within 3 cm
    of the truth (the blended map is not)."""
    sam, log, truth = _scene(np.random.default_rng(10 + seed), blend=0.25)
    before = [ids.copy() for _, _, ids, _ in log.rows]
    err_before = np.abs(sam.landmark_xy() - LMS).max()
    done = reassociate(sam, log, SB, radius=0.6)
    after = [ids for _, _, ids, _ in log.rows]
    for ids, t in zip(after, truth, strict=True):
        np.testing.assert_array_equal(ids, t)  # the ids each landmark had most often
    steps = [k for k, *_ in log.rows]
    for a, b in zip(_relabelled(before, done.relabels, steps), after, strict=True):
        np.testing.assert_array_equal(a, b)
    assert done.relabels.shape[0] == sum(int((b != t).sum()) for b, t in zip(before, truth,
                                                                             strict=True))
    assert np.abs(sam.landmark_xy() - LMS).max() < 0.03 < err_before


def test_a_chain_of_landmarks_is_not_merged():
    """Ten landmarks 0.5 m apart in a line, seen a few at a time (range 1.3 m), every
    association right: single linkage chains them into one cluster that is never seen
    whole, so the most-seen-at-once rule would merge distinct landmarks. The chain is
    wider than MAX_EXTENT x the radius: nothing is relabelled, the ten stay."""
    rng = np.random.default_rng(0)
    lms = np.array([[0.5 * i, 1.0] for i in range(10)])
    sam, log, pose = LocalSAM(1e-3, 1e-3), DetectionLog(), gtsam.Pose2()
    for k in range(60):
        odo = None
        if k:
            pose = pose.compose(gtsam.Pose2(0.1, 0, 0))
            odo = Odometry(dx=0.1, dy=0.0, dtheta=0.0, sigma_xy=0.005, sigma_theta=0.002)
        d = np.array([pose.transformTo(gtsam.Point2(*m)) for m in lms])
        z = np.column_stack([np.arctan2(d[:, 1], d[:, 0]), np.hypot(*d.T)])
        z += rng.normal(0, [SB, SR], z.shape)
        ids = np.where(z[:, 1] > 1.3, -1, np.arange(len(lms)))
        sam.update(k, odo, z, ids, SB, SR)
        log.record(k, z, ids, SR)
    done = reassociate(sam, log, SB, radius=0.6)
    assert done.relabels.shape == (0, 3)
    assert sam.landmark_ids.tolist() == list(range(10))
    assert np.abs(sam.landmark_xy() - lms).max() < 0.05


def test_duplicates_merge_and_ids_are_never_reused():
    """A landmark split over two ids (detections alternating) is one member again: one
    id goes, and a landmark created afterwards gets a fresh id, not the dropped one."""
    rng = np.random.default_rng(3)
    sam, log, _ = _scene(rng, steps=40)
    # Landmark 4's detections alternate between ids 4 and 5 (a duplicate).
    for k, (_, _, ids, _) in enumerate(log.rows):
        if k % 2:
            ids[4] = 5
    init = {i: sam.landmark_xy()[min(i, 4)] for i in range(6)}
    sam.rebuild(log.rows, init, SB)
    assert sam.landmark_ids.tolist() == [0, 1, 2, 3, 4, 5]
    done = reassociate(sam, log, SB, radius=0.6)
    assert done.landmarks_before == 6 and done.landmarks_after == 5
    kept = sam.landmark_ids.tolist()
    assert len(kept) == 5 and {0, 1, 2, 3} <= set(kept)
    assert sam.next_landmark_id() == 6
    odo = Odometry(dx=0.2, dy=0.0, dtheta=0.1, sigma_xy=0.005, sigma_theta=0.002)
    sam.update(40, odo, np.array([[0.0, 4.0]]), np.array([sam.next_landmark_id()]), SB, SR)
    assert sam.landmark_ids.tolist()[-1] == 6


@pytest.mark.parametrize("seed", range(5))
def test_discarded_detections_give_back_a_member_the_map_missed(seed):
    """Range noise half the spacing of a pair (0.15 m for 0.32 m): every detection of
    landmark 1 was discarded (ambiguous), so the map lacks it. Re-association that takes
    the discarded detections near a landmark's cluster (``join_gate``) counts two members
    seen at once, gives landmark 1 its own id (at least 60 % of its detections get an id,
    the rest lying beyond the gate of landmark 0; at least 80 % of those one id that at
    most 20 % of landmark 0's share) and puts it within 8 cm of the truth (half a range
    sigma); without them the map still lacks it and its detections stay discarded."""
    sb, sr = 0.03, 0.15
    for join in (None, 25.0):
        sam, log, _ = _scene(np.random.default_rng(60 + seed), sb=sb, sr=sr)
        for _, _, ids, _ in log.rows:
            ids[1] = -1
        sam.rebuild(log.rows, {i: sam.landmark_xy()[j] for j, i in
                               enumerate(sam.landmark_ids.tolist()) if i != 1}, sb)
        assert 1 not in sam.landmark_ids.tolist()
        reassociate(sam, log, sb, radius=0.6, join_gate=join)
        got = np.array([ids[[0, 1]] for _, _, ids, _ in log.rows])
        if join is None:
            assert (got[:, 1] == -1).all() and sam.landmark_ids.shape[0] == 4
            continue
        assert sam.landmark_ids.shape[0] == 5
        ones = got[got[:, 1] >= 0, 1]
        assert ones.size >= 0.6 * len(got)
        top = np.bincount(ones).argmax()
        assert (ones == top).mean() >= 0.8 and (got[:, 0] == top).mean() <= 0.2
        row = sam.landmark_ids.tolist().index(top)
        assert np.hypot(*(sam.landmark_xy()[row] - LMS[1])) < 0.08


def test_a_discarded_detection_at_range_zero_joins_nothing():
    """A discarded detection of range 0 (a singular point covariance: no bearing spread)
    neither joins a cluster nor stops the re-association; the one beyond ``max_range``
    neither."""
    sam, log, _ = _scene(np.random.default_rng(5), steps=20)
    log.record(20, np.array([[0.3, 0.0], [0.0, 9.0]]), np.array([-1, -1]), SR)
    odo = Odometry(dx=0.2, dy=0.0, dtheta=0.1, sigma_xy=0.005, sigma_theta=0.002)
    sam.update(20, odo, log.rows[-1][1], log.rows[-1][2], SB, SR)
    done = reassociate(sam, log, SB, radius=0.6, join_gate=1e9, max_range=5.0)
    assert log.rows[-1][2].tolist() == [-1, -1]
    assert not (done.relabels[:, 0] == 20).any()


def test_rarely_seen_copies_are_dropped_unless_new():
    """A copy of landmark 4 1.5 m off (a wrong association's leftover: three detections
    whose range reads 1.5 m long, given their own id) is dropped with min_detections 5:
    its detections discarded (-1), relabel rows saying so, the map without it. The same
    copy first seen within the grace steps is kept."""
    for grace, kept in ((0, False), (50, True)):
        rng = np.random.default_rng(7)
        sam, log, _ = _scene(rng, steps=40)
        copy = (37, 38, 39)  # log rows whose detection of landmark 4 becomes the copy
        for k in copy:
            log.rows[k][2][4] = 9
            log.rows[k][1][4, 1] += 1.5
        init = {i: sam.landmark_xy()[i] for i in range(5)}
        init[9] = sam.landmark_xy()[4] + [1.5, 0.0]
        sam.rebuild(log.rows, init, SB)
        done = reassociate(sam, log, SB, radius=0.6, min_detections=5, grace=grace)
        assert (9 in sam.landmark_ids.tolist()) == kept, grace
        if kept:  # nothing discarded, the copy's detections keep their id
            assert not (done.relabels[:, 2] == -1).any()
            assert all(log.rows[k][2][4] == 9 for k in copy)
        else:
            assert sorted(done.relabels.tolist()) == [[37, 4, -1], [38, 4, -1], [39, 4, -1]]
            assert all(log.rows[k][2][4] == -1 for k in copy)
            assert sam.landmark_ids.tolist() == [0, 1, 2, 3, 4]


def _report(step: int, assoc, relabels=None) -> StepReport:
    return StepReport(
        v=SCHEMA_VERSION, robot=0, step=step, metrics=Metrics(),
        associations=Array.of(np.asarray(assoc, np.int64), "<i8"),
        local_ids=Array.of(np.zeros(0, np.int64), "<i8"), local_xy=Array.of(np.zeros((0, 2))),
        neighborhood=EMPTY_NEIGHBORHOOD,
        relabels=None if relabels is None else Array.of(np.asarray(relabels, np.int64), "<i8"),
    )


@pytest.mark.parametrize("seed", range(20))
def test_scorer_after_relabels_equals_a_recount_from_scratch(seed):
    """Random reports and random relabels (of this and earlier steps): labels and the
    association scores equal those of a scorer fed only the final associations."""
    rng = np.random.default_rng(seed)
    n_steps, n_truth, n_ids = 30, 6, 9
    truth = [rng.integers(0, n_truth, int(rng.integers(0, 5))) for _ in range(n_steps)]
    assoc = [np.where(rng.random(t.size) < 0.2, -1, rng.integers(0, n_ids, t.size))
             for t in truth]
    final = [a.copy() for a in assoc]
    live = Scorer(landmarks=np.zeros((n_truth, 2)), known_start=False)
    for k in range(n_steps):
        rows = []
        if k % 7 == 6:
            for s in range(k + 1):
                for i in np.nonzero(final[s] >= 0)[0].tolist():
                    if rng.random() < 0.3:
                        final[s][i] = int(rng.integers(-1, n_ids + 3))  # -1: discard
                        rows.append((s, i, final[s][i]))
        live.observe(0, truth[k], _report(k, assoc[k], rows if rows else None))
    fresh = Scorer(landmarks=np.zeros((n_truth, 2)), known_start=False)
    for k in range(n_steps):
        fresh.observe(0, truth[k], _report(k, final[k]))
    assert live._labels[0] == fresh._labels[0]
    assert live.association_scores() == fresh.association_scores()
    assert live.bad_relabels == 0


def test_scorer_drops_and_counts_relabels_naming_nothing():
    s = Scorer(landmarks=np.zeros((3, 2)), known_start=False)
    s.observe(0, np.array([0, 1]), _report(0, [0, -1]))
    # Unknown step, index past the step's measurements, id -2 (twice).
    s.observe(0, np.array([2]), _report(1, [1], [(5, 0, 1), (0, 2, 1), (0, 1, -3), (0, 0, -2)]))
    assert s.bad_relabels == 4 and s.relabels == 0
    assert s._labels[0] == {0: 0, 1: 2}
    # -1 discards a measurement (id 0 loses its only one, so its label), and a discarded
    # measurement may be given an id again (a re-association that considers it).
    s.observe(0, np.zeros(0, np.int64), _report(2, [], [(0, 0, -1)]))
    assert s._labels[0] == {1: 2} and s.relabels == 1 and s.bad_relabels == 4
    s.observe(0, np.zeros(0, np.int64), _report(3, [], [(0, 0, 2), (0, 1, 1)]))
    # id 1 now holds truths 1 and 2 once each: the label is the lower
    assert s._labels[0] == {1: 1, 2: 0} and s.relabels == 3 and s.bad_relabels == 4
    assert association_pair_counts(np.concatenate(s._pairs_log[0])) == (0, 1, 0)


@pytest.mark.parametrize("bad, why", [
    (np.zeros((2, 2), np.int64), "expected (r, 3)"),
    (np.zeros((1, 3)), "expected (r, 3) integers"),
    (np.array([[9, 0, 1]]), "out of range"),
    (np.array([[1, -1, 1]]), "out of range"),
    (np.array([[1, 0, -2]]), "out of range"),
])
def test_decode_rejects_malformed_relabels(bad, why):
    rep = _report(3, [0])
    dtype = "<i8" if bad.dtype.kind == "i" else "<f8"
    data = encode(msgspec.structs.replace(rep, relabels=Array.of(bad, dtype)))
    with pytest.raises(MessageError, match=r"StepReport\.relabels: .*" + why.replace(
            "(", r"\(").replace(")", r"\)")):
        decode(data, StepReport)
    ok = decode(encode(_report(3, [0], [[3, 0, 2], [0, 0, -1]])), StepReport)
    assert ok.relabels.numpy().tolist() == [[3, 0, 2], [0, 0, -1]]


def test_config_ignores_reassociation_in_known_mode():
    from robot_agent.agent import Agent

    on = cfgmod.parse_set(["agent.reassociate_every=10"])
    assert Agent(0, cfgmod.load(None, on)).detections is not None
    known = cfgmod.parse_set(["agent.reassociate_every=10", "association.mode=known"])
    assert Agent(0, cfgmod.load(None, known)).detections is None


# A simulated world dense enough for nearest neighbour to blunder: landmarks 0.3 m
# apart at least, range std 0.15 m.
DENSE = ["world.landmarks=60", "world.min_landmark_separation=0.3", "sensing.sigma_range=0.15",
         "agent.split_same_step=true", "agent.reassociate_every=20",
         "neighborhood.refresh_every=5", "agent.condense_every=5"]


def _agents_alone(sets: list[str], steps: int):
    """The config of ``sets``, its world and agents, and a generator of ``(world step,
    robot, report)`` over ``steps`` steps with no messages delivered (local maps only)."""
    from robot_agent.agent import Agent
    from world_server.world import World

    cfg = cfgmod.load(None, cfgmod.parse_set(sets))
    world = World(cfg)
    agents = {r: Agent(r, cfg) for r in range(cfg.robots.count)}

    def run():
        for _ in range(steps):
            ws = world.step()
            for r, a in agents.items():
                yield ws, r, a.step(world.step_input(ws, r, [], False, False))[1]

    return cfg, world, agents, run()


@pytest.mark.parametrize("more", [[], ["agent.reassociate_discarded=true",
                                     "agent.reassociate_rounds=2",
                                     "agent.reassociate_more_members=1"]],
                         ids=["committed", "discarded-too"])
def test_agents_and_scorer_agree_on_every_association_after_relabels(more):
    """Five agents, 80 steps, re-associating every 20 (also taking the discarded
    detections again, twice in a row, choosing member counts): the world's scorer,
    following the reports' relabels, holds exactly the associations each agent's graph
    now uses, the local maps are exactly the ids those use, and something was
    relabelled."""
    _, world, agents, steps = _agents_alone(DENSE + more, 80)
    scorer = Scorer(landmarks=np.asarray(world.scenario.landmarks), known_start=False)
    relabelled = revived = 0
    for ws, r, rep in steps:
        for st, i, new in ([] if rep.relabels is None else rep.relabels.numpy().tolist()):
            row = scorer._log_row.get(r, {}).get(st)
            if row is not None and new >= 0 and scorer._pairs_log[r][row][i, 1] < 0:
                revived += 1  # a discarded detection given an id
        scorer.observe(r, ws.truth_ids[r], decode(encode(rep), StepReport))
        relabelled += 0 if rep.relabels is None else rep.relabels.shape[0]
        assert (rep.relabels is not None) == (ws.step > 0 and ws.step % 20 == 0)
    assert relabelled > 0 and scorer.bad_relabels == 0
    assert (revived > 0) == bool(more), revived
    for r, a in agents.items():
        assert a.reassociations == 3
        logged = {k: ids for k, _, ids, _ in a.detections.rows}
        for k, pairs in enumerate(scorer._pairs_log[r]):
            np.testing.assert_array_equal(pairs[:, 1], logged.get(k, np.full(len(pairs), -1)))
        used = set(np.concatenate([ids for ids in logged.values()]).tolist()) - {-1}
        assert used == set(a.sam.landmark_ids.tolist())
        assert set(scorer._labels[r]) == used


def test_the_neighborhood_is_solved_again_after_a_rebuild():
    """Re-association every 20 steps, neighborhood refresh every 7: at a rebuild the
    reported neighborhood is solved again, so its own members are ids of the new map."""
    sets = [*DENSE, "neighborhood.refresh_every=7", "agent.condense_every=7"]
    cfg, _, _, steps = _agents_alone(sets, 61)
    checked = 0
    for ws, r, rep in steps:
        if rep.relabels is not None:
            own = {lid for ms in rep.neighborhood.member_lists() for rr, lid in ms if rr == r}
            assert own == set(rep.local_ids.numpy().tolist()), (r, ws.step)
            checked += 1
    assert checked == 3 * cfg.robots.count


def test_relabels_of_rounds_in_a_row_are_the_last_of_each_detection():
    """Several re-associations in a row report one row per detection, its last id, in the
    order detections first changed (a scorer applying them ends where applying every
    round's rows in turn does)."""
    rows = np.array([[3, 0, 5], [4, 1, -1], [3, 0, 6], [2, 2, 1], [4, 1, 7]], np.int64)
    np.testing.assert_array_equal(last_relabels(rows), [[3, 0, 6], [4, 1, 7], [2, 2, 1]])
    assert last_relabels(np.zeros((0, 3), np.int64)).shape == (0, 3)
