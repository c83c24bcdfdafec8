"""LocalSAM: incremental ISAM2 against batch gtsam, marginals against gtsam.Marginals."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scene_util import separated_points

from common.messages import Odometry
from robot_agent.association import KnownAssociator
from robot_agent.local_sam import LocalSAM, landmark_key, measurement_points, pose_key

SIGMA_BEARING = 0.02  # rad
SIGMA_RANGE = 0.05  # m
PRIOR_XY = 1e-3  # m
PRIOR_TH = 1e-3  # rad


def _run(rng, lms, start, steps, sensing=5.0, radius=4.0, s_xy=0.05, s_th=0.01):
    """A unicycle random walk kept near its start; noisy odometry and bearing-range."""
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
                np.arctan2(q[vis, 1], q[vis, 0]) + rng.normal(0, SIGMA_BEARING, vis.size),
                r[vis] + rng.normal(0, SIGMA_RANGE, vis.size),
            )
        )
        out.append(dict(step=k, odometry=odo, z=z, ids=vis.astype(np.int64), pose=pose))
    return out


def _known_sam(run, start=None) -> LocalSAM:
    sam = LocalSAM(PRIOR_XY, PRIOR_TH, start=start)
    known = KnownAssociator()
    for d in run:
        sam.update(
            d["step"], d["odometry"], d["z"], known(d["ids"]).ids, SIGMA_BEARING, SIGMA_RANGE
        )
    return sam


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_incremental_matches_batch(seed):
    rng = np.random.default_rng(seed)
    lms = separated_points(rng, 40, 16.0)
    run = _run(rng, lms, np.array([8.0, 8.0, 0.5]), 60)
    sam = _known_sam(run)
    batch = gtsam.LevenbergMarquardtOptimizer(
        sam.graph, sam.estimate, gtsam.LevenbergMarquardtParams()
    ).optimize()
    for k in sam.steps:
        a, b = sam.pose_at(k), batch.atPose2(pose_key(k))
        assert np.hypot(a.x() - b.x(), a.y() - b.y()) < 1e-2  # m
        assert abs(a.theta() - b.theta()) < 2e-3  # rad
    for lid, xy in zip(sam.landmark_ids, sam.landmark_xy(), strict=True):
        assert np.linalg.norm(xy - batch.atPoint2(landmark_key(lid))) < 1e-2
    # Only the new factors of each step went to ISAM2, and the copy holds all of them.
    assert sam.graph.size() == 1 + (len(run) - 1) + sum(len(d["ids"]) for d in run)


def test_own_frame_and_known_start():
    rng = np.random.default_rng(3)
    lms = separated_points(rng, 30, 16.0)
    start = np.array([5.0, 7.0, 1.0])
    run = _run(rng, lms, start, 20)
    own = _known_sam(run)
    known = _known_sam(run, start=start)
    p0 = own.pose_at(0)
    assert abs(p0.x()) < 1e-2 and abs(p0.y()) < 1e-2 and abs(p0.theta()) < 1e-2
    q0 = known.pose_at(0)
    assert np.allclose([q0.x(), q0.y(), q0.theta()], start, atol=1e-2)
    # The two maps differ by the start transform only.
    t = gtsam.Pose2(*start)
    pts = t.transformFrom(own.landmark_xy().T).T
    assert np.abs(pts - known.landmark_xy()).max() < 1e-3
    # Every landmark estimate is near the truth (world frame, known start).
    assert np.abs(known.landmark_xy() - lms[known.landmark_ids]).max() < 0.3


def test_marginals_and_predicted_joint_covariance():
    rng = np.random.default_rng(4)
    lms = separated_points(rng, 30, 16.0)
    run = _run(rng, lms, np.array([8.0, 8.0, 0.0]), 30)
    sam = _known_sam(run)
    marg = gtsam.Marginals(sam.graph, sam.estimate)
    for lid in sam.landmark_ids[:5]:
        # ISAM2 linearizes at its own (lagging) point, Marginals at the estimate.
        ref = marg.marginalCovariance(landmark_key(lid))
        assert np.abs(sam.landmark_covariance(lid) - ref).max() < 2e-2 * np.abs(ref).max()
    # Predicted joint covariance: add the next pose with only its odometry factor and ask
    # gtsam for the joint marginal of (new pose, landmarks).
    odo = Odometry(dx=0.5, dy=0.0, dtheta=0.1, sigma_xy=0.05, sigma_theta=0.01)
    ids = sam.landmark_ids[:4]
    pose, p = sam.predicted_joint_covariance(odo, ids)
    g = gtsam.NonlinearFactorGraph(sam.graph)
    v = gtsam.Values(sam.estimate)
    xk = pose_key(sam.last_step + 1)
    g.add(
        gtsam.BetweenFactorPose2(
            pose_key(sam.last_step),
            xk,
            gtsam.Pose2(0.5, 0.0, 0.1),
            gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, 0.01]),
        )
    )
    v.insert(xk, pose)
    ref = (
        gtsam.Marginals(g, v)
        .jointMarginalCovariance([xk] + [landmark_key(i) for i in ids])
        .fullMatrix()
    )
    assert np.abs(p - ref).max() < 2e-2 * np.abs(ref).max()
    assert pose.equals(sam.predict(odo), 1e-12)


def test_new_landmark_initialized_from_measurement():
    sam = LocalSAM(PRIOR_XY, PRIOR_TH, start=[1.0, 2.0, np.pi / 2])
    z = np.array([[0.0, 3.0], [np.pi / 2, 2.0]])
    sam.update(0, None, z, [7, 3], SIGMA_BEARING, SIGMA_RANGE)
    assert sam.landmark_ids.tolist() == [3, 7]
    np.testing.assert_allclose(sam.landmark_xy(), [[-1.0, 2.0], [1.0, 5.0]], atol=1e-6)
    np.testing.assert_allclose(
        measurement_points(gtsam.Pose2(1.0, 2.0, np.pi / 2), z),
        [[1.0, 5.0], [-1.0, 2.0]],
        atol=1e-12,
    )
    assert sam.next_landmark_id() == 8
    # Discarded measurements (-1) add nothing.
    odo = Odometry(dx=0.5, dy=0.0, dtheta=0.0, sigma_xy=0.05, sigma_theta=0.01)
    before = sam.graph.size()
    sam.update(1, odo, z, [-1, -1], SIGMA_BEARING, SIGMA_RANGE)
    assert sam.graph.size() == before + 1
    with pytest.raises(ValueError):
        sam.update(1, odo, z, [3, 7], SIGMA_BEARING, SIGMA_RANGE)


def test_robust_kernel_condenses_like_marginals():
    rng = np.random.default_rng(6)
    lms = separated_points(rng, 30, 16.0)
    run = _run(rng, lms, np.array([8.0, 8.0, 0.0]), 25)
    run[10]["z"][0, 1] += 2.0  # one gross range outlier
    sam = LocalSAM(PRIOR_XY, PRIOR_TH, robust_kernel=1.345)
    known = KnownAssociator()
    for d in run:
        sam.update(
            d["step"], d["odometry"], d["z"], known(d["ids"]).ids, SIGMA_BEARING, SIGMA_RANGE
        )
    plain = _known_sam(run)
    lid = int(run[10]["ids"][0])
    truth = lms[lid] - np.array([8.0, 8.0])  # start heading 0: own frame = shifted world
    k = int(np.nonzero(sam.landmark_ids == lid)[0][0])
    assert (
        np.linalg.norm(sam.landmark_xy()[k] - truth)
        <= np.linalg.norm(plain.landmark_xy()[k] - truth) + 1e-3
    )
    cm = sam.condense()
    ref = (
        gtsam.Marginals(sam.graph, sam.estimate)
        .jointMarginalInformation(sam.landmark_keys)
        .fullMatrix()
    )
    assert np.abs(cm.information - ref).max() < 1e-9 * np.abs(ref).max()
