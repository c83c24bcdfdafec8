"""Re-localization for unlabeled local association after detection gaps.

:class:`LocalAssociator` is the agent's unlabeled local association plus the local SAM
update, one per robot. By default it is exactly :func:`association.associate_local` then
``LocalSAM.update``. With ``agent.relocalize_after`` set, a robot that committed no
measurement for that many steps is *lost* (odometry alone drifts: on MRCLAM run 6 up to
0.5 rad and 0.8 m in a 26 s gap, and nearest neighbour then matches the next cluster of
landmarks at small chi2): its detections are buffered and matched as a constellation
against the whole local map with the pose correction free (:func:`relocalize`), and an
accepted correction restarts association from the corrected pose (:func:`associate_at`).

Pure module (numpy and gtsam only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from .association import (
    LocalAssociation,
    _assign,
    _innovation_d2,
    _innovations,
    _predict,
    _rot,
    _wrap,
    associate_local,
    frame_groups,
    rigid_fit,
)
from .local_sam import LocalSAM, measurement_points
from .members import point_covariances

if TYPE_CHECKING:  # pragma: no cover
    from common.messages import Odometry


@dataclass(frozen=True)
class RelocalizeParams:
    """Re-localization of a robot that went without detections (:class:`LocalAssociator`).

    The first five and ``min_span`` are ``cfg.agent.relocalize_*`` (see common/config.py
    for each).
    """

    after: int  # steps without a committed measurement that make the robot lost
    window: int  # steps of measurements buffered while lost
    margin: float  # chi2; cost of the best different pose hypothesis above the best
    min_landmarks: int  # distinct landmarks the accepted hypothesis matches
    new_distance: float  # m; while lost, a detection this far from every landmark is new
    sigma_theta: float = 0.3  # rad; prior std of the heading correction (drift), "fixed"
    sigma_xy: float = 1.0  # m; prior std of the position correction (drift), "fixed"
    # "fixed": the drift prior is sigma_theta / sigma_xy; "marginal": it is the ISAM2
    # marginal covariance of the predicted pose (its whole uncertainty in the own frame,
    # grown by the calibrated odometry sigmas over the gap; cfg agent.relocalize_prior).
    prior: str = "fixed"
    max_prior: float = 11.3  # chi2 (3 dof, 99 %); larger corrections are not considered
    outlier: float = 9.0  # chi2; cost of a buffered measurement matching no landmark
    point_sigma: float = 0.05  # m; isotropic std added to a buffered point (odometry, map)
    pair_min: float = 0.5  # m; pairs of points shorter than this give no rotation
    tolerance: float = 0.3  # m; pair lengths agreeing within this give a hypothesis
    distinct: float = 0.6  # m; hypotheses moving the buffer's centroid this far differ
    refine_iterations: int = 3  # count; fit-then-reassign rounds per hypothesis
    iterations: int = 3  # count; extra ISAM2 updates after a correction
    # m or None; the landmarks the accepted correction matches must span this (one cluster,
    # members closer than the range noise, fixes neither heading nor member); cfg
    # agent.relocalize_min_span.
    min_span: float | None = None


@dataclass(frozen=True)
class Relocalization:
    """A pose correction: ``p' = R(theta) (p - center) + center + t`` (own frame)."""

    theta: float
    t: np.ndarray
    center: np.ndarray
    cost: float
    runner_up: float
    landmarks: int
    detections: int = 0  # buffered detections matched
    prior: float = 0.0  # chi2; the drift prior's cost of the correction
    span: float = 0.0  # m; largest distance between two matched landmarks

    def apply(self, pose: gtsam.Pose2) -> gtsam.Pose2:
        xy = _rot(self.theta) @ (np.array([pose.x(), pose.y()]) - self.center)
        xy = xy + self.center + self.t
        return gtsam.Pose2(float(xy[0]), float(xy[1]), pose.theta() + self.theta)


def drift_information(p: RelocalizeParams, pose_cov: np.ndarray | None = None,
                      heading: float = 0.0) -> np.ndarray:
    """3x3 information of the drift prior on a correction ``[theta rad, tx m, ty m]``
    (own frame, about the current position). ``pose_cov``: the predicted pose's 3x3
    covariance, tangent ``[x, y, theta]`` in its body frame (gtsam's Pose2 convention) at
    ``heading`` rad; None (or ``p.prior == "fixed"``): the fixed stds of ``p``."""
    if pose_cov is None or p.prior == "fixed":
        return np.diag([p.sigma_theta**-2, p.sigma_xy**-2, p.sigma_xy**-2])
    c, s = np.cos(heading), np.sin(heading)
    # body [x, y, theta] -> [theta, own x, own y] (a body shift rotated by the heading).
    j = np.array([[0.0, 0.0, 1.0], [c, -s, 0.0], [s, c, 0.0]])
    pc = j @ np.asarray(pose_cov, float).reshape(3, 3) @ j.T
    return np.linalg.inv(0.5 * (pc + pc.T))


def _prior_cost(w: np.ndarray, theta: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Drift prior chi2 of corrections ``theta`` (h,) rad, ``t`` (h, 2) m under information
    ``w`` (3, 3) over ``[theta, tx, ty]``."""
    v = np.column_stack((np.asarray(theta, float).reshape(-1), np.asarray(t, float).reshape(-1, 2)))
    return np.einsum("hi,ij,hj->h", v, w, v)


def relocalize(
    lxy: np.ndarray,
    pts: np.ndarray,
    cov: np.ndarray,
    groups: np.ndarray,
    center: np.ndarray,
    p: RelocalizeParams,
    prior_information: np.ndarray | None = None,
) -> Relocalization | None:
    """The pose correction that best aligns buffered detections with the map, or None.

    ``lxy`` (n, 2) map landmarks; ``pts`` (m, 2) buffered detections placed with the
    uncorrected poses, ``cov`` (m, 2, 2) their covariances, ``groups`` (m,) their (step,
    sensor frame) group (two detections of one group are two landmarks); ``center`` (2,) the
    current position, about which the correction rotates. Hypotheses: every detection on
    every landmark (translation only) and every pair of detections at least ``pair_min``
    apart on every pair of landmarks as far apart (within ``tolerance``); each is refined
    (assign each detection its nearest landmark by chi2, weighted rigid fit on the inliers)
    and costed: sum over detections of min(chi2, ``outlier``) plus the drift prior on the
    correction (``prior_information``, 3x3 over ``[theta, tx, ty]``: default
    :func:`drift_information` of ``p``'s fixed stds). Accepted when the best different
    hypothesis costs ``margin`` more and the best matches ``min_landmarks`` distinct
    landmarks (spanning ``min_span`` m, when set).
    """
    n, m = lxy.shape[0], pts.shape[0]
    if n == 0 or m == 0:
        return None
    wp = drift_information(p) if prior_information is None else np.asarray(prior_information)
    # Rotation hypotheses are kept within 4 prior stds of the heading correction.
    sig_theta = float(np.sqrt(np.linalg.inv(wp)[0, 0]))
    q = pts - center
    lq = lxy - center
    # Hypotheses (theta, t): translations, then pair rotations.
    th = [np.zeros(m * n)]
    tt = [(lq[None, :, :] - q[:, None, :]).reshape(-1, 2)]
    if m >= 2 and n >= 2:
        ia, ib = np.triu_indices(m, 1)
        dq = q[ib] - q[ia]
        lp = np.linalg.norm(dq, axis=1)
        keep = lp >= p.pair_min
        ia, ib, dq, lp = ia[keep], ib[keep], dq[keep], lp[keep]
        ja, jb = np.nonzero(~np.eye(n, dtype=bool))
        dl = lq[jb] - lq[ja]
        ll = np.linalg.norm(dl, axis=1)
        pi, pj = np.nonzero(np.abs(lp[:, None] - ll[None, :]) <= p.tolerance)
        if pi.size:
            ang = np.arctan2(dl[pj, 1], dl[pj, 0]) - np.arctan2(dq[pi, 1], dq[pi, 0])
            ang = _wrap(ang)
            ok = np.abs(ang) <= 4.0 * sig_theta
            pi, pj, ang = pi[ok], pj[ok], ang[ok]
            mid_q = 0.5 * (q[ia[pi]] + q[ib[pi]])
            mid_l = 0.5 * (lq[ja[pj]] + lq[jb[pj]])
            c, s = np.cos(ang), np.sin(ang)
            rq = np.column_stack(
                (c * mid_q[:, 0] - s * mid_q[:, 1], s * mid_q[:, 0] + c * mid_q[:, 1])
            )
            th.append(ang)
            tt.append(mid_l - rq)
    theta = np.concatenate(th)
    t = np.concatenate(tt)
    # The drift prior bounds the correction (a robot is never this far off).
    prior = _prior_cost(wp, theta, t)
    keep = prior <= p.max_prior
    theta, t = theta[keep], t[keep]
    if theta.shape[0] == 0:
        return None
    info = np.linalg.inv(cov)  # (m, 2, 2)

    def score(theta: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        c, s = np.cos(theta), np.sin(theta)
        x = c[:, None] * q[None, :, 0] - s[:, None] * q[None, :, 1] + t[:, None, 0]
        y = s[:, None] * q[None, :, 0] + c[:, None] * q[None, :, 1] + t[:, None, 1]
        ex = lq[None, None, :, 0] - x[:, :, None]  # (h, m, n)
        ey = lq[None, None, :, 1] - y[:, :, None]
        # Covariances rotate with the correction; for |theta| << 1 the unrotated
        # information is close enough for ranking (refinement re-scores).
        d2 = (info[None, :, None, 0, 0] * ex * ex + 2 * info[None, :, None, 0, 1] * ex * ey
              + info[None, :, None, 1, 1] * ey * ey)
        best = d2.argmin(axis=2)
        bd = np.take_along_axis(d2, best[:, :, None], axis=2)[:, :, 0]
        cost = np.minimum(bd, p.outlier).sum(1)
        cost += _prior_cost(wp, theta, t)
        return cost, best, bd

    # Coarse scoring in chunks (memory), then refine the best few distinct ones.
    costs = np.empty(theta.shape[0])
    for a in range(0, theta.shape[0], 512):
        costs[a : a + 512] = score(theta[a : a + 512], t[a : a + 512])[0]
    order = np.argsort(costs, kind="stable")
    cq = q.mean(0)
    refined: list[tuple[float, float, np.ndarray, int]] = []
    seen: list[np.ndarray] = []
    for h in order[:200].tolist():
        cen = _rot(theta[h]) @ cq + t[h]
        if any(np.linalg.norm(cen - c0) < 0.5 * p.distinct for c0 in seen):
            continue
        seen.append(cen)
        th_h, t_h = float(theta[h]), t[h].copy()
        for _ in range(p.refine_iterations):
            _, best, bd = score(np.array([th_h]), t_h[None, :])
            inl = bd[0] < p.outlier
            if not inl.any():
                break
            src, dst = q[inl], lq[best[0][inl]]
            w = 1.0 / np.trace(cov[inl], axis1=1, axis2=2)
            if np.ptp(src, axis=0).max() >= p.pair_min:
                th_h, t_h = rigid_fit(dst, src, w)
            else:
                r = _rot(th_h)
                t_h = ((w[:, None] * (dst - src @ r.T)).sum(0)) / w.sum()
        if float(_prior_cost(wp, np.array([th_h]), t_h[None, :])[0]) > p.max_prior:
            continue
        cost, best, bd = score(np.array([th_h]), t_h[None, :])
        inl = bd[0] < p.outlier
        ml = lq[np.unique(best[0][inl])]  # the distinct landmarks matched
        span = float(np.sqrt(((ml[:, None] - ml[None]) ** 2).sum(-1)).max()) if ml.size else 0.0
        refined.append((float(cost[0]), th_h, t_h, ml.shape[0], span))
        if len(refined) >= 12:
            break
    if not refined:
        return None
    refined.sort(key=lambda r: r[0])
    c0, th0, t0, nl, span0 = refined[0]
    cen0 = _rot(th0) @ cq + t0
    runner = min(
        (r[0] for r in refined[1:] if np.linalg.norm(_rot(r[1]) @ cq + r[2] - cen0) >= p.distinct
         or abs(_wrap(np.array(r[1] - th0))) >= 0.15),
        default=float("inf"),
    )
    if nl < p.min_landmarks or runner - c0 < p.margin:
        return None
    if p.min_span is not None and span0 < p.min_span:
        return None
    pr0 = float(_prior_cost(wp, np.array([th0]), t0[None, :])[0])
    return Relocalization(th0, t0, np.asarray(center, float), c0, runner, nl, m, pr0, span0)


class LocalAssociator:
    """The agent's unlabeled local association and local SAM update, one per robot.

    :meth:`step` associates a step's measurements and updates ``sam``. Without
    ``relocalize`` (the default) that is exactly :func:`associate_local` then
    ``sam.update`` every step. With it: a robot that committed no measurement for
    ``after`` steps (a detection gap: odometry alone drifts, measured on MRCLAM run 6 up
    to 0.5 rad and 0.8 m in 26 s, and nearest neighbour then matches the *next* cluster
    of landmarks at small chi2) is *lost*. While lost its detections are not used for
    nearest neighbour; they are buffered (``window`` steps) and matched as a
    constellation against the whole map with the pose correction free
    (:func:`relocalize`). An accepted correction re-localizes the robot: the step's
    detections are associated from the corrected pose and the pose starts there. A
    detection farther than ``new_distance`` from every landmark (a part of the world not
    yet mapped) is a new landmark and ends the lost state.
    """

    def __init__(
        self,
        gate: float,
        new_gate: float,
        relocalize: RelocalizeParams | None = None,
        split: bool = False,
        max_range: float | None = None,
        range_sigma_per_m: float | None = None,
        joint: bool = False,
    ) -> None:
        self.gate = float(gate)
        self.range_sigma_per_m = None if range_sigma_per_m is None else float(range_sigma_per_m)
        self.new_gate = float(new_gate)
        self.split = bool(split)
        self.max_range = None if max_range is None else float(max_range)
        self.params = relocalize
        self.joint = bool(joint)
        self.last_commit: int | None = None
        self.buffer: list[tuple[int, np.ndarray]] = []
        self.relocalizations: list[tuple[int, Relocalization]] = []

    @classmethod
    def from_config(cls, cfg: object) -> LocalAssociator:
        a = cfg.agent  # type: ignore[attr-defined]
        params = None
        if a.relocalize_after is not None:
            params = RelocalizeParams(
                after=int(a.relocalize_after),
                window=int(a.relocalize_window),
                margin=float(a.relocalize_margin),
                min_landmarks=int(a.relocalize_min_landmarks),
                new_distance=float(a.relocalize_new_distance),
                min_span=None if a.relocalize_min_span is None else float(a.relocalize_min_span),
                prior=str(a.relocalize_prior),
            )
        return cls(
            a.association_gate, a.new_landmark_gate, params, a.split_same_step,
            a.association_max_range, a.range_sigma_per_m, a.joint_compatibility,
        )

    def range_sigma(self, z: np.ndarray, sigma_range: float) -> float | np.ndarray:
        """The range std of each detection (m,) with ``range_sigma_per_m`` (that times the
        range, at least that times 1 m), else the scalar ``sigma_range``."""
        if self.range_sigma_per_m is None:
            return sigma_range
        return self.range_sigma_per_m * np.maximum(np.asarray(z, float).reshape(-1, 2)[:, 1], 1.0)

    def lost(self, sam: LocalSAM, step: int) -> bool:
        p = self.params
        if p is None or sam.landmark_ids.shape[0] == 0 or self.last_commit is None:
            return False
        return step - self.last_commit > p.after

    def step(
        self,
        sam: LocalSAM,
        step: int,
        odometry: Odometry | None,
        measurements: np.ndarray,
        sigma_bearing: float,
        sigma_range: float,
        frames: np.ndarray | None = None,
    ) -> LocalAssociation:
        """Associate ``measurements`` (m, 2) of ``step`` (their sensor ``frames`` (m,),
        None = one frame) and update ``sam`` with them."""
        z_all = np.asarray(measurements, dtype=float).reshape(-1, 2)
        use = np.ones(z_all.shape[0], dtype=bool)
        if self.max_range is not None:
            use = z_all[:, 1] <= self.max_range
        z = z_all[use]
        fr = None if frames is None else np.asarray(frames, np.int64).reshape(-1)[use]
        initial = None
        if self.lost(sam, step) and z.shape[0]:
            la, initial = self._lost_step(sam, step, odometry, z, sigma_bearing, sigma_range,
                                          frame_groups(fr, z.shape[0]))
        else:
            la = associate_local(
                sam, odometry, z, sigma_bearing, self.range_sigma(z, sigma_range), self.gate,
                self.new_gate, split=self.split, joint=self.joint, frames=fr,
            )
        if not use.all():
            ids = np.full(z_all.shape[0], -1, dtype=np.int64)
            is_new = np.zeros(z_all.shape[0], dtype=bool)
            d2 = np.full(z_all.shape[0], np.inf)
            ids[use], is_new[use], d2[use] = la.ids, la.is_new, la.d2
            la = LocalAssociation(ids, is_new, d2)
        sam.update(
            step, odometry, z_all, la.ids, sigma_bearing, self.range_sigma(z_all, sigma_range),
            initial_pose=initial,
        )
        if initial is not None and self.params is not None:
            sam.iterate(self.params.iterations)
        if np.any(la.ids >= 0):
            self.last_commit = step
            self.buffer = []
        return la

    def _lost_step(
        self,
        sam: LocalSAM,
        step: int,
        odometry: Odometry | None,
        z: np.ndarray,
        sigma_bearing: float,
        sigma_range: float,
        frames: np.ndarray,
    ) -> tuple[LocalAssociation, gtsam.Pose2 | None]:
        p = self.params
        assert p is not None
        m = z.shape[0]
        ids = np.full(m, -1, dtype=np.int64)
        is_new = np.zeros(m, dtype=bool)
        pred = sam.predict(odometry)
        self.buffer = [b for b in self.buffer if b[0] > step - p.window]
        self.buffer.append((step, z, frames))
        pts, heads, zs, groups = [], [], [], []
        for s, zz, ff in self.buffer:
            pose = pred if s == step else sam.pose_at(s)
            pts.append(measurement_points(pose, zz))
            heads.append(np.full(zz.shape[0], pose.theta()))
            zs.append(zz)
            groups.append(np.column_stack([np.full(zz.shape[0], s), ff]))
        pts_a = np.concatenate(pts)
        zs_a = np.concatenate(zs)
        cov = point_covariances(
            np.concatenate(heads), zs_a, sigma_bearing, self.range_sigma(zs_a, sigma_range),
            p.point_sigma,
        )
        lxy = sam.landmark_xy()
        center = np.array([pred.x(), pred.y()])
        # One group per (step, frame): a group reports each landmark at most once.
        group = np.unique(np.concatenate(groups), axis=0, return_inverse=True)[1].reshape(-1)
        w = None
        if p.prior == "marginal":
            w = drift_information(p, sam.predicted_joint_covariance(odometry, [])[1],
                                  pred.theta())
        rel = relocalize(lxy, pts_a, cov, group, center, p, w)
        if rel is not None:
            self.relocalizations.append((step, rel))
            pose = rel.apply(pred)
            la = associate_at(
                sam, pose, z, sigma_bearing, self.range_sigma(z, sigma_range), self.gate,
                self.new_gate, frames=frames,
            )
            return la, pose
        # Not re-localized: only detections far from every landmark are used (new ones).
        cur = measurement_points(pred, z)
        dmin = np.sqrt(((cur[:, None, :] - lxy[None, :, :]) ** 2).sum(-1)).min(axis=1)
        nxt = sam.next_landmark_id()
        for i in np.nonzero(dmin > p.new_distance)[0].tolist():
            ids[i] = nxt
            is_new[i] = True
            nxt += 1
        return LocalAssociation(ids, is_new, np.full(m, np.inf)), None


def associate_at(
    sam: LocalSAM,
    pose: gtsam.Pose2,
    measurements: np.ndarray,
    sigma_bearing: float,
    sigma_range: float,
    gate: float,
    new_gate: float,
    pose_sigma: tuple[float, float] = (0.05, 0.02),
    frames: np.ndarray | None = None,
) -> LocalAssociation:
    """Nearest-neighbour association from a given ``pose`` (e.g. re-localized), not the
    ISAM2 prediction: innovation covariance from each landmark's marginal, the
    measurement noise and ``pose_sigma`` (m, rad) for the pose; greedy, one measurement
    per landmark and sensor frame (``frames``), as :func:`associate_local`."""
    z = np.asarray(measurements, dtype=float).reshape(-1, 2)
    lids = sam.landmark_ids
    lxy = sam.landmark_xy()
    pts = measurement_points(pose, z)
    dist2 = ((pts[:, None, :] - lxy[None, :, :]) ** 2).sum(-1)
    k = min(6, lids.shape[0])
    cand = np.unique(np.argsort(dist2, axis=1, kind="stable")[:, :k])
    qx, qy, r, hz, rt = _predict(pose, lxy[cand])
    hl = hz @ rt
    pll = np.stack([sam.landmark_covariance(int(lids[j])) for j in cand.tolist()])
    s = hl @ pll @ hl.transpose(0, 2, 1)
    sxy, sth = pose_sigma
    # Pose: position like a landmark shift (isotropic), heading straight into the bearing.
    s += sxy**2 * hl @ hl.transpose(0, 2, 1)
    s[:, 0, 0] += sigma_bearing**2 + sth**2
    d2 = _innovation_d2(_innovations(z, qx, qy, r), s, sigma_range)
    pcov = None if frames is None else point_covariances(
        np.full(z.shape[0], pose.theta()), z, sigma_bearing, sigma_range)
    ids, is_new = _assign(d2, lids[cand], gate, new_gate, sam.next_landmark_id(),
                          frames=frames, points=pts, point_cov=pcov)
    return LocalAssociation(ids, is_new, d2.min(axis=1))
