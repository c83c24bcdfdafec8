"""robot_agent/members.py (cluster members from projected detections) and
LocalSAM.rebuild, against brute force, truth on synthetic clusters and a batch solve."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from common.messages import Odometry
from robot_agent.local_sam import LocalSAM, landmark_key, pose_key
from robot_agent.members import members_seen_at_once, mixture, project, split_cluster

SB, SR = 0.01, 0.05


def _cluster(rng, k: int, n_steps: int, sep: float = 0.5, most: int | None = None):
    """k members ``sep`` m apart seen from random poses 2-4 m away, each step seeing a
    random subset of them (at least one, at most ``most``): points, covariances, steps,
    member truth."""
    centers = np.array([[sep * j, 0.3 * sep * (j % 2)] for j in range(k)])
    pts, covs, steps, truth = [], [], [], []
    for s in range(n_steps):
        ang = rng.uniform(-np.pi, np.pi)
        pose = np.array([3 * np.cos(ang), 3 * np.sin(ang), ang + np.pi + rng.normal(0, 0.2)])
        seen = [j for j in range(k) if rng.random() < 0.7] or [int(rng.integers(k))]
        if most is not None and len(seen) > most:
            seen = sorted(rng.choice(seen, most, replace=False).tolist())
        d = centers[seen] - pose[:2]
        z = np.column_stack([np.arctan2(d[:, 1], d[:, 0]) - pose[2], np.hypot(*d.T)])
        z += rng.normal(0, [SB, SR], z.shape)
        p, c = project(pose, z, SB, SR)
        pts.append(p)
        covs.append(c)
        steps += [s] * len(seen)
        truth += seen
    return (np.concatenate(pts), np.concatenate(covs), np.asarray(steps), np.asarray(truth),
            centers)


@pytest.mark.parametrize("seed", range(20))
def test_projection_inverts_the_measurement_model(seed):
    rng = np.random.default_rng(seed)
    pose = np.array([*rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)])
    lm = rng.uniform(-5, 5, (6, 2))
    d = lm - pose[:2]
    z = np.column_stack([np.arctan2(d[:, 1], d[:, 0]) - pose[2], np.hypot(*d.T)])
    p, c = project(pose, z, SB, SR)
    np.testing.assert_allclose(p, lm, atol=1e-12)
    # Covariance: range std along the ray, range x bearing std across it.
    u = d / np.hypot(*d.T)[:, None]
    np.testing.assert_allclose(np.einsum("ni,nij,nj->n", u, c, u), SR**2, rtol=1e-9)
    v = np.column_stack([-u[:, 1], u[:, 0]])
    np.testing.assert_allclose(np.einsum("ni,nij,nj->n", v, c, v), (z[:, 1] * SB) ** 2,
                               rtol=1e-9)


@pytest.mark.parametrize("seed", range(30))
def test_members_seen_at_once_is_the_largest_step(seed):
    rng = np.random.default_rng(seed)
    steps = rng.integers(0, 20, int(rng.integers(1, 60)))
    brute = max(sum(1 for t in steps if t == s) for s in set(steps.tolist()))
    assert members_seen_at_once(steps) == brute
    assert members_seen_at_once(np.array([], int)) == 0


@pytest.mark.parametrize("seed", range(10))
def test_split_cluster_recovers_separated_members(seed):
    """Members 0.5 m apart (10 range sigmas), 40 steps: the split finds every member (k
    from the steps alone), assigns every detection to its own one, and each mean is
    within 3 cm of the truth."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 4))
    pts, cov, steps, truth, centers = _cluster(rng, k, 40)
    member, mu = split_cluster(pts, cov, steps)
    assert members_seen_at_once(steps) == k == mu.shape[0]
    # Members are unlabelled: match each to its nearest true center.
    near = np.argmin(((mu[:, None] - centers[None]) ** 2).sum(-1), axis=1)
    assert sorted(near.tolist()) == list(range(k))
    assert (near[member] == truth).all()
    assert np.abs(mu - centers[near]).max() < 0.03


@pytest.mark.parametrize("seed", range(10))
def test_split_cluster_gives_one_step_distinct_members(seed):
    """Whatever the data, the detections of one step never share a member."""
    rng = np.random.default_rng(50 + seed)
    pts, cov, steps, _, _ = _cluster(rng, 3, 30, sep=0.1)  # overlapping members
    member, _ = split_cluster(pts, cov, steps)
    for s in np.unique(steps):
        m = member[steps == s]
        assert len(set(m.tolist())) == m.size


@pytest.mark.parametrize("seed", range(10))
def test_members_beyond_the_most_seen_at_once_are_found_by_the_information_criterion(seed):
    """Three members 0.5 m apart, never more than two seen in one step: the most seen at
    once says 2 and so does the split without ``more``; with ``more`` the Bayesian
    information criterion finds the third, every detection on its own member."""
    rng = np.random.default_rng(200 + seed)
    pts, cov, steps, truth, centers = _cluster(rng, 3, 60, most=2)
    assert members_seen_at_once(steps) == 2
    assert split_cluster(pts, cov, steps)[1].shape[0] == 2
    member, mu = split_cluster(pts, cov, steps, more=2)
    assert mu.shape[0] == 3
    near = np.argmin(((mu[:, None] - centers[None]) ** 2).sum(-1), axis=1)
    assert sorted(near.tolist()) == [0, 1, 2] and (near[member] == truth).all()


def test_the_information_criterion_seldom_splits_one_landmark():
    """One landmark seen 40 times from all around, 100 seeds, up to 3 more members
    allowed: it stays one member in at least 95 (the criterion's penalty, 3 ln n per
    member, is beaten by chance alone now and then: 2 of these 100)."""
    split = 0
    for seed in range(100):
        pts, cov, steps, _, _ = _cluster(np.random.default_rng(300 + seed), 1, 40)
        member, mu = split_cluster(pts, cov, steps, more=3)
        split += mu.shape[0] > 1
        assert set(member.tolist()) <= set(range(mu.shape[0]))
    assert split <= 5, split


@pytest.mark.parametrize("seed", range(10))
def test_confidence_leaves_out_exactly_the_ambiguous_detections(seed):
    """Overlapping members (0.1 m apart): with ``confidence`` a detection keeps the member
    it would have had exactly when that member's responsibility reaches it, else -1."""
    rng = np.random.default_rng(400 + seed)
    pts, cov, steps, _, _ = _cluster(rng, 2, 40, sep=0.1)
    member, _ = split_cluster(pts, cov, steps)
    _, resp, _ = mixture(pts, cov, members_seen_at_once(steps))  # the split's own mixture
    sure, _ = split_cluster(pts, cov, steps, confidence=0.9)
    ok = resp[np.arange(len(member)), member] >= 0.9
    np.testing.assert_array_equal(sure, np.where(ok, member, -1))
    assert 0 < (sure < 0).sum() < len(sure)


def test_mixture_is_deterministic_and_no_worse_than_its_seeds():
    rng = np.random.default_rng(3)
    pts, cov, _, _, _ = _cluster(rng, 3, 30, sep=0.3)
    a = mixture(pts, cov, 3)
    b = mixture(pts, cov, 3)
    np.testing.assert_array_equal(a[0], b[0])
    one = mixture(pts, cov, 3, restarts=1)
    assert a[2] >= one[2]  # the best of 8 seedings includes the first


def _sam_run(rng):
    """A robot circling 4 landmarks for 30 steps, known association."""
    lms = np.array([[2.0, 0.0], [0.0, 2.0], [-2.0, 0.0], [0.3, -2.0]])
    sam = LocalSAM(1e-3, 1e-3)
    pose = gtsam.Pose2()
    meas = []
    for k in range(30):
        odo = None
        if k:
            u = gtsam.Pose2(0.2, 0.0, 0.2)
            pose = pose.compose(u)
            odo = Odometry(dx=0.2 + rng.normal(0, 0.01), dy=rng.normal(0, 0.01),
                           dtheta=0.2 + rng.normal(0, 0.005), sigma_xy=0.01, sigma_theta=0.005)
        d = np.array([pose.transformTo(gtsam.Point2(*m)) for m in lms])
        z = np.column_stack([np.arctan2(d[:, 1], d[:, 0]), np.hypot(*d.T)])
        z += rng.normal(0, [SB, SR], z.shape)
        ids = np.arange(4)
        sam.update(k, odo, z, ids, SB, SR)
        meas.append((k, z, ids))
    return sam, meas, lms


def test_rebuild_with_the_same_associations_is_the_batch_optimum():
    """Rebuilt from its own measurements, the map is the batch optimum of the same graph
    (Levenberg-Marquardt to convergence as the oracle)."""
    sam, meas, _ = _sam_run(np.random.default_rng(0))
    oracle = gtsam.LevenbergMarquardtOptimizer(sam.graph, sam.estimate).optimize()
    init = {i: sam.landmark_xy()[i] + 0.1 for i in range(4)}  # started 14 cm off
    sam.rebuild(meas, init, SB, SR)
    for i in range(4):
        np.testing.assert_allclose(sam.estimate.atPoint2(landmark_key(i)),
                                   oracle.atPoint2(landmark_key(i)), atol=1e-6)
    np.testing.assert_allclose(sam.pose().translation(),
                               oracle.atPose2(pose_key(29)).translation(), atol=1e-6)


def test_rebuild_relabels_and_goes_on():
    """New ids replace the old (landmark 3's measurements given id 7, landmark 2's
    dropped): the map is exactly the ids used, and updates continue on the rebuilt graph."""
    rng = np.random.default_rng(1)
    sam, meas, lms = _sam_run(rng)
    new = [(k, z, np.array([0, 1, -1, 7])) for k, z, _ in meas]
    xy = sam.landmark_xy()
    sam.rebuild(new, {0: xy[0], 1: xy[1], 7: xy[3]}, SB, SR)
    assert sam.landmark_ids.tolist() == [0, 1, 7]
    keys = {k for i in range(sam.graph.size()) for k in sam.graph.at(i).keys()}
    assert landmark_key(2) not in keys and landmark_key(7) in keys
    np.testing.assert_allclose(sam.landmark_xy()[2], lms[3], atol=0.1)
    odo = Odometry(dx=0.2, dy=0.0, dtheta=0.2, sigma_xy=0.01, sigma_theta=0.005)
    sam.update(30, odo, np.zeros((0, 2)), np.zeros(0, np.int64), SB, SR)
    assert sam.last_step == 30 and sam.landmark_ids.tolist() == [0, 1, 7]
