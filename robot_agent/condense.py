"""Condensed maps: a local graph with every pose eliminated, a Gaussian on its landmarks.

The local graph is linearized at the current estimate and every pose is eliminated
(Schur complement). gtsam does it: ``lin.eliminatePartialSequential(pose KeyVector)``
(COLAMD ordering of the poses; measured here the fastest exact option: 12 ms against 44 ms
for the chronological ordering and 14 ms for ``lin.marginal`` on 400 poses / 97 landmarks),
then ``rest.hessian(landmark ordering)``. The result equals
``gtsam.Marginals(graph, estimate).jointMarginalInformation(landmarks)`` (the tests hold
that to 1e-9 relative).

Frame: the robot's own frame. Over ``d = x - lin_point`` (stacked ``[l0.x, l0.y, l1.x,
...]``, m) the density is ``exp(-1/2 d' H d + eta' d)``; ``H`` in 1/m^2, ``eta`` in 1/m.

Pure module.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from functools import cached_property

import gtsam
import numpy as np

from common.messages import Array, CondensedMap, pack_upper, unpack_upper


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
        try:
            low = np.linalg.cholesky(h)
            r = low.T
            b = np.linalg.solve(low, self.vector)
        except np.linalg.LinAlgError:
            w, v = np.linalg.eigh(h)
            s = np.sqrt(np.clip(w, 0.0, None))
            r = s[:, None] * v.T
            inv = np.zeros_like(s)
            ok = s > 1e-12 * max(float(s.max()), 1e-300)
            inv[ok] = 1.0 / s[ok]
            b = inv * (v.T @ self.vector)
        return r, b

    @cached_property
    def covariance(self) -> np.ndarray:
        """(2n, 2n) covariance [m^2]: the inverse of the information matrix."""
        if self.size == 0:
            return np.zeros((0, 0))
        return np.linalg.inv(self.information)

    @cached_property
    def covariance_blocks(self) -> np.ndarray:
        """(n, 2, 2) marginal covariance [m^2] of each landmark (own frame)."""
        n = self.size
        c = self.covariance.reshape(n, 2, n, 2)
        idx = np.arange(n)
        return np.ascontiguousarray(c[idx, :, idx, :])

    @cached_property
    def mean(self) -> np.ndarray:
        """(n, 2) m: the Gaussian's mean, ``lin_point + H^-1 eta`` (== lin_point at an optimum)."""
        if self.size == 0:
            return np.zeros((0, 2))
        return self.lin_point + (self.covariance @ self.vector).reshape(-1, 2)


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
) -> Condensed:
    """Eliminate every pose of ``graph`` linearized at ``estimate``; Gaussian on landmarks.

    ``landmark_keys``: the landmarks kept, in the order of the result (use ascending local
    id). ``pose_keys``: every other variable of the graph (eliminated). ``ids``: the local
    ids for the result (default: the keys' symbol indices). Landmark estimates in
    ``estimate`` are the linearization point; the returned ``vector`` is the gradient term
    there (near zero when the estimate is converged).
    """
    lkeys = [int(k) for k in landmark_keys]
    if ids is None:
        ids = [gtsam.Symbol(k).index() for k in lkeys]
    ids = np.asarray(ids, dtype=np.int64).reshape(-1)
    n = len(lkeys)
    if n == 0:
        return Condensed(ids, np.zeros((0, 2)), np.zeros((0, 0)), np.zeros(0), robot, version)
    lin = graph.linearize(estimate)
    _, rest = lin.eliminatePartialSequential(gtsam.KeyVector([int(k) for k in pose_keys]))
    h, eta = rest.hessian(_ordering(lkeys))
    h = np.asarray(h)
    h = 0.5 * (h + h.T)  # exact symmetry: the message sends only the upper triangle
    lp = np.array([estimate.atPoint2(k) for k in lkeys], dtype=float).reshape(n, 2)
    return Condensed(ids, lp, h, np.asarray(eta, dtype=float).reshape(-1), robot, version)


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
