"""The neighborhood map of robot i: its condensed map fused with at most K-1 others.

Design (exact, and light on Python callbacks):

* The reference frame is robot i's own frame (fixed). Every *merged* landmark is one
  point in that frame: correspondences between robots' landmarks are applied by merging
  (union-find), which is the hard constraint ``l_a = T_j l_b`` solved by substitution
  rather than approximated by a stiff soft factor.
* The points are grouped in *landmark blocks*: the landmarks of one set of robots (those
  only i saw, those i and j share, ...) are one Vector variable ``[x0, y0, x1, y1, ...]``.
  Every landmark of a block is in every map of its robots, so a map's factor covers the
  blocks it touches whole. Why: gtsam eliminates variable by variable, and with one Point2
  per landmark its bookkeeping of 2x2 blocks costs more than the arithmetic; blocks give
  the same optimum with a few variables instead of one per landmark (docs/decisions.md,
  "Landmark blocks").
* Each other robot j whose frame is unknown has a Pose2 variable ``T_j`` (pose of j's frame
  in i's frame). Its condensed map, a Gaussian on its landmarks in j's own frame, becomes
  ONE factor on ``(T_j, its landmarks)``: the whitened residual ``r = R (T_j^-1 l - x0)
  - b`` with ``R' R = H`` and ``R' b = eta`` (so ``||r||^2 / 2`` is exactly the condensed
  map's negative log density, constant dropped). That needs a ``gtsam.CustomFactor``
  (gtsam's Python wheel has no built-in factor for this); there is one per other robot,
  at most K-1, each with analytic Jacobians computed in numpy (dense 2n x (3 + 2n)).
* Robot i's own map, and the map of any robot whose frame is known and held fixed (e.g.
  ``known_start``: every frame is the world frame), is linear in the landmark variables,
  so it is a built-in ``gtsam.LinearContainerFactor`` over a dense HessianFactor (exact:
  a Vector's retraction is addition; its A'A is formed once, not at every elimination).
* A *tie* (:func:`resolve_outvoted` with a centroid std) is one more point ``c`` that
  some maps' centroid landmarks (:meth:`Condensed.centroids`) stand for, held at the mean
  of its target landmarks by a stiff linear factor (``TIE_SIGMA``); it is not reported.
* Levenberg-Marquardt (gtsam) solves it, started from the match transforms or a previous
  solution; landmark marginal covariances (i's frame) come from the dense information
  at the solution (or ``gtsam.Marginals``, which the tests hold equal).

Keys of the neighborhood graph (distinct from the local graph's ``x``/``l``):

* ``nb_transform_key(j) = gtsam.symbol('t', j)``: T_j;
* ``nb_block_key(b) = gtsam.symbol('b', b)``: landmark block b (blocks in ascending
  order of their robot sets; in a block, landmarks in the order of ``members``);
* ``gtsam.symbol('c', t)``: tie t (a 2-vector).

Each condensed map holds only its robot's own measurements, so rebuilding from the cache
never double counts.

Pure module (the only clock use is ``time.perf_counter`` to *measure* reported times).
"""

from __future__ import annotations

import time
import weakref
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import gtsam
import numpy as np
from scipy.linalg import lapack

from common.messages import NeighborhoodMap

from .association import FrameLink
from .condense import Condensed
from .fusion_kernels import transform_residual
from .kernels import arg
from .members import clusters

MAX_LANDMARK_ID = 2**32 - 1

Member = tuple[int, int]  # (robot id, local landmark id)

# A warm start's frame is used only within this of the match's (m, rad).
WARM_SHIFT = 0.5
WARM_ANGLE = 0.1
# m; how tightly a tie holds a centroid at its targets' mean (a hard constraint in effect).
TIE_SIGMA = 1e-4


def nb_transform_key(robot: int) -> int:
    """Neighborhood key of the pose of robot ``robot``'s frame."""
    return gtsam.symbol("t", int(robot))


def nb_block_key(index: int) -> int:
    """Neighborhood key of landmark block ``index`` (a Vector of its landmarks' x, y)."""
    return gtsam.symbol("b", int(index))


@dataclass
class NeighborhoodResult:
    """The fused map of robot ``owner``, in its own frame.

    ``robots``: robots whose maps are in the solution (owner first, then ascending);
    ``versions``: their condensed map versions. Landmark ``k``: ``members[k]`` (the
    ``(robot, local id)`` pairs merged into it, sorted), ``xy[k]`` m, ``cov[k]`` 2x2 m^2
    (None when covariances were not asked for). ``transforms``: other robot -> pose of its
    frame in the owner's frame. ``correspondences``: merges applied (sum over landmarks of
    members - 1); ``rejected``: correspondences refused (unknown id, or they would merge
    two landmarks of one robot); ``dropped``: robots given but not anchored to the owner's
    frame by >= 2 shared landmarks (nor fixed). ``outvoted``: landmarks left out, or kept
    only as their centroids, by a second solve (:func:`resolve_outvoted`). ``iterations``:
    LM iterations (0 for the owner's map alone with dense covariances: its own mean and
    marginals, no solve); ``time_s``: the whole solve (build, optimize, covariances),
    ``optimize_time_s`` LM only, wall seconds measured with perf_counter. Errors: gtsam
    graph error (0.5 chi2; 0 where nothing was solved).
    """

    owner: int
    robots: list[int]
    versions: dict[int, int]
    members: list[list[Member]]
    xy: np.ndarray
    cov: np.ndarray | None
    transforms: dict[int, gtsam.Pose2]
    correspondences: int = 0
    rejected: int = 0
    dropped: list[int] = field(default_factory=list)
    outvoted: int = 0
    iterations: int = 0
    time_s: float = 0.0
    optimize_time_s: float = 0.0
    initial_error: float = 0.0
    final_error: float = 0.0
    _row: dict[Member, int] = field(default_factory=dict, repr=False)
    _report: NeighborhoodMap | None = field(
        default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self._row:
            self._row = {m: k for k, ms in enumerate(self.members) for m in ms}

    @property
    def landmarks(self) -> int:
        """Landmarks in the system (after merging)."""
        return len(self.members)

    def row(self, robot: int, local_id: int) -> int | None:
        """Row of the landmark a member belongs to, or None."""
        return self._row.get((int(robot), int(local_id)))

    def position(self, robot: int, local_id: int) -> np.ndarray | None:
        k = self.row(robot, local_id)
        return None if k is None else self.xy[k]

    def report(self) -> NeighborhoodMap:
        """The StepReport form (``neighborhood`` field), built once: a kept solution is
        reported again at every step until the next solve."""
        if self._report is None:
            self._report = self._build_report()
        return self._report

    def _build_report(self) -> NeighborhoodMap:
        n = self.landmarks
        cov = self.cov if self.cov is not None else np.zeros((n, 2, 2))
        rows = [(k, r, i) for k, ms in enumerate(self.members) for r, i in ms]
        return NeighborhoodMap.of_arrays(self.xy, cov, np.array(rows, np.int64).reshape(-1, 3))

    def report_transforms(self) -> list[tuple[int, float, float, float]]:
        """``[j, x m, y m, theta rad]`` for each other robot, ascending j."""
        return [
            (int(j), float(t.x()), float(t.y()), float(t.theta()))
            for j, t in sorted(self.transforms.items())
        ]


class _Groups:
    """Union-find over members that never puts two landmarks of one robot together."""

    def __init__(self) -> None:
        self.parent: dict[Member, Member] = {}
        self.robots: dict[Member, dict[int, int]] = {}  # root -> robot -> local id

    def find(self, m: Member) -> Member:
        root = m
        while self.parent[root] != root:
            root = self.parent[root]
        while self.parent[m] != root:  # path compression
            self.parent[m], m = root, self.parent[m]
        return root

    def link(self, a: Member, b: Member) -> bool:
        """Add both members (each a group of its own if new), then :meth:`union` them:
        one call per correspondence."""
        parent = self.parent
        if a not in parent:
            parent[a] = a
            self.robots[a] = {a[0]: a[1]}
        if b not in parent:
            parent[b] = b
            self.robots[b] = {b[0]: b[1]}
        return self.union(a, b)

    def union(self, a: Member, b: Member) -> bool:
        """Merge; False (nothing done) if that would join two landmarks of one robot."""
        ra, rb = self.find(a), self.find(b)
        if ra == rb:
            return True
        ga, gb = self.robots[ra], self.robots[rb]
        if ga.keys() & gb.keys():
            return False
        if len(ga) < len(gb):
            ra, rb, ga, gb = rb, ra, gb, ga
        self.parent[rb] = ra
        ga.update(gb)
        del self.robots[rb]
        return True


@dataclass(frozen=True)
class _Layout:
    """Where one map's landmarks sit among the solve's Vector variables.

    ``keys[j]`` holds exactly the map's landmarks ``cols[j]`` (indices into ``cm.ids``),
    in the variable's point order ``[x0, y0, x1, y1, ...]``: a landmark block holds the
    landmarks of one set of robots, each of which is in every one of those maps; a tie's
    centroid is one point. ``coords[j]``: the columns of variable j among the map's 2n
    coordinates (x, y of ``cols[j]``); ``points``: the ``cols`` one after the other (point
    p of the variables is landmark ``points[p]``); ``point_coords``: the ``coords`` one
    after the other (x, y of ``points``); ``spans[j]``: variable j's columns
    ``[lo, hi)`` among the variables' 2n coordinates in that order. Built by
    :func:`_layout`.
    """

    keys: list[int]
    cols: list[np.ndarray]
    coords: list[np.ndarray] = field(repr=False)
    points: np.ndarray = field(repr=False)
    point_coords: np.ndarray = field(repr=False)
    spans: list[tuple[int, int]] = field(repr=False)

    def blocks(self, a: np.ndarray) -> list[tuple[int, np.ndarray]]:
        """``a`` (m, 2n), columns over the map's landmarks in its order, as (key, columns of
        that variable) terms."""
        return [(int(k), a[:, c]) for k, c in zip(self.keys, self.coords, strict=True)]


def _layout(slots: Sequence[tuple[int, int]]) -> _Layout:
    """The :class:`_Layout` of a map whose landmark i sits at point ``slots[i][1]`` of
    variable ``slots[i][0]``."""
    n = len(slots)
    if n == 0:
        return _Layout([], [], [], np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64), [])
    table = np.array(slots, dtype=np.uint64).reshape(n, 2)  # gtsam keys, points
    key = table[:, 0]
    order = np.lexsort((table[:, 1], key))  # by variable, then by point in it
    sorted_keys = key[order]
    # Where the variable changes; plain slices of one array per variable (cheaper than
    # np.split and one column_stack per variable, which would dominate this function).
    bounds = [0, *(np.flatnonzero(sorted_keys[1:] != sorted_keys[:-1]) + 1).tolist(), n]
    point_coords = np.empty(2 * n, dtype=np.int64)
    point_coords[0::2] = 2 * order
    point_coords[1::2] = 2 * order + 1
    runs = list(zip(bounds[:-1], bounds[1:], strict=True))  # each variable's points
    return _Layout(
        sorted_keys[bounds[:-1]].tolist(),
        [order[lo:hi] for lo, hi in runs],
        [point_coords[2 * lo : 2 * hi] for lo, hi in runs],
        order,
        point_coords,
        [(2 * lo, 2 * hi) for lo, hi in runs],
    )


def _jacobian_factor(
    terms: Sequence[tuple[int, np.ndarray]], b: np.ndarray
) -> gtsam.JacobianFactor:
    """A dense JacobianFactor ``||sum_j A_j d_j - b||^2`` over ``(key, A_j)`` terms (unit
    noise).

    The Python wheel's JacobianFactor constructors stop at 3 keys; GaussianConditional
    takes any list of (key, block) terms, and a JacobianFactor copy of it is the plain
    factor (the blocks need not be triangular once it is no longer a conditional).
    """
    cond = gtsam.GaussianConditional(list(terms), len(terms), b,
                                     gtsam.noiseModel.Unit.Create(b.shape[0]))
    return gtsam.JacobianFactor(cond)


def condensed_factor(cm: Condensed, keys: Sequence[int]) -> gtsam.LinearContainerFactor:
    """The condensed map as a linear factor on one Point2 variable per landmark (``keys``,
    in the map's row order, in the map's frame): ``||R d - b||^2`` about its lin point,
    the Gaussian of the measurements it was condensed from."""
    r, b = cm.sqrt_information
    values = gtsam.Values()
    terms = []
    for k, key in enumerate(keys):
        x, y = (float(v) for v in cm.lin_point[k])
        values.insert(int(key), gtsam.Point2(x, y))
        terms.append((int(key), np.ascontiguousarray(r[:, 2 * k: 2 * k + 2])))
    hessian = gtsam.HessianFactor(_jacobian_factor(terms, np.asarray(b, float)))
    return gtsam.LinearContainerFactor(hessian, values)


def _linear_factor(
    cm: Condensed, layout: _Layout, frame: gtsam.Pose2 | None
) -> gtsam.LinearContainerFactor:
    """The condensed map as a linear factor on its landmarks' variables in the owner's frame.

    ``frame``: pose of the map's frame in the owner's frame (None = identity). Substituting
    ``x = frame^-1 l`` is affine in ``l``: ``A = R blockdiag(Rot^T)``, lin point ``frame x0``.
    """
    r, b = cm.sqrt_information
    lp = cm.lin_point
    if frame is not None:
        rot = np.asarray(frame.rotation().matrix())
        n = cm.size
        # Block k of A is R[:, block k] @ Rot^T (the Jacobian of x_k = Rot^T (l_k - t)).
        a = (r.reshape(2 * n, n, 2) @ rot.T).reshape(2 * n, 2 * n)
        lp = lp @ rot.T + np.array([frame.x(), frame.y()])
    else:
        a = r
    values = gtsam.Values()
    for k, c in zip(layout.keys, layout.cols, strict=True):
        values.insert(int(k), np.ascontiguousarray(lp[c].reshape(-1), dtype=float))
    # Held as a HessianFactor (A'A formed once here): the factor is linear, and as a
    # JacobianFactor every elimination and information matrix of the solve would form A'A
    # of its dense 2n x 2n block again (the largest cost inside gtsam's LM).
    hessian = gtsam.HessianFactor(_jacobian_factor(layout.blocks(a), b))
    return gtsam.LinearContainerFactor(hessian, values)


# Per map and point order, the transform factor's state-independent arrays. A map's
# factor is rebuilt at every solve it enters, and most solves see the other robots' maps
# (one object per robot and version, shared by a pool's agents) in the order of the solve
# before: only the owner's map changed. Keyed weakly by the map, so they go with it.
_PARTS: weakref.WeakKeyDictionary[Condensed, dict[bytes, tuple[np.ndarray, ...]]] = (
    weakref.WeakKeyDictionary())
_PARTS_PER_MAP = 8  # point orders kept per map (the oldest dropped first)


def _transform_parts(cm: Condensed, layout: _Layout) -> tuple[np.ndarray, ...]:
    """``(rv, x0, b, jt_xy)`` of :func:`transform_residual` for map ``cm`` with its
    landmarks in the layout's point order (``layout.points``): everything in the
    variables' point order, R's columns permuted once, so the callback reads the variables
    as they come and hands gtsam contiguous column ranges, no gather or scatter per call.
    The arrays are shared between factors: nothing writes to them."""
    memo = _PARTS.get(cm)
    if memo is None:
        memo = _PARTS[cm] = {}
    key = layout.points.tobytes()
    parts = memo.get(key)
    if parts is None:
        r, b = cm.sqrt_information
        rv = arg(r[:, layout.point_coords])
        # d e / d T: the translation columns do not depend on the state.
        jt_xy = arg(np.column_stack((-rv[:, 0::2].sum(1), -rv[:, 1::2].sum(1))))
        parts = (rv, arg(cm.lin_point[layout.points].reshape(-1)), arg(b), jt_xy)
        if len(memo) >= _PARTS_PER_MAP:
            del memo[next(iter(memo))]
        memo[key] = parts
    return parts


def _transform_factor(cm: Condensed, tkey: int, layout: _Layout) -> gtsam.CustomFactor:
    """The condensed map of a robot with unknown frame: a factor on (T_j, its landmarks).

    Residual ``R (T^-1 l - x0) - b`` (unit noise). Jacobians: ``d(T^-1 l)/d l = Rot^T``
    and, for gtsam's body-frame Pose2 tangent, ``d(T^-1 l)/d T = [[-1, 0, qy], [0, -1,
    -qx]]`` with ``q = T^-1 l``.
    """
    n = cm.size
    rv, x0, b, jt_xy = _transform_parts(cm, layout)
    tk = int(tkey)
    lkeys = layout.keys
    keys = [tk] + lkeys
    spans = layout.spans

    def error(this: gtsam.CustomFactor, v: gtsam.Values, jac: list | None) -> np.ndarray:
        t = v.atPose2(tk)
        flat = v.atVector(lkeys[0]) if len(lkeys) == 1 else np.concatenate(
            [v.atVector(k) for k in lkeys])
        e, jt, jl = transform_residual(flat, t.x(), t.y(), t.theta(), rv, x0, b, jt_xy,
                                       jac is not None)
        if jac is not None:
            jac[0] = jt
            for j, (lo, hi) in enumerate(spans):
                jac[j + 1] = jl[:, lo:hi]
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(2 * n), keys, error)


def _dense_marginals(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    landmark_keys: Sequence[int],
    other_keys: Sequence[int],
) -> np.ndarray:
    """(N, 2, 2) marginal covariances of the points of Vector ``landmark_keys`` (in the
    order of those keys, then of each one's points) from the dense information.

    gtsam linearizes at ``values`` and gives the dense information ``H = A' A`` (columns:
    landmarks, then ``other_keys``); it is factored once (Cholesky) and only the 2x2
    diagonal blocks of ``H^-1`` are formed. Same numbers as ``gtsam.Marginals``.
    """
    order = gtsam.Ordering()
    for key in list(landmark_keys) + list(other_keys):
        order.push_back(int(key))
    # gtsam sums the factors' own Gram matrices (block-sparse with landmark blocks, so
    # cheaper than the dense Jacobian's A'A).
    h, _ = graph.linearize(values).hessian(order)
    n = sum(values.atVector(int(k)).shape[0] for k in landmark_keys) // 2
    idx = np.arange(n)
    # LAPACK: Cholesky (dpotrf), then the inverse from it (dpotri, n^3 / 3 + n^3 / 3
    # flops), which measured 2-3x faster than inverting the triangular factor with numpy's
    # general (LU) inverse at 150-250 unknowns; only the lower triangle is written.
    chol, info = lapack.dpotrf(h, lower=1, clean=0)
    if info == 0:
        inv, info = lapack.dpotri(chol, lower=1)
    if info != 0:
        # Numerically singular (a barely constrained frame): pseudo-inverse, finite.
        cov = np.linalg.pinv(h, hermitian=True)
        return np.ascontiguousarray(cov[: 2 * n, : 2 * n].reshape(n, 2, n, 2)[idx, :, idx, :])
    blocks = inv[: 2 * n, : 2 * n].reshape(n, 2, n, 2)[idx, :, idx, :]
    blocks[:, 0, 1] = blocks[:, 1, 0]  # the upper triangle holds the factor, not H^-1
    return np.ascontiguousarray(blocks)


def _optimize(
    graph: gtsam.NonlinearFactorGraph,
    values: gtsam.Values,
    params: gtsam.LevenbergMarquardtParams | None,
    max_iterations: int,
) -> tuple[gtsam.Values, int, float, float]:
    """gtsam Levenberg-Marquardt; on an indeterminant system retry with QR (DESIGN.md).

    Returns (solution, iterations, initial error, final error)."""
    lm = params if params is not None else gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(max_iterations)
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm)
        initial = opt.error()  # the optimizer's own evaluations: none repeated for reports
        return opt.optimize(), int(opt.iterations()), float(initial), float(opt.error())
    except RuntimeError:
        qr = gtsam.LevenbergMarquardtParams()
        qr.setMaxIterations(max_iterations)
        qr.setLinearSolverType("MULTIFRONTAL_QR")
        opt = gtsam.LevenbergMarquardtOptimizer(graph, values, qr)
        initial = opt.error()
        return opt.optimize(), int(opt.iterations()), float(initial), float(opt.error())


def map_residuals(
    result: NeighborhoodResult, maps: Mapping[int, Condensed]
) -> dict[int, tuple[float, int]]:
    """Robot -> ``(chi2, dof)`` of its condensed map at the fused solution.

    ``chi2`` = ``e' H e`` with ``e`` the map's landmarks of the solution, taken into the
    robot's frame by its solved transform, minus the map's mean, ``H`` its information;
    ``dof`` = 2 x (its landmarks merged with another robot's), less 3 for a solved frame
    (not the owner's, the reference): what the others can contradict. Landmarks of the map
    missing from the solution are marginalized out of ``H`` (Schur complement). A
    consistent map is chi2-distributed with about ``dof`` degrees of freedom (fewer: the
    fused solution leans towards it). ``maps``: robot -> the map the solve used (the
    owner's too)."""
    out: dict[int, tuple[float, int]] = {}
    for r in result.robots:
        cm = maps.get(r)
        if cm is None or cm.size == 0:
            continue
        rows = [result.row(r, int(lid)) for lid in cm.ids.tolist()]
        ok = np.array([k is not None for k in rows])
        if not ok.any():
            continue
        xy = np.array([result.xy[k] if k is not None else (0.0, 0.0) for k in rows], float)
        tf = result.transforms.get(r)
        if tf is not None and r != result.owner:
            c, s = np.cos(tf.theta()), np.sin(tf.theta())
            d = xy - np.array([tf.x(), tf.y()])
            xy = np.column_stack((c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]))
        shared = sum(1 for k in rows if k is not None
                     and len({q for q, _ in result.members[k]}) > 1)
        sel = np.repeat(ok, 2)
        e = (xy - cm.mean).reshape(-1)[sel]
        h = cm.information
        info = h[np.ix_(sel, sel)]
        if not sel.all():  # the marginal of the landmarks in the solution (Schur complement)
            info = info - h[np.ix_(sel, ~sel)] @ np.linalg.solve(h[np.ix_(~sel, ~sel)],
                                                                 h[np.ix_(~sel, sel)])
        # A solved frame absorbs 3 of the dof; the owner's frame is the reference.
        frame = 0 if r == result.owner or r not in result.transforms else 3
        out[r] = (float(e @ info @ e), 2 * shared - frame)
    return out


def inconsistent_map(
    result: NeighborhoodResult, maps: Mapping[int, Condensed], alpha: float
) -> int | None:
    """The other robot whose map the fused solution contradicts most, or None.

    Each map's :func:`map_residuals` is tested against the chi2 quantile ``1 - alpha`` of
    its dof, scaled by the a posteriori variance factor: the median chi2 / dof over the
    neighborhood's maps (at least 1). Unlabeled association leaves every map somewhat
    overconfident (blended members), which the factor absorbs; one distorted map (a robot
    that re-localized onto the wrong cluster) stands out by orders of magnitude. Needs
    three maps with dof >= 1 (with two, which one is wrong is undecidable). Returns the
    failing robot (not the owner) with the largest chi2 over its threshold."""
    from scipy.stats import chi2 as _chi2

    res = {r: v for r, v in map_residuals(result, maps).items() if v[1] >= 1}
    if len(res) < 3:
        return None
    factor = max(1.0, float(np.median([c / d for c, d in res.values()])))
    worst, ratio = None, 1.0
    for r, (c, d) in sorted(res.items()):
        q = c / (factor * float(_chi2.ppf(1.0 - alpha, d)))
        if r != result.owner and q > ratio:
            worst, ratio = r, q
    return worst


def outvoted(result: NeighborhoodResult, radius: float, min_robots: int) -> dict[int, list[int]]:
    """Robot -> local ids of its copies of a cluster that the other maps outvote.

    The landmarks of ``result`` (owner's frame) are clustered by single linkage at
    ``radius`` m. In a cluster whose largest landmark merges members of n >= ``min_robots``
    robots, the robots of its n-robot landmarks agree on it, and a landmark there is
    outvoted when

    - none of its robots is one of the agreeing: the copies of a map that paired none of
      their members (over-split, or members blended), alone or merged with another such
      map; each is off by its own map's error (MRCLAM run 6: robots 0 and 4 paired each
      other's versions of a cluster, robots 1, 2 and 3 theirs); or
    - it is one robot's only, and that robot has more members in the cluster than any
      other: the members its map split too many (an extra landmark that only it saw goes
      too, but where another robot has as many members it stays).

    Robots and ids ascending.
    """
    if result.landmarks == 0:
        return {}
    group = clusters(result.xy, radius)
    out: dict[int, set[int]] = {}
    for g in range(int(group.max()) + 1):
        rows = np.nonzero(group == g)[0].tolist()
        robots_of = [{r for r, _ in result.members[k]} for k in rows]
        top = max(len(rs) for rs in robots_of)
        if top < min_robots:
            continue
        agreeing = set().union(*(rs for rs in robots_of if len(rs) == top))
        count: dict[int, int] = {}
        for rs in robots_of:
            for r in rs:
                count[r] = count.get(r, 0) + 1
        for k, rs in zip(rows, robots_of, strict=True):
            if not rs & agreeing:
                for r, lid in result.members[k]:
                    out.setdefault(r, set()).add(int(lid))
            elif len(rs) == 1:
                (r,) = rs
                if count[r] > max((c for q, c in count.items() if q != r), default=0):
                    out.setdefault(r, set()).add(int(result.members[k][0][1]))
    return {r: sorted(ids) for r, ids in sorted(out.items())}


def resolve_outvoted(
    first: NeighborhoodResult,
    own: Condensed,
    others: Sequence[Condensed],
    links: Sequence[FrameLink],
    radius: float,
    min_robots: int,
    centroid_sigma: float | None = None,
    **solve_kw,
) -> NeighborhoodResult:
    """``first`` (the solve of ``own``, ``others``, ``links``), or, where it has outvoted
    copies (:func:`outvoted` at ``radius`` m, ``min_robots``), the neighborhood solved
    again without them: their maps marginalized over the rest (:meth:`Condensed.marginal`),
    the links' pairs that name them removed, warm started from ``first``. Why: each copy
    is off by its own map's error, and it still pulls its map's frame fit and so the
    agreeing maps' landmarks.

    ``centroid_sigma`` (m; None = the copies are dropped): a map's copies of one cluster
    are kept as their centroid (:meth:`Condensed.centroids`, this added in quadrature to
    its std), tied to the mean of the cluster's landmarks that are not outvoted. Why: a
    blended or over-split version of a cluster still says where the cluster is (MRCLAM
    run 6: the two maps that agree on a cluster can both be off by 0.1 m in the same
    direction while the outvoted versions lie on the other side). The price: a map whose
    copies cover only some of the cluster's landmarks pulls the cluster toward its part
    (noise-free, one of two landmarks 0.2 m apart seen: 1.5 cm at 0; the std weakens the
    pull). The centroid's id is ``MAX_LANDMARK_ID - g`` (cluster ``g`` of ``first``).

    ``solve_kw``: :func:`solve_neighborhood`'s keywords but ``initial`` and ``ties``. The
    result's ``outvoted`` counts the outvoted copies (left out, or kept only as their
    centroids); its ``time_s`` is both solves'.
    Where gtsam cannot solve the neighborhood without them, ``first``."""
    drop = outvoted(first, radius, min_robots)
    if not drop:
        return first
    groups_of: dict[int, dict[int, list[int]]] = {}
    ties: list[tuple[list[Member], list[Member]]] = []
    if centroid_sigma is not None:
        group = clusters(first.xy, radius)
        gone = {(r, lid) for r, ids in drop.items() for lid in ids}
        for r, ids in drop.items():
            for lid in ids:
                g = int(group[first.row(r, lid)])
                groups_of.setdefault(r, {}).setdefault(g, []).append(lid)
        for g in sorted({g for d in groups_of.values() for g in d}):
            targets = [m for k in np.nonzero(group == g)[0].tolist()
                       for m in first.members[k] if m not in gone]
            if not targets:
                for d in groups_of.values():
                    d.pop(g, None)
                continue
            cms = [(r, MAX_LANDMARK_ID - g) for r, d in sorted(groups_of.items()) if g in d]
            ties.append((cms, targets))

    def kept(cm: Condensed) -> Condensed:
        r = int(cm.robot)
        gone = drop.get(r)
        if not gone:
            return cm
        grp = groups_of.get(r, {})
        grouped = {lid for ids in grp.values() for lid in ids}
        out = cm.marginal(np.setdiff1d(cm.ids, [x for x in gone if x not in grouped]))
        if grp:
            gs = sorted(grp)
            out = out.centroids([grp[g] for g in gs], [MAX_LANDMARK_ID - g for g in gs],
                                float(centroid_sigma))
        return out

    def unnamed(ln: FrameLink) -> FrameLink:
        pairs = np.asarray(ln.pairs, np.int64).reshape(-1, 2)
        ok = ~np.isin(pairs[:, 0], drop.get(ln.robot_a, [])) & ~np.isin(
            pairs[:, 1], drop.get(ln.robot_b, []))
        return FrameLink(ln.robot_a, ln.robot_b, pairs[ok], ln.transform)

    try:
        again = solve_neighborhood(kept(own), [kept(cm) for cm in others],
                                   [unnamed(ln) for ln in links], initial=first, ties=ties,
                                   **solve_kw)
    except (np.linalg.LinAlgError, RuntimeError, ValueError):
        return first  # gtsam could not solve it without them: the copies stay
    again.outvoted = sum(len(v) for v in drop.values())
    again.time_s += first.time_s
    return again


def select_neighbors(
    owner: int,
    versions: Mapping[int, int],
    matches: Mapping[int, int],
    k: int,
    known_frames: bool = False,
) -> list[int]:
    """Which other robots' maps go into the owner's neighborhood (at most ``k - 1``).

    ``versions``: robot -> cached map version (e.g. ``MapCache.versions()``);
    ``matches``: robot -> correspondences of a verified match with the owner's map
    (robots without one absent or 0). Policy: only robots with a verified match (their
    frame can be placed; with ``known_frames`` every cached robot is eligible), most
    correspondences first (most shared information), ties by freshest version, then
    lowest id. Returns robot ids in that order. ``k`` counts the owner.
    """
    cand = [r for r in versions if r != owner and (known_frames or matches.get(r, 0) > 0)]
    cand.sort(key=lambda r: (-matches.get(r, 0), -versions[r], r))
    return cand[: max(0, int(k) - 1)]


def solve_neighborhood(
    own: Condensed,
    others: Sequence[Condensed],
    links: Sequence[FrameLink],
    *,
    k: int | None = None,
    fixed: Mapping[int, gtsam.Pose2] | None = None,
    initial: NeighborhoodResult | None = None,
    max_iterations: int = 20,
    covariances: bool = True,
    covariance_method: str = "dense",
    params: gtsam.LevenbergMarquardtParams | None = None,
    ties: Sequence[tuple[Sequence[Member], Sequence[Member]]] = (),
) -> NeighborhoodResult:
    """Fuse ``own`` (the owner's condensed map) with ``others`` in the owner's frame.

    ``links``: correspondences and relative frames between pairs of the given robots (from
    ``association.match_maps(...).link(...)`` or ``match_known``); their transforms
    initialize the unknown frames (composed along links from the owner). ``k``: the
    neighborhood bound (``cfg.neighborhood.k``): more than ``k - 1`` others raises.
    ``fixed``: robot -> known pose of its frame in the owner's frame, held constant (e.g.
    identity for everyone under ``known_start``). ``initial``: a previous result to warm
    start from (its transforms and landmark positions, by member). ``max_iterations``:
    LM iterations (``cfg.neighborhood.max_iterations``). ``covariances``: compute landmark
    marginal covariances (the costly part for large neighborhoods). ``params``: LM
    parameters (its max iterations is overwritten). ``covariance_method``:
    ``"dense"`` (default; gtsam linearizes the graph at the solution, numpy inverts its
    dense information once: the neighborhood information is dense anyway, and this
    measured 10x faster than ``gtsam.Marginals`` at 150 landmarks) or ``"marginals"``
    (``gtsam.Marginals.marginalCovariance`` per landmark; the tests hold both equal).
    ``ties``: ``(centroid members, target members)``: the given maps' centroid landmarks
    (:meth:`Condensed.centroids`) are not landmarks of the result; each tie's are one
    variable held (``TIE_SIGMA``) at the mean of the target members' landmarks (each
    landmark once, however many of its members are named). A centroid with no target in
    the solve (none of the targets' robots anchored) is a variable of its own: in effect
    marginalized out.
    """
    t_start = time.perf_counter()
    owner = int(own.robot)
    if k is not None and len(others) > int(k) - 1:
        raise ValueError(f"{len(others)} other maps exceed the neighborhood bound k={k}")
    fixed = {int(r): p for r, p in (fixed or {}).items() if int(r) != owner}
    maps: dict[int, Condensed] = {owner: own}
    for cm in others:
        r = int(cm.robot)
        if r == owner or r in maps:
            raise ValueError(f"robot {r} given twice (or as the owner)")
        maps[r] = cm

    # --- merge correspondences ----------------------------------------------------------
    groups = _Groups()
    rejected = 0
    link_tf: dict[tuple[int, int], gtsam.Pose2] = {}
    for ln in sorted(links, key=lambda x: (x.robot_a, x.robot_b)):
        a, b = int(ln.robot_a), int(ln.robot_b)
        if a not in maps or b not in maps or a == b:
            continue
        link_tf.setdefault((a, b), ln.transform)
        ia, ib = maps[a].index, maps[b].index
        for la, lb in np.asarray(ln.pairs, dtype=np.int64).reshape(-1, 2).tolist():
            if la not in ia or lb not in ib:
                rejected += 1
                continue
            if not groups.link((a, la), (b, lb)):
                rejected += 1

    # --- which robots are anchored to the owner's frame ----------------------------------
    shared: dict[tuple[int, int], int] = {}
    for rob in groups.robots.values():
        rs = sorted(rob)
        for i in range(len(rs)):
            for j in range(i + 1, len(rs)):
                shared[(rs[i], rs[j])] = shared.get((rs[i], rs[j]), 0) + 1
    adj: dict[int, list[int]] = {}
    for (ra, rb), cnt in sorted(shared.items()):
        if cnt >= 2:  # two points fix a planar rigid transform
            adj.setdefault(ra, []).append(rb)
            adj.setdefault(rb, []).append(ra)
    anchored = {owner} | {r for r in fixed if r in maps}
    frontier = sorted(anchored)
    while frontier:
        nxt = []
        for r in frontier:
            for q in adj.get(r, []):
                if q not in anchored:
                    anchored.add(q)
                    nxt.append(q)
        frontier = sorted(nxt)
    dropped = sorted(r for r in maps if r not in anchored)
    robots = [owner] + sorted(r for r in anchored if r != owner)

    # --- initial frames: compose link transforms from the owner; a warm start's frame
    # replaces that only when it agrees (a re-made match may have moved the frame) -------
    frames: dict[int, gtsam.Pose2] = {owner: gtsam.Pose2()}
    frames.update({r: p for r, p in fixed.items() if r in anchored})
    changed = True
    while changed:
        changed = False
        for (a, b), tf in sorted(link_tf.items()):
            if a in frames and b not in frames and b in anchored:
                frames[b] = frames[a].compose(tf)
                changed = True
            elif b in frames and a not in frames and a in anchored:
                frames[a] = frames[b].compose(tf.inverse())
                changed = True
    for r in robots:  # anchored through groups but no transform path: cannot happen
        frames.setdefault(r, gtsam.Pose2())
    warm = {owner} | set(fixed)  # robots whose frame the warm start agrees with
    if initial is not None:
        for r, p in initial.transforms.items():
            if r in anchored and r not in fixed and r != owner:
                d = frames[r].between(p)
                if np.hypot(d.x(), d.y()) < WARM_SHIFT and abs(d.theta()) < WARM_ANGLE:
                    frames[r] = p
                    warm.add(r)

    # --- variables ------------------------------------------------------------------------
    ties = [([(int(r), int(lid)) for r, lid in cms], [(int(r), int(lid)) for r, lid in tg])
            for cms, tg in ties]
    tied = {m for cms, _ in ties for m in cms}
    root_members: dict[Member, list[Member]] = {}
    parent = groups.parent
    for r in robots:
        for lid in maps[r].ids.tolist():
            m = (r, lid)
            if m in tied:
                continue
            root = groups.find(m) if m in parent else m
            root_members.setdefault(root, []).append(m)
    member_lists = sorted((sorted(ms) for ms in root_members.values()), key=lambda ms: ms[0])
    land_of: dict[Member, int] = {}  # member -> its merged landmark (row of member_lists)
    guesses = np.zeros((len(member_lists), 2))
    correspondences = 0
    # Landmark blocks (module docstring): the landmarks of one set of robots are one Vector
    # variable, each landmark two of its coordinates.
    by_robots: dict[tuple[int, ...], list[int]] = {}
    init_row = initial._row if initial is not None else None
    for k, ms in enumerate(member_lists):
        correspondences += len(ms) - 1
        rs = {r for r, _ in ms}
        by_robots.setdefault(tuple(sorted(rs)), []).append(k)
        guess = None
        if init_row is not None and warm.issuperset(rs):
            for m in ms:
                row = init_row.get(m)
                if row is not None:
                    guess = initial.xy[row]
                    break
        if guess is None:
            # The owner's member if any, else the first: its map point in the owner's frame.
            m = next((x for x in ms if x[0] == owner), ms[0])
            cm = maps[m[0]]
            guess = frames[m[0]].transformFrom(cm.lin_point[cm.index[m[1]]])
        guesses[k] = guess
        for m in ms:
            land_of[m] = k
    block_lands = [np.array(ks, dtype=np.int64) for _, ks in sorted(by_robots.items())]
    block_keys = [nb_block_key(i) for i in range(len(block_lands))]
    slot: dict[Member, tuple[int, int]] = {}  # member -> (variable key, point in it)
    values = gtsam.Values()
    for key, lands in zip(block_keys, block_lands, strict=True):
        values.insert(key, np.ascontiguousarray(guesses[lands].reshape(-1)))
        for pos, k in enumerate(lands.tolist()):
            for m in member_lists[k]:
                slot[m] = (key, pos)
    for r in robots:
        if r != owner and r not in fixed:
            values.insert(nb_transform_key(r), frames[r])
    # Ties: one point per tie, the centroid members' variable, held at the mean of its
    # targets' landmarks by a linear factor (exact: linear in the Vector variables).
    tie_factors: list[gtsam.LinearContainerFactor] = []
    tie_keys: list[int] = []
    for t, (cms, targets) in enumerate(ties):
        tlands = sorted({land_of[m] for m in targets if m in land_of})
        cms = [m for m in cms if m[0] in anchored]
        if not tlands or not cms:
            continue
        ckey = gtsam.symbol("c", t)
        values.insert(ckey, guesses[tlands].mean(axis=0))
        for m in cms:
            slot[m] = (ckey, 0)
        # (mean of targets - c) / TIE_SIGMA = 0; at the insertion point it is 0, so b = 0.
        terms: dict[int, np.ndarray] = {}
        for k in tlands:
            key, pos = slot[member_lists[k][0]]
            if key not in terms:
                terms[key] = np.zeros((2, values.atVector(key).shape[0]))
            terms[key][:, 2 * pos : 2 * pos + 2] = np.eye(2) / (len(tlands) * TIE_SIGMA)
        terms[ckey] = -np.eye(2) / TIE_SIGMA
        lin = gtsam.Values()
        for key in terms:
            lin.insert(key, values.atVector(key))
        tie_factors.append(gtsam.LinearContainerFactor(
            _jacobian_factor(list(terms.items()), np.zeros(2)), lin))
        tie_keys.append(ckey)
    # A centroid whose tie has no target here (its targets' robots not anchored) keeps a
    # variable of its own, in its map's factor only: the same as marginalizing it out.
    for m in sorted(m for m in tied if m[0] in anchored and m not in slot):
        ckey = gtsam.symbol("c", len(ties) + len(tie_keys))
        cm = maps[m[0]]
        guess = frames[m[0]].transformFrom(cm.lin_point[cm.index[m[1]]])
        values.insert(ckey, np.asarray(guess, dtype=float).reshape(2))
        slot[m] = (ckey, 0)
        tie_keys.append(ckey)

    if values.size() == 0:
        return NeighborhoodResult(
            owner,
            robots,
            {r: int(maps[r].version) for r in robots},
            [],
            np.zeros((0, 2)),
            np.zeros((0, 2, 2)) if covariances else None,
            {},
            0,
            rejected,
            dropped,
            time_s=time.perf_counter() - t_start,
        )

    if (robots == [owner] and not tie_factors and not tie_keys
            and covariance_method == "dense" and own.cholesky is not None):
        # The owner's map alone: the neighborhood is its own Gaussian, whose mean and
        # marginals the map already holds (matching reads them too), so there is nothing
        # to solve (Levenberg-Marquardt would take two iterations to reach that mean to its
        # tolerance; a fifth of paper_50's refreshes are of a lone map).
        # Only for a positive definite information: otherwise the solve's factor is an
        # eigen square root with negative eigenvalues clipped, which the plain inverse
        # is not.
        rows = [own.index[ms[0][1]] for ms in member_lists]
        return NeighborhoodResult(
            owner, robots, {owner: int(own.version)}, member_lists, own.mean[rows],
            own.covariance_blocks[rows] if covariances else None, {}, 0, rejected, dropped,
            time_s=time.perf_counter() - t_start,
        )

    # --- factors --------------------------------------------------------------------------
    graph = gtsam.NonlinearFactorGraph()
    for r in robots:
        cm = maps[r]
        if cm.size == 0:
            continue
        layout = _layout([slot[(r, lid)] for lid in cm.ids.tolist()])
        if r == owner:
            graph.add(_linear_factor(cm, layout, None))
        elif r in fixed:
            graph.add(_linear_factor(cm, layout, fixed[r]))
        else:
            graph.add(_transform_factor(cm, nb_transform_key(r), layout))

    for f in tie_factors:
        graph.add(f)

    # --- optimize ---------------------------------------------------------------------------
    t_opt = time.perf_counter()
    result, iterations, init_err, final_err = _optimize(
        graph, values, params, int(max_iterations)
    )
    optimize_time = time.perf_counter() - t_opt

    xy = np.zeros((len(member_lists), 2))
    for key, lands in zip(block_keys, block_lands, strict=True):
        xy[lands] = result.atVector(key).reshape(-1, 2)
    cov = None
    if covariances and member_lists:
        if covariance_method == "marginals":
            marg = gtsam.Marginals(graph, result)
            cov = np.zeros((len(member_lists), 2, 2))
            for key, lands in zip(block_keys, block_lands, strict=True):
                c = np.asarray(marg.marginalCovariance(key))
                idx = np.arange(len(lands))
                cov[lands] = c.reshape(len(lands), 2, len(lands), 2)[idx, :, idx, :]
        else:
            cov = np.zeros((len(member_lists), 2, 2))
            cov[np.concatenate(block_lands)] = _dense_marginals(
                graph,
                result,
                block_keys,
                [nb_transform_key(r) for r in robots if r != owner and r not in fixed]
                + tie_keys,
            )
    transforms = {
        r: (fixed[r] if r in fixed else result.atPose2(nb_transform_key(r)))
        for r in robots
        if r != owner
    }
    return NeighborhoodResult(
        owner=owner,
        robots=robots,
        versions={r: int(maps[r].version) for r in robots},
        members=member_lists,
        xy=xy,
        cov=cov,
        transforms=transforms,
        correspondences=correspondences,
        rejected=rejected,
        dropped=dropped,
        iterations=iterations,
        time_s=time.perf_counter() - t_start,
        optimize_time_s=optimize_time,
        initial_error=float(init_err),
        final_error=float(final_err),
    )
