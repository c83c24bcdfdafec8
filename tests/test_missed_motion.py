"""The odometry of missed steps (world_server/missed_motion.py): the composed mean against
the true poses, the propagated covariance against a Monte Carlo of the same noise, and the
message's diagonal stds never below it (the PSD order)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from common.messages import Odometry
from world_server.missed_motion import compose, diagonal_bound, missed_odometry


def _steps(rng, n):
    return [Odometry(dx=float(rng.uniform(0.1, 0.6)), dy=float(rng.normal(0, 0.02)),
                     dtheta=float(rng.normal(0, 0.3)), sigma_xy=0.03, sigma_theta=0.02,
                     sigma_y=0.01) for _ in range(n)]


def test_the_composed_mean_is_the_chain_of_poses():
    rng = np.random.default_rng(0)
    odo = _steps(rng, 12)
    pose, _ = compose(odo)
    chain = gtsam.Pose2()
    for o in odo:
        chain = chain.compose(gtsam.Pose2(o.dx, o.dy, o.dtheta))
    assert pose.equals(chain, 1e-12)
    one = missed_odometry(odo[:1])
    assert (one.dx, one.dy, one.dtheta) == pytest.approx((odo[0].dx, odo[0].dy, odo[0].dtheta))


@pytest.mark.parametrize("n", [1, 5, 20])
def test_the_covariance_matches_a_monte_carlo_of_the_noise(n):
    """Noisy increments ``U_i exp(e_i)``, e_i ~ N(0, diag(sigmas²)), composed 20,000
    times: the spread of ``log(mean^-1 sample)`` equals the propagated covariance (within
    a 6 % sampling tolerance on each std and correlation 0.03); the message's diagonal stds
    bound it (D - cov PSD)."""
    rng = np.random.default_rng(n)
    odo = _steps(rng, n)
    mean, cov = compose(odo)
    samples = []
    for _ in range(20_000):
        t = gtsam.Pose2()
        for o in odo:
            e = rng.normal(size=3) * np.array(o.sigmas())
            t = t.compose(gtsam.Pose2(o.dx, o.dy, o.dtheta)).compose(gtsam.Pose2.Expmap(e))
        samples.append(gtsam.Pose2.Logmap(mean.between(t)))
    mc = np.cov(np.array(samples).T)
    std, std_mc = np.sqrt(np.diag(cov)), np.sqrt(np.diag(mc))
    assert std_mc == pytest.approx(std, rel=0.06)
    corr = cov / np.outer(std, std)
    corr_mc = mc / np.outer(std_mc, std_mc)
    assert np.abs(corr - corr_mc).max() < 0.03
    s_xy, s_th = diagonal_bound(cov)
    d = np.diag([s_xy**2, s_xy**2, s_th**2])
    assert np.linalg.eigvalsh(d - cov).min() >= -1e-15


def test_the_bound_holds_for_any_covariance():
    """Random PSD covariances (strongly correlated ones included): the bound is never
    below (D - cov PSD); and for a covariance whose xy block is isotropic and uncorrelated
    with the heading it is exactly twice it (the price of the cross term's worst case)."""
    rng = np.random.default_rng(7)
    for _ in range(2000):
        a = rng.normal(size=(3, 3)) * rng.uniform(0.01, 1.0, size=3)
        cov = a @ a.T
        s_xy, s_th = diagonal_bound(cov)
        d = np.diag([s_xy**2, s_xy**2, s_th**2])
        assert np.linalg.eigvalsh(d - cov).min() >= -1e-12 * np.trace(cov)
    s_xy, s_th = diagonal_bound(np.diag([0.04, 0.04, 0.01]))
    assert (s_xy, s_th) == pytest.approx((np.sqrt(0.08), np.sqrt(0.02)))
