"""Neighborhood maps against the centralized batch solve; bounds, keys, selection."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scene_util import separated_points

from common.messages import Odometry
from robot_agent.association import (
    FrameLink,
    KnownAssociator,
    MatchParams,
    associate_local,
    match_known,
    match_maps,
)
from robot_agent.condense import Condensed
from robot_agent.local_sam import LocalSAM
from robot_agent.neighborhood import (
    MAX_LANDMARK_ID,
    nb_block_key,
    nb_transform_key,
    outvoted,
    resolve_outvoted,
    select_neighbors,
    solve_neighborhood,
)

SB, SR = 0.02, 0.05  # rad, m: measurement noise
PRIOR = 1e-3  # m and rad


def _run(rng, lms, start, steps, sensing=5.0, radius=4.0, s_xy=0.05, s_th=0.01):
    """Unicycle random walk near its start: list of (step, odometry, z, truth ids)."""
    pose = gtsam.Pose2(*start)
    centre = np.asarray(start[:2], dtype=float)
    w = 0.0
    out = []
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
                np.arctan2(q[vis, 1], q[vis, 0]) + rng.normal(0, SB, vis.size),
                r[vis] + rng.normal(0, SR, vis.size),
            )
        )
        out.append((k, odo, z, vis.astype(np.int64)))
    return out


def _local(run, start=None, known=True) -> LocalSAM:
    sam = LocalSAM(PRIOR, PRIOR, start=start)
    oracle = KnownAssociator()
    for k, odo, z, truth in run:
        ids = oracle(truth).ids if known else associate_local(sam, odo, z, SB, SR, 9.21, 25.0).ids
        sam.update(k, odo, z, ids, SB, SR)
    return sam


def _centralized(runs, sams, frames, priors, landmark_init=None):
    """One batch gtsam solve of every robot's raw measurements (truth association).

    ``priors[i]``: the prior mean (reference frame) of robot i's first pose, or None (free).
    ``frames[i]``: pose of robot i's local frame in the reference frame, used only to move
    its local estimate there as initial values. ``landmark_init``: (n, 2) initial landmark
    positions by truth id (default: the local estimates, which needs oracle local ids).
    """
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    noise_br = gtsam.noiseModel.Diagonal.Sigmas([SB, SR])
    for i, (run, sam, frame, prior) in enumerate(zip(runs, sams, frames, priors, strict=True)):

        def x(k, i=i):
            return gtsam.symbol(chr(ord("a") + i), k)

        if prior is not None:
            g.add(
                gtsam.PriorFactorPose2(
                    x(0), gtsam.Pose2(*prior), gtsam.noiseModel.Diagonal.Sigmas([PRIOR] * 3)
                )
            )
        for k, odo, z, truth in run:
            v.insert(x(k), frame.compose(sam.pose_at(k)))
            if odo is not None:
                g.add(
                    gtsam.BetweenFactorPose2(
                        x(k - 1),
                        x(k),
                        gtsam.Pose2(odo.dx, odo.dy, odo.dtheta),
                        gtsam.noiseModel.Diagonal.Sigmas(
                            [odo.sigma_xy, odo.sigma_xy, odo.sigma_theta]
                        ),
                    )
                )
            for (b, r), t in zip(z, truth.tolist(), strict=True):
                lk = gtsam.symbol("l", t)
                g.add(gtsam.BearingRangeFactor2D(x(k), lk, gtsam.Rot2(b), r, noise_br))
                if not v.exists(lk):
                    v.insert(
                        lk,
                        frame.transformFrom(sam.estimate.atPoint2(lk))
                        if landmark_init is None
                        else landmark_init[t],
                    )
    return g, gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()


def _two_robot_world(seed, steps=50):
    rng = np.random.default_rng(seed)
    lms = separated_points(rng, 55, 20.0)
    starts = [np.array([8.0, 10.0, 0.3]), np.array([11.5, 9.5, 2.0])]
    runs = [_run(rng, lms, s, steps) for s in starts]
    return lms, starts, runs


@pytest.mark.parametrize("seed", [0, 1])
def test_known_frames_equal_centralized(seed):
    lms, starts, runs = _two_robot_world(seed)
    sams = [_local(r, start=s) for r, s in zip(runs, starts, strict=True)]
    cms = [s.condense(robot=i, version=len(runs[i]) - 1) for i, s in enumerate(sams)]
    m = match_known(
        cms[0].ids,
        cms[0].lin_point,
        cms[0].covariance_blocks,
        cms[1].ids,
        cms[1].lin_point,
        cms[1].covariance_blocks,
    )
    assert m is not None and m.inliers >= 6
    res = solve_neighborhood(
        cms[0], [cms[1]], [m.link(0, cms[0].ids, 1, cms[1].ids)], k=4, fixed={1: gtsam.Pose2()}
    )
    g, cen = _centralized(runs, sams, [gtsam.Pose2()] * 2, starts)
    assert res.robots == [0, 1] and res.correspondences == m.inliers
    assert res.landmarks == np.union1d(cms[0].ids, cms[1].ids).size
    marg = gtsam.Marginals(g, cen)
    for ms, xy, cov in zip(res.members, res.xy, res.cov, strict=True):
        key = gtsam.symbol("l", ms[0][1])  # oracle: local id == truth id
        assert np.linalg.norm(xy - cen.atPoint2(key)) < 0.01  # m
        ref = marg.marginalCovariance(key)
        assert np.abs(cov - ref).max() < 0.1 * np.abs(ref).max()
    assert res.iterations <= 2  # all factors linear: one Gauss-Newton step
    assert res.time_s > 0 and res.optimize_time_s > 0


def test_unknown_frame_equals_centralized():
    """Robot 1 in its own frame: its transform is a variable; the centralized reference
    has a prior on robot 0's start only, robot 1's first pose free."""
    lms, starts, runs = _two_robot_world(2)
    sam0 = _local(runs[0], start=starts[0])
    sam1 = _local(runs[1])
    cm0, cm1 = sam0.condense(robot=0), sam1.condense(robot=1)
    m = match_known(
        cm0.ids, cm0.lin_point, cm0.covariance_blocks, cm1.ids, cm1.lin_point, cm1.covariance_blocks
    )
    # A poor initial transform: LM must still land on the optimum.
    guess = m.transform.compose(gtsam.Pose2(0.3, -0.2, 0.05))
    link = FrameLink(0, 1, m.link(0, cm0.ids, 1, cm1.ids).pairs, guess)
    res = solve_neighborhood(cm0, [cm1], [link], k=2, max_iterations=20)
    _, cen = _centralized(
        runs, [sam0, sam1], [gtsam.Pose2(), gtsam.Pose2(*starts[1])], [starts[0], None]
    )
    for ms, xy in zip(res.members, res.xy, strict=True):
        assert np.linalg.norm(xy - cen.atPoint2(gtsam.symbol("l", ms[0][1]))) < 0.01
    t, ref = res.transforms[1], cen.atPose2(gtsam.symbol("b", 0))
    assert np.hypot(t.x() - ref.x(), t.y() - ref.y()) < 0.01
    assert abs(t.theta() - ref.theta()) < 2e-3
    # Warm start from the solution: no worse, and converges at once.
    again = solve_neighborhood(cm0, [cm1], [link], k=2, initial=res)
    assert again.iterations <= res.iterations
    assert np.abs(again.xy - res.xy).max() < 1e-4
    # Dense and gtsam.Marginals covariances agree.
    mg = solve_neighborhood(cm0, [cm1], [link], initial=res, covariance_method="marginals")
    assert np.abs(mg.cov - again.cov).max() < 1e-8 * np.abs(again.cov).max()


def test_unlabeled_end_to_end_from_constellations():
    lms, starts, runs = _two_robot_world(3, steps=60)
    sams = [_local(r, known=False) for r in runs]  # own frames, unlabeled
    cms = [s.condense(robot=i) for i, s in enumerate(sams)]
    m = match_maps(
        cms[0].lin_point,
        cms[0].covariance_blocks,
        cms[1].lin_point,
        cms[1].covariance_blocks,
        MatchParams(),
        np.random.default_rng(0),
    )
    assert m is not None
    truth = gtsam.Pose2(*starts[0]).between(gtsam.Pose2(*starts[1]))
    res = solve_neighborhood(cms[0], [cms[1]], [m.link(0, cms[0].ids, 1, cms[1].ids)], k=4)
    # Against the truth: as good as the two local maps allow (a few cm).
    err = truth.between(res.transforms[1])
    assert np.hypot(err.x(), err.y()) < 0.15 and abs(err.theta()) < np.radians(1.0)
    # Against the centralized solve (truth association, robot 0's frame, robot 1 free).
    truth_xy = gtsam.Pose2(*starts[0]).transformTo(lms.T).T
    _, cen = _centralized(runs, sams, [gtsam.Pose2(), truth], [np.zeros(3), None], truth_xy)
    ref = cen.atPose2(gtsam.symbol("b", 0))
    t = res.transforms[1]
    assert np.hypot(t.x() - ref.x(), t.y() - ref.y()) < 0.02
    assert abs(t.theta() - ref.theta()) < 2e-3
    # Every fused landmark sits on a centralized one (nearest, robot 0's frame).
    cen_xy = np.array(
        [
            cen.atPoint2(gtsam.symbol("l", t))
            for t in np.union1d(
                np.concatenate([r[3] for r in runs[0]]), np.concatenate([r[3] for r in runs[1]])
            )
        ]
    )
    dd = np.sqrt(((res.xy[:, None, :] - cen_xy[None]) ** 2).sum(-1))
    near = dd.argmin(1)
    assert np.percentile(dd.min(1), 90) < 0.01
    # The rest within their own uncertainty (unlabeled association may discard a few
    # measurements that the truth-associated centralized solve uses).
    nu = res.xy - cen_xy[near]
    assert np.einsum("ki,kij,kj->k", nu, np.linalg.inv(res.cov), nu).max() < 9.21
    assert res.landmarks == cen_xy.shape[0] == np.unique(near).size  # no duplicates
    rep = res.report()
    assert len(rep) == res.landmarks
    assert rep.member_lists() == [[tuple(x) for x in ms] for ms in res.members]
    assert np.array_equal(rep.xy.numpy(), res.xy)
    assert np.array_equal(rep.cov.numpy().reshape(-1, 2, 2), res.cov)
    assert res.report_transforms()[0][0] == 1


def _synthetic(robot: int, ids, xy, version=0, sigma=0.02) -> Condensed:
    n = len(ids)
    h = np.eye(2 * n) / sigma**2
    return Condensed(
        np.asarray(ids, dtype=np.int64), np.asarray(xy, float), h, np.zeros(2 * n), robot, version
    )


def test_bound_selection_and_chains():
    rng = np.random.default_rng(0)
    world = rng.uniform(0, 10, (12, 2))
    frames = {r: gtsam.Pose2(*rng.uniform(-2, 2, 2), rng.uniform(-1, 1)) for r in range(5)}
    cms = {
        r: _synthetic(r, np.arange(12) + 10 * r, frames[r].transformTo(world.T).T, version=r)
        for r in range(5)
    }

    def link(a, b, n=6):
        pairs = np.column_stack((np.arange(n) + 10 * a, np.arange(n) + 10 * b))
        return FrameLink(a, b, pairs, frames[a].between(frames[b]))

    # Policy: verified matches only, most correspondences, then freshest, then lowest id.
    versions = {r: cms[r].version for r in range(5)}
    sel = select_neighbors(0, versions, {1: 5, 2: 9, 3: 5, 4: 0}, k=3)
    assert sel == [2, 3]
    assert select_neighbors(0, versions, {}, k=4) == []
    assert select_neighbors(0, versions, {}, k=4, known_frames=True) == [4, 3, 2]
    with pytest.raises(ValueError):
        solve_neighborhood(cms[0], [cms[1], cms[2], cms[3], cms[4]], [], k=4)
    # A chain 0-1-2 (2 linked to 1 only) places 2 through 1; 3 has no link: dropped.
    res = solve_neighborhood(cms[0], [cms[1], cms[2], cms[3]], [link(0, 1), link(1, 2)], k=4)
    assert res.robots == [0, 1, 2] and res.dropped == [3]
    assert len(res.robots) <= 4
    for r in (1, 2):
        assert res.transforms[r].equals(frames[0].between(frames[r]), 1e-6)
    np.testing.assert_allclose(res.position(2, 25), frames[0].transformTo(world[5]), atol=1e-6)
    # A stale warm start far from the links' frame is ignored (the match moved).
    stale = solve_neighborhood(cms[0], [cms[1]], [link(0, 1)], k=2)
    stale.transforms[1] = gtsam.Pose2(5.0, 5.0, 2.0)
    again = solve_neighborhood(cms[0], [cms[1]], [link(0, 1)], k=2, initial=stale)
    assert again.transforms[1].equals(frames[0].between(frames[1]), 1e-6)
    # One landmark of 1 claimed by two of 0's: the second is refused, nothing merges twice.
    bad = FrameLink(
        0, 1, np.array([[0, 10], [1, 10], [2, 12], [3, 13]]), frames[0].between(frames[1])
    )
    res2 = solve_neighborhood(cms[0], [cms[1]], [bad], k=2)
    assert res2.rejected == 1
    assert all(len({r for r, _ in ms}) == len(ms) for ms in res2.members)


def test_keys_distinct_over_range():
    robots = [0, 1, 9_999, 10_000, 2**24 - 1]
    blocks = [0, 1, 999_999, 2**40]
    keys = {nb_block_key(i) for i in blocks} | {nb_transform_key(r) for r in robots}
    keys |= {gtsam.symbol("x", 400), gtsam.symbol("l", 1_000_000), gtsam.symbol("c", 0)}
    assert len(keys) == len(blocks) + len(robots) + 3
    sym = gtsam.Symbol(nb_block_key(2**40))
    assert chr(sym.chr()) == "b" and sym.index() == 2**40


def _map_gaussian_error(cm: Condensed, frame: gtsam.Pose2, pts: np.ndarray) -> float:
    """The condensed map's negative log density (constant as in its factor) at landmarks
    ``pts`` (n, 2) in the owner's frame, its frame at ``frame``."""
    x = np.asarray([frame.transformTo(p) for p in pts]).reshape(-1)
    r, b = cm.sqrt_information
    d = x - cm.lin_point.reshape(-1)
    return 0.5 * d @ cm.information @ d - cm.vector @ d + 0.5 * b @ b


# Landmarks 3, 0 of a 5-landmark map in block 0, 4, 1 in block 1, landmark 2 a centroid:
# the variables hold them out of the map's own order.
_SLOTS = [(1, 1), (1, 0), (2, 0), (0, 0), (0, 1)]


def _blocked_map(rng):
    from robot_agent.neighborhood import _layout

    n = 5
    a = rng.normal(size=(2 * n, 2 * n))
    cm = Condensed(
        np.arange(n), rng.normal(size=(n, 2)), a.T @ a + np.eye(2 * n), rng.normal(size=2 * n), 1, 0
    )
    keys = [nb_block_key(0), nb_block_key(1), gtsam.symbol("c", 0)]
    layout = _layout([(keys[k], pos) for k, pos in _SLOTS])
    return cm, keys, layout


def _random_values(rng, keys, tkey=None, frame=None):
    v = gtsam.Values()
    if tkey is not None:
        v.insert(tkey, frame)
    for k, dim in zip(keys, (4, 4, 2), strict=True):
        v.insert(k, rng.normal(size=dim))
    return v


def test_transform_factor_jacobians_numerically():
    """A map's factor over landmark blocks that hold its landmarks out of its own order
    (and a centroid): analytic Jacobians against finite differences, and the residual is
    the condensed Gaussian of the landmarks read back in the map's order."""
    from robot_agent.neighborhood import _transform_factor

    rng = np.random.default_rng(1)
    cm, keys, layout = _blocked_map(rng)
    tkey = nb_transform_key(1)
    f = _transform_factor(cm, tkey, layout)
    v = _random_values(rng, keys, tkey, gtsam.Pose2(0.4, -0.3, 0.8))
    order = gtsam.Ordering()
    for k in [tkey] + keys:
        order.push_back(k)
    g = gtsam.GaussianFactorGraph()
    g.add(f.linearize(v))
    jac, _ = g.jacobian(order)
    e0 = f.unwhitenedError(v)
    num = np.zeros_like(jac)
    eps = 1e-6
    col = 0
    for k in [tkey] + keys:
        dim = 3 if k == tkey else v.atVector(k).shape[0]
        for d in range(dim):
            w = gtsam.Values(v)
            delta = np.zeros(dim)
            delta[d] = eps
            if k == tkey:
                w.update(k, v.atPose2(k).retract(delta))
            else:
                w.update(k, v.atVector(k) + delta)
            num[:, col] = (f.unwhitenedError(w) - e0) / eps
            col += 1
    assert np.abs(jac - num).max() < 1e-4 * max(1.0, np.abs(num).max())
    pts = np.array([v.atVector(keys[k])[2 * pos : 2 * pos + 2] for k, pos in _SLOTS])
    assert f.error(v) == pytest.approx(_map_gaussian_error(cm, v.atPose2(tkey), pts), rel=1e-9)
    r, b = cm.sqrt_information
    assert np.allclose(r.T @ b, cm.vector)


def test_transform_factor_of_one_map_in_two_layouts():
    """One map's factor is built from parts cached per point order: two layouts of the same
    map, built in turn (each twice), each give its own condensed Gaussian, never the
    other's parts."""
    from robot_agent.neighborhood import _layout, _transform_factor

    rng = np.random.default_rng(3)
    cm, keys, layout_a = _blocked_map(rng)
    swapped = [(1 - k if k < 2 else k, pos) for k, pos in _SLOTS]  # blocks 0 and 1 swapped
    layout_b = _layout([(keys[k], pos) for k, pos in swapped])
    assert [c.tolist() for c in layout_a.cols] != [c.tolist() for c in layout_b.cols]
    tkey = nb_transform_key(1)
    frame = gtsam.Pose2(0.4, -0.3, 0.8)
    for slots, layout in ((_SLOTS, layout_a), (swapped, layout_b)) * 2:
        f = _transform_factor(cm, tkey, layout)
        v = _random_values(rng, keys, tkey, frame)
        pts = np.array([v.atVector(keys[k])[2 * pos : 2 * pos + 2] for k, pos in slots])
        assert f.error(v) == pytest.approx(_map_gaussian_error(cm, frame, pts), rel=1e-9)


def test_linear_factor_is_the_condensed_gaussian():
    """The own (or a fixed-frame) map's linear factor over out-of-order blocks equals the
    condensed Gaussian at any landmark values, with or without a frame."""
    from robot_agent.neighborhood import _linear_factor

    rng = np.random.default_rng(2)
    cm, keys, layout = _blocked_map(rng)
    for frame in (None, gtsam.Pose2(0.4, -0.3, 0.8)):
        f = _linear_factor(cm, layout, frame)
        for _ in range(5):
            v = _random_values(rng, keys)
            pts = np.array([v.atVector(keys[k])[2 * pos : 2 * pos + 2] for k, pos in _SLOTS])
            want = _map_gaussian_error(cm, frame or gtsam.Pose2(), pts)
            assert f.error(v) == pytest.approx(want, rel=1e-9)


def test_three_robots_unknown_frames_equal_centralized():
    rng = np.random.default_rng(9)
    lms = separated_points(rng, 60, 20.0)
    starts = [np.array([8.0, 10.0, 0.3]), np.array([11.5, 9.5, 2.0]), np.array([10, 12.5, -1.0])]
    runs = [_run(rng, lms, s, 40) for s in starts]
    sams = [_local(r) for r in runs]  # every robot in its own frame
    cms = [s.condense(robot=i, version=39) for i, s in enumerate(sams)]
    links = []
    for a, b in ((0, 1), (1, 2), (0, 2)):
        m = match_known(
            cms[a].ids,
            cms[a].mean,
            cms[a].covariance_blocks,
            cms[b].ids,
            cms[b].mean,
            cms[b].covariance_blocks,
        )
        links.append(m.link(a, cms[a].ids, b, cms[b].ids))
    res = solve_neighborhood(cms[0], cms[1:], links, k=3)
    assert res.robots == [0, 1, 2] and not res.dropped and res.rejected == 0
    s0 = gtsam.Pose2(*starts[0])
    frames = [gtsam.Pose2()] + [s0.between(gtsam.Pose2(*s)) for s in starts[1:]]
    truth_xy = s0.transformTo(lms.T).T
    _, cen = _centralized(runs, sams, frames, [np.zeros(3), None, None], truth_xy)
    for ms, xy in zip(res.members, res.xy, strict=True):
        assert np.linalg.norm(xy - cen.atPoint2(gtsam.symbol("l", ms[0][1]))) < 0.01
        assert len({lid for _, lid in ms}) == 1  # only same-truth landmarks merged
    for r, ch in ((1, "b"), (2, "c")):
        t, ref = res.transforms[r], cen.atPose2(gtsam.symbol(ch, 0))
        assert np.hypot(t.x() - ref.x(), t.y() - ref.y()) < 0.01


def _outvote_world():
    """Three robots' maps of one world, robot 1's frame and robot 2's frame moved: a
    2-member cluster P seen over-split by robot 2 (three copies, none paired), a 3-member
    cluster Q of which robot 2 paired two members and has one more of its own (as many as
    the others), a cluster R only robot 2 saw, and four single landmarks every map pairs
    (the frames' anchors)."""
    p = [(0.0, 0.0), (0.2, 0.0)]
    q = [(5.0, 0.0), (5.2, 0.1), (5.0, 0.25)]
    singles = [(0.0, 5.0), (5.0, 5.0), (10.0, 2.0), (-3.0, -3.0)]
    r_only = [(8.0, -4.0), (8.2, -4.1)]
    frames = {0: gtsam.Pose2(), 1: gtsam.Pose2(1.0, -2.0, 0.3), 2: gtsam.Pose2(-1.5, 0.5, -0.2)}
    world = {0: p + q + singles, 1: p + q + singles}
    # Robot 2: singles 0-3 (ids 0-3), P as three copies (ids 4-6), Q's first two (7, 8)
    # and a copy of its third (9), R (10, 11).
    world[2] = singles + [(-0.02, 0.01), (0.1, -0.03), (0.22, 0.02)] + q[:2] + [(5.03, 0.22)] \
        + r_only
    cms = {}
    for r, pts in world.items():
        local = frames[r].transformTo(np.asarray(pts, float).T).T
        cms[r] = _synthetic(r, np.arange(len(pts)), local, version=r)
    # 0 and 1 pair everything (ids equal); 2 pairs its singles and Q's first two members.
    two = np.array([[5 + k, k] for k in range(4)] + [[2, 7], [3, 8]], np.int64)
    links = [
        FrameLink(0, 1, np.column_stack([np.arange(9)] * 2), frames[0].between(frames[1])),
        FrameLink(0, 2, two, frames[0].between(frames[2])),
        FrameLink(1, 2, two, frames[1].between(frames[2])),
    ]
    return cms, links


def test_outvoted_copies_are_those_of_a_map_that_paired_none_of_a_cluster():
    cms, links = _outvote_world()
    res = solve_neighborhood(cms[0], [cms[1], cms[2]], links, k=3)
    assert res.robots == [0, 1, 2]
    # P: robot 2's three copies paired with nobody while 0 and 1 agree: outvoted. Q: robot
    # 2 paired two members, so its third is kept; R: nobody else there, kept.
    assert outvoted(res, 0.6, 2) == {2: [4, 5, 6]}
    assert outvoted(res, 0.6, 3) == {}  # P's landmarks merge two robots, not three
    # Robot 2 with one more member of Q than anyone else (two paired, two of its own):
    # both of its own are outvoted; with as many as another robot, none would be.
    cms[2] = _synthetic(2, np.append(cms[2].ids, 12), np.vstack(
        [cms[2].lin_point, gtsam.Pose2(-1.5, 0.5, -0.2).transformTo(np.array([5.1, 0.35]))]))
    res = solve_neighborhood(cms[0], [cms[1], cms[2]], links, k=3)
    assert outvoted(res, 0.6, 2) == {2: [4, 5, 6, 9, 12]}
    # The radius says what a cluster is: at 5 cm each agreed landmark is a cluster with the
    # copies within 5 cm of it (P's 4 and 6, Q's extra 9, which now merged nothing there);
    # P's middle copy 5, 10 cm from both, is a cluster of its own.
    assert outvoted(res, 0.05, 2) == {2: [4, 6, 9]}


def test_outvoted_takes_the_larger_coalition():
    """Robots 0, 1 and 2 pair a 2-member cluster; robots 3 and 4 pair their own versions of
    it (10 cm off) with each other only: those copies go, merged or not. Every map pairs
    the four single landmarks."""
    singles = np.array([(0.0, 5.0), (5.0, 5.0), (10.0, 2.0), (-3.0, -3.0)])
    cluster = np.array([(0.0, 0.0), (0.2, 0.0)])
    cms = {r: _synthetic(r, np.arange(6), np.vstack([singles, cluster + (0.1 if r > 2 else 0)]),
                         version=r) for r in range(5)}
    every, four = np.column_stack([np.arange(6)] * 2), np.column_stack([np.arange(4)] * 2)
    links = [FrameLink(0, r, every if r < 3 else four, gtsam.Pose2()) for r in range(1, 5)]
    links.append(FrameLink(3, 4, every, gtsam.Pose2()))
    res = solve_neighborhood(cms[0], [cms[r] for r in range(1, 5)], links, k=5)
    assert sorted(len(ms) for ms in res.members) == [2, 2, 3, 3, 5, 5, 5, 5]
    assert outvoted(res, 0.6, 2) == {3: [4, 5], 4: [4, 5]}
    # Solved again without them, the link 3-4's pairs that name them are gone as well (not
    # refused as unknown ids), and the maps of 3 and 4 keep their single landmarks only.
    again = resolve_outvoted(res, cms[0], [cms[r] for r in range(1, 5)], links, 0.6, 2, k=5)
    assert again.outvoted == 4 and again.rejected == res.rejected == 0
    assert sorted(len(ms) for ms in again.members) == [3, 3, 5, 5, 5, 5]


def test_resolve_outvoted_is_the_solve_without_the_copies():
    """The second solve equals a plain solve of the marginalized maps with the links'
    pairs that name the copies removed (exactly: same graph), the copies gone and every
    other member kept; and with nothing outvoted the first result comes back unchanged."""
    cms, links = _outvote_world()
    first = solve_neighborhood(cms[0], [cms[1], cms[2]], links, k=3)
    again = resolve_outvoted(first, cms[0], [cms[1], cms[2]], links, 0.6, 2, k=3)
    assert again.outvoted == 3 and again.time_s >= first.time_s
    members = {m for ms in again.members for m in ms}
    assert members == {m for ms in first.members for m in ms} - {(2, 4), (2, 5), (2, 6)}
    sub = cms[2].marginal([0, 1, 2, 3, 7, 8, 9, 10, 11])
    ref = solve_neighborhood(cms[0], [cms[1], sub], links, k=3, initial=first)
    assert ref.members == again.members
    np.testing.assert_array_equal(ref.xy, again.xy)
    assert resolve_outvoted(first, cms[0], [cms[1], cms[2]], links, 0.6, 4, k=3) is first


def _random_gaussian_map(rng, robot, xy, sigma=0.03) -> Condensed:
    """A condensed map with a random dense information (correlated landmarks) around
    ``xy`` (its own frame), its mean off the linearization point."""
    n = len(xy)
    m = rng.normal(size=(2 * n, 2 * n))
    h = (m @ m.T / (2 * n) + np.eye(2 * n)) / sigma**2
    return Condensed(np.arange(n, dtype=np.int64), np.asarray(xy, float)
                     + rng.normal(0, 0.01, (n, 2)), h, rng.normal(0, 1.0 / sigma, 2 * n),
                     robot, 0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_tied_centroid_equals_the_linear_least_squares_with_the_mean_substituted(seed):
    """Frames fixed, every factor is linear, so the fused map is a least-squares problem:
    robot 2's centroid landmark replaced by the mean of the two landmarks it is tied to
    (substitution, the exact constraint) gives the oracle, solved with numpy. The tie is
    not a landmark of the result."""
    rng = np.random.default_rng(seed)
    world = rng.uniform(0, 6, (6, 2))
    cms = {r: _random_gaussian_map(rng, r, world) for r in (0, 1)}
    # Robot 2 saw landmarks 0-3; its "landmark 4" is one point near the mean of 4 and 5.
    cms[2] = _random_gaussian_map(rng, 2, np.vstack([world[:4], world[4:6].mean(0)]))
    every = np.column_stack([np.arange(6)] * 2)
    links = [FrameLink(0, 1, every, gtsam.Pose2()),
             FrameLink(0, 2, every[:4], gtsam.Pose2()), FrameLink(1, 2, every[:4], gtsam.Pose2())]
    fixed = {1: gtsam.Pose2(), 2: gtsam.Pose2()}
    res = solve_neighborhood(cms[0], [cms[1], cms[2]], links, k=3, fixed=fixed,
                             ties=[([(2, 4)], [(0, 4), (0, 5)])])
    assert res.landmarks == 6 and all((2, 4) not in ms for ms in res.members)
    # The oracle: unknowns z (6 landmarks x 2); map r says R_r (S_r z - x0_r) = b_r.
    rows, rhs = [], []
    for r, cm in cms.items():
        s = np.zeros((2 * cm.size, 12))
        for k in range(cm.size):
            src = [k] if not (r == 2 and k == 4) else [4, 5]
            for j in src:
                s[2 * k:2 * k + 2, 2 * j:2 * j + 2] = np.eye(2) / len(src)
        rr, b = cm.sqrt_information
        rows.append(rr @ s)
        rhs.append(b + rr @ cm.lin_point.reshape(-1))
    z = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0].reshape(6, 2)
    order = [ms[0][1] for ms in res.members]  # each landmark's robot-0 id
    np.testing.assert_allclose(res.xy, z[order], atol=1e-5)


def test_outvoted_copies_kept_as_their_centroid():
    """``resolve_outvoted(..., centroid_sigma)``: robot 2's outvoted copies of cluster P
    (10 cm off in x) are kept as one centroid tied to the mean of P's agreed landmarks:
    the same members are reported as when they are dropped, P moves toward robot 2's
    version by less than its offset, and with the tie widened to 1 km the result is the
    dropped one. It is the plain solve of robot 2's map with the copies made a centroid."""
    cms, links = _outvote_world()
    shifted = cms[2].lin_point.copy()
    shifted[4:7] += gtsam.Pose2(-1.5, 0.5, -0.2).rotation().unrotate(gtsam.Point2(0.1, 0.0))
    cms[2] = Condensed(cms[2].ids, shifted, cms[2].information, cms[2].vector, 2, 2)
    first = solve_neighborhood(cms[0], [cms[1], cms[2]], links, k=3)
    dropped = resolve_outvoted(first, cms[0], [cms[1], cms[2]], links, 0.6, 2, k=3)
    tied = resolve_outvoted(first, cms[0], [cms[1], cms[2]], links, 0.6, 2, 0.0, k=3)
    wide = resolve_outvoted(first, cms[0], [cms[1], cms[2]], links, 0.6, 2, 1e3, k=3)
    assert tied.members == dropped.members == wide.members and tied.outvoted == 3
    p_rows = [dropped.row(0, 0), dropped.row(0, 1)]
    np.testing.assert_allclose(dropped.xy[p_rows], [(0.0, 0.0), (0.2, 0.0)], atol=1e-9)
    moved = tied.xy[p_rows] - dropped.xy[p_rows]
    assert np.all((moved[:, 0] > 0.01) & (moved[:, 0] < 0.1)), moved
    np.testing.assert_allclose(wide.xy, dropped.xy, atol=1e-6)
    # P is cluster 0 of the first solve's clusters: the centroid's id is MAX_LANDMARK_ID.
    sub = cms[2].centroids([[4, 5, 6]], [MAX_LANDMARK_ID], 0.0)
    ref = solve_neighborhood(cms[0], [cms[1], sub], links, k=3, initial=first,
                             ties=[([(2, MAX_LANDMARK_ID)], [(0, 0), (1, 0), (0, 1), (1, 1)])])
    np.testing.assert_allclose(ref.xy, tied.xy, atol=1e-12)


def _whole_problem(cms, n, points):
    """The whitened residuals of condensed maps ``cms`` (robot -> map; robot 0 the owner,
    frame fixed at the origin) over ``v = [n landmarks x, y (owner's frame), then x, y,
    theta of robot 1's frame, robot 2's, ...]``: a scipy least-squares oracle.
    ``points(r, z)``: robot r's map points in the owner's frame, from the landmarks ``z``
    (n, 2), in its map's order."""

    def residuals(v):
        z = v[: 2 * n].reshape(n, 2)
        out = []
        for r, cm in cms.items():
            x, y, th = (0.0, 0.0, 0.0) if r == 0 else v[2 * n + 3 * (r - 1):2 * n + 3 * r]
            rot_t = np.array([[np.cos(th), np.sin(th)], [-np.sin(th), np.cos(th)]])
            q = (points(r, z) - (x, y)) @ rot_t.T
            rr, b = cm.sqrt_information
            out.append(rr @ (q.reshape(-1) - cm.lin_point.reshape(-1)) - b)
        return np.concatenate(out)

    return residuals


def test_ties_with_unknown_frames_equal_a_scipy_least_squares_oracle():
    """Frames unknown, the owner's map and robot 3's each hold one centroid of landmarks 4
    and 5, both tied to robot 1's (the targets name two members of each landmark: the
    mean is over landmarks). The oracle: scipy's nonlinear least squares over the
    landmarks and frames with each centroid replaced by the mean (substitution). Dense
    covariances equal gtsam.Marginals' with the tie in the graph."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(5)
    world = rng.uniform(0, 6, (6, 2))
    frames = {0: gtsam.Pose2(), 1: gtsam.Pose2(0.5, -1.0, 0.3), 2: gtsam.Pose2(-1.0, 0.4, -0.5),
              3: gtsam.Pose2(0.2, 0.8, 1.1)}
    c = MAX_LANDMARK_ID
    cms, src = {}, {}
    for r, f in frames.items():
        full = r in (1, 2)
        pts = world if full else np.vstack([world[:4], world[4:6].mean(0)])
        cm = _random_gaussian_map(rng, r, f.transformTo(pts.T).T)
        ids = np.arange(6) if full else np.array([0, 1, 2, 3, c])
        cms[r] = Condensed(ids, cm.lin_point, cm.information, cm.vector, r, 0)
        src[r] = [[k] for k in range(6)] if full else [[0], [1], [2], [3], [4, 5]]
    every, four = np.column_stack([np.arange(6)] * 2), np.column_stack([np.arange(4)] * 2)
    links = [FrameLink(0, 1, four, frames[1]), FrameLink(0, 2, four, frames[2]),
             FrameLink(0, 3, four, frames[3]), FrameLink(1, 2, every, frames[1].between(frames[2]))]
    ties = [([(0, c), (3, c)], [(1, 4), (2, 4), (1, 5)])]
    kw = {"k": 4, "ties": ties}
    res = solve_neighborhood(cms[0], [cms[1], cms[2], cms[3]], links, **kw)
    assert res.robots == [0, 1, 2, 3] and res.landmarks == 6
    assert all(m[1] != c for ms in res.members for m in ms)

    residuals = _whole_problem(cms, 6, lambda r, z: np.array([z[s].mean(0) for s in src[r]]))

    v0 = np.concatenate([world.reshape(-1)] + [[f.x(), f.y(), f.theta()]
                                                for r, f in frames.items() if r])
    sol = least_squares(residuals, v0, xtol=1e-14, ftol=1e-14, gtol=1e-14).x
    order = [next(lid for r, lid in ms if r == 1) for ms in res.members]
    np.testing.assert_allclose(res.xy, sol[:12].reshape(6, 2)[order], atol=1e-5)
    for r in (1, 2, 3):
        t = res.transforms[r]
        np.testing.assert_allclose([t.x(), t.y(), t.theta()], sol[9 + 3 * r:12 + 3 * r],
                                   atol=1e-5)
    marg = solve_neighborhood(cms[0], [cms[1], cms[2], cms[3]], links,
                              covariance_method="marginals", **kw)
    np.testing.assert_allclose(res.cov, marg.cov, rtol=1e-6, atol=1e-12)


def test_a_centroid_whose_targets_are_not_in_the_solve_is_marginalized_out():
    """Robots 0 and 5 (outvoted) held robots 1-3 in the neighborhood only through their
    copies' pairs: without them 1-4 are not anchored, so the tie has no target. Its
    centroids then are free variables of their own maps (marginalized out, in effect):
    the result is the dropped one, not the first solve given back."""
    singles = np.array([(0.0, 5.0), (5.0, 5.0), (10.0, 2.0), (-3.0, -3.0)])
    cluster = np.array([(0.0, 0.0), (0.2, 0.0)])
    cms = {r: _synthetic(r, np.arange(6), np.vstack(
        [singles, cluster + (0.1 if r in (0, 4) else 0)]), version=r) for r in range(6)}
    every, four = np.column_stack([np.arange(6)] * 2), np.column_stack([np.arange(4)] * 2)
    links = [FrameLink(0, 4, np.array([[0, 0], [4, 4], [5, 5]]), gtsam.Pose2()),
             FrameLink(0, 5, four, gtsam.Pose2())]
    links += [FrameLink(4, q, four, gtsam.Pose2()) for q in (1, 2, 3)]
    links += [FrameLink(a, b, every, gtsam.Pose2()) for a, b in ((1, 2), (1, 3), (2, 3))]
    others = [cms[r] for r in range(1, 6)]
    first = solve_neighborhood(cms[0], others, links, k=6)
    assert outvoted(first, 0.6, 2) == {0: [1, 2, 3, 4, 5], 4: [4, 5], 5: [1, 2, 3, 4, 5]}
    dropped = resolve_outvoted(first, cms[0], others, links, 0.6, 2, k=6)
    tied = resolve_outvoted(first, cms[0], others, links, 0.6, 2, 0.0, k=6)
    assert tied is not first and tied.outvoted == dropped.outvoted == 12
    assert tied.robots == dropped.robots == [0] and tied.members == dropped.members
    np.testing.assert_allclose(tied.xy, dropped.xy, atol=1e-9)
    np.testing.assert_allclose(tied.cov, dropped.cov, rtol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_four_correlated_maps_in_unknown_frames_equal_least_squares_and_marginals(seed):
    """Four maps in unknown frames (correlated random Gaussians, means off their
    linearization points), sharing landmarks 0-5, each with three that only it holds. The
    oracle for the estimate is scipy's least squares over every landmark and frame; for
    the dense covariances, gtsam.Marginals of the same graph at the same solution."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(seed)
    world = rng.uniform(0, 8, (18, 2))
    frames = {0: gtsam.Pose2(), 1: gtsam.Pose2(0.7, -1.0, 0.4), 2: gtsam.Pose2(-1.2, 0.3, -0.6),
              3: gtsam.Pose2(0.1, 1.1, 1.3)}
    seen = {r: np.r_[np.arange(6), 6 + 3 * r + np.arange(3)] for r in frames}
    cms = {r: _random_gaussian_map(rng, r, f.transformTo(world[seen[r]].T).T)
           for r, f in frames.items()}
    shared = np.column_stack([np.arange(6)] * 2)
    links = [FrameLink(0, r, shared, frames[r]) for r in (1, 2, 3)]
    links.append(FrameLink(1, 2, shared, frames[1].between(frames[2])))
    res = solve_neighborhood(cms[0], [cms[1], cms[2], cms[3]], links, k=4)
    assert res.robots == [0, 1, 2, 3] and res.landmarks == 18
    assert sum(len(ms) == 1 for ms in res.members) == 12  # three alone in each map

    residuals = _whole_problem(cms, 18, lambda r, z: z[seen[r]])

    v0 = np.concatenate([world.reshape(-1)] + [[f.x(), f.y(), f.theta()]
                                                for r, f in frames.items() if r])
    sol = least_squares(residuals, v0, xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    truth_of = {(r, lid): int(seen[r][lid]) for r in frames for lid in range(9)}
    order = [truth_of[ms[0]] for ms in res.members]
    np.testing.assert_allclose(res.xy, sol[:36].reshape(18, 2)[order], atol=1e-5)
    for r in (1, 2, 3):
        t = res.transforms[r]
        np.testing.assert_allclose([t.x(), t.y(), t.theta()], sol[33 + 3 * r:36 + 3 * r],
                                   atol=1e-5)
    marg = solve_neighborhood(cms[0], [cms[1], cms[2], cms[3]], links, k=4,
                              covariance_method="marginals")
    np.testing.assert_array_equal(marg.xy, res.xy)
    np.testing.assert_allclose(res.cov, marg.cov, rtol=1e-8, atol=1e-14)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_owners_map_alone_is_its_own_gaussian_with_no_solve(seed):
    """No other map: the neighborhood is the owner's condensed map itself, its mean
    ``lin_point + H^-1 eta`` and marginal covariances (numpy's inverse as the oracle), with
    no Levenberg-Marquardt; gtsam's solve and Marginals of the same factor agree."""
    rng = np.random.default_rng(seed)
    g = _random_gaussian_map(rng, 0, rng.uniform(0, 8, (7, 2)))
    ids = np.array([40, 7, 19, 3, 88, 12, 5])  # unsorted: results are in members' order
    cm = Condensed(ids, g.lin_point, g.information, g.vector, 0, 0)
    # Robot 1 shares one landmark only: dropped, so the owner's map is alone.
    other = _synthetic(1, [0, 1], [(1.0, 1.0), (2.0, 0.0)])
    links = [FrameLink(0, 1, np.array([[7, 0]]), gtsam.Pose2())]
    res = solve_neighborhood(cm, [other], links)
    assert res.dropped == [1] and res.robots == [0]
    cov = np.linalg.inv(cm.information)
    mean = cm.lin_point + (cov @ cm.vector).reshape(-1, 2)
    order = np.argsort(ids)
    assert res.iterations == 0 and res.members == [[(0, int(i))] for i in ids[order]]
    np.testing.assert_allclose(res.xy, mean[order], rtol=0, atol=1e-12)
    blocks = cov.reshape(7, 2, 7, 2)[np.arange(7), :, np.arange(7), :]
    np.testing.assert_allclose(res.cov, blocks[order], rtol=1e-10)
    solved = solve_neighborhood(cm, [other], links, covariance_method="marginals")
    assert solved.iterations >= 1
    np.testing.assert_allclose(solved.xy, res.xy, atol=1e-6)
    np.testing.assert_allclose(solved.cov, res.cov, rtol=1e-8)
