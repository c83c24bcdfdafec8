"""The odometry of a robot over steps its agent missed (it died and was re-admitted).

The world keeps drawing every robot's noisy odometry while its agent is down (the robot's
encoders kept counting); a re-admitted agent gets the composition of those increments,
from the pose of the last step it completed, as one Odometry. Pure: no transport.

Frames: each increment is in the previous body frame (m, m, rad), its noise the message's
independent per-axis std in that frame (right perturbation, as gtsam's BetweenFactorPose2
reads it). The composed covariance, propagated exactly, is correlated; the Odometry
message holds per-axis stds only, so it carries a diagonal bound no smaller than the
composed covariance in the PSD order (:func:`diagonal_bound`): a re-admitted robot is
never more certain of where it went than its odometry allows.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np

from common.messages import Odometry


def compose(odometry: Sequence[Odometry]) -> tuple[gtsam.Pose2, np.ndarray]:
    """The composed motion of ``odometry`` (first to last) and its 3x3 covariance over
    ``[x m, y m, theta rad]`` in the last body frame's tangent space."""
    if not odometry:
        raise ValueError("compose: no odometry to compose")
    pose = gtsam.Pose2()
    cov = np.zeros((3, 3))
    for o in odometry:
        u = gtsam.Pose2(o.dx, o.dy, o.dtheta)
        # T exp(a) U exp(b) = T U exp(Ad(U^-1) a) exp(b): the earlier noise seen from the
        # new body frame, plus the new increment's own.
        ad = u.inverse().AdjointMap()
        cov = ad @ cov @ ad.T + np.diag(np.square(o.sigmas()))
        pose = pose.compose(u)
    return pose, cov


def diagonal_bound(cov: np.ndarray) -> tuple[float, float]:
    """Stds ``(sigma_xy m, sigma_theta rad)`` with diag(s_xy², s_xy², s_th²) >= ``cov``.

    With a = lambda_max of the xy block and b = cov[2, 2], D = 2 diag(a, a, b) works: D - cov
    has the blocks 2aI - A >= aI and b, and the cross term c obeys |c|² <= a b (cov is
    PSD), so the Schur complement (2aI - A) - c c'/b >= aI - aI = 0.
    """
    cov = np.asarray(cov, dtype=float)
    a = float(np.linalg.eigvalsh(cov[:2, :2])[-1])
    b = float(cov[2, 2])
    return float(np.sqrt(2.0 * max(a, 0.0))), float(np.sqrt(2.0 * max(b, 0.0)))


def missed_odometry(odometry: Sequence[Odometry]) -> Odometry:
    """One Odometry for the motion of ``odometry`` composed, with conservative stds."""
    pose, cov = compose(odometry)
    s_xy, s_th = diagonal_bound(cov)
    return Odometry(dx=float(pose.x()), dy=float(pose.y()), dtheta=float(pose.theta()),
                    sigma_xy=s_xy, sigma_theta=s_th)
