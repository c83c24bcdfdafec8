"""Re-localization of a lost robot (agent.relocalize_*) and same-step splitting
(agent.split_same_step): synthetic clustered maps built with numpy, and defaults that keep
plain nearest neighbour."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from common import config as cfgmod
from common.messages import Odometry
from robot_agent.association import associate_local
from robot_agent.local_sam import LocalSAM, measurement_points
from robot_agent.members import point_covariances
from robot_agent.relocalize import (
    LocalAssociator,
    RelocalizeParams,
    drift_information,
    relocalize,
)

SB, SR = 0.0136, 0.05  # rad, m
PARAMS = RelocalizeParams(after=10, window=10, margin=30.0, min_landmarks=3, new_distance=3.0)

# MRCLAM-like: tight clusters (members 0.2-0.3 m apart) about 2 m apart.
CLUSTERS = np.array([[1.0, 0.6], [3.2, 0.6], [3.35, 2.55], [1.2, 2.8]])
OFFSETS = [np.array([[0.0, 0.0], [0.1, -0.17], [0.27, -0.19]]),
           np.array([[0.0, 0.0], [0.14, 0.12]]),
           np.array([[0.0, 0.0], [-0.19, 0.15], [0.07, 0.24]]),
           np.array([[0.0, 0.0], [0.2, 0.0]])]
MAP = np.concatenate([c + o for c, o in zip(CLUSTERS, OFFSETS, strict=True)])
CLUSTER_OF = np.concatenate([np.full(len(o), i) for i, o in enumerate(OFFSETS)])


def _measure(pose: gtsam.Pose2, pts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    q = pose.transformTo(pts.T).T
    z = np.column_stack((np.arctan2(q[:, 1], q[:, 0]), np.hypot(q[:, 0], q[:, 1])))
    return z + rng.normal(0.0, [SB, SR], z.shape)


def _drifted(true: gtsam.Pose2, dtheta: float, dxy: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(true.x() + dxy[0], true.y() + dxy[1], true.theta() + dtheta)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relocalize_recovers_the_cluster_nearest_neighbour_gets_wrong(seed):
    rng = np.random.default_rng(seed)
    true = gtsam.Pose2(2.2, -2.0, 1.25)  # south of the map, looking north
    # A drift as after MRCLAM's detection gaps: 0.4 rad, 0.5 m.
    est = _drifted(true, 0.4, np.array([0.3, -0.4]))
    z = np.concatenate([_measure(true, MAP, rng) for _ in range(3)])
    pts = measurement_points(est, z)
    # Nearest neighbour from the drifted pose puts detections in the wrong cluster.
    nn = np.argmin(((pts[:, None] - MAP[None]) ** 2).sum(-1), axis=1)
    truth = np.tile(np.arange(MAP.shape[0]), 3)
    assert np.mean(CLUSTER_OF[nn] != CLUSTER_OF[truth]) > 0.3
    cov = point_covariances(np.full(len(z), est.theta()), z, SB, SR, PARAMS.point_sigma)
    rel = relocalize(MAP, pts, cov, np.repeat(np.arange(3), MAP.shape[0]),
                     np.array([est.x(), est.y()]), PARAMS)
    assert rel is not None
    fixed = rel.apply(est)
    assert abs(fixed.theta() - true.theta()) < 0.02
    assert np.hypot(fixed.x() - true.x(), fixed.y() - true.y()) < 0.05
    # From the corrected pose every detection lands in its own cluster.
    nn2 = np.argmin(((measurement_points(fixed, z)[:, None] - MAP[None]) ** 2).sum(-1), axis=1)
    assert np.all(CLUSTER_OF[nn2] == CLUSTER_OF[truth])


def test_relocalize_refuses_an_ambiguous_constellation():
    # Identical two-member clusters on a 2 m grid and only one of them seen: every
    # cluster fits equally well, so no correction may be accepted.
    rng = np.random.default_rng(3)
    grid = np.array([[x, y] for x in (0.0, 2.0, 4.0) for y in (0.0, 2.0, 4.0)])
    lms = np.concatenate([grid, grid + [0.2, 0.0]])
    true = gtsam.Pose2(2.1, -1.5, np.pi / 2)
    est = _drifted(true, 0.05, np.array([0.6, 0.1]))
    seen = np.array([1, 1 + 9])  # cluster at (0, 2)... and its twin member
    z = np.concatenate([_measure(true, lms[seen], rng) for _ in range(4)])
    pts = measurement_points(est, z)
    cov = point_covariances(np.full(len(z), est.theta()), z, SB, SR, PARAMS.point_sigma)
    p = RelocalizeParams(after=10, window=10, margin=30.0, min_landmarks=2, new_distance=3.0)
    assert relocalize(lms, pts, cov, np.repeat(np.arange(4), 2),
                      np.array([est.x(), est.y()]), p) is None


def _odo(a: gtsam.Pose2, b: gtsam.Pose2, s_xy=0.005, s_th=0.017) -> Odometry:
    rel = a.between(b)
    return Odometry(dx=rel.x(), dy=rel.y(), dtheta=rel.theta(), sigma_xy=s_xy, sigma_theta=s_th)


def test_lost_robot_relocalizes_instead_of_matching_the_next_cluster():
    """A robot maps the clusters, drives blind while its odometry drifts by 0.35 rad, then
    sees them again: the associator re-localizes and every re-sighting goes to its own
    landmark, where plain nearest neighbour commits cross-cluster associations."""

    def drive(assoc: LocalAssociator) -> tuple[int, int]:
        sam = LocalSAM(1e-3, 1e-3)
        true = gtsam.Pose2(2.2, -2.0, 1.25)
        creator: dict[int, int] = {}
        wrong = right = 0
        r = np.random.default_rng(11)
        for k in range(40):
            nxt = true.compose(gtsam.Pose2(0.02, 0.0, 0.0))
            odo = None if k == 0 else _odo(true, nxt)
            if k > 0 and 12 <= k < 30:
                # Blind stretch: odometry under-reports the turn by 0.35 rad in total.
                odo = Odometry(dx=odo.dx, dy=odo.dy, dtheta=odo.dtheta + 0.35 / 18,
                               sigma_xy=odo.sigma_xy, sigma_theta=odo.sigma_theta)
            if k > 0:
                true = nxt
            vis = np.arange(MAP.shape[0]) if (k < 12 or k >= 30) else np.zeros(0, int)
            z = _measure(true, MAP[vis], r) if vis.size else np.zeros((0, 2))
            la = assoc.step(sam, k, odo, z, SB, SR)
            for lid, new, t in zip(la.ids.tolist(), la.is_new.tolist(), vis.tolist(), strict=True):
                if lid < 0:
                    continue
                if new:
                    creator[lid] = t
                elif k >= 30:
                    same = CLUSTER_OF[creator[lid]] == CLUSTER_OF[t]
                    right += int(same)
                    wrong += int(not same)
        return right, wrong

    _, wrong_nn = drive(LocalAssociator(9.21, 25.0))
    right, wrong = drive(LocalAssociator(9.21, 25.0, PARAMS))
    assert wrong_nn > 0
    assert wrong == 0 and right > 0


def test_split_same_step_creates_the_second_member():
    sam = LocalSAM(1e-3, 1e-3)
    one = np.array([[0.0, 3.0]])
    sam.update(0, None, one, np.array([0]), SB, 0.178)
    odo = Odometry(dx=0.0, dy=0.0, dtheta=0.0, sigma_xy=0.005, sigma_theta=0.017)
    # Two detections of one step 0.15 m apart in range: inside every gate of landmark 0.
    z = np.array([[0.0, 3.0], [0.0, 3.15]])
    plain = associate_local(sam, odo, z, SB, 0.178, 9.21, 25.0)
    split = associate_local(sam, odo, z, SB, 0.178, 9.21, 25.0, split=True)
    assert sorted(plain.ids.tolist()) == [-1, 0]
    assert sorted(split.ids.tolist()) == [0, 1] and split.is_new.sum() == 1


def test_defaults_are_plain_nearest_neighbour():
    cfg = cfgmod.load("default.yaml")
    a = cfg.agent
    assert a.relocalize_after is None and not a.split_same_step
    assert a.association_max_range is None and a.range_sigma_per_m is None
    assoc = LocalAssociator.from_config(cfg)
    assert assoc.params is None and assoc.range_sigma(np.ones((3, 2)), SR) == SR
    # Bit-identical to associate_local + sam.update on a drive with a blind stretch.
    rng = np.random.default_rng(7)
    s1, s2 = LocalSAM(1e-3, 1e-3), LocalSAM(1e-3, 1e-3)
    true = gtsam.Pose2(2.2, -2.0, 1.25)
    for k in range(30):
        nxt = true.compose(gtsam.Pose2(0.05, 0.0, 0.02))
        odo = None if k == 0 else _odo(true, nxt)
        if k > 0:
            true = nxt
        z = _measure(true, MAP, rng) if not 10 <= k < 25 else np.zeros((0, 2))
        la = associate_local(s1, odo, z, SB, SR, a.association_gate, a.new_landmark_gate)
        s1.update(k, odo, z, la.ids, SB, SR)
        lb = assoc.step(s2, k, odo, z, SB, SR)
        assert np.array_equal(la.ids, lb.ids)
    assert np.array_equal(s1.landmark_xy(), s2.landmark_xy())
    assert s1.pose().equals(s2.pose(), 0.0)


def test_range_sigma_per_m_scales_gating_and_factor_with_range():
    """agent.range_sigma_per_m: the same 0.3 m range error is outside the gate at 1.5 m
    (std 0.045 m) and inside at 8 m (0.24 m); an array of equal stds is exactly the
    scalar; the factor uses the per-detection std (a near detection pulls harder)."""
    cfg = cfgmod.load("default.yaml", {"agent.range_sigma_per_m": 0.03})
    assoc = LocalAssociator.from_config(cfg)
    z_far = np.array([[0.0, 8.0], [0.1, 0.5]])
    assert np.allclose(assoc.range_sigma(z_far, 0.178), [0.24, 0.03])
    odo = Odometry(dx=0.0, dy=0.0, dtheta=0.0, sigma_xy=1e-4, sigma_theta=1e-4)
    for rng_m, inside in ((1.5, False), (8.0, True)):
        sam = LocalSAM(1e-4, 1e-4)
        sam.update(0, None, np.array([[0.0, rng_m]]), np.array([0]), SB, 0.01)
        z = np.array([[0.0, rng_m + 0.3]])
        la = associate_local(sam, odo, z, SB, assoc.range_sigma(z, 0.178), 9.21, 25.0)
        assert (la.ids[0] == 0) == inside, (rng_m, la.d2)
        same = associate_local(sam, odo, z, SB, np.full(1, 0.07), 9.21, 25.0)
        assert np.array_equal(
            same.d2, associate_local(sam, odo, z, SB, 0.07, 9.21, 25.0).d2
        )
    # Factor: two detections of one landmark, 0.2 m apart in range, one near-weighted.
    def fused(sig: np.ndarray) -> float:
        sam = LocalSAM(1e-4, 1e-4)
        sam.update(0, None, np.array([[0.0, 2.0], [0.0, 2.2]]), np.array([0, 0]), SB, sig)
        return float(sam.landmark_xy()[0, 0])
    assert fused(np.array([0.05, 0.05])) == pytest.approx(2.1, abs=1e-3)
    assert fused(np.array([0.02, 0.2])) == pytest.approx(2.0 + 0.2 / 101, abs=2e-3)
    assert fused(np.array([0.05, 0.05])) == fused(0.05)


def test_min_span_refuses_an_unopposed_single_cluster_relocalization():
    """MRCLAM run 6, robot 0 at step 1430: three detections of one tight cluster, no other
    cluster inside the drift prior (runner-up inf), accepted as a 2.2 m translation that left
    a 0.6 rad heading error. One cluster's members (closer than the range noise) fix neither
    the heading nor which member is which; ``min_span`` refuses it, two clusters pass."""
    rng = np.random.default_rng(3)
    near = CLUSTERS[0] + OFFSETS[0]
    far = np.array([[6.5, 0.6], [6.65, 0.8]])  # beyond the drift prior of a cluster-0 fit
    lms = np.concatenate([near, far])
    true = gtsam.Pose2(1.2, -2.0, 1.5)
    est = _drifted(true, 0.0, np.array([0.4, 0.3]))
    z = np.concatenate([_measure(true, near, rng) for _ in range(3)])
    pts = measurement_points(est, z)
    cov = point_covariances(np.full(len(z), est.theta()), z, SB, SR, PARAMS.point_sigma)
    args = (lms, pts, cov, np.repeat(np.arange(3), near.shape[0]), np.array([est.x(), est.y()]))
    rel = relocalize(*args, PARAMS)
    assert rel is not None and rel.runner_up == float("inf") and rel.span < 0.5
    spanned = RelocalizeParams(**{**PARAMS.__dict__, "min_span": 1.0})
    assert relocalize(*args, spanned) is None
    # Two clusters in view: the same rule accepts.
    two = np.concatenate([near, CLUSTERS[1] + OFFSETS[1]])
    lms2 = np.concatenate([two, far])
    z2 = np.concatenate([_measure(true, two, rng) for _ in range(3)])
    pts2 = measurement_points(est, z2)
    cov2 = point_covariances(np.full(len(z2), est.theta()), z2, SB, SR, PARAMS.point_sigma)
    rel2 = relocalize(lms2, pts2, cov2, np.repeat(np.arange(3), two.shape[0]),
                      np.array([est.x(), est.y()]), spanned)
    assert rel2 is not None and rel2.span >= 1.0
    assert np.hypot(*(np.array([rel2.apply(est).x(), rel2.apply(est).y()])
                      - [true.x(), true.y()])) < 0.15


def test_joint_compatibility_untangles_a_cluster_the_greedy_pairing_swaps():
    """Two landmarks 0.3 m apart at 5 m (0.06 rad), seen in one step from a pose whose
    heading is 0.05 rad off (inside its 0.1 rad std): each detection alone is nearer the
    other landmark's prediction and greedy swaps them; jointly the shared heading error
    explains the correct pairing and not the swap."""
    from robot_agent.association import _assign, _jcbb

    lxy = np.array([[5.0, 0.0], [5.0, 0.3]])
    pred_b = np.arctan2(lxy[:, 1], lxy[:, 0])
    pred_r = np.hypot(lxy[:, 0], lxy[:, 1])
    err = 0.05
    z = np.column_stack((pred_b - err, pred_r))  # truth: detection i is landmark i
    nu = np.stack((z[:, None, 0] - pred_b[None], z[:, None, 1] - pred_r[None]), axis=-1)
    g = np.zeros((2, 2, 2, 2))
    g[:, :, 0, 0] = 0.1**2  # bearing shares the heading variance
    r = np.tile(np.diag([SB**2, SR**2]), (2, 1, 1))
    d2 = np.einsum("mci,cij,mcj->mc", nu, np.linalg.inv(g[[0, 1], [0, 1]] + r[0]), nu)
    greedy, _ = _assign(d2, np.array([10, 11]), 9.21, 25.0, 12)
    assert greedy.tolist() == [11, 10]  # swapped
    pairing = _jcbb(nu, g, r, d2, 9.21)
    assert pairing.tolist() == [0, 1]
    ids, is_new = _assign(d2, np.array([10, 11]), 9.21, 25.0, 12, pairing=pairing)
    assert ids.tolist() == [10, 11] and not is_new.any()


def test_marginal_drift_prior_is_the_pose_covariance_in_correction_coordinates():
    """Monte Carlo oracle: body-frame perturbations of a pose drawn from its covariance
    (gtsam's Pose2 retraction) give corrections [theta, tx, ty] (own frame, about the
    pose's position) whose covariance is the inverse of the marginal drift information."""
    rng = np.random.default_rng(4)
    pose = gtsam.Pose2(1.5, -0.7, 2.2)
    m = rng.normal(size=(3, 3))
    p_body = m @ m.T * 1e-4 + np.diag([1e-4, 4e-4, 9e-4])
    xi = rng.multivariate_normal(np.zeros(3), p_body, 20000)
    moved = [pose.retract(x) for x in xi]
    corr = np.array([[q.theta() - pose.theta(), q.x() - pose.x(), q.y() - pose.y()]
                     for q in moved])
    marginal = RelocalizeParams(**{**PARAMS.__dict__, "prior": "marginal"})
    w = drift_information(marginal, p_body, pose.theta())
    np.testing.assert_allclose(np.cov(corr.T), np.linalg.inv(w), rtol=0.05, atol=2e-6)
    # "fixed" ignores the covariance.
    np.testing.assert_allclose(drift_information(PARAMS, p_body, pose.theta()),
                               np.diag([0.3**-2, 1.0, 1.0]))


def test_marginal_prior_refuses_a_correction_odometry_cannot_explain():
    """The scene of the first test, a 0.4 rad / 0.5 m drift: inside the fixed prior
    (0.3 rad, 1 m stds) it is re-localized; with the marginal prior of a pose whose
    odometry integrated 0.05 rad and 5 cm over the gap the same correction is a 9-sigma
    event and is refused, while a drift the covariance allows is still corrected."""
    rng = np.random.default_rng(0)
    true = gtsam.Pose2(2.2, -2.0, 1.25)
    z = np.concatenate([_measure(true, MAP, rng) for _ in range(3)])
    groups = np.repeat(np.arange(3), MAP.shape[0])
    p_body = np.diag([0.05**2, 0.05**2, 0.05**2])
    marginal = RelocalizeParams(**{**PARAMS.__dict__, "prior": "marginal"})
    for drift, fixed_ok, marginal_ok in (((0.4, [0.3, -0.4]), True, False),
                                        ((0.06, [0.05, -0.04]), True, True)):
        est = _drifted(true, drift[0], np.array(drift[1]))
        pts = measurement_points(est, z)
        cov = point_covariances(np.full(len(z), est.theta()), z, SB, SR, PARAMS.point_sigma)
        c = np.array([est.x(), est.y()])
        assert (relocalize(MAP, pts, cov, groups, c, PARAMS) is not None) == fixed_ok
        w = drift_information(marginal, p_body, est.theta())
        rel = relocalize(MAP, pts, cov, groups, c, marginal, w)
        assert (rel is not None) == marginal_ok
        if rel is not None:
            fixed = rel.apply(est)
            assert abs(fixed.theta() - true.theta()) < 0.02
