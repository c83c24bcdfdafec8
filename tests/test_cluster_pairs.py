"""robot_agent/cluster_pairs.py: member correspondences of clustered landmarks, against
truth on synthetic maps, brute force, and through match_maps."""

from __future__ import annotations

import itertools
from dataclasses import replace

import numpy as np
import pytest

from robot_agent.association import MatchParams, match_maps, rigid_fit
from robot_agent.cluster_pairs import _best_assignment, cluster_pairs
from robot_agent.members import clusters


def _clustered_world(rng, n_clusters: int = 6):
    """Clusters of 2-3 members 0.18-0.36 m apart, clusters 2-3 m apart (run 6's layout)."""
    pts = []
    for c in range(n_clusters):
        centre = np.array([2.5 * (c % 3), 2.5 * (c // 3)]) + rng.uniform(-0.3, 0.3, 2)
        k = int(rng.integers(2, 4))
        ang = rng.uniform(0, 2 * np.pi)
        for j in range(k):
            r = rng.uniform(0.18, 0.36)
            pts.append(centre + r * np.array([np.cos(ang + 2.1 * j), np.sin(ang + 2.1 * j)]) / 2)
    return np.array(pts)


def _distorted(rng, truth, shift: float, jitter: float):
    """A map of ``truth`` as run 6's maps are off: a smooth warp, an offset of ``shift``
    m (std) per cluster (a distortion moves a cluster together) and ``jitter`` m per
    landmark."""
    warp = rng.normal(0, shift, (2, 2)) / 5.0
    cl = clusters(truth, 0.6)
    per_cluster = rng.normal(0, shift, (int(cl.max()) + 1, 2))[cl]
    return (truth + truth @ warp.T + rng.normal(0, shift, 2) + per_cluster
            + rng.normal(0, jitter, truth.shape))


@pytest.mark.parametrize("seed", range(20))
def test_pairs_are_right_where_nearest_neighbour_is_not(seed):
    """Two maps of the same clustered world, each warped by ~0.1 m and jittered 1 cm: the
    cluster pairs are all right and cover most landmarks, while nearest neighbour under
    the same frame pairs some wrongly (the failure this module exists for)."""
    rng = np.random.default_rng(seed)
    truth = _clustered_world(rng)
    a = _distorted(rng, truth, 0.1, 0.01)
    b = _distorted(rng, truth, 0.1, 0.01)
    pairs = cluster_pairs(a, b, np.zeros((0, 2), np.int64), radius=0.6, tolerance=0.15)
    assert pairs.shape[0] >= 0.6 * truth.shape[0]
    assert (pairs[:, 0] == pairs[:, 1]).all()


def test_nearest_neighbour_pairs_wrong_members_on_such_maps():
    """The premise of the tests above: on the same maps (B in A's frame, the oracle fit
    over every true pair), each B landmark's nearest A landmark is another member for a
    share of them, over 20 seeds."""
    wrong = total = 0
    for seed in range(20):
        rng = np.random.default_rng(seed)
        truth = _clustered_world(rng)
        a = _distorted(rng, truth, 0.1, 0.01)
        b = _distorted(rng, truth, 0.1, 0.01)
        th, t = rigid_fit(a, b)
        rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        nn = np.argmin((((b @ rot.T + t)[:, None] - a[None]) ** 2).sum(-1), axis=1)
        wrong += int((nn != np.arange(len(b))).sum())
        total += len(b)
    assert wrong >= 0.05 * total, (wrong, total)


@pytest.mark.parametrize("seed", range(10))
def test_ambiguous_clusters_give_no_pairs(seed):
    """B misses three landmarks, so some clusters have a member fewer than in A: whatever
    is paired is right, and the clusters B saw whole are still paired (at least half of
    B's landmarks). One landmark against several gives no pair, even sitting exactly on
    one of them with the gate's pair to it: a free offset fits one point to any member."""
    rng = np.random.default_rng(100 + seed)
    truth = _clustered_world(rng)
    a = _distorted(rng, truth, 0.08, 0.01)
    keep = np.ones(truth.shape[0], bool)
    keep[rng.choice(truth.shape[0], 3, replace=False)] = False
    b_rows = np.nonzero(keep)[0]
    b = _distorted(rng, truth[keep], 0.08, 0.01)
    pairs = cluster_pairs(a, b, np.zeros((0, 2), np.int64), radius=0.6, tolerance=0.15)
    assert (pairs[:, 0] == b_rows[pairs[:, 1]]).all()
    assert pairs.shape[0] >= 0.5 * b.shape[0], (pairs.shape[0], b.shape[0])
    one_a = np.array([[0.0, 0.0], [0.3, 0.0]])
    for one_b in (np.array([[0.15, 0.0]]), np.array([[0.0, 0.0]])):
        assert cluster_pairs(one_a, one_b, np.array([[0, 0]]), 0.6, 0.15).shape == (0, 2)


def test_single_landmarks_keep_their_gated_pair():
    a = np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])
    b = a + 0.05
    gated = np.array([[0, 0], [1, 1]])
    np.testing.assert_array_equal(cluster_pairs(a, b, gated, 0.6, 0.15), [[0, 0], [1, 1]])


@pytest.mark.parametrize("seed", range(10))
def test_best_assignment_is_the_brute_force_minimum(seed):
    rng = np.random.default_rng(200 + seed)
    a = rng.uniform(0, 0.5, (int(rng.integers(1, 4)), 2))
    b = rng.uniform(0, 0.5, (int(rng.integers(1, 4)), 2))
    n = min(len(a), len(b))
    brute = min(
        np.sqrt(((e - e.mean(0)) ** 2).sum(1).mean())
        for sa in itertools.permutations(range(len(a)), n)
        for sb in itertools.permutations(range(len(b)), n)
        for e in [a[list(sa)] - b[list(sb)]]
    )
    ranked = _best_assignment(a, b)
    assert ranked[0][0] == pytest.approx(brute, abs=1e-12)
    assert all(x[0] <= y[0] for x, y in itertools.pairwise(ranked))


def _two_maps(seed: int, shift: float):
    """A clustered world seen in two warped maps (``shift`` m per cluster, 1 cm jitter): A
    in the world frame, B in its own, rotated and shifted. Returns ``(a, b, b_in_a, theta,
    t, cov, params)`` with ``A = rot(theta) b + t`` and a 5 cm covariance per landmark."""
    rng = np.random.default_rng(seed)
    truth = _clustered_world(rng, 8)
    a = _distorted(rng, truth, shift, 0.01)
    th, t = rng.uniform(-np.pi, np.pi), rng.uniform(-5, 5, 2)
    rot = np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    b_in_a = _distorted(rng, truth, shift, 0.01)
    cov = np.tile(np.eye(2) * 0.05**2, (truth.shape[0], 1, 1))
    p = MatchParams(min_landmarks=4, min_quality=4, conflict_radius=0.15, min_side=1.0)
    return a, (b_in_a - t) @ rot, b_in_a, th, t, cov, p


def test_match_maps_with_clusters_pairs_members_right():
    """Through match_maps (search, then cluster pairs, then the re-fit), B in its own
    frame, rotated and shifted, 20 seeds: wherever the plain gated match is accepted, the
    cluster one is too, with every pair right (the plain one has wrong pairs on some), and
    its frame within 0.01 rad and 5 cm of the oracle: the rigid fit over every true
    correspondence (the maps are warped, so that, not the generating frame, is the best
    any matcher can do)."""
    accepted = plain_wrong = 0
    for seed in range(20):
        a, b, _, _, _, cov, p = _two_maps(300 + seed, 0.08)
        plain = match_maps(a, cov, b, cov, p, np.random.default_rng(0))
        if plain is None:
            continue
        accepted += 1
        plain_wrong += int((plain.pairs[:, 0] != plain.pairs[:, 1]).any())
        m = match_maps(a, cov, b, cov, replace(p, cluster_radius=0.6, cluster_tolerance=0.15),
                       np.random.default_rng(0))
        assert m is not None, seed
        assert (m.pairs[:, 0] == m.pairs[:, 1]).all() and m.pairs.shape[0] >= 4, seed
        o_th, o_t = rigid_fit(a, b)
        assert abs(np.angle(np.exp(1j * (m.transform.theta() - o_th)))) < 0.01, seed
        assert np.hypot(m.transform.x() - o_t[0], m.transform.y() - o_t[1]) < 0.05, seed
    assert accepted >= 10 and plain_wrong >= 1, (accepted, plain_wrong)


def test_known_frames_pair_members_cluster_by_cluster():
    """With the frame known (``known_transform``: agent.known_start), match_maps chooses
    the pairs cluster by cluster when a cluster radius is set, exactly as cluster_pairs
    under that frame (so every pair is right on these warped maps, where the gate alone
    pairs wrong members on some seeds), and keeps the gated pairs without one; the frame
    stays the known one either way, and ``inliers`` counts the pairs the match carries
    (the agent keeps and ranks matches by it). B is in its own frame, rotated and shifted."""
    import gtsam

    gate_wrong = 0
    for seed in range(20):
        a, b, b_in_a, th, t, cov, p = _two_maps(500 + seed, 0.1)
        known = gtsam.Pose2(float(t[0]), float(t[1]), float(th))
        gated = match_maps(a, cov, b, cov, p, np.random.default_rng(0), known_transform=known)
        gate_wrong += int((gated.pairs[:, 0] != gated.pairs[:, 1]).any())
        pc = replace(p, cluster_radius=0.6, cluster_tolerance=0.15)
        m = match_maps(a, cov, b, cov, pc, np.random.default_rng(0), known_transform=known)
        want = cluster_pairs(a, b_in_a, gated.pairs, 0.6, 0.15)
        np.testing.assert_array_equal(m.pairs, want)
        assert m.pairs.shape[0] >= 4, seed
        assert (m.pairs[:, 0] == m.pairs[:, 1]).all(), seed
        assert m.inliers == m.pairs.shape[0] and gated.inliers == gated.pairs.shape[0]
        assert m.transform.equals(known, 0.0) and gated.transform.equals(known, 0.0)
    assert gate_wrong >= 1, gate_wrong
