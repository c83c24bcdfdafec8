"""Condensed maps: a local graph with every pose eliminated, a Gaussian on its landmarks.

The local graph is linearized at the current estimate and every pose is eliminated
(Schur complement). gtsam does it: ``lin.eliminatePartialSequential(pose KeyVector)``
(COLAMD ordering of the poses, the fastest of the exact options measured, against the
chronological ordering and ``lin.marginal``: docs/decisions.md, "Condensing by partial
elimination"), then ``rest.hessian(landmark ordering)``. The result equals
``gtsam.Marginals(graph, estimate).jointMarginalInformation(landmarks)`` (the tests hold
that to 1e-9 relative).

Frame: the robot's own frame. Over ``d = x - lin_point`` (stacked ``[l0.x, l0.y, l1.x,
...]``, m) the density is ``exp(-1/2 d' H d + eta' d)``; ``H`` in 1/m^2, ``eta`` in 1/m.

Pure module.
"""

from __future__ import annotations

import itertools
from collections import deque
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from functools import cached_property

import gtsam
import numpy as np
from scipy.linalg import lapack, solve_triangular

from common.messages import Array, CondensedMap, mirror_triangle, pack_upper, unpack_upper


def _read_only(a: np.ndarray) -> np.ndarray:
    """``a``, no longer writable: a derived quantity is cached on its map, which the agents
    of one process may share (robot_agent/decoded_maps.py), so none may edit it."""
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Condensed:
    """A condensed map in numpy form (the decoded :class:`CondensedMap`).

    ``ids`` (n,) int64 local landmark ids; ``lin_point`` (n, 2) m; ``information`` (2n, 2n)
    symmetric; ``vector`` (2n,). ``robot``/``version``: origin robot and the step it was
    made (-1 when unknown). Unpacks as ``ids, lin_point, H, eta = condensed``.
    Derived quantities (square-root information, marginal covariances) are computed once
    and cached on the object, so keep one object per (robot, version).
    """

    ids: np.ndarray
    lin_point: np.ndarray
    information: np.ndarray
    vector: np.ndarray
    robot: int = -1
    version: int = -1
    # The joint with the newest pose it was condensed from (condense's keep_pose), or None;
    # never sent (the wire form is the map alone).
    pose_joint: PoseJoint | None = field(default=None, repr=False)

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.ids, self.lin_point, self.information, self.vector))

    @property
    def size(self) -> int:
        """Number of landmarks."""
        return int(self.ids.shape[0])

    @cached_property
    def index(self) -> dict[int, int]:
        """Local id -> row in ``ids``."""
        return {int(i): k for k, i in enumerate(self.ids.tolist())}

    @cached_property
    def sqrt_information(self) -> tuple[np.ndarray, np.ndarray]:
        """``(R, b)`` with ``R' R = H`` (R upper triangular, 2n x 2n) and ``R' b = eta``.

        ``||R d - b||^2 = d' H d - 2 eta' d + const``: the whitened residual used by the
        neighborhood factors. Falls back to a symmetric eigen square root (negative
        eigenvalues clipped) if H is not numerically positive definite.
        """
        h = self.information
        m = h.shape[0]
        if m == 0:
            return np.zeros((0, 0)), np.zeros(0)
        low = self.cholesky
        if low is not None:
            r = low.T
            b = solve_triangular(low, self.vector, lower=True)
        else:
            w, v = np.linalg.eigh(h)
            s = np.sqrt(np.clip(w, 0.0, None))
            r = s[:, None] * v.T
            inv = np.zeros_like(s)
            ok = s > 1e-12 * max(float(s.max()), 1e-300)
            inv[ok] = 1.0 / s[ok]
            b = inv * (v.T @ self.vector)
        return _read_only(r), _read_only(b)

    @cached_property
    def cholesky(self) -> np.ndarray | None:
        """Lower-triangular ``L`` with ``L L' = H``, or None when H is not numerically
        positive definite (computed once: the screen of a received map, its square-root
        information and its covariance share it)."""
        try:
            return _read_only(np.linalg.cholesky(self.information))
        except np.linalg.LinAlgError:
            return None

    @cached_property
    def covariance(self) -> np.ndarray:
        """(2n, 2n) covariance [m^2]: the inverse of the information matrix."""
        if self.size == 0:
            return np.zeros((0, 0))
        low = self.cholesky
        if low is not None:
            # From the Cholesky factor (LAPACK dpotri): half the flops of a general inverse.
            inv, info = lapack.dpotri(low, lower=1)
            if info == 0:
                # dpotri writes the lower half; the upper is the factor's, zero. One sum
                # (mirror_triangle) makes it symmetric, cheaper than two np.tril masks.
                return _read_only(mirror_triangle(inv))
        return _read_only(np.linalg.inv(self.information))

    @cached_property
    def covariance_blocks(self) -> np.ndarray:
        """(n, 2, 2) marginal covariance [m^2] of each landmark (own frame)."""
        n = self.size
        c = self.covariance.reshape(n, 2, n, 2)
        idx = np.arange(n)
        return _read_only(np.ascontiguousarray(c[idx, :, idx, :]))

    @cached_property
    def mean(self) -> np.ndarray:
        """(n, 2) m: the Gaussian's mean, ``lin_point + H^-1 eta`` (== lin_point at an optimum)."""
        if self.size == 0:
            return np.zeros((0, 2))
        return _read_only(self.lin_point + (self.covariance @ self.vector).reshape(-1, 2))

    def marginal(self, keep: Sequence[int] | np.ndarray) -> Condensed:
        """The same Gaussian over only the landmarks whose ids are in ``keep`` (the others
        marginalized out: the Schur complement of the information form, at the same
        linearization point, so the kept landmarks' means and covariances are unchanged).
        Rows stay in this map's order; ``robot`` and ``version`` are kept."""
        keep_set = {int(i) for i in np.asarray(keep, np.int64).reshape(-1).tolist()}
        rows = np.array([k for k, i in enumerate(self.ids.tolist()) if i in keep_set], np.int64)
        if rows.size == self.size:
            return self
        k = np.stack([2 * rows, 2 * rows + 1], 1).reshape(-1)
        d = np.setdiff1d(np.arange(2 * self.size), k)  # not empty: some row is left out
        h, eta = self.information, self.vector
        hkd = h[np.ix_(k, d)]
        sol = np.linalg.solve(h[np.ix_(d, d)], np.column_stack([hkd.T, eta[d]]))
        info = h[np.ix_(k, k)] - hkd @ sol[:, :-1]
        vec = eta[k] - hkd @ sol[:, -1]
        return Condensed(self.ids[rows].copy(), self.lin_point[rows].copy(),
                         0.5 * (info + info.T), vec, self.robot, self.version)

    def centroids(
        self, groups: Sequence[Sequence[int]], new_ids: Sequence[int], inflate: float
    ) -> Condensed:
        """The same Gaussian with each group of landmarks (ids) replaced by one landmark at
        the group's mean, id ``new_ids[g]``, appended after the others (which keep their
        order): ``y = A x`` is linear, so its covariance is ``A H^-1 A'`` exactly; each
        centroid's 2x2 covariance is then widened by ``inflate**2`` m^2 (isotropic), for
        a group whose members need not be the same landmarks as what it is tied to.
        ``robot`` and ``version`` are kept."""
        where = self.index
        rows = [[where[int(i)] for i in g] for g in groups]
        grouped = {k for g in rows for k in g}
        rest = [k for k in range(self.size) if k not in grouped]
        n_out = len(rest) + len(rows)
        a = np.zeros((2 * n_out, 2 * self.size))
        for o, k in enumerate(rest):
            a[2 * o : 2 * o + 2, 2 * k : 2 * k + 2] = np.eye(2)
        for g, ks in enumerate(rows):
            o = len(rest) + g
            for k in ks:
                a[2 * o : 2 * o + 2, 2 * k : 2 * k + 2] = np.eye(2) / len(ks)
        cov_x = np.linalg.inv(self.information)
        cov_y = a @ cov_x @ a.T
        for g in range(len(rows)):
            o = len(rest) + g
            cov_y[2 * o : 2 * o + 2, 2 * o : 2 * o + 2] += float(inflate) ** 2 * np.eye(2)
        info = np.linalg.inv(0.5 * (cov_y + cov_y.T))
        info = 0.5 * (info + info.T)
        vec = info @ (a @ (cov_x @ self.vector))
        lin = (a @ self.lin_point.reshape(-1)).reshape(-1, 2)
        ids = np.concatenate([self.ids[rest], np.asarray(new_ids, np.int64)])
        return Condensed(ids, lin, info, vec, self.robot, self.version)


@dataclass(frozen=True, eq=False)
class PoseJoint:
    """The Gaussian of one pose and a local graph's landmarks, with every other pose
    eliminated: what :func:`condense` had before it eliminated that pose too.

    ``keys``: the pose's key, then the landmarks' keys (the condensed map's order);
    ``information``: (3 + 2n) square, over ``[x, y, theta]`` of the pose (gtsam's Pose2
    tangent, body frame) then ``[l0.x, l0.y, ...]`` (m, own frame), linearized at the
    estimate the map was condensed at. Local association gates with its covariance
    (:meth:`robot_agent.local_sam.LocalSAM.predicted_joint_covariance`).
    """

    keys: tuple[int, ...]
    information: np.ndarray

    @cached_property
    def _rows(self) -> dict[int, int]:
        """Key -> its first row (the pose 0, landmark i 3 + 2i)."""
        return {k: 0 if i == 0 else 1 + 2 * i for i, k in enumerate(self.keys)}

    @cached_property
    def _cholesky(self) -> np.ndarray | None:
        low, info = lapack.dpotrf(self.information, lower=1, clean=1)
        return low if info == 0 else None

    def covariance(self, keys: Sequence[int]) -> np.ndarray | None:
        """Joint covariance of ``keys`` (the pose first, then landmarks; rows in the
        order given), or None when a key is not in it or the information is not
        numerically positive definite. From the Cholesky factor ``L``: the rows ``S`` of
        ``H^-1`` are ``W' W`` with ``W = L^-1 E_S``, no full inverse."""
        if not keys or int(keys[0]) != self.keys[0]:
            return None
        rows = [0, 1, 2]
        for k in keys[1:]:
            r = self._rows.get(int(k), 0)
            if r < 3:
                return None
            rows += [r, r + 1]
        low = self._cholesky
        if low is None:
            return None
        sel = np.zeros((low.shape[0], len(rows)))
        sel[rows, np.arange(len(rows))] = 1.0
        w = solve_triangular(low, sel, lower=True, check_finite=False)
        return w.T @ w


def _ordering(keys: Sequence[int]) -> gtsam.Ordering:
    o = gtsam.Ordering()
    for k in keys:
        o.push_back(int(k))
    return o


def condense(
    graph: gtsam.NonlinearFactorGraph,
    estimate: gtsam.Values,
    landmark_keys: Sequence[int],
    pose_keys: Sequence[int],
    *,
    ids: np.ndarray | Sequence[int] | None = None,
    robot: int = -1,
    version: int = -1,
    keep_pose: int | None = None,
) -> Condensed:
    """Eliminate every pose of ``graph`` linearized at ``estimate``; Gaussian on landmarks.

    ``landmark_keys``: the landmarks kept, in the order of the result (use ascending local
    id). ``pose_keys``: every other variable of the graph (eliminated). ``ids``: the local
    ids for the result (default: the keys' symbol indices). Landmark estimates in
    ``estimate`` are the linearization point; the returned ``vector`` is the gradient term
    there (near zero when the estimate is converged). ``keep_pose``: one of ``pose_keys``
    (the newest) eliminated last, by hand: the joint before it is the result's
    :attr:`Condensed.pose_joint`, the map its Schur complement (the same Gaussian, for the
    cost of one 3x3 solve).
    """
    lkeys = [int(k) for k in landmark_keys]
    if ids is None:
        ids = [gtsam.Symbol(k).index() for k in lkeys]
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    n = len(lkeys)
    if n == 0:
        return Condensed(ids, np.zeros((0, 2)), np.zeros((0, 0)), np.zeros(0), robot, version)
    lin = graph.linearize(estimate)
    pose_list = [int(k) for k in pose_keys]
    keep = int(keep_pose) if keep_pose is not None and int(keep_pose) in pose_list else None
    _, rest = lin.eliminatePartialSequential(
        gtsam.KeyVector([k for k in pose_list if k != keep]))
    joint = None
    if keep is None:
        h, eta = rest.hessian(_ordering(lkeys))
        h, eta = np.asarray(h), np.asarray(eta, dtype=float).reshape(-1)
    else:
        j, eta_j = rest.hessian(_ordering([keep] + lkeys))
        j, eta_j = np.asarray(j), np.asarray(eta_j, dtype=float).reshape(-1)
        j = 0.5 * (j + j.T)
        joint = PoseJoint(tuple([keep] + lkeys), j)
        # The pose eliminated: the Schur complement of its 3x3 block.
        hxl = j[:3, 3:]
        sol = np.linalg.solve(j[:3, :3], np.column_stack((hxl, eta_j[:3])))
        h = j[3:, 3:] - hxl.T @ sol[:, :-1]
        eta = eta_j[3:] - hxl.T @ sol[:, -1]
    h = 0.5 * (h + h.T)  # exact symmetry: the message sends only the upper triangle
    lp = np.array([estimate.atPoint2(k) for k in lkeys], dtype=float).reshape(n, 2)
    return Condensed(ids, lp, h, eta, robot, version, pose_joint=joint)


def to_message(robot: int, version: int, condensed: Condensed, dtype: str = "<f8") -> CondensedMap:
    """The wire form. ``dtype``: ``"<f8"`` (exact) or ``"<f4"`` for the information (half
    the bytes; the linearization point always travels as float64 so positions keep mm)."""
    return CondensedMap(
        robot=int(robot),
        version=int(version),
        landmark_ids=Array.of(condensed.ids, "<i8"),
        lin_point=Array.of(condensed.lin_point, "<f8"),
        information_upper=Array.of(pack_upper(condensed.information), dtype),
        information_vector=Array.of(condensed.vector, dtype),
    )


def from_message(cm: CondensedMap) -> Condensed:
    """The numpy form of a CondensedMap validated by ``decode`` (or made here):
    ``ids, lin_point, H, eta``. The finiteness scan is not repeated."""
    ids = cm.landmark_ids.numpy("landmark_ids", check=False).astype(np.int64)
    n = ids.shape[0]
    lp = cm.lin_point.numpy("lin_point", check=False).astype(float).reshape(n, 2)
    h = unpack_upper(
        cm.information_upper.numpy("information_upper", check=False).astype(float), 2 * n
    )
    eta = cm.information_vector.numpy("information_vector", check=False).astype(float)
    eta = eta.reshape(2 * n)
    return Condensed(ids, lp, h, eta, int(cm.robot), int(cm.version))


class LaggedCondenser:
    """Condensed maps at a cost that does not grow with the run: poses older than ``lag``
    steps are folded, once, into a linear marginal factor on (boundary pose, landmarks).

    ``condense`` eliminates every pose like :func:`condense`, but only the last ``lag``
    steps (and the boundary pose) are relinearized at the current estimate; the older
    steps keep the linearization they had when they left the window (the fixed-lag
    smoother's marginalization, here only for the condensed map: the local estimate stays
    the full ISAM2 smoothing). The landmarks in the marginal are Point2, so moving them
    later is exact for the linear factor; only the old poses' linearization is frozen.
    With ``lag`` >= the steps so far it *is* :func:`condense` (the tests hold both equal).

    Feed it the local graph as it grows: ``observe(graph, step)`` after each
    ``LocalSAM.update`` (the factors appended since the last call belong to ``step``: its
    odometry factor, measurements and, for the first step, the prior). Pose keys come
    from ``pose_key``; the caller gives them through ``condense``. Costs: each step that
    leaves the window eliminates one pose from the dense marginal (O(n^3) in the landmarks
    n); each condense eliminates ``lag`` poses.
    """

    def __init__(self, lag: int) -> None:
        if lag < 1:
            raise ValueError(f"lag must be >= 1 step, got {lag}")
        self.lag = int(lag)
        self._taken = 0  # factors of the local graph observed so far
        # The steps not folded yet, oldest first, each with its own small graph of the
        # local graph's factors (the same objects): a window is a push_back per step, not
        # a call per factor.
        self._steps: deque[tuple[int, gtsam.NonlinearFactorGraph]] = deque()
        self._marginal = gtsam.NonlinearFactorGraph()  # LinearContainerFactors
        self._boundary: int | None = None  # pose key kept by the marginal

    def observe(self, graph: gtsam.NonlinearFactorGraph, step: int) -> None:
        end = int(graph.size())
        g = gtsam.NonlinearFactorGraph()
        for i in range(self._taken, end):
            g.add(graph.at(i))
        self._taken = end
        self._steps.append((int(step), g))

    def reseed(self, graph: gtsam.NonlinearFactorGraph, pose_step) -> None:
        """Start again on a local graph rebuilt as a whole (a map taken back,
        :meth:`robot_agent.local_sam.LocalSAM.adopt`): its factors are the window, each
        with the newest step ``pose_step(key)`` among its pose keys (None: not a pose);
        a factor on no pose (the prior on the landmarks) goes with the first step."""
        steps: dict[int, gtsam.NonlinearFactorGraph] = {}
        loose = []
        for i in range(int(graph.size())):
            f = graph.at(i)
            at = [s for s in (pose_step(k) for k in f.keys()) if s is not None]
            if at:
                steps.setdefault(max(at), gtsam.NonlinearFactorGraph()).add(f)
            else:
                loose.append(f)
        order = sorted(steps)
        for f in loose:
            steps[order[0]].add(f)
        self._taken = int(graph.size())
        self._steps = deque((s, steps[s]) for s in order)
        self._marginal = gtsam.NonlinearFactorGraph()
        self._boundary = None

    def _window(self, upto: int | None = None) -> gtsam.NonlinearFactorGraph:
        """The marginal and the factors of the window's first ``upto`` steps (default all),
        in order."""
        g = gtsam.NonlinearFactorGraph()
        g.push_back(self._marginal)
        for _, sg in itertools.islice(self._steps, upto):
            g.push_back(sg)
        return g

    def _fold(self, estimate: gtsam.Values, pose_key) -> None:
        """Fold the oldest step of the window into the marginal."""
        step = self._steps[0][0]
        g = self._window(1)
        lin = g.linearize(estimate)
        if self._boundary is not None:
            _, lin = lin.eliminatePartialSequential(gtsam.KeyVector([self._boundary]))
        marginal = gtsam.NonlinearFactorGraph()
        for i in range(lin.size()):
            f = lin.at(i)
            if f is None:
                continue
            point = gtsam.Values()
            for k in f.keys():
                point.insert(k, estimate.atPose2(k) if k == pose_key(step) else
                             estimate.atPoint2(k))
            marginal.add(gtsam.LinearContainerFactor(f, point))
        self._marginal = marginal
        self._boundary = pose_key(step)
        self._steps.popleft()  # in the marginal now

    def condense(
        self,
        graph: gtsam.NonlinearFactorGraph,
        estimate: gtsam.Values,
        landmark_keys: Sequence[int],
        pose_key,
        *,
        ids: np.ndarray | Sequence[int] | None = None,
        robot: int = -1,
        version: int = -1,
        keep_pose: int | None = None,
    ) -> Condensed:
        """As :func:`condense` of the whole local graph, with the older steps folded.

        ``graph``: the local graph :meth:`observe` was fed (its factors were taken there).
        ``pose_key``: step -> the pose's key (``local_sam.pose_key``); ``keep_pose`` as in
        :func:`condense` (a pose of the window)."""
        while len(self._steps) > self.lag:
            self._fold(estimate, pose_key)
        poses = ([] if self._boundary is None else [self._boundary]) + [
            pose_key(s) for s, _ in self._steps
        ]
        return condense(
            self._window(), estimate, landmark_keys, poses, ids=ids, robot=robot,
            version=version, keep_pose=keep_pose,
        )
