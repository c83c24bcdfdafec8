"""Association: local nearest neighbour on a simulated run; constellation map matching."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scene_util import separated_points

from common.messages import Odometry
from robot_agent.association import (
    KnownAssociator,
    MatchParams,
    _Maps,
    _triangle_pairs,
    _triangles_uncached,
    associate_local,
    match_known,
    match_maps,
    rigid_fit,
)
from robot_agent.local_sam import LocalSAM, landmark_key, odometry_pose, pose_key

SIGMA_BEARING = 0.02  # rad
SIGMA_RANGE = 0.05  # m
GATE, NEW_GATE = 9.21, 25.0  # cfg.agent defaults


def _run(rng, lms, start, steps, sensing=5.0, radius=4.0, s_xy=0.05, s_th=0.01, frames=1):
    """Unicycle random walk near its start; noisy odometry, bearing-range, truth ids.

    ``frames`` > 1: each visible landmark is also reported, with probability 0.6 each, by
    sensor frames 1..frames-1 of the step, every report with its own noise (a camera
    faster than the step, as MRCLAM's); yields ``(k, odo, z, truth, frame)`` shuffled, so
    the order carries no identity."""
    pose = gtsam.Pose2(*start)
    centre = np.asarray(start[:2], dtype=float)
    w = 0.0
    for k in range(steps):
        odo = None
        if k > 0:
            w = float(np.clip(w + rng.normal(0, 0.3), -0.8, 0.8))
            to_c = centre - np.array([pose.x(), pose.y()])
            if np.linalg.norm(to_c) > radius:
                err = np.arctan2(to_c[1], to_c[0]) - pose.theta()
                w = float(np.clip(2.0 * np.arctan2(np.sin(err), np.cos(err)), -0.8, 0.8))
            new = pose.compose(gtsam.Pose2(0.5, 0.0, w))
            rel = pose.between(new)
            odo = Odometry(
                dx=rel.x() + rng.normal(0, s_xy),
                dy=rel.y() + rng.normal(0, s_xy),
                dtheta=rel.theta() + rng.normal(0, s_th),
                sigma_xy=s_xy,
                sigma_theta=s_th,
            )
            pose = new
        q = pose.transformTo(lms.T).T
        r = np.hypot(q[:, 0], q[:, 1])
        vis = np.nonzero(r < sensing)[0]
        z = np.column_stack(
            (
                np.arctan2(q[vis, 1], q[vis, 0]) + rng.normal(0, SIGMA_BEARING, vis.size),
                r[vis] + rng.normal(0, SIGMA_RANGE, vis.size),
            )
        )
        if frames == 1:
            yield k, odo, z, vis.astype(np.int64)
            continue
        zs, ts, fs = [z], [vis], [np.zeros(vis.size, np.int64)]
        for f in range(1, frames):
            v = vis[rng.random(vis.size) < 0.6]
            zs.append(np.column_stack((
                np.arctan2(q[v, 1], q[v, 0]) + rng.normal(0, SIGMA_BEARING, v.size),
                r[v] + rng.normal(0, SIGMA_RANGE, v.size))))
            ts.append(v)
            fs.append(np.full(v.size, f, np.int64))
        perm = rng.permutation(sum(t.size for t in ts))
        yield (k, odo, np.concatenate(zs)[perm], np.concatenate(ts).astype(np.int64)[perm],
               np.concatenate(fs)[perm])


# --- local ----------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_local_association_precision(seed):
    rng = np.random.default_rng(seed)
    lms = separated_points(rng, 45, 18.0)
    sam = LocalSAM(1e-3, 1e-3)
    creator: dict[int, int] = {}  # local id -> truth id of the measurement that made it
    correct = wrong = discarded = 0
    for k, odo, z, truth in _run(rng, lms, np.array([9.0, 9.0, 0.0]), 120):
        a = associate_local(sam, odo, z, SIGMA_BEARING, SIGMA_RANGE, GATE, NEW_GATE)
        for lid, new, t in zip(a.ids.tolist(), a.is_new.tolist(), truth.tolist(), strict=True):
            if lid < 0:
                discarded += 1
            elif new:
                creator[lid] = t
            elif creator[lid] == t:
                correct += 1
            else:
                wrong += 1
        # Each landmark at most once per step.
        kept = a.ids[a.ids >= 0]
        assert kept.size == np.unique(kept).size
        sam.update(k, odo, z, a.ids, SIGMA_BEARING, SIGMA_RANGE)
    precision = correct / (correct + wrong)
    seen = len(set(creator.values()))
    assert precision > 0.99, (correct, wrong)
    assert len(creator) <= 1.1 * seen  # few duplicate landmarks
    assert discarded <= 0.05 * (correct + wrong + discarded)


def _gate_chi2_oracle(sam: LocalSAM, odo: Odometry, z: np.ndarray) -> np.ndarray:
    """(m, n) chi2 of each measurement against each landmark, from gtsam alone: the graph
    plus the predicted pose (an odometry factor), gtsam.Marginals' joint of (pose,
    landmark), the bearing-range factor's own Jacobians, plus the measurement noise."""
    graph = gtsam.NonlinearFactorGraph(sam.graph)
    values = gtsam.Values(sam.estimate)
    prev, new = pose_key(sam.last_step), pose_key(sam.last_step + 1)
    u = odometry_pose(odo)
    sig = np.array([odo.sigma_xy, odo.sigma_xy, odo.sigma_theta])
    graph.add(gtsam.BetweenFactorPose2(prev, new, u, gtsam.noiseModel.Diagonal.Sigmas(sig)))
    pose = values.atPose2(prev).compose(u)
    values.insert(new, pose)
    marginals = gtsam.Marginals(graph, values)
    unit = gtsam.noiseModel.Unit.Create(2)
    r = np.diag([SIGMA_BEARING**2, SIGMA_RANGE**2])
    out = np.empty((len(z), len(sam.landmark_ids)))
    for j, lid in enumerate(sam.landmark_ids.tolist()):
        lk = landmark_key(lid)
        jm = marginals.jointMarginalCovariance(gtsam.KeyVector([new, lk]))
        p = np.block([[jm.at(new, new), jm.at(new, lk)], [jm.at(lk, new), jm.at(lk, lk)]])
        f = gtsam.BearingRangeFactor2D(new, lk, gtsam.Rot2(0.0), 1.0, unit).linearize(values)
        assert list(f.keys()) == [new, lk]
        h = f.jacobian()[0]  # (2, 5): d(bearing, range) / d(pose tangent, landmark)
        s = h @ p @ h.T + r
        lxy = values.atPoint2(lk)
        q = pose.transformTo(lxy)
        pred = np.array([np.arctan2(q[1], q[0]), np.hypot(q[0], q[1])])
        nu = z - pred
        nu[:, 0] = np.arctan2(np.sin(nu[:, 0]), np.cos(nu[:, 0]))
        out[:, j] = np.einsum("mi,ij,mj->m", nu, np.linalg.inv(s), nu)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gate_chi2_equals_gtsams_joint_marginal(seed):
    """The local gate's chi2 (the predicted pose's joint covariance with the landmarks,
    cross terms included, through the measurement Jacobians) is gtsam's: after a drifting
    walk the pose and the landmarks it keeps seeing are strongly correlated, and a gate
    without the cross covariance reads another chi2."""
    rng = np.random.default_rng(seed)
    lms = separated_points(rng, 30, 14.0)
    walk = list(_run(rng, lms, np.array([7.0, 7.0, 0.0]), 41, s_xy=0.05, s_th=0.03))
    sam = LocalSAM(1e-3, 1e-3)
    for k, odo, z, truth in walk[:-1]:
        sam.update(k, odo, z, truth, SIGMA_BEARING, SIGMA_RANGE)
    sam.iterate(5)  # ISAM2 linearized at its estimate, as Marginals is
    _, odo, z, truth = walk[-1]
    assert len(z) >= 3
    n = len(sam.landmark_ids)
    a = associate_local(sam, odo, z, SIGMA_BEARING, SIGMA_RANGE, GATE, NEW_GATE,
                        max_candidates=n)
    oracle = _gate_chi2_oracle(sam, odo, z)
    # Every measurement's smallest chi2 (its own landmark, as the oracle confirms).
    np.testing.assert_array_equal(sam.landmark_ids[oracle.argmin(axis=1)], truth)
    # Within 0.2 % here (ISAM2's and Marginals' linearization points differ by less than
    # the relinearization threshold); without the cross covariance 16-33 % off.
    np.testing.assert_allclose(a.d2, oracle.min(axis=1), rtol=0.01)


def test_several_frames_of_a_step_see_one_landmark_once():
    """A landmark reported by several sensor frames of one step (StepInput.frames) is one
    landmark: its detections share its id, at the first sighting too, and one frame
    never gives two detections one id. Pooled over 6 seeds: landmarks made at most 5 %
    above those seen (two first sightings farther apart than the 99 % gate stay two), and
    above 99 % precision. The same detections as one frame (no frame information) make
    about two landmarks per landmark, which is what the frames prevent."""
    made = {True: 0, False: 0}
    seen = correct = wrong = 0
    for seed in range(6):
        for use_frames in (True, False):
            rng = np.random.default_rng(seed)
            lms = separated_points(rng, 45, 18.0)
            sam = LocalSAM(1e-3, 1e-3)
            creator: dict[int, int] = {}
            for k, odo, z, truth, fr in _run(rng, lms, np.array([9.0, 9.0, 0.0]), 80,
                                             frames=3):
                a = associate_local(sam, odo, z, SIGMA_BEARING, SIGMA_RANGE, GATE, NEW_GATE,
                                    frames=fr if use_frames else None)
                if use_frames:
                    for lid, t in zip(a.ids.tolist(), truth.tolist(), strict=True):
                        if lid >= 0 and lid in creator:
                            correct += creator[lid] == t
                            wrong += creator[lid] != t
                    for f in np.unique(fr).tolist():
                        kept = a.ids[(fr == f) & (a.ids >= 0)]
                        assert kept.size == np.unique(kept).size
                for lid, t in zip(a.ids.tolist(), truth.tolist(), strict=True):
                    if lid >= 0:
                        creator.setdefault(lid, t)
                sam.update(k, odo, z, a.ids, SIGMA_BEARING, SIGMA_RANGE)
            made[use_frames] += len(creator)
            seen += len(set(creator.values())) if use_frames else 0
    assert made[True] <= 1.05 * seen, (made, seen)
    assert correct / (correct + wrong) > 0.99, (correct, wrong)
    assert made[False] > 1.5 * seen, (made, seen)


def test_frames_none_equals_one_frame():
    """frames=None and every measurement in frame 0 are the same association."""
    rng = np.random.default_rng(5)
    lms = separated_points(rng, 30, 14.0)
    sam = LocalSAM(1e-3, 1e-3)
    for k, odo, z, _ in _run(rng, lms, np.array([7.0, 7.0, 0.0]), 40):
        a = associate_local(sam, odo, z, SIGMA_BEARING, SIGMA_RANGE, GATE, NEW_GATE,
                            split=True)
        b = associate_local(sam, odo, z, SIGMA_BEARING, SIGMA_RANGE, GATE, NEW_GATE,
                            split=True, frames=np.zeros(z.shape[0], np.int64))
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.is_new, b.is_new)
        sam.update(k, odo, z, a.ids, SIGMA_BEARING, SIGMA_RANGE)


def test_first_step_all_new_and_known_associator():
    sam = LocalSAM(1e-3, 1e-3)
    z = np.array([[0.1, 2.0], [1.0, 3.0]])
    a = associate_local(sam, None, z, SIGMA_BEARING, SIGMA_RANGE, GATE, NEW_GATE)
    assert a.ids.tolist() == [0, 1] and a.is_new.all()
    known = KnownAssociator()
    assert known([-1, 3]).ids.tolist() == [-1, 3]  # truth -1: no known landmark, unused
    r = known([40, 7])
    assert r.ids.tolist() == [40, 7] and r.is_new.all()
    r = known([7, 12])
    assert r.ids.tolist() == [7, 12] and r.is_new.tolist() == [False, True]
    seq = KnownAssociator(identity=False)
    assert seq([40, 7]).ids.tolist() == [0, 1]
    assert seq([7, 40, 9]).ids.tolist() == [1, 0, 2]


# --- multi-robot ------------------------------------------------------------------------


def _local_map(rng, world, centre, radius, sigma):
    """Landmarks within ``radius`` of ``centre`` in a random frame near the centre, with
    random anisotropic covariances and noise drawn from them."""
    sel = np.nonzero(np.hypot(*(world - centre).T) < radius)[0]
    frame = gtsam.Pose2(*(centre + rng.uniform(-3, 3, 2)), rng.uniform(-np.pi, np.pi))
    loc = frame.transformTo(world[sel].T).T
    s = sigma * rng.uniform(0.7, 1.3, (sel.size, 2))
    a = rng.uniform(0, np.pi, sel.size)
    c, sn = np.cos(a), np.sin(a)
    rot = np.stack((np.stack((c, -sn), -1), np.stack((sn, c), -1)), -2)
    cov = rot @ (s[:, :, None] ** 2 * np.eye(2)) @ rot.transpose(0, 2, 1)
    noisy = loc + (np.linalg.cholesky(cov) @ rng.normal(size=(sel.size, 2, 1)))[..., 0]
    return sel, noisy, cov, frame


def _overlapping_pair(seed, min_shared=6):
    rng = np.random.default_rng(seed)
    world = separated_points(rng, 110, 30.0)
    while True:
        ca = rng.uniform(10, 20, 2)
        ang = rng.uniform(0, 2 * np.pi)
        cb = ca + rng.uniform(5, 9) * np.array([np.cos(ang), np.sin(ang)])
        a = _local_map(rng, world, ca, 6.0, 0.02)
        b = _local_map(rng, world, cb, 6.0, 0.02)
        if np.intersect1d(a[0], b[0]).size >= min_shared:
            return a, b


PARAMS = MatchParams(min_landmarks=4, tolerance=0.3, chi2=9.21)  # cfg.association defaults


@pytest.mark.parametrize("seed", range(8))
def test_match_recovers_transform_on_partial_overlap(seed):
    (sa, la, ca, fa), (sb, lb, cb, fb) = _overlapping_pair(seed)
    shared = np.intersect1d(sa, sb).size
    assert shared < min(sa.size, sb.size)  # partial overlap
    m = match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(seed))
    assert m is not None, f"no match with {shared} shared landmarks"
    truth = fa.between(fb)  # pose of B's frame in A's frame
    err = truth.between(m.transform)
    assert np.hypot(err.x(), err.y()) < 0.05  # m
    assert abs(np.degrees(err.theta())) < 1.0  # deg
    # Every claimed correspondence is a true one, and most shared landmarks are found.
    np.testing.assert_array_equal(sa[m.pairs[:, 0]], sb[m.pairs[:, 1]])
    assert m.inliers >= max(PARAMS.min_landmarks, shared - 2)
    # The link form carries local ids (here the row ids offset by 100).
    link = m.link(1, np.arange(sa.size) + 100, 2, np.arange(sb.size) + 100)
    np.testing.assert_array_equal(link.pairs, m.pairs + 100)


@pytest.mark.parametrize("seed", range(8))
def test_no_match_on_disjoint_maps(seed):
    rng = np.random.default_rng(100 + seed)
    # Two different worlds over the same area: every constellation overlaps, none agrees.
    wa = separated_points(rng, 110, 30.0)
    wb = separated_points(rng, 110, 30.0)
    _, la, ca, _ = _local_map(rng, wa, np.array([15.0, 15.0]), 7.0, 0.03)
    _, lb, cb, _ = _local_map(rng, wb, np.array([15.0, 15.0]), 7.0, 0.03)
    assert match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(seed)) is None


def test_no_match_on_far_apart_regions():
    rng = np.random.default_rng(7)
    world = separated_points(rng, 200, 40.0)
    _, la, ca, _ = _local_map(rng, world, np.array([8.0, 8.0]), 6.0, 0.03)
    _, lb, cb, _ = _local_map(rng, world, np.array([32.0, 32.0]), 6.0, 0.03)
    assert match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(0)) is None


def test_match_deterministic_and_prior_and_known_transform():
    (sa, la, ca, fa), (sb, lb, cb, fb) = _overlapping_pair(3)
    m1 = match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(11))
    m2 = match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(11))
    assert m1 is not None and m2 is not None
    np.testing.assert_array_equal(m1.pairs, m2.pairs)
    assert m1.transform.equals(m2.transform, 0.0)
    # A good prior is confirmed without a search.
    mp = match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(0), prior=m1.transform)
    assert mp is not None and mp.runner_up == -1
    np.testing.assert_array_equal(mp.pairs, m1.pairs)
    # Known frames: only gating under the given transform.
    truth = fa.between(fb)
    mk = match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(0), known_transform=truth)
    assert mk.transform.equals(truth, 0.0)
    np.testing.assert_array_equal(sa[mk.pairs[:, 0]], sb[mk.pairs[:, 1]])


def test_match_known_and_rigid_fit():
    rng = np.random.default_rng(5)
    b = rng.uniform(-5, 5, (10, 2))
    t = gtsam.Pose2(1.0, -2.0, 0.7)
    a = t.transformFrom(b.T).T
    th, tr = rigid_fit(a, b)
    assert abs(th - 0.7) < 1e-12 and np.allclose(tr, [1.0, -2.0])
    cov = np.tile(np.eye(2) * 1e-4, (10, 1, 1))
    ids_a = np.arange(10)
    ids_b = np.array([3, 1, 0, 2, 99, 5, 6, 7, 8, 9])
    m = match_known(ids_a, a, cov, ids_b, a[[3, 1, 0, 2, 4, 5, 6, 7, 8, 9]], cov)
    assert m is not None and m.inliers == 9
    assert m.transform.equals(gtsam.Pose2(), 1e-9)
    assert match_known(ids_a[:1], a[:1], cov[:1], ids_a[:1], a[:1], cov[:1]) is None


@pytest.mark.parametrize("seed", range(8))
def test_weighted_rigid_fit_minimizes_the_weighted_squared_error(seed):
    """The closed form against a brute-force search over the angle (the optimal
    translation at a given angle is the weighted centroids' difference)."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 30))
    b = rng.uniform(-5, 5, (k, 2))
    a = gtsam.Pose2(*rng.uniform(-3, 3, 3)).transformFrom(b.T).T + rng.normal(0, 0.3, (k, 2))
    w = rng.uniform(0.01, 5.0, k)

    def cost(theta):
        r = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        rb = b @ r.T
        t = np.average(a - rb, axis=0, weights=w)
        return float(np.sum(w * ((rb + t - a) ** 2).sum(1))), t

    th, t = rigid_fit(a, b, w)
    grid = np.linspace(-np.pi, np.pi, 20001)
    best = min(cost(g)[0] for g in grid)
    assert cost(th)[0] <= best + 1e-9
    np.testing.assert_allclose(t, cost(th)[1], atol=1e-12)


@pytest.mark.parametrize("seed", range(10))
def test_triangles_equal_their_definition(seed):
    """Each landmark with every two of its k nearest (the lower index first on equal
    distances: integer coordinates make many), each triangle once, in the order of its
    sorted vertex triple; vertices by opposite side (shortest first), sides in range."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 40))
    xy = rng.integers(0, 8, (n, 2)).astype(float) if seed % 2 else rng.uniform(0, 15, (n, 2))
    p = MatchParams()
    d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
    k = min(p.neighbors, n - 1)
    tri = set()
    for i in range(n):
        near = sorted(range(n), key=lambda j: (d[i, j], j != i, j))[1 : k + 1]
        for u in range(k):
            for w in range(u + 1, k):
                tri.add(tuple(sorted((i, near[u], near[w]))))
    want_v, want_s = [], []
    for t in sorted(tri):
        opp = [d[t[1], t[2]], d[t[0], t[2]], d[t[0], t[1]]]
        rank = sorted(range(3), key=lambda c: (opp[c], c))
        sides = [opp[c] for c in rank]
        if sides[0] >= p.min_side and sides[2] <= p.max_side:
            want_v.append([t[c] for c in rank])
            want_s.append(sides)
    verts, sides = _triangles_uncached(xy, p)
    assert verts.tolist() == want_v
    np.testing.assert_allclose(sides, np.array(want_s).reshape(-1, 3), rtol=1e-15)


@pytest.mark.parametrize("seed", range(10))
def test_triangle_pairs_equal_brute_force(seed):
    """Every pair of triangles whose sorted sides all agree within the tolerance, ordered
    by B's triangle then A's, on sides quantized so that many sit at the tolerance."""
    rng = np.random.default_rng(seed)
    tol = 0.25

    def sides(count):
        s = np.sort(np.round(rng.uniform(0.5, 6.0, (count, 3)) / 0.05) * 0.05, axis=1)
        return s

    sa, sb = sides(int(rng.integers(0, 300))), sides(int(rng.integers(0, 300)))
    ia, ib = _triangle_pairs(sa, sb, tol)
    want = [(i, j) for j in range(sb.shape[0]) for i in range(sa.shape[0])
            if np.all(np.abs(sa[i] - sb[j]) <= tol)]
    assert list(zip(ia.tolist(), ib.tolist(), strict=True)) == want


@pytest.mark.slow
def test_false_match_rate_on_many_partial_overlaps():
    """Statistical regression: random partial overlaps of every size, 2-5 cm noise."""
    wrong = found = eligible = 0
    for seed in range(120):
        rng = np.random.default_rng(50_000 + seed)
        world = separated_points(rng, int(rng.choice([100, 150])), 30.0)
        rad = float(rng.uniform(4, 8))
        ca = rng.uniform(10, 20, 2)
        ang = rng.uniform(0, 2 * np.pi)
        cb = ca + rng.uniform(0.6, 2.0) * rad * np.array([np.cos(ang), np.sin(ang)])
        sa, la, cva, _ = _local_map(rng, world, ca, rad, float(rng.choice([0.02, 0.03, 0.05])))
        sb, lb, cvb, _ = _local_map(rng, world, cb, rad, 0.03)
        shared = np.intersect1d(sa, sb).size
        m = match_maps(la, cva, lb, cvb, PARAMS, np.random.default_rng(seed))
        eligible += shared >= 8
        if m is not None:
            ok = np.mean(sa[m.pairs[:, 0]] == sb[m.pairs[:, 1]]) >= 0.8
            wrong += not ok
            found += ok and shared >= 8
    assert wrong == 0
    assert found >= 0.95 * eligible


def test_runner_ratio_rejects_a_close_runner_up():
    """The case that corrupted a paper-scale neighborhood: quality 7 against a runner-up
    of 5 passes the margin (2) but not a ratio of 2; a clear winner passes both."""
    from common.config import load
    from robot_agent.association import MatchParams, _accept, _Hyp

    seven = _Hyp(0.0, np.zeros(2), pairs=np.zeros((7, 2), dtype=np.int64))
    plain = MatchParams.from_config(load().association)
    strict = MatchParams.from_config(load(None, {"association.match_runner_ratio": 2.0})
                                     .association)
    assert plain.runner_ratio == 1.0 and strict.runner_ratio == 2.0
    assert _accept(seven, 5, plain) and not _accept(seven, 5, strict)
    assert _accept(seven, 3, strict) and _accept(seven, 0, strict)


def test_max_rms_refuses_a_loose_fit():
    from common.config import load
    from robot_agent.association import MatchParams, _accept, _Hyp

    loose = _Hyp(0.0, np.zeros(2), pairs=np.zeros((8, 2), dtype=np.int64), rms=0.30)
    tight = _Hyp(0.0, np.zeros(2), pairs=np.zeros((8, 2), dtype=np.int64), rms=0.05)
    p = MatchParams.from_config(load(None, {"association.match_max_rms": 0.15}).association)
    assert not _accept(loose, 2, p) and _accept(tight, 2, p)
    assert _accept(loose, 2, MatchParams.from_config(load().association))  # default: no limit


def test_max_chi2_refuses_a_fit_its_covariances_do_not_cover():
    from common.config import load
    from robot_agent.association import MatchParams, _accept, _Hyp

    pairs = np.zeros((6, 2), dtype=np.int64)
    chance = _Hyp(0.0, np.zeros(2), pairs=pairs, d2sum=6 * 3.2, rms=0.13)  # r10 step 121
    true = _Hyp(0.0, np.zeros(2), pairs=pairs, d2sum=6 * 0.5, rms=0.13)
    p = MatchParams.from_config(load(None, {"association.match_max_chi2": 3.0,
                                            "association.match_max_rms": 0.15}).association)
    assert not _accept(chance, 2, p) and _accept(true, 2, p)
    assert _accept(chance, 2, MatchParams.from_config(load().association))  # default: none
    assert load("paper_bound_r10.yaml").association.match_max_chi2 == 3.0


@pytest.mark.parametrize("seed", range(30))
def test_max_chi2_keeps_true_overlaps(seed):
    """Under the maps' own covariances a true overlap's inliers average about chi2 2 (less,
    gated at 9.21): the paper configs' limit of 3 must not refuse it, and the match carries
    that mean."""
    (sa, la, ca, fa), (sb, lb, cb, fb) = _overlapping_pair(seed)
    m = match_maps(la, ca, lb, cb, PARAMS, np.random.default_rng(seed))
    assert m is not None
    strict = MatchParams(min_landmarks=4, tolerance=0.3, chi2=9.21, max_chi2=3.0)
    m2 = match_maps(la, ca, lb, cb, strict, np.random.default_rng(seed))
    assert m2 is not None and np.array_equal(m.pairs, m2.pairs)
    assert 0.0 < m.chi2 < 3.0


def _clustered(rng: np.random.Generator, clusters: int, size: float) -> list[np.ndarray]:
    """Landmarks in tight clusters as in MRCLAM run 6: 2-3 members 0.2-0.35 m apart,
    cluster centres at least 1.7 m apart. One (k, 2) array per cluster."""
    centres = separated_points(rng, clusters, size, sep=1.7)
    out = []
    for c in centres:
        k = int(rng.integers(2, 4))
        ang = rng.uniform(0, 2 * np.pi) + np.arange(k) * 2 * np.pi / k
        rad = rng.uniform(0.12, 0.2)  # members 0.2-0.35 m apart
        out.append(c + rad * np.column_stack((np.cos(ang), np.sin(ang))))
    return out


def _clustered_maps(seed: int, dup_offset: float = 0.25):
    """Map A: every member (2 cm noise). Map B: the same landmarks in another frame (2 cm
    noise) plus, per cluster, one duplicate ``dup_offset`` m outside the cluster (a
    landmark estimate that absorbed cluster-mates' measurements: beyond the gate of every
    member, closer than a metre). Returns A, cov A, B, cov B, true transform (B in A),
    and for each B row the A row it truly is (-1: duplicate)."""
    rng = np.random.default_rng(seed)
    cl = _clustered(rng, 8, 10.0)
    world = np.concatenate(cl)
    sig = 0.02
    a = world + rng.normal(0, sig, world.shape)
    tf = gtsam.Pose2(rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-np.pi, np.pi))
    b_rows, truth = [], []
    start = 0
    for members in cl:
        for j in range(members.shape[0]):
            b_rows.append(world[start + j])
            truth.append(start + j)
        c = members.mean(0)
        away = (members[0] - c) / np.linalg.norm(members[0] - c)
        b_rows.append(members[0] + dup_offset * away)
        truth.append(-1)
        start += members.shape[0]
    bw = np.asarray(b_rows) + rng.normal(0, sig, (len(b_rows), 2))
    b = tf.inverse().transformFrom(bw.T).T  # world (= A frame) -> B frame
    cov_a = np.tile(np.eye(2) * sig**2, (a.shape[0], 1, 1))
    cov_b = np.tile(np.eye(2) * sig**2, (b.shape[0], 1, 1))
    return a, cov_a, b, cov_b, tf, np.asarray(truth)


CLUSTER_KEYS = {
    "association.match_conflict_radius": 0.15,
    "association.match_min_side": 1.0,
    "association.match_min_quality": 8,
}


def test_match_param_keys_default_to_the_simulation_values():
    from common.config import load

    assert MatchParams.from_config(load().association) == MatchParams()
    p = MatchParams.from_config(load(None, CLUSTER_KEYS).association)
    assert (p.conflict_radius, p.min_side, p.min_quality) == (0.15, 1.0, 8)


def test_clustered_constellation_needs_the_cluster_keys():
    """Tight clusters with one mixed duplicate per cluster (MRCLAM run 6): with the
    default conflict radius (1 m) every duplicate is a conflict of the true overlap and
    it is refused; with the cluster keys the true match is found, every pair right."""
    from common.config import load

    default = MatchParams.from_config(load().association)
    clustered = MatchParams.from_config(load(None, CLUSTER_KEYS).association)
    refused = found = 0
    for seed in range(8):
        a, ca, b, cb, tf, truth = _clustered_maps(seed)
        refused += match_maps(a, ca, b, cb, default, np.random.default_rng(0)) is None
        m = match_maps(a, ca, b, cb, clustered, np.random.default_rng(0))
        if m is None:
            continue  # measured: 1 of the 8 (too few triangles left among the duplicates)
        assert np.all(truth[m.pairs[:, 1]] == m.pairs[:, 0]), seed
        assert m.inliers >= 16 and m.conflicts <= 1, seed
        assert abs(m.transform.theta() - tf.theta()) < 0.02, seed
        assert np.hypot(m.transform.x() - tf.x(), m.transform.y() - tf.y()) < 0.05, seed
        found += 1
    assert refused == 8
    assert found >= 7


def test_cluster_keys_still_refuse_chance_alignments():
    """Two unrelated clustered constellations: with the cluster keys (smaller conflict
    radius, fewer triangles) no match is claimed."""
    from common.config import load

    p = MatchParams.from_config(load(None, CLUSTER_KEYS).association)
    claimed = 0
    for seed in range(12):
        a, ca, _, _, _, _ = _clustered_maps(seed)
        _, _, b, cb, _, _ = _clustered_maps(1000 + seed)
        claimed += match_maps(a, ca, b, cb, p, np.random.default_rng(0)) is not None
    assert claimed == 0


# --- the gate's nearest neighbours and one-to-one choice against brute force ---------------


def _brute_gate(a, cov_a, b, cov_b, theta, t, inflate, chi2):
    """Oracle: every B landmark's nearest A landmark over all pairs, its Mahalanobis d2
    with S = cov_a + R cov_b R' + inflate^2 I inverted explicitly, the gate, and the
    one-to-one rule (an A landmark keeps its smallest d2). Returns (pairs, d2 of every B
    landmark, its distance^2 to the nearest A landmark)."""
    rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
    bt = b @ rot.T + t
    dist = ((bt[:, None, :] - a[None, :, :]) ** 2).sum(-1)
    nn = dist.argmin(1)
    d2 = np.empty(len(b))
    for j in range(len(b)):
        s = cov_a[nn[j]] + rot @ cov_b[j] @ rot.T + inflate**2 * np.eye(2)
        nu = bt[j] - a[nn[j]]
        d2[j] = nu @ np.linalg.solve(s, nu)
    best: dict[int, int] = {}
    for j in np.nonzero(d2 < chi2)[0]:
        i = int(nn[j])
        if i not in best or d2[j] < d2[best[i]]:
            best[i] = int(j)
    pairs = sorted((i, j) for i, j in best.items())
    return sorted(pairs, key=lambda p: p[1]), d2, dist[np.arange(len(b)), nn]


@pytest.mark.parametrize("seed", range(12))
def test_gate_nearest_neighbours_equal_brute_force(seed):
    """_Maps.verify and _Maps.score (compiled: robot_agent/match_kernels.py) give the
    inliers, conflicts and counts of the nearest neighbour over all of A, on partial
    overlaps with anisotropic covariances up to 0.3 m^2 and wrong hypotheses."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(5, 300)), int(rng.integers(5, 300))  # small and large maps
    a = rng.uniform(0, 40, (n, 2))
    th0 = rng.uniform(-3, 3)
    r0 = np.array([[np.cos(th0), -np.sin(th0)], [np.sin(th0), np.cos(th0)]])
    k = min(n, m) // 2
    b = np.vstack([(a[:k] - 3.0) @ r0 + rng.normal(0, 0.03, (k, 2)),
                   rng.uniform(0, 40, (m - k, 2))])

    def covs(count, top):
        g = rng.normal(size=(count, 2, 2)) * np.sqrt(rng.uniform(1e-4, top, (count, 1, 1)))
        return g @ g.transpose(0, 2, 1) + 1e-6 * np.eye(2)

    cov_a, cov_b = covs(n, 0.05), covs(m, 0.3)
    p = MatchParams()
    maps = _Maps(a, cov_a, b, cov_b, p)
    # The true transform of the overlap (a = R(th0) b + 3), then random ones.
    hyps = [(th0, np.array([3.0, 3.0]))]
    hyps += [(rng.uniform(-3, 3), rng.uniform(-5, 5, 2)) for _ in range(30)]
    counts = maps.score(np.array([h[0] for h in hyps]), np.array([h[1] for h in hyps]), 0.1)
    for (theta, t), count in zip(hyps, counts, strict=True):
        for inflate in (0.0, 0.15):
            pairs, d2, dist2 = _brute_gate(a, cov_a, b, cov_b, theta, t, inflate, p.chi2)
            h = maps.verify(theta, t, inflate)
            assert [tuple(x) for x in h.pairs.tolist()] == pairs
            inlier = np.zeros(m, bool)
            inlier[[j for _, j in pairs]] = True
            assert h.conflicts == int(np.sum(~inlier & (dist2 < p.conflict_radius**2)))
            np.testing.assert_allclose(h.d2sum, d2[inlier].sum(), rtol=1e-9)
        # score: distinct A landmarks of the gated B landmarks (inflated as given).
        _, d2, _ = _brute_gate(a, cov_a, b, cov_b, theta, t, 0.1, p.chi2)
        rot = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        nn = (((b @ rot.T + t)[:, None, :] - a[None]) ** 2).sum(-1).argmin(1)
        assert count == len(set(nn[d2 < p.chi2].tolist()))
    assert counts[0] >= k // 2  # the true transform gates most of the overlap
