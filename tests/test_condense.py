"""Condensed maps: every pose eliminated must equal gtsam's joint marginal information."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.messages import Odometry, Outgoing, decode, encode
from robot_agent.condense import Condensed, condense, from_message, to_message
from robot_agent.local_sam import LocalSAM, landmark_key, pose_key

SIGMA_BR = (0.02, 0.05)  # rad, m


def _random_local_graph(seed: int, steps: int = 25, n_landmarks: int = 15) -> LocalSAM:
    """A random local map: random walk, random visible subsets, labelled measurements."""
    rng = np.random.default_rng(seed)
    lms = rng.uniform(-6, 6, (n_landmarks, 2))
    sam = LocalSAM(1e-3, 1e-3, start=rng.uniform(-1, 1, 3) if seed % 2 else None)
    pose = sam.predict(None)  # the true start coincides with the prior mean
    for k in range(steps):
        odo = None
        if k > 0:
            u = gtsam.Pose2(rng.uniform(0.2, 0.6), rng.normal(0, 0.05), rng.normal(0, 0.3))
            pose = pose.compose(u)
            odo = Odometry(
                dx=u.x() + rng.normal(0, 0.03),
                dy=u.y() + rng.normal(0, 0.03),
                dtheta=u.theta() + rng.normal(0, 0.01),
                sigma_xy=0.03,
                sigma_theta=0.01,
            )
        q = pose.transformTo(lms.T).T
        r = np.hypot(q[:, 0], q[:, 1])
        vis = np.nonzero((r < 7.0) & (rng.random(n_landmarks) < 0.7))[0]
        if k == 0 and vis.size == 0:
            vis = np.array([0])
        z = np.column_stack(
            (
                np.arctan2(q[vis, 1], q[vis, 0]) + rng.normal(0, 0.02, vis.size),
                r[vis] + rng.normal(0, 0.05, vis.size),
            )
        )
        sam.update(k, odo, z, vis, *SIGMA_BR)
    return sam


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a - b).max() / np.abs(b).max())


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_condensed_equals_joint_marginal_information(seed):
    sam = _random_local_graph(seed)
    cm = sam.condense(robot=3, version=24)
    lkeys = sam.landmark_keys
    ref = gtsam.Marginals(sam.graph, sam.estimate).jointMarginalInformation(lkeys).fullMatrix()
    assert cm.information.shape == (2 * len(lkeys), 2 * len(lkeys))
    assert _rel(cm.information, ref) < 1e-9
    # The information vector, through an independent gtsam path (marginal factor graph).
    lin = sam.graph.linearize(sam.estimate)
    order = gtsam.Ordering()
    for k in lkeys:
        order.push_back(k)
    _, eta = lin.marginal(lkeys).hessian(order)
    assert np.abs(cm.vector - eta.reshape(-1)).max() <= 1e-9 * max(1.0, np.abs(eta).max())
    # Linearization point = the landmark estimates; ids = local ids.
    np.testing.assert_array_equal(cm.ids, sam.landmark_ids)
    np.testing.assert_allclose(cm.lin_point, sam.landmark_xy(), atol=0)
    assert (cm.robot, cm.version) == (3, 24)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(min_value=10, max_value=10_000), steps=st.integers(2, 15))
def test_condensed_property(seed, steps):
    sam = _random_local_graph(seed, steps=steps, n_landmarks=8)
    cm = condense(sam.graph, sam.estimate, sam.landmark_keys, sam.pose_keys)
    ref = (
        gtsam.Marginals(sam.graph, sam.estimate)
        .jointMarginalInformation(sam.landmark_keys)
        .fullMatrix()
    )
    assert _rel(cm.information, ref) < 1e-9
    np.testing.assert_array_equal(cm.information, cm.information.T)


def test_covariance_blocks_and_mean():
    sam = _random_local_graph(7)
    cm = sam.condense()
    marg = gtsam.Marginals(sam.graph, sam.estimate)
    for k, lid in enumerate(cm.ids.tolist()):
        ref = marg.marginalCovariance(landmark_key(lid))
        assert _rel(cm.covariance_blocks[k], ref) < 1e-7
    # At the ISAM2 estimate the gradient is small: the mean is within mm of the lin point.
    assert np.abs(cm.mean - cm.lin_point).max() < 5e-3
    r, b = cm.sqrt_information
    assert _rel(r.T @ r, cm.information) < 1e-10
    assert np.abs(r.T @ b - cm.vector).max() < 1e-8 * max(1.0, np.abs(cm.vector).max())


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_marginal_equals_joint_marginal_of_the_kept_landmarks(seed):
    """``Condensed.marginal`` over every other landmark (Schur complement) is gtsam's joint
    marginal information of those landmarks on the whole local graph, with the same
    information vector (gtsam's marginal factor graph) and the same means."""
    sam = _random_local_graph(seed)
    cm = sam.condense(robot=2, version=7)
    keep = cm.ids[::2]
    sub = cm.marginal(keep)
    keys = [landmark_key(int(i)) for i in keep.tolist()]
    ref = gtsam.Marginals(sam.graph, sam.estimate).jointMarginalInformation(keys).fullMatrix()
    assert _rel(sub.information, ref) < 1e-8
    order = gtsam.Ordering()
    for k in keys:
        order.push_back(k)
    _, eta = sam.graph.linearize(sam.estimate).marginal(keys).hessian(order)
    assert np.abs(sub.vector - eta.reshape(-1)).max() <= 1e-8 * max(1.0, np.abs(eta).max())
    np.testing.assert_array_equal(sub.ids, keep)
    np.testing.assert_allclose(sub.mean, cm.mean[::2], atol=1e-9)
    assert (sub.robot, sub.version) == (2, 7)
    assert cm.marginal(cm.ids) is cm  # nothing left out: the same map


@pytest.mark.parametrize("seed", [0, 3])
def test_centroids_are_the_group_means_of_the_joint_marginal(seed):
    """``Condensed.centroids``: each group becomes one landmark whose mean is the group's
    mean and whose covariance is ``(1/n^2)`` times the sum of the group's joint marginal
    blocks (gtsam's joint marginal covariance on the whole local graph) plus ``inflate^2``;
    the other landmarks keep their means and covariances; centroid and kept landmark stay
    correlated as in the joint."""
    sam = _random_local_graph(seed)
    cm = sam.condense(robot=2, version=7)
    assert cm.size >= 5
    g0, g1 = cm.ids[[0, 2]].tolist(), cm.ids[[1, 3, 4]].tolist()
    inflate = 0.03
    out = cm.centroids([g0, g1], [900, 901], inflate)
    rest = [i for i in cm.ids.tolist() if i not in g0 + g1]
    np.testing.assert_array_equal(out.ids, rest + [900, 901])
    assert (out.robot, out.version) == (2, 7)
    cov_out = np.linalg.inv(out.information)
    keys = [landmark_key(int(i)) for i in cm.ids.tolist()]
    joint = gtsam.Marginals(sam.graph, sam.estimate).jointMarginalCovariance(keys).fullMatrix()
    row = {int(i): k for k, i in enumerate(cm.ids.tolist())}
    a = np.zeros((2 * out.size, 2 * cm.size))  # the oracle's own averaging matrix
    for o, grp in enumerate([[i] for i in rest] + [g0, g1]):
        for i in grp:
            a[2 * o:2 * o + 2, 2 * row[i]:2 * row[i] + 2] = np.eye(2) / len(grp)
    ref = a @ joint @ a.T
    for o in (out.size - 2, out.size - 1):
        ref[2 * o:2 * o + 2, 2 * o:2 * o + 2] += inflate**2 * np.eye(2)
    assert _rel(cov_out, ref) < 1e-8
    np.testing.assert_allclose(out.mean, (a @ cm.mean.reshape(-1)).reshape(-1, 2), atol=1e-9)
    np.testing.assert_allclose(out.mean[:len(rest)], cm.mean[[row[i] for i in rest]], atol=1e-9)


def test_message_round_trip():
    sam = _random_local_graph(8)
    cm = sam.condense(robot=5, version=24)
    msg = to_message(5, 24, cm)
    wire = encode(Outgoing.of(5, 24, [(6, [msg])]))
    back = decode(wire, Outgoing, robot=5).map_messages()[0].maps[0]
    ids, lp, h, eta = from_message(back)
    np.testing.assert_array_equal(ids, cm.ids)
    np.testing.assert_array_equal(lp, cm.lin_point)
    np.testing.assert_array_equal(h, cm.information)
    np.testing.assert_array_equal(eta, cm.vector)
    d = from_message(back)
    assert isinstance(d, Condensed) and (d.robot, d.version) == (5, 24)
    # float32 halves the information bytes and keeps it to float32 precision.
    small = from_message(to_message(5, 24, cm, dtype="<f4"))
    assert _rel(small.information, cm.information) < 1e-6
    assert len(to_message(5, 24, cm, dtype="<f4").information_upper.data) * 2 == len(
        msg.information_upper.data
    )


def test_empty_and_single_pose():
    sam = LocalSAM(1e-3, 1e-3)
    sam.update(0, None, np.zeros((0, 2)), np.zeros(0, dtype=np.int64), *SIGMA_BR)
    cm = sam.condense()
    assert cm.size == 0 and cm.information.shape == (0, 0)
    sam2 = LocalSAM(1e-3, 1e-3)
    sam2.update(0, None, np.array([[0.3, 2.0]]), [0], *SIGMA_BR)
    cm2 = sam2.condense()
    ref = (
        gtsam.Marginals(sam2.graph, sam2.estimate)
        .jointMarginalInformation([landmark_key(0)])
        .fullMatrix()
    )
    assert _rel(cm2.information, ref) < 1e-9
    assert pose_key(0) != landmark_key(0)


# --- the lagged condenser ------------------------------------------------------------------


def _lagged_run(seed: int, lag: int, steps: int = 30, condense_every: int = 1):
    """Replay _random_local_graph's updates, feeding a LaggedCondenser at every step and
    condensing every ``condense_every`` steps; returns (sam, last lagged condensed map)."""
    from robot_agent.condense import LaggedCondenser

    ref = _random_local_graph(seed, steps=steps)
    # Regrow the same graph step by step, every fold and condense at the final estimate.
    graph = gtsam.NonlinearFactorGraph()
    lc = LaggedCondenser(lag)
    out = None
    per_step = _factors_per_step(ref)
    for step, factors in enumerate(per_step):
        graph.push_back(factors)
        lc.observe(graph, step)
        if step % condense_every == 0 or step == len(per_step) - 1:
            out = lc.condense(graph, ref.estimate, ref.landmark_keys, pose_key)
    return ref, out


def _factors_per_step(sam: LocalSAM) -> list[gtsam.NonlinearFactorGraph]:
    """The local graph cut into the factors of each step (each ends on that step's pose)."""
    steps: list[gtsam.NonlinearFactorGraph] = []
    for i in range(sam.graph.size()):
        f = sam.graph.at(i)
        newest = max(gtsam.Symbol(k).index() for k in f.keys()
                     if gtsam.Symbol(k).chr() == gtsam.Symbol(pose_key(0)).chr())
        while len(steps) <= newest:
            steps.append(gtsam.NonlinearFactorGraph())
        steps[newest].add(f)
    return steps


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("lag", [1, 3, 10])
def test_lagged_condense_is_exact_at_one_linearization_point(seed, lag):
    """Folded and condensed at the same estimate, the lagged map is the exact Schur
    complement: the joint marginal information of the whole graph (Marginals)."""
    ref, cm = _lagged_run(seed, lag)
    want = gtsam.Marginals(ref.graph, ref.estimate).jointMarginalInformation(
        ref.landmark_keys).fullMatrix()
    assert _rel(cm.information, np.asarray(want)) < 1e-8
    np.testing.assert_allclose(cm.lin_point, ref.landmark_xy(), atol=0)


def test_lagged_condense_with_lag_beyond_the_run_is_condense():
    ref, cm = _lagged_run(4, lag=1000)
    exact = ref.condense()
    np.testing.assert_array_equal(cm.information, exact.information)
    np.testing.assert_array_equal(cm.vector, exact.vector)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_lagged_condense_in_a_live_run_stays_close_to_exact(seed):
    """In an agent's life the old steps were folded at older estimates: the map differs
    from the exact one only through those frozen linearizations: the means within 1 mm,
    the marginal standard deviations within 5 %."""
    from robot_agent.condense import LaggedCondenser

    rng_ref = _random_local_graph(seed, steps=60)
    per_step = _factors_per_step(rng_ref)
    # Re-run ISAM2 step by step so each fold sees that step's estimate.
    isam = gtsam.ISAM2()
    graph = gtsam.NonlinearFactorGraph()
    lc = LaggedCondenser(8)
    rng = np.random.default_rng(seed)
    pose_chr = gtsam.Symbol(pose_key(0)).chr()
    for step, factors in enumerate(per_step):
        new = gtsam.Values()
        for k in factors.keyVector():
            if not isam.valueExists(k) and not new.exists(k):
                # Initialized 5 cm / 0.02 rad off the final estimate: estimates move as
                # the run goes on, so folds happen at estimates that later change.
                if gtsam.Symbol(k).chr() == pose_chr:
                    p = rng_ref.estimate.atPose2(k)
                    new.insert(k, gtsam.Pose2(p.x() + rng.normal(0, 0.05),
                                              p.y() + rng.normal(0, 0.05),
                                              p.theta() + rng.normal(0, 0.02)))
                else:
                    new.insert(k, rng_ref.estimate.atPoint2(k) + rng.normal(0, 0.05, 2))
        isam.update(factors, new)
        graph.push_back(factors)
        lc.observe(graph, step)
        keys = [k for k in rng_ref.landmark_keys if isam.valueExists(k)]
        lagged = lc.condense(graph, isam.calculateEstimate(), keys, pose_key)
    est = isam.calculateEstimate()
    exact = condense(graph, est, rng_ref.landmark_keys, [pose_key(s) for s in
                     range(len(per_step))])
    np.testing.assert_allclose(lagged.mean, exact.mean, atol=1e-3)
    sd_l = np.sqrt(np.diagonal(lagged.covariance))
    sd_e = np.sqrt(np.diagonal(exact.covariance))
    assert np.max(np.abs(sd_l / sd_e - 1)) < 0.05


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4, 5])
def test_pose_joint_is_the_joint_marginal_and_its_schur_complement_the_map(seed):
    """condense(keep_pose=newest): the map equals the plain condense (the newest pose
    eliminated by hand), and the pose joint's covariance of (pose, some landmarks) equals
    gtsam.Marginals of the whole graph at the estimate, in the order asked."""
    sam = _random_local_graph(seed)
    newest = pose_key(sam.last_step)
    plain = condense(sam.graph, sam.estimate, sam.landmark_keys, sam.pose_keys)
    kept = condense(sam.graph, sam.estimate, sam.landmark_keys, sam.pose_keys,
                    keep_pose=newest)
    assert _rel(kept.information, plain.information) < 1e-9
    assert np.abs(kept.vector - plain.vector).max() < 1e-9 * max(1.0, np.abs(plain.vector).max())
    assert plain.pose_joint is None and kept.pose_joint is not None
    rng = np.random.default_rng(seed)
    lkeys = sam.landmark_keys
    some = [lkeys[i] for i in rng.permutation(len(lkeys))[: max(1, len(lkeys) // 2)]]
    keys = [newest] + some
    want = np.asarray(gtsam.Marginals(sam.graph, sam.estimate).jointMarginalCovariance(
        gtsam.KeyVector(keys)).fullMatrix())
    got = kept.pose_joint.covariance(keys)
    assert _rel(got, want) < 1e-8
    # Not a joint of these keys: another pose first, a landmark it does not hold.
    assert kept.pose_joint.covariance([pose_key(0)] + some) is None
    assert kept.pose_joint.covariance([newest, landmark_key(10_000)]) is None


def test_lagged_pose_joint_equals_the_plain_one_within_the_lag():
    """With a lag beyond the run the lagged condenser's pose joint is condense's."""
    ref, _ = _lagged_run(2, lag=1000)
    from robot_agent.condense import LaggedCondenser

    lc = LaggedCondenser(1000)
    graph = gtsam.NonlinearFactorGraph()
    for step, factors in enumerate(_factors_per_step(ref)):
        graph.push_back(factors)
        lc.observe(graph, step)
    newest = pose_key(ref.last_step)
    lagged = lc.condense(graph, ref.estimate, ref.landmark_keys, pose_key, keep_pose=newest)
    plain = condense(ref.graph, ref.estimate, ref.landmark_keys, ref.pose_keys,
                     keep_pose=newest)
    assert _rel(lagged.pose_joint.information, plain.pose_joint.information) < 1e-12


def test_association_gates_with_the_pose_joint_only_at_its_estimate():
    """LocalSAM.predicted_joint_covariance takes the pose joint handed over for the
    current estimate (equal to it, propagated), and after an update, which changes the
    estimate, ISAM2's joint marginal again (equal to it exactly)."""
    sam = _random_local_graph(1)
    newest = pose_key(sam.last_step)
    ids = sam.landmark_ids[:4].tolist()
    keys = [newest] + [landmark_key(i) for i in ids]
    isam_p = np.asarray(sam._isam.jointMarginalCovariance(keys).fullMatrix())
    cm = condense(sam.graph, sam.estimate, sam.landmark_keys, sam.pose_keys, keep_pose=newest)
    sam.set_pose_joint(cm.pose_joint)
    _, p = sam.predicted_joint_covariance(None, ids)
    np.testing.assert_array_equal(p, cm.pose_joint.covariance(keys))
    # A different linearization than ISAM2's, but the same Gaussian to first order.
    assert _rel(p, isam_p) < 0.1
    step = sam.last_step + 1
    odo = Odometry(dx=0.3, dy=0.0, dtheta=0.05, sigma_xy=0.03, sigma_theta=0.01)
    sam.update(step, odo, np.zeros((0, 2)), np.zeros(0, np.int64), *SIGMA_BR)
    _, p2 = sam.predicted_joint_covariance(None, ids)
    keys2 = [pose_key(step)] + [landmark_key(i) for i in ids]
    np.testing.assert_array_equal(
        p2, np.asarray(sam._isam.jointMarginalCovariance(keys2).fullMatrix()))
