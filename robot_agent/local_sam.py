"""Local smoothing and mapping of one robot: gtsam ISAM2 over poses and point landmarks.

Frames and units: everything is in the robot's *own frame* (its first pose, prior at the
origin) unless a known start is given, in which case the prior sits at that start and the
own frame is the world frame. Poses are ``gtsam.Pose2`` (x m, y m, theta rad);
landmarks ``Point2`` (m). Measurements are ``[bearing rad, range m]`` in the body frame of
the pose they were taken from.

Keys (local graph only; the neighborhood graph has its own, see ``neighborhood.py``):

* ``gtsam.symbol('x', step)``: the pose at world step ``step``;
* ``gtsam.symbol('l', local_id)``: the landmark with local id ``local_id`` (>= 0).

Every :meth:`LocalSAM.update` hands ISAM2 only the factors and variables of that step.
A copy of every factor is kept in :attr:`LocalSAM.graph`: condensing re-linearizes the
whole local graph at the current estimate (ISAM2's own linearization point lags behind).

Pure module: no transport, viewer or clock.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

import gtsam
import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from common.messages import Odometry

    from .condense import Condensed, PoseJoint

_X = ord("x")
_L = ord("l")


def pose_key(step: int) -> int:
    """Local-graph key of the pose at world step ``step``."""
    return gtsam.symbol("x", int(step))


def landmark_key(local_id: int) -> int:
    """Local-graph key of landmark ``local_id``."""
    return gtsam.symbol("l", int(local_id))


def pose_step(key: int) -> int | None:
    """The world step of a local-graph pose key (:func:`pose_key`), None for another key."""
    sym = gtsam.Symbol(key)
    return int(sym.index()) if sym.chr() == _X else None


def landmark_id(key: int) -> int | None:
    """The local id of a landmark key (:func:`landmark_key`), None for another key."""
    sym = gtsam.Symbol(key)
    return int(sym.index()) if sym.chr() == _L else None


def odometry_pose(odometry: Odometry) -> gtsam.Pose2:
    """The relative motion of an Odometry message as a Pose2 (previous body frame)."""
    return gtsam.Pose2(float(odometry.dx), float(odometry.dy), float(odometry.dtheta))


def measurement_points(pose: gtsam.Pose2, measurements: np.ndarray) -> np.ndarray:
    """(m, 2) positions [m] of bearing-range measurements taken from ``pose``.

    Same frame as ``pose``. ``measurements``: (m, 2) ``[bearing rad, range m]``.
    """
    z = np.asarray(measurements, dtype=float).reshape(-1, 2)
    ang = pose.theta() + z[:, 0]
    return np.column_stack((pose.x() + z[:, 1] * np.cos(ang), pose.y() + z[:, 1] * np.sin(ang)))


def default_isam2_params(threshold: float = 0.05, skip: int = 1) -> gtsam.ISAM2Params:
    """ISAM2 parameters of LocalSAM: relinearize variables whose update exceeds
    ``threshold`` (tangent units: m, rad), checked every ``skip`` updates
    (``agent.relinearize_threshold`` / ``relinearize_skip``). Not gtsam's defaults (0.1,
    every 10th update): on Victoria Park they leave landmarks 3 x farther from the batch
    optimum, and unlabeled association on MRCLAM run 6 loses its map (docs/decisions.md,
    "Local SAM relinearizes at every update")."""
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(float(threshold))
    p.relinearizeSkip = int(skip)
    return p


class LocalSAM:
    """ISAM2 over a robot's poses (one per step) and its landmarks, in its own frame.

    ``start``: ``[x, y, theta]`` of a known start (the prior's mean; own frame = world
    frame), or None for the origin. ``prior_sigma_xy`` m, ``prior_sigma_theta`` rad: the
    prior on the first pose (``cfg.agent``). ``params``: ISAM2 parameters (default
    :func:`default_isam2_params`). ``robust_kernel``: Huber threshold (whitened units,
    ``cfg.agent.robust_kernel``) on the bearing-range factors, or None for plain Gaussian
    (real data has gross outliers; the condensed map is then the marginal of the
    reweighted linearization, still exactly what ``gtsam.Marginals`` gives). ``first_id``:
    new landmarks are numbered from it (a robot that started over keeps its new ids apart
    from those of the map it may take back, :meth:`adopt`).

    Typical step (see also ``association.associate_local``)::

        sam.update(step, odometry, measurements, local_ids, sigma_bearing, sigma_range)
    """

    def __init__(
        self,
        prior_sigma_xy: float,
        prior_sigma_theta: float,
        start: Sequence[float] | None = None,
        params: gtsam.ISAM2Params | None = None,
        robust_kernel: float | None = None,
        first_id: int = 0,
    ) -> None:
        self._params = params if params is not None else default_isam2_params()
        self._isam = gtsam.ISAM2(self._params)
        self._prior_noise = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([prior_sigma_xy, prior_sigma_xy, prior_sigma_theta], dtype=float)
        )
        self._start = gtsam.Pose2(*map(float, start)) if start is not None else gtsam.Pose2()
        self.graph = gtsam.NonlinearFactorGraph()
        # The full estimate and the landmark rows, computed on demand and kept until the
        # estimate changes (None: stale). A step needs only the newest pose and the
        # landmarks; the full estimate grows with the trajectory.
        self._estimate: gtsam.Values | None = gtsam.Values()
        self._steps: list[int] = []
        self._lm_ids: list[int] = []  # sorted ascending (== key order of the Values)
        self._lm_set: set[int] = set()
        self._lm_xy: np.ndarray | None = np.zeros((0, 2))
        # Ids below it were used once (a rebuild may drop some) or are not this map's.
        self._id_floor = int(first_id)
        self._noise_cache: dict[tuple[float, ...], gtsam.noiseModel.Base] = {}
        self._robust_kernel = None if robust_kernel is None else float(robust_kernel)
        # Bumped by every change of the estimate; a pose joint is used only at its revision.
        self._revision = 0
        self._pose_joint: tuple[int, PoseJoint] | None = None

    # --- queries --------------------------------------------------------------------

    @property
    def estimate(self) -> gtsam.Values:
        """The current ISAM2 estimate of every pose and landmark (computed on first use
        after a change, then kept)."""
        if self._estimate is None:
            self._estimate = self._isam.calculateEstimate()
        return self._estimate

    @property
    def steps(self) -> list[int]:
        """World steps that have a pose, ascending."""
        return list(self._steps)

    @property
    def last_step(self) -> int | None:
        """World step of the newest pose, or None before the first update."""
        return self._steps[-1] if self._steps else None

    @property
    def pose_keys(self) -> list[int]:
        return [pose_key(k) for k in self._steps]

    @property
    def landmark_ids(self) -> np.ndarray:
        """(n,) int64 local landmark ids, ascending."""
        return np.asarray(self._lm_ids, dtype=np.int64)

    @property
    def landmark_keys(self) -> list[int]:
        return [landmark_key(i) for i in self._lm_ids]

    def has_landmark(self, local_id: int) -> bool:
        return int(local_id) in self._lm_set

    def next_landmark_id(self) -> int:
        """The smallest id above every landmark id used so far (new landmarks count up; an
        id a :meth:`rebuild` dropped is never given to another landmark)."""
        return max(self._id_floor, self._lm_ids[-1] + 1 if self._lm_ids else 0)

    def landmark_xy(self) -> np.ndarray:
        """(n, 2) landmark estimates [m] in the own frame, rows in :attr:`landmark_ids`."""
        if self._lm_xy is None:
            if not self._lm_ids:
                xy = np.zeros((0, 2))
            elif self._estimate is not None or len(self._lm_ids) > len(self._steps):
                # The whole estimate when it is at hand or cheaper (fewer poses than
                # landmarks); Values iterate in key order and 'l' keys sort by local id.
                xy = gtsam.utilities.extractPoint2(self.estimate)
            else:  # per key: the landmarks only, not every pose
                est = self._isam.calculateEstimatePoint2
                xy = [est(landmark_key(i)) for i in self._lm_ids]
            self._lm_xy = np.asarray(xy, float).reshape(-1, 2)
        return self._lm_xy.copy()

    def pose(self) -> gtsam.Pose2:
        """Estimate of the newest pose (own frame). Raises before the first update."""
        if not self._steps:
            raise RuntimeError("LocalSAM has no pose yet")
        return self.pose_at(self._steps[-1])

    def pose_at(self, step: int) -> gtsam.Pose2:
        """Estimate of the pose of world ``step`` (own frame)."""
        if self._estimate is not None:
            return self._estimate.atPose2(pose_key(step))
        return self._isam.calculateEstimatePose2(pose_key(step))

    def landmark_covariance(self, local_id: int) -> np.ndarray:
        """2x2 marginal covariance [m^2] of a landmark (ISAM2 marginal, own frame)."""
        return np.asarray(self._isam.marginalCovariance(landmark_key(local_id)))

    def pose_covariance(self) -> np.ndarray:
        """3x3 marginal covariance of the newest pose (tangent [x, y, theta], body frame)."""
        return np.asarray(self._isam.marginalCovariance(pose_key(self._steps[-1])))

    def predict(self, odometry: Odometry | None) -> gtsam.Pose2:
        """The pose the next update will start from: newest estimate composed with odometry.

        Before the first update: the start (origin or known start).
        """
        if not self._steps:
            return self._start
        last = self.pose()
        return last if odometry is None else last.compose(odometry_pose(odometry))

    def predicted_joint_covariance(
        self, odometry: Odometry | None, landmark_ids: Sequence[int]
    ) -> tuple[gtsam.Pose2, np.ndarray]:
        """Predicted next pose and the joint covariance of (that pose, given landmarks).

        Returns ``(pose, P)`` with ``P`` (3 + 2c) x (3 + 2c): pose block first (tangent
        [x, y, theta] in the body frame of the predicted pose, gtsam's Pose2 convention),
        then each landmark (x, y in the own frame) in the order given. The joint marginal of
        the newest pose and the landmarks comes from the pose joint of the condensed map
        (:meth:`set_pose_joint`) when one is of the current estimate, since that joint's
        Cholesky factor gives them several times cheaper, else from ISAM2
        (``jointMarginalCovariance``). The two differ by linearization: the condensed map's
        at the current estimate for its last ``condense_lag`` steps, ISAM2's where each
        variable was last relinearized; against ``gtsam.Marginals`` of the whole graph at
        the estimate the pose joint's diagonal is the closer of the two (docs/decisions.md,
        "Local association gates with the condensed map's pose joint"). The pose block is
        propagated through the odometry: a body perturbation ``xi`` of ``x_{k-1}`` becomes
        ``Ad(u^-1) xi`` at ``x_k = x_{k-1} u``, plus the odometry noise. Cross covariances
        matter: pose and recently seen landmarks are strongly correlated, and ignoring that
        would inflate every gate as the robot drifts.
        """
        ids = [int(i) for i in landmark_ids]
        if not self._steps:
            raise RuntimeError("LocalSAM has no pose yet")
        keys = [pose_key(self._steps[-1])] + [landmark_key(i) for i in ids]
        p = None
        if self._pose_joint is not None and self._pose_joint[0] == self._revision:
            p = self._pose_joint[1].covariance(keys)
        if p is None:
            p = np.asarray(self._isam.jointMarginalCovariance(keys).fullMatrix())
        if odometry is None:
            return self.pose(), p
        u = odometry_pose(odometry)
        ad = np.asarray(u.inverse().AdjointMap())
        # Apply the linear map blockdiag(Ad, I) on both sides, then add odometry noise.
        p[:3, :] = ad @ p[:3, :]
        p[:, :3] = p[:, :3] @ ad.T
        q = np.array(odometry.sigmas()) ** 2
        p[:3, :3] += np.diag(q)
        return self.pose().compose(u), p

    def set_pose_joint(self, joint: PoseJoint | None) -> None:
        """Hand over the pose joint of a map just condensed from this graph at the current
        :attr:`estimate` (``condense(..., keep_pose=newest pose key)``): the association
        before the next update gates with it. Any later change of the estimate (update,
        rebuild, iterate) retires it."""
        self._pose_joint = None if joint is None else (self._revision, joint)

    # --- update -----------------------------------------------------------------------

    def _noise(self, sigmas: tuple[float, ...], robust: bool = False) -> gtsam.noiseModel.Base:
        key = (*sigmas, float(robust))
        model = self._noise_cache.get(key)
        if model is None:
            model = self._make_noise(sigmas, robust)
            self._noise_cache[key] = model
        return model

    def _make_noise(self, sigmas: tuple[float, ...], robust: bool = False) -> gtsam.noiseModel.Base:
        model = gtsam.noiseModel.Diagonal.Sigmas(np.asarray(sigmas, dtype=float))
        if robust and self._robust_kernel is not None:
            model = gtsam.noiseModel.Robust.Create(
                gtsam.noiseModel.mEstimator.Huber.Create(self._robust_kernel), model
            )
        return model

    def update(
        self,
        step: int,
        odometry: Odometry | None,
        measurements: np.ndarray,
        landmark_ids: np.ndarray | Sequence[int],
        sigma_bearing: float,
        sigma_range: float,
        initial_pose: gtsam.Pose2 | None = None,
    ) -> None:
        """Add the pose of ``step`` and its measurements, then one ISAM2 update.

        ``odometry``: motion since the previous pose (ignored for the first pose, which
        gets the prior). ``measurements``: (m, 2) ``[bearing rad, range m]``;
        ``landmark_ids``: (m,) local ids from association (-1 = discarded, not added). An
        id not yet in the map creates that landmark, initialized from the predicted pose and
        the measurement. Sigmas: rad and m, the measurement noise std (``sigma_range`` may
        be one per measurement, (m,)). ``initial_pose``:
        the initial estimate of the new pose (and of the landmarks it creates) instead of
        the prediction, e.g. a re-localized pose (the odometry factor is unchanged).
        """
        step = int(step)
        if self._steps and step <= self._steps[-1]:
            raise ValueError(f"step {step} is not after the last step {self._steps[-1]}")
        z = np.asarray(measurements, dtype=float).reshape(-1, 2)
        ids = np.asarray(landmark_ids, dtype=np.int64).reshape(-1)
        if ids.shape[0] != z.shape[0]:
            raise ValueError(f"{z.shape[0]} measurements but {ids.shape[0]} landmark ids")
        factors = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        xk = pose_key(step)
        if not self._steps:
            pose = self._start
            factors.add(gtsam.PriorFactorPose2(xk, pose, self._prior_noise))
        else:
            if odometry is None:
                raise ValueError(f"step {step}: odometry is required after the first pose")
            u = odometry_pose(odometry)
            pose = self.pose().compose(u) if initial_pose is None else initial_pose
            noise = self._noise(odometry.sigmas())
            factors.add(gtsam.BetweenFactorPose2(pose_key(self._steps[-1]), xk, u, noise))
        values.insert(xk, pose)

        keep = ids >= 0
        if np.any(keep):
            sr = np.asarray(sigma_range, dtype=float)
            if sr.ndim == 0:
                noises = [self._noise((float(sigma_bearing), float(sr)), robust=True)] * int(
                    keep.sum()
                )
            else:  # one range std per measurement (not cached: ranges are continuous)
                noises = [
                    self._make_noise((float(sigma_bearing), float(v)), robust=True)
                    for v in sr.reshape(-1)[keep].tolist()
                ]
            pts = measurement_points(pose, z[keep])
            new_ids: list[int] = []
            for (b, r), lid, pt, meas_noise in zip(
                z[keep], ids[keep].tolist(), pts, noises, strict=True
            ):
                lk = landmark_key(lid)
                factors.add(gtsam.BearingRangeFactor2D(xk, lk, gtsam.Rot2(b), r, meas_noise))
                if lid not in self._lm_set and lid not in new_ids:
                    values.insert(lk, gtsam.Point2(pt[0], pt[1]))
                    new_ids.append(lid)
            if new_ids:
                self._lm_set.update(new_ids)
                self._lm_ids = sorted(self._lm_set)

        self._isam.update(factors, values)
        self.graph.push_back(factors)
        self._steps.append(step)
        self._refresh()

    def rebuild(
        self,
        measurements: Sequence[tuple],
        landmarks: dict[int, np.ndarray],
        sigma_bearing: float,
        sigma_range: float | None = None,
        iterations: int = 10,
    ) -> None:
        """Replace every bearing-range factor by ``measurements`` and re-solve in batch.

        ``measurements``: per step ``(step, z (m, 2) [bearing rad, range m], landmark ids
        (m,))``, ids -1 = not used, e.g. associated again against the smoothed trajectory;
        a fourth element, when there, is that step's range std (m; scalar or (m,)) instead
        of ``sigma_range``. ``landmarks``: local id -> initial [x, y] (m, own frame) of
        every id they use. The prior and the odometry are kept, and so is a map taken back
        (:meth:`adopt`) with its landmarks; the map becomes exactly the ids used and
        those. The graph is solved by Levenberg-Marquardt (at most ``iterations``) from
        the current poses and handed to a fresh ISAM2, so later updates go on from there.
        Noise as in :meth:`update` (the robust kernel on every bearing-range factor).
        """
        graph = gtsam.NonlinearFactorGraph()
        held: set[int] = set()  # landmarks a kept factor holds (a map taken back: adopt)
        for i in range(self.graph.size()):
            f = self.graph.at(i)
            if not isinstance(f, gtsam.BearingRangeFactor2D):
                graph.add(f)
                held.update(i for i in map(landmark_id, f.keys()) if i is not None)
        used: set[int] = set(held)
        for row in measurements:
            step, z, ids = row[:3]
            z = np.asarray(z, float).reshape(-1, 2)
            ids = np.asarray(ids, np.int64).reshape(-1)
            if len(row) < 4 and sigma_range is None:
                raise ValueError(f"step {step}: no range std (row or sigma_range)")
            sr = np.asarray(row[3] if len(row) > 3 else sigma_range, float)
            # One range std per measurement is not cached (continuous), as in update.
            make = self._noise if sr.ndim == 0 else self._make_noise
            xk = pose_key(int(step))
            for (b, r), lid, s in zip(z, ids.tolist(), np.broadcast_to(sr, ids.shape).tolist(),
                                      strict=True):
                if lid >= 0:
                    noise = make((float(sigma_bearing), float(s)), robust=True)
                    graph.add(gtsam.BearingRangeFactor2D(xk, landmark_key(lid), gtsam.Rot2(b),
                                                         r, noise))
                    used.add(lid)
        values = gtsam.Values()
        for k in self._steps:
            values.insert(pose_key(k), self.estimate.atPose2(pose_key(k)))
        for lid in sorted(used):
            xy = landmarks.get(lid)
            if xy is None:  # held by a kept factor only: from the current estimate
                xy = self.estimate.atPoint2(landmark_key(lid))
            x, y = np.asarray(xy, float)
            values.insert(landmark_key(lid), gtsam.Point2(x, y))
        self._restart(graph, values, used, iterations)

    def _restart(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                 ids: set[int], iterations: int) -> None:
        """Make ``graph`` the local graph, with landmarks ``ids``: solved in batch by
        Levenberg-Marquardt (at most ``iterations``) from ``values``, then handed to a
        fresh ISAM2 (the :meth:`rebuild` and :meth:`adopt` of a whole graph)."""
        lm = gtsam.LevenbergMarquardtParams()
        lm.setMaxIterations(int(iterations))
        result = gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize()
        self._id_floor = max(self.next_landmark_id(), max(ids, default=-1) + 1)
        self._isam = gtsam.ISAM2(self._params)
        self._isam.update(graph, result)
        self.graph = graph
        self._lm_set = ids
        self._lm_ids = sorted(ids)
        self._refresh()

    def adopt(
        self,
        prior: Condensed,
        frame: gtsam.Pose2,
        rename: dict[int, int],
        iterations: int = 20,
    ) -> None:
        """Take a condensed map of this robot's own back and go on in its frame.

        ``prior``: the map (its landmarks only, in its own frame: the information of the
        measurements it was condensed from); ``frame``: the pose of this graph's frame in
        the prior's frame (a map match); ``rename``: this graph's landmark id -> the
        prior's id of the same landmark. The graph's first-pose prior (the frame's origin,
        no information) is dropped, the prior enters as one linear factor on its
        landmarks' keys, every bearing-range factor names the renamed ids, and the poses
        and landmarks move into the prior's frame; the whole is solved by
        Levenberg-Marquardt (at most ``iterations``) and handed to a fresh ISAM2. Each
        measurement counts once: the prior holds only measurements from before this
        graph's first pose. The map becomes the prior's landmarks and the graph's not
        renamed."""
        from .neighborhood import condensed_factor

        graph = gtsam.NonlinearFactorGraph()
        graph.add(condensed_factor(prior, [landmark_key(i) for i in prior.ids.tolist()]))
        dropped_prior = False
        for i in range(self.graph.size()):
            f = self.graph.at(i)
            if isinstance(f, gtsam.PriorFactorPose2) and not dropped_prior:
                dropped_prior = True  # the origin of this graph's frame: no measurement
                continue
            if isinstance(f, gtsam.BearingRangeFactor2D):
                xk, lk = f.keys()
                lid = landmark_id(lk)
                if lid in rename:
                    z = f.measured()
                    f = gtsam.BearingRangeFactor2D(xk, landmark_key(rename[lid]), z.bearing(),
                                                   z.range(), f.noiseModel())
            graph.add(f)
        est = self.estimate
        values = gtsam.Values()
        for k in self._steps:
            values.insert(pose_key(k), frame.compose(est.atPose2(pose_key(k))))
        prior_xy = prior.mean.reshape(-1, 2)
        ids = set(prior.ids.tolist())
        for lid, xy in zip(prior.ids.tolist(), prior_xy, strict=True):
            values.insert(landmark_key(lid), gtsam.Point2(float(xy[0]), float(xy[1])))
        for lid in self._lm_ids:
            target = rename.get(lid, lid)
            if target in ids:
                if lid not in rename:
                    raise ValueError(f"landmark id {lid} is in both maps and not renamed")
                continue  # one of the prior's landmarks
            p = frame.transformFrom(est.atPoint2(landmark_key(lid)))
            values.insert(landmark_key(target), gtsam.Point2(float(p[0]), float(p[1])))
            ids.add(target)
        self._restart(graph, values, ids, iterations)

    def iterate(self, iterations: int) -> None:
        """``iterations`` more ISAM2 updates without new factors (each relinearizes every
        variable that moved more than the threshold, whatever ``relinearize_skip``, and
        takes one more Gauss-Newton step), e.g. after a large correction."""
        for _ in range(int(iterations)):
            self._isam.update(force_relinearize=True)
        if iterations > 0:
            self._refresh()

    def _refresh(self) -> None:
        """The estimate changed: retire what was computed from the old one."""
        self._revision += 1
        self._estimate = None
        self._lm_xy = None

    # --- condensing -----------------------------------------------------------------

    def condense(self, robot: int = -1, version: int = -1) -> Condensed:
        """The condensed map (every pose eliminated) at the current estimate."""
        from .condense import condense

        return condense(
            self.graph,
            self.estimate,
            self.landmark_keys,
            self.pose_keys,
            ids=self.landmark_ids,
            robot=robot,
            version=version,
        )
