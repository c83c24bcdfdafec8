"""Data association: local (measurement -> landmark) and multi-robot (map <-> map).

Local, unlabeled (:func:`associate_local`): each measurement is compared with the nearby
landmarks of the local map by the Mahalanobis distance of its innovation in measurement
space ``[bearing rad, range m]``. The innovation covariance is exact to first order:
``S = J P J' + R`` with ``P`` the ISAM2 *joint* marginal of the predicted pose and the
candidate landmarks (cross terms included) and ``R`` the measurement noise. Greedy
assignment by increasing distance, each landmark at most once per step; a measurement
with no landmark inside ``gate`` is a new landmark when every landmark is beyond
``new_gate``, else it is discarded (-1: ambiguous). Local, known (:class:`KnownAssociator`):
truth id -> local id.

Multi-robot (:func:`match_maps`): find the landmarks two condensed maps share and the
pose of B's frame in A's frame from the constellations alone. Triangles of nearby
landmarks are indexed by their sorted side lengths; triangle pairs whose sides agree
within ``tolerance`` give transform hypotheses; hypotheses are clustered, verified against
the maps' covariances (chi2 gate), refined by a weighted rigid fit on their inliers and
ranked (RANSAC style, a caller-given ``np.random.Generator`` makes it deterministic). A
hypothesis' *quality* is its inliers minus its conflicts (landmarks that land within about
a landmark separation of one of the other map's landmarks but fail the gate: a true
overlap has almost none, a chance alignment collects them as fast as inliers). The best is
accepted only with ``min_landmarks`` inliers, a quality of at least ``min_quality`` and a
margin over the best *different* hypothesis, and few conflicts (see :class:`MatchParams`
for the measured false-match rates behind the defaults). :func:`match_known` is the
oracle (shared truth ids).

Pure module (numpy, gtsam, and numba for the compiled inner loops: ``match_kernels``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import gtsam
import numpy as np

from . import match_kernels as _kernels
from .cluster_pairs import cluster_pairs
from .kernels import arg
from .local_sam import LocalSAM, measurement_points
from .members import point_covariances

if TYPE_CHECKING:  # pragma: no cover
    from common.messages import Odometry

# ======================================================================================
# Local association
# ======================================================================================


@dataclass(frozen=True)
class LocalAssociation:
    """Result of one step's local association.

    ``ids`` (m,) int64: the local landmark id of each measurement (-1 = discarded);
    ``is_new`` (m,) bool: the id is a new landmark; ``d2`` (m,): the smallest chi2 distance
    to any candidate landmark (inf when there was none).
    """

    ids: np.ndarray
    is_new: np.ndarray
    d2: np.ndarray


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _innovation_d2(nu: np.ndarray, s: np.ndarray, sigma_range: float | np.ndarray) -> np.ndarray:
    """(m, c) chi2 of innovations ``nu`` (m, c, 2) under ``s`` (c, 2, 2) plus the range
    variance: ``sigma_range`` a scalar (m) or one per measurement (m,)."""
    sr = np.asarray(sigma_range, dtype=float)
    if sr.ndim == 0:
        s = s.copy()
        s[:, 1, 1] += float(sr) ** 2
        return np.einsum("mci,cij,mcj->mc", nu, np.linalg.inv(s), nu)
    sm = np.repeat(s[None], nu.shape[0], axis=0)
    sm[:, :, 1, 1] += sr[:, None] ** 2
    return np.einsum("mci,mcij,mcj->mc", nu, np.linalg.inv(sm), nu)


def _predict(pose: gtsam.Pose2, lxy: np.ndarray) -> tuple[np.ndarray, ...]:
    """Predicted measurement ``h(x, l) = (bearing, range)`` of landmarks ``lxy`` (c, 2)
    from ``pose``, with ``q = x^-1 l``: returns ``(qx, qy, r, hz, rt)``, the body-frame
    coordinates (c,), the ranges (c,), ``hz = dh/dq`` (c, 2, 2) and ``rt = Rot^T``."""
    th = pose.theta()
    ct, st = np.cos(th), np.sin(th)
    d = lxy - np.array([pose.x(), pose.y()])
    qx = ct * d[:, 0] + st * d[:, 1]
    qy = -st * d[:, 0] + ct * d[:, 1]
    r2 = np.maximum(qx * qx + qy * qy, 1e-12)
    r = np.sqrt(r2)
    hz = np.empty((lxy.shape[0], 2, 2))
    hz[:, 0, 0], hz[:, 0, 1] = -qy / r2, qx / r2
    hz[:, 1, 0], hz[:, 1, 1] = qx / r, qy / r
    return qx, qy, r, hz, np.array([[ct, st], [-st, ct]])


def _innovations(z: np.ndarray, qx: np.ndarray, qy: np.ndarray, r: np.ndarray) -> np.ndarray:
    """(m, c, 2) innovations ``z - h`` of measurements ``z`` (m, 2) against the
    predictions of :func:`_predict`, bearing wrapped."""
    nu = np.empty((z.shape[0], qx.shape[0], 2))
    nu[:, :, 0] = _wrap(z[:, None, 0] - np.arctan2(qy, qx)[None, :])
    nu[:, :, 1] = z[:, None, 1] - r[None, :]
    return nu


def frame_groups(frames: np.ndarray | None, m: int) -> np.ndarray:
    """(m,) int64 sensor frame of each of ``m`` measurements, renumbered 0..F-1 (None: all
    one frame, 0). One frame reports each landmark at most once (``StepInput.frames``)."""
    if frames is None:
        return np.zeros(m, np.int64)
    return np.unique(np.asarray(frames, np.int64).reshape(-1), return_inverse=True)[1].reshape(-1)


def _assign(
    d2: np.ndarray, cand_ids: np.ndarray, gate: float, new_gate: float, next_id: int,
    split: bool = False, pairing: np.ndarray | None = None, frames: np.ndarray | None = None,
    points: np.ndarray | None = None, point_cov: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Greedy assignment of measurements to candidates in increasing ``d2`` (m, c)
    (deterministic tie-break by the stable sort over (measurement, candidate) order), one
    measurement per candidate and sensor frame (``frames`` (m,), see :func:`frame_groups`;
    None = one frame), then new landmarks (ids from ``next_id``) for the measurements left
    beyond ``new_gate`` of every candidate (``split``: see :func:`associate_local`).
    Returns ``(ids, is_new)``; ``cand_ids`` (c,) are the candidates' landmark ids.
    ``pairing`` (m,) candidate columns (-1 = none, e.g. from :func:`_jcbb`) replaces the
    greedy pass. ``points`` (m, 2) / ``point_cov`` (m, 2, 2): the measurements' implied
    positions and covariances (own frame); with them a new landmark of a later frame is
    the one an earlier frame of the step started when the two are within ``gate``
    (:func:`_same_new`), not a second one."""
    m, c = d2.shape
    fr = frame_groups(frames, m)
    ids = np.full(m, -1, dtype=np.int64)
    is_new = np.zeros(m, dtype=bool)
    best = d2.min(axis=1) if c else np.full(m, np.inf)
    used_m = np.zeros(m, dtype=bool)
    used_c = np.zeros((int(fr.max()) + 1 if m else 1, c), dtype=bool)
    if pairing is not None:
        for i, j in enumerate(pairing.tolist()):
            if j >= 0:
                used_m[i] = used_c[fr[i], j] = True
                ids[i] = cand_ids[j]
    for f in [] if pairing is not None else np.argsort(d2, axis=None, kind="stable").tolist():
        i, j = divmod(f, c)
        if d2[i, j] >= gate:
            break
        if used_m[i] or used_c[fr[i], j]:
            continue
        used_m[i] = used_c[fr[i], j] = True
        ids[i] = cand_ids[j]
    new = [i for i in range(m) if not used_m[i] and (
        best[i] > new_gate or (split and not np.any((d2[i] < new_gate) & ~used_c[fr[i]])))]
    for i, lid in zip(new, _same_new(new, fr, gate, points, point_cov, next_id), strict=True):
        ids[i] = lid
        is_new[i] = True
    return ids, is_new


def _same_new(
    new: list[int], fr: np.ndarray, gate: float, points: np.ndarray | None,
    point_cov: np.ndarray | None, next_id: int,
) -> list[int]:
    """The id of each new-landmark measurement ``new`` (indices, increasing): a fresh one
    from ``next_id`` up, or, in frame order, that of a new landmark an earlier frame of the
    step started whose implied position is within chi2 ``gate`` (2 dof; covariance the sum
    of the two measurements', the pose error being common) and that no measurement of this
    frame took yet: a landmark seen in two frames of the step is one landmark."""
    if points is None or point_cov is None or fr.max(initial=0) == 0:
        return list(range(next_id, next_id + len(new)))
    out: dict[int, int] = {}
    made: list[tuple[int, int, int]] = []  # (id, measurement, frame) of each started landmark
    nxt = next_id
    for f in sorted({int(fr[i]) for i in new}):
        taken: set[int] = set()
        here = [i for i in new if fr[i] == f]
        pairs = []
        for i in here:
            for lid, j, fj in made:
                if fj < f:
                    d = points[i] - points[j]
                    pairs.append((float(d @ np.linalg.solve(point_cov[i] + point_cov[j], d)),
                                  i, lid))
        done: set[int] = set()
        for d2, i, lid in sorted(pairs):
            if d2 >= gate:
                break
            if i in done or lid in taken:
                continue
            out[i] = lid
            done.add(i)
            taken.add(lid)
        for i in here:
            if i not in out:
                out[i] = nxt
                made.append((nxt, i, f))
                nxt += 1
    return [out[i] for i in new]


def _jcbb(
    nu: np.ndarray, g: np.ndarray, r: np.ndarray, d2: np.ndarray, gate: float,
    max_nodes: int = 4000, frames: np.ndarray | None = None,
) -> np.ndarray | None:
    """Joint compatibility branch and bound (Neira and Tardos 2001) over one step.

    ``nu`` (m, c, 2) innovations of measurements against candidates; ``g`` (c, c, 2, 2)
    covariances between the predicted measurements of candidates (pose and landmark terms,
    cross terms included); ``r`` (m, 2, 2) measurement noise; ``d2`` (m, c) individual chi2.
    Pairs are tried only where ``d2 < gate``; a hypothesis is kept when its joint chi2 is
    under the quantile of ``gate``'s confidence at 2k dof; a candidate takes at most one
    measurement per sensor frame (``frames``, :func:`frame_groups`). Returns (m,) the
    candidate column of each measurement (-1 unpaired) of the hypothesis with the most pairs,
    then the smallest joint chi2; None when the search exceeded ``max_nodes``.
    """
    from scipy.stats import chi2 as _chi2

    m = d2.shape[0]
    fr = frame_groups(frames, m).tolist()
    conf = float(_chi2.cdf(gate, 2))
    thr = _chi2.ppf(conf, 2 * np.arange(1, m + 1))
    compat = [np.nonzero(d2[i] < gate)[0][np.argsort(d2[i][d2[i] < gate])].tolist()
              for i in range(m)]
    best: list = [0, np.inf, [-1] * m]
    nodes = [0]

    def joint(pairs: list[tuple[int, int]]) -> float:
        ii = [a for a, _ in pairs]
        jj = [b for _, b in pairs]
        k = len(pairs)
        v = nu[ii, jj].reshape(-1)
        sm = g[np.ix_(jj, jj)].transpose(0, 2, 1, 3).reshape(2 * k, 2 * k).copy()
        for a, i in enumerate(ii):
            sm[2 * a : 2 * a + 2, 2 * a : 2 * a + 2] += r[i]
        return float(v @ np.linalg.solve(sm, v))

    def dfs(i: int, pairs: list[tuple[int, int]], used: set[tuple[int, int]],
            cost: float) -> bool:
        nodes[0] += 1
        if nodes[0] > max_nodes:
            return False
        if len(pairs) + (m - i) < best[0]:
            return True
        if i == m:
            if len(pairs) > best[0] or (len(pairs) == best[0] and cost < best[1]):
                a = [-1] * m
                for x, y in pairs:
                    a[x] = y
                best[0], best[1], best[2] = len(pairs), cost, a
            return True
        for j in compat[i]:
            if (fr[i], j) in used:
                continue
            trial = pairs + [(i, j)]
            cj = joint(trial)
            if cj < thr[len(trial) - 1] and not dfs(i + 1, trial, used | {(fr[i], j)}, cj):
                return False
        return dfs(i + 1, pairs, used, cost)

    if not dfs(0, [], set(), 0.0):
        return None
    return np.asarray(best[2], dtype=np.int64)


def associate_local(
    sam: LocalSAM,
    odometry: Odometry | None,
    measurements: np.ndarray,
    sigma_bearing: float,
    sigma_range: float,
    gate: float,
    new_gate: float,
    max_candidates: int = 6,
    split: bool = False,
    joint: bool = False,
    frames: np.ndarray | None = None,
) -> LocalAssociation:
    """Nearest-neighbour association of unlabeled measurements before ``sam.update``.

    ``measurements`` (m, 2) ``[bearing rad, range m]`` taken at the pose ``sam.predict(
    odometry)``. ``gate`` / ``new_gate``: chi2 (2 dof) thresholds (``cfg.agent.
    association_gate``, ``cfg.agent.new_landmark_gate``). ``max_candidates``: per
    measurement, the landmarks nearest (Euclidean, own frame) to its implied position
    whose joint covariance is fetched; the union is one ISAM2 joint-marginal query.
    New landmarks get ids counting up from ``sam.next_landmark_id()``. ``split``: a
    measurement left unassigned whose every candidate inside ``new_gate`` went to another
    measurement of the same step is a new landmark too (one step sees a landmark at most
    once, so it can only be another one: how a tight cluster's members get separated).
    ``joint``: with two or more measurements, the pairing is joint compatibility branch and
    bound (:func:`_jcbb`) instead of greedy: the measurements of one step share the pose
    error, so their relative geometry tells a cluster's members apart where each alone
    (its innovation covariance dominated by the pose) cannot; the greedy pass remains the
    fallback when the search is too large. ``frames`` (m,): each measurement's sensor frame
    within the step (``StepInput.frames``; None = one frame): "one detection per landmark"
    holds per frame, and a landmark two frames see is one landmark (:func:`_assign`).
    """
    z = np.asarray(measurements, dtype=float).reshape(-1, 2)
    m = z.shape[0]
    ids = np.full(m, -1, dtype=np.int64)
    is_new = np.zeros(m, dtype=bool)
    best = np.full(m, np.inf)
    lids = sam.landmark_ids
    n = lids.shape[0]
    if m == 0:
        return LocalAssociation(ids, is_new, best)
    pred = sam.predict(odometry)  # before the first update: the start
    pts = measurement_points(pred, z)
    # Only several frames can start one landmark twice (_same_new): one frame needs none.
    pcov = None if frames is None else point_covariances(
        np.full(m, pred.theta()), z, sigma_bearing, sigma_range)
    if n == 0 or sam.last_step is None:
        ids, is_new = _assign(np.zeros((m, 0)), lids[:0], gate, new_gate,
                              sam.next_landmark_id(), frames=frames, points=pts,
                              point_cov=pcov)
        return LocalAssociation(ids, is_new, best)

    lxy = sam.landmark_xy()
    dist2 = ((pts[:, None, :] - lxy[None, :, :]) ** 2).sum(-1)
    k = min(int(max_candidates), n)
    near = np.argpartition(dist2, k - 1, axis=1)[:, :k] if k < n else np.tile(np.arange(n), (m, 1))
    cand = np.unique(near)
    c = cand.shape[0]
    pose, p = sam.predicted_joint_covariance(odometry, lids[cand])

    # Predicted measurement h(x, l) = (bearing, range) of q = x^-1 l and its Jacobians.
    qx, qy, r, hz, rt = _predict(pose, lxy[cand])
    dpose = np.zeros((c, 2, 3))
    dpose[:, 0, 0] = dpose[:, 1, 1] = -1.0
    dpose[:, 0, 2], dpose[:, 1, 2] = qy, -qx
    hx = hz @ dpose  # (c, 2, 3), pose tangent in the body frame (gtsam Pose2)
    hl = hz @ rt  # (c, 2, 2)
    pxx = p[:3, :3]
    pxl = p[:3, 3:].reshape(3, c, 2).transpose(1, 0, 2)  # (c, 3, 2)
    idx = np.arange(c)
    pll = p[3:, 3:].reshape(c, 2, c, 2)[idx, :, idx, :]  # (c, 2, 2)
    cross = hx @ pxl @ hl.transpose(0, 2, 1)
    s = hx @ pxx @ hx.transpose(0, 2, 1) + cross + cross.transpose(0, 2, 1)
    s += hl @ pll @ hl.transpose(0, 2, 1)
    s[:, 0, 0] += sigma_bearing**2
    nu = _innovations(z, qx, qy, r)
    d2 = _innovation_d2(nu, s, sigma_range)
    pairing = None
    if joint and m >= 2:
        pll_full = p[3:, 3:].reshape(c, 2, c, 2)
        t1 = np.einsum("jab,bc,kdc->jkad", hx, pxx, hx)
        t2 = np.einsum("jab,kbc,kdc->jkad", hx, pxl, hl)
        t4 = np.einsum("jab,jbkc,kdc->jkad", hl, pll_full, hl)
        g = t1 + t2 + t2.transpose(1, 0, 3, 2) + t4
        rn = np.zeros((m, 2, 2))
        rn[:, 0, 0] = sigma_bearing**2
        rn[:, 1, 1] = np.broadcast_to(np.asarray(sigma_range, float), (m,)) ** 2
        pairing = _jcbb(nu, g, rn, d2, gate, frames=frames)
    ids, is_new = _assign(d2, lids[cand], gate, new_gate, sam.next_landmark_id(), split,
                          pairing, frames, pts, pcov)
    return LocalAssociation(ids, is_new, d2.min(axis=1))


class KnownAssociator:
    """Oracle local association (``association.mode: known``): truth id -> local id.

    ``identity=True`` (default) makes the local id *equal* the truth id, so condensed maps
    carry truth ids and other robots can correspond landmarks by id (:func:`match_known`);
    that is what the oracle mode is for. ``identity=False`` numbers landmarks 0, 1, ... in
    order of first sighting instead.
    """

    def __init__(self, identity: bool = True) -> None:
        self.identity = identity
        self.mapping: dict[int, int] = {}

    def __call__(self, truth_ids: np.ndarray | Sequence[int]) -> LocalAssociation:
        t = np.asarray(truth_ids, dtype=np.int64).reshape(-1)
        ids = np.empty_like(t)
        is_new = np.zeros(t.shape[0], dtype=bool)
        for k, tid in enumerate(t.tolist()):
            if tid < 0:  # a detection of no known landmark (a misread barcode): unused
                ids[k] = -1
                continue
            lid = self.mapping.get(tid)
            if lid is None:
                lid = tid if self.identity else len(self.mapping)
                self.mapping[tid] = lid
                is_new[k] = True
            ids[k] = lid
        return LocalAssociation(ids, is_new, np.zeros(t.shape[0]))


# ======================================================================================
# Multi-robot association
# ======================================================================================


@dataclass(frozen=True)
class MatchParams:
    """Parameters of :func:`match_maps` (those marked cfg are ``cfg.association.match_*``)."""

    min_landmarks: int = 4  # count; inliers needed (cfg.association.match_min_landmarks)
    tolerance: float = 0.3  # m; side-length tolerance (cfg.association.match_tolerance)
    chi2: float = 9.21  # chi2 2 dof; per-landmark gate (cfg.association.match_chi2)
    neighbors: int = 6  # count; nearest neighbours of a landmark forming its triangles
    min_side: float = 0.5  # m; shorter triangle sides carry no orientation information (cfg)
    max_side: float = 12.0  # m; longer sides mostly join landmarks seen far apart
    max_hypotheses: int = 4000  # count; triangle pairs kept (random subset beyond)
    max_verify: int = 400  # count; hypothesis clusters scored (batch, vectorized)
    refine_top: int = 8  # count; best-scoring clusters refined and compared
    # count; quality (inliers - conflicts) the best needs. Measured on 1400 random partial
    # overlaps (tests' generator, 100-250 landmarks in 30 m x 30 m, 2-5 cm noise): with 4
    # (the config's match_min_landmarks) 4 % of the matches claimed were chance alignments,
    # with 5 0.6 %, with 6 none, while 98.5 % of the overlaps sharing >= 6 still matched.
    min_quality: int = 6  # (cfg.association.match_min_quality)
    margin: int = 2  # count; quality (inliers - conflicts) over the best different hypothesis
    # ratio; ... and at least this many times its quality (cfg.association.
    # match_runner_ratio). At paper scale (thousands of searches a run) a chance alignment
    # can pass the margin alone: on paper_50.yaml without the ratio, robot 42 at step 172
    # accepted 7 inliers, all wrong, over a runner-up of 5, and its neighborhood stayed
    # corrupted for the rest of the run (docs/decisions.md, "Chance alignments refused at
    # paper scale").
    runner_ratio: float = 1.0
    # m; inlier fit RMS above this is refused (cfg.association.match_max_rms; inf = none).
    # On paper_50.yaml, every match checked against truth: true matches fit at 0.02-0.074
    # m, the chance alignments that passed the other gates at 0.187-0.303 m (7-8 inliers,
    # runner-up 2-3).
    max_rms: float = float("inf")
    # chi2 (2 dof) per inlier; a larger mean is refused (cfg.association.match_max_chi2).
    # Every match accepted on paper_bound_r10.yaml in 260 steps, judged against truth: 198
    # true matches at mean chi2 0.06-2.76 (median 0.50), the 6 chance alignments (6
    # inliers each, all wrong, RMS 0.12-0.14 m: under max_rms) at 3.07-5.76. The
    # covariances scale the test with the maps (an RMS limit cannot: far landmarks of a
    # large map are honestly that uncertain).
    max_chi2: float = float("inf")
    conflict_radius: float = 1.0  # m; a non-inlier this close to a landmark is a conflict
    # (about the world's minimum landmark separation: two true landmarks are never closer;
    # cfg.association.match_conflict_radius)
    max_conflict_ratio: float = 0.2  # conflicts allowed per inlier
    refine_iterations: int = 3  # count; fit-then-regate rounds per hypothesis
    distinct_angle: float = 0.05  # rad; hypotheses farther apart than this are different
    distinct_shift: float = 0.6  # m; ... or whose map centroid lands this far apart
    # m or None; pairs chosen cluster by cluster (robot_agent/cluster_pairs.py) after the
    # match is accepted (cfg.association.match_cluster_radius), and the residual RMS an
    # assignment may have (cfg.association.match_cluster_tolerance).
    cluster_radius: float | None = None
    cluster_tolerance: float = 0.15

    @classmethod
    def from_config(cls, assoc_cfg: object, **overrides: object) -> MatchParams:
        """From ``cfg.association`` (match_min_landmarks, match_tolerance, match_chi2,
        match_runner_ratio, match_max_rms, match_max_chi2, match_min_quality,
        match_conflict_radius, match_min_side, match_cluster_radius, match_cluster_tolerance)."""
        return cls(
            cluster_radius=None if assoc_cfg.match_cluster_radius is None  # type: ignore[attr-defined]
            else float(assoc_cfg.match_cluster_radius),  # type: ignore[attr-defined]
            cluster_tolerance=float(assoc_cfg.match_cluster_tolerance),  # type: ignore[attr-defined]
            min_quality=int(assoc_cfg.match_min_quality),  # type: ignore[attr-defined]
            conflict_radius=float(assoc_cfg.match_conflict_radius),  # type: ignore[attr-defined]
            min_side=float(assoc_cfg.match_min_side),  # type: ignore[attr-defined]
            min_landmarks=int(assoc_cfg.match_min_landmarks),  # type: ignore[attr-defined]
            tolerance=float(assoc_cfg.match_tolerance),  # type: ignore[attr-defined]
            chi2=float(assoc_cfg.match_chi2),  # type: ignore[attr-defined]
            runner_ratio=float(assoc_cfg.match_runner_ratio),  # type: ignore[attr-defined]
            max_rms=float("inf") if assoc_cfg.match_max_rms is None  # type: ignore[attr-defined]
            else float(assoc_cfg.match_max_rms),  # type: ignore[attr-defined]
            max_chi2=float("inf") if assoc_cfg.match_max_chi2 is None  # type: ignore[attr-defined]
            else float(assoc_cfg.match_max_chi2),  # type: ignore[attr-defined]
            **overrides,  # type: ignore[arg-type]
        )


@dataclass(frozen=True)
class FrameLink:
    """Correspondences between two robots' maps and the relative frame.

    ``pairs`` (c, 2) int64 ``[local id in robot_a, local id in robot_b]``; ``transform``:
    the pose of robot_b's frame in robot_a's frame (``p_a = transform.transformFrom(p_b)``).
    """

    robot_a: int
    robot_b: int
    pairs: np.ndarray
    transform: gtsam.Pose2

    def inverse(self) -> FrameLink:
        return FrameLink(
            self.robot_b, self.robot_a, self.pairs[:, ::-1].copy(), self.transform.inverse()
        )


@dataclass(frozen=True)
class Match:
    """A verified match of map B into map A.

    ``pairs`` (c, 2) int64 row indices ``[row in A, row in B]``; ``transform``: pose of B's
    frame in A's frame. ``inliers`` = c (with ``MatchParams.cluster_radius`` the pairs are
    chosen cluster by cluster and may be fewer or more: ``inliers``, ``rms``, ``chi2`` and
    ``conflicts`` stay those of the gate that accepted the match, except under a known
    frame, where nothing is accepted and ``inliers`` = c); ``runner_up``: quality
    (inliers minus conflicts, at least 0) of the best hypothesis with a different
    transform (-1: no search was run, e.g. a confirmed prior);
    ``conflicts``: B landmarks within ``conflict_radius`` of an A landmark that failed the
    gate; ``rms`` m: residual of the rigid fit; ``hypotheses``: hypotheses verified;
    ``chi2``: the mean chi2 (2 dof) of the inliers under the maps' covariances.
    """

    pairs: np.ndarray
    transform: gtsam.Pose2
    inliers: int
    runner_up: int = -1
    conflicts: int = 0
    rms: float = 0.0
    hypotheses: int = 0
    chi2: float = 0.0

    def link(self, robot_a: int, ids_a: np.ndarray, robot_b: int, ids_b: np.ndarray) -> FrameLink:
        """As local-id correspondences (``ids_*``: the maps' landmark ids by row)."""
        ia = np.asarray(ids_a, dtype=np.int64)[self.pairs[:, 0]]
        ib = np.asarray(ids_b, dtype=np.int64)[self.pairs[:, 1]]
        return FrameLink(int(robot_a), int(robot_b), np.column_stack((ia, ib)), self.transform)


@dataclass
class _Hyp:
    theta: float
    t: np.ndarray
    pairs: np.ndarray = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))
    d2sum: float = 0.0
    rms: float = 0.0
    conflicts: int = 0

    @property
    def n(self) -> int:
        return int(self.pairs.shape[0])

    @property
    def quality(self) -> int:
        """Inliers minus conflicts: a chance alignment lands among the other map's
        landmarks and collects conflicts as fast as inliers, a true overlap does not."""
        return self.n - self.conflicts


def _rot(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])


def rigid_fit(
    a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None
) -> tuple[float, np.ndarray]:
    """Weighted least-squares rigid transform with ``a ~ R(theta) b + t``.

    ``a``, ``b`` (k, 2) m; ``w`` (k,) weights (default 1). Returns ``(theta rad, t (2,))``.
    Closed form (2-D Procrustes, no reflection).
    """
    a = arg(np.reshape(a, (-1, 2)))
    b = arg(np.reshape(b, (-1, 2)))
    w = np.ones(a.shape[0]) if w is None else arg(np.reshape(w, -1))
    theta, tx, ty = _kernels.rigid_fit(a, b, w)
    return float(theta), np.array([tx, ty])


def _triangles(xy: np.ndarray, p: MatchParams) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of nearby landmarks: vertices (t, 3) ordered by their opposite side's
    length (shortest first) and the sorted side lengths (t, 3) m.

    Memoized on the exact coordinates: an agent matches its own map against every cached
    map, and a pool of agents in one process matches the same maps many times.
    """
    xy = np.ascontiguousarray(xy, dtype=float)
    key = (xy.tobytes(), p.neighbors, p.min_side, p.max_side)
    hit = _TRIANGLE_CACHE.get(key)
    if hit is not None:
        return hit
    out = _triangles_uncached(xy, p)
    for arr in out:
        arr.setflags(write=False)
    if len(_TRIANGLE_CACHE) >= _TRIANGLE_CACHE_SIZE:
        _TRIANGLE_CACHE.pop(next(iter(_TRIANGLE_CACHE)))  # oldest first (insertion order)
    _TRIANGLE_CACHE[key] = out
    return out


_TRIANGLE_CACHE: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
_TRIANGLE_CACHE_SIZE = 256


def _row_keys(rows: np.ndarray) -> np.ndarray:
    """One int64 key per row of a (k, c) integer array, ordered as the rows are
    lexicographically (mixed radix over each column's range), so ``np.unique`` over the
    keys gives the rows ``np.unique(axis=0)`` would, in its order: over rows it sorts
    structured views, which is slower. The ranges here (landmark rows, hypothesis cells)
    stay far below 2**63 in product."""
    if rows.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    lo = rows.min(axis=0)
    span = rows.max(axis=0) - lo + 1
    key = np.zeros(rows.shape[0], dtype=np.int64)
    for j in range(rows.shape[1]):
        key = key * span[j] + (rows[:, j] - lo[j])
    return key


def _triangles_uncached(xy: np.ndarray, p: MatchParams) -> tuple[np.ndarray, np.ndarray]:
    if xy.shape[0] < 3:
        return np.zeros((0, 3), dtype=np.int64), np.zeros((0, 3))
    return _kernels.triangles(arg(xy), int(p.neighbors),
                              float(p.min_side), float(p.max_side))


def _triangle_pairs(sa: np.ndarray, sb: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) of triangles whose sorted sides agree within ``tol`` (ordered by
    ib, then ia)."""
    if sa.shape[0] == 0 or sb.shape[0] == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    # The cached triangles are read-only: arg copies them (a few hundred rows).
    return _kernels.triangle_pairs(arg(sa), arg(sb), float(tol))


def _fit3(pa: np.ndarray, pb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Vectorized unweighted rigid fits of (h, 3, 2) point triples: theta, t, rms."""
    ca = pa.mean(1)
    cb = pb.mean(1)
    a0 = pa - ca[:, None, :]
    b0 = pb - cb[:, None, :]
    sxx = (b0[..., 0] * a0[..., 0] + b0[..., 1] * a0[..., 1]).sum(1)
    sxy = (b0[..., 0] * a0[..., 1] - b0[..., 1] * a0[..., 0]).sum(1)
    th = np.arctan2(sxy, sxx)
    c, s = np.cos(th), np.sin(th)
    rb = np.stack(
        (
            c[:, None] * b0[..., 0] - s[:, None] * b0[..., 1],
            s[:, None] * b0[..., 0] + c[:, None] * b0[..., 1],
        ),
        axis=-1,
    )
    rms = np.sqrt(((rb - a0) ** 2).sum(-1).mean(1))
    t = ca - np.stack((c * cb[:, 0] - s * cb[:, 1], s * cb[:, 0] + c * cb[:, 1]), axis=-1)
    return th, t, rms


class _Maps:
    """The two constellations with their covariances, and verification under a transform.

    The gate, its refinement and the batch score run compiled
    (:mod:`robot_agent.match_kernels`): at paper scale the maps hold tens of landmarks and
    numpy's fixed cost per call would be most of each verification.
    """

    def __init__(self, a, cov_a, b, cov_b, p: MatchParams) -> None:
        self.a = arg(np.reshape(a, (-1, 2)))
        self.b = arg(np.reshape(b, (-1, 2)))
        self.cov_a = arg(np.reshape(cov_a, (-1, 2, 2)))
        self.cov_b = arg(np.reshape(cov_b, (-1, 2, 2)))
        self.p = p
        # cov_b = [[p, q], [q, r]] in double-angle form: R C R' = hs + hd (c2, -c2) ...
        cbp, cbr = self.cov_b[:, 0, 0], self.cov_b[:, 1, 1]
        self._cbq = arg(self.cov_b[:, 0, 1])
        self._hs, self._hd = 0.5 * (cbp + cbr), 0.5 * (cbp - cbr)

    def _gate_args(self) -> tuple[np.ndarray, ...]:
        return self.a, self.cov_a, self.b, self._hs, self._hd, self._cbq

    def score(self, th: np.ndarray, t: np.ndarray, inflate: float) -> np.ndarray:
        """Inlier counts (one-to-one) of many hypotheses at once (h,).

        Same gate as :meth:`verify`; used to rank raw hypotheses before refining the best.
        """
        if th.shape[0] == 0 or self.b.shape[0] == 0:
            return np.zeros(th.shape[0], dtype=np.int64)
        return _kernels.score(*self._gate_args(), arg(np.reshape(th, -1)),
                              arg(np.reshape(t, (-1, 2))),
                              float(inflate), float(self.p.chi2))

    def verify(self, theta: float, t: np.ndarray, inflate: float = 0.0) -> _Hyp:
        """Gate every B landmark against its nearest A landmark under (theta, t).

        One-to-one (an A landmark keeps its closest B); ``inflate`` m is added as an
        isotropic std to the gate covariance (a raw triangle hypothesis is only as good
        as its three noisy vertices).
        """
        t = np.asarray(t, dtype=float)
        if self.a.shape[0] == 0:
            return _Hyp(float(theta), t)
        pairs, d2sum, rms, conflicts = _kernels.verify(
            *self._gate_args(), float(theta), float(t[0]), float(t[1]), float(inflate),
            float(self.p.chi2), float(self.p.conflict_radius))
        return _Hyp(float(theta), t, pairs, float(d2sum), float(rms), int(conflicts))

    def refine(self, h: _Hyp) -> _Hyp:
        """Weighted rigid fit on the inliers, regate (strict), repeat until the set is stable.

        The result is always gated strictly, whatever gate produced ``h``.
        """
        if h.n < 2 or self.p.refine_iterations < 1:
            return h
        theta, tx, ty, pairs, d2sum, rms, conflicts = _kernels.refine(
            self.a, self.cov_a, self.b, self.cov_b, self._hs, self._hd, self._cbq,
            float(h.theta), float(h.t[0]), float(h.t[1]),
            arg(h.pairs, np.int64), float(self.p.chi2),
            float(self.p.conflict_radius), int(self.p.refine_iterations))
        return _Hyp(float(theta), np.array([tx, ty]), pairs, float(d2sum), float(rms),
                    int(conflicts))


def _accept(best: _Hyp, runner: int, p: MatchParams) -> bool:
    return (
        best.n >= p.min_landmarks
        and best.quality >= p.min_quality
        and best.quality - max(runner, 0) >= p.margin
        and best.quality >= p.runner_ratio * max(runner, 0)
        and best.rms <= p.max_rms
        and best.d2sum <= p.max_chi2 * best.n
        and best.conflicts <= p.max_conflict_ratio * best.n
    )


def _to_match(h: _Hyp, runner: int, hyps: int) -> Match:
    return Match(
        pairs=h.pairs,
        transform=gtsam.Pose2(float(h.t[0]), float(h.t[1]), float(h.theta)),
        inliers=h.n,
        runner_up=runner,
        conflicts=h.conflicts,
        rms=h.rms,
        hypotheses=hyps,
        chi2=h.d2sum / h.n if h.n else 0.0,
    )


def _by_clusters(maps: _Maps, h: _Hyp, p: MatchParams, runner: int, hyps: int) -> Match | None:
    """The accepted hypothesis ``h`` as a Match; with ``p.cluster_radius`` its pairs chosen
    cluster by cluster (:func:`robot_agent.cluster_pairs.cluster_pairs`), the transform
    re-fitted to them and the pairs chosen again from that; None when fewer than
    ``p.min_landmarks`` pairs are left (the frame rests on right pairs only). The match's
    acceptance statistics (inliers, conflicts, runner-up) stay those of the gate."""
    if p.cluster_radius is None:
        return _to_match(h, runner, hyps)
    theta, t = h.theta, h.t
    for _ in range(2):
        pairs = cluster_pairs(maps.a, maps.b @ _rot(theta).T + t, h.pairs, p.cluster_radius,
                              p.cluster_tolerance)
        if pairs.shape[0] < p.min_landmarks:
            return None
        theta, t = rigid_fit(maps.a[pairs[:, 0]], maps.b[pairs[:, 1]])
    m = _to_match(h, runner, hyps)
    return replace(m, pairs=pairs, transform=gtsam.Pose2(float(t[0]), float(t[1]),
                                                                    float(theta)))


def match_maps(
    lm_a: np.ndarray,
    cov_a: np.ndarray,
    lm_b: np.ndarray,
    cov_b: np.ndarray,
    params: MatchParams,
    rng: np.random.Generator,
    *,
    prior: gtsam.Pose2 | None = None,
    known_transform: gtsam.Pose2 | None = None,
    search: bool = True,
) -> Match | None:
    """Match constellation B (its own frame) into constellation A (its own frame).

    ``lm_a`` (n, 2), ``lm_b`` (m, 2) m: landmark positions; ``cov_a`` (n, 2, 2),
    ``cov_b`` (m, 2, 2) m^2: their marginal covariances (e.g.
    ``Condensed.covariance_blocks``). ``rng``: the only randomness (subsampling of
    hypotheses when there are more than ``params.max_hypotheses``).

    ``prior``: a transform believed from an earlier match; it is verified and refined
    first and, if it passes (inliers, conflicts), returned without a search (runner_up
    -1): cheap tracking of a known match. ``search=False``: with a prior, no search when
    the prior fails (None): for a transform known otherwise (composed through a third
    map), where a search could only find a chance alignment that contradicts it.
    ``known_transform``: frames are known (e.g.
    ``known_start``): only gate under it (with ``params.cluster_radius``, then choose
    the pairs cluster by cluster under it); always returns a Match (possibly with no
    pairs), transform unchanged.

    Returns None unless the best hypothesis has ``min_landmarks`` inliers, a quality
    (inliers - conflicts) of ``min_quality`` and ``margin`` over the best different
    hypothesis, at most ``max_conflict_ratio`` conflicts per inlier, an inlier fit RMS of at
    most ``max_rms`` and a mean inlier chi2 of at most ``max_chi2``.
    """
    p = params
    maps = _Maps(lm_a, cov_a, lm_b, cov_b, p)
    if known_transform is not None:
        theta = known_transform.theta()
        t = np.array([known_transform.x(), known_transform.y()])
        h = maps.verify(theta, t)
        pairs = h.pairs
        if p.cluster_radius is not None:
            # Known frames do not make the members' pairs any less ambiguous: choose them
            # cluster by cluster as after a search (the frame stays the known one).
            pairs = cluster_pairs(maps.a, maps.b @ _rot(theta).T + t, h.pairs,
                                  p.cluster_radius, p.cluster_tolerance)
        # The agent keeps and ranks a match by its inliers: under a known frame those are
        # the pairs it carries (the cluster pairs may be more than the gate's).
        return Match(pairs, known_transform, int(pairs.shape[0]), -1, h.conflicts, h.rms, 1,
                     h.d2sum / h.n if h.n else 0.0)
    if maps.a.shape[0] < p.min_landmarks or maps.b.shape[0] < p.min_landmarks:
        return None
    if prior is not None:
        h = maps.refine(
            maps.verify(prior.theta(), np.array([prior.x(), prior.y()]), inflate=p.tolerance / 2)
        )
        if _accept(h, 0, p):
            m = _by_clusters(maps, h, p, -1, 1)
            # Too few cluster pairs under the prior: search like a failed prior.
            if m is not None or not search:
                return m
        elif not search:
            return None

    va, sa = _triangles(maps.a, p)
    vb, sb = _triangles(maps.b, p)
    ia, ib = _triangle_pairs(sa, sb, p.tolerance)
    if ia.size == 0:
        return None
    if ia.size > p.max_hypotheses:
        pick = np.sort(rng.choice(ia.size, size=p.max_hypotheses, replace=False))
        ia, ib = ia[pick], ib[pick]
    th, t, rms = _fit3(maps.a[va[ia]], maps.b[vb[ib]])
    ok = rms <= p.tolerance
    th, t, rms, ia, ib = th[ok], t[ok], rms[ok], ia[ok], ib[ok]
    if th.size == 0:
        return None

    # Cluster hypotheses in (angle, where B's centroid lands in A): the centroid instead
    # of B's origin keeps the translation free of the lever arm of the angle error.
    cb = maps.b.mean(0)
    land = (
        np.column_stack(
            (np.cos(th) * cb[0] - np.sin(th) * cb[1], np.sin(th) * cb[0] + np.cos(th) * cb[1])
        )
        + t
    )
    cell = np.column_stack(
        (
            np.floor(_wrap(th) / (2 * p.distinct_angle)),
            np.floor(land / (2 * p.distinct_shift)),
        )
    ).astype(np.int64)
    _, inv, votes = np.unique(_row_keys(cell), return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    members = np.argsort(inv, kind="stable")  # hypotheses grouped by cluster
    bounds = np.concatenate(([0], np.cumsum(votes)))
    # Per cluster its best-fitting member (the cluster's representative for scoring).
    rep_order = np.lexsort((rms, inv))
    first = np.ones(rep_order.size, dtype=bool)
    first[1:] = inv[rep_order][1:] != inv[rep_order][:-1]
    reps = rep_order[first]  # reps[c] represents cluster c
    by_votes = np.lexsort((rms[reps], -votes))[: p.max_verify]
    # A strict-ish batch score of the top clusters; a true overlap both collects votes
    # (many triangles agree) and scores high, a chance alignment rarely does both.
    counts = np.zeros(reps.size, dtype=np.int64)
    counts[by_votes] = maps.score(th[reps[by_votes]], t[reps[by_votes]], inflate=p.tolerance / 4)
    if counts.max() < p.min_quality - 1:
        # Measured: every accepted match had a raw count >= min_quality; one short of it
        # is kept as margin. Most non-overlapping pairs stop here, before any refinement.
        return None
    by_score = by_votes[np.lexsort((np.arange(by_votes.size), -counts[by_votes]))]
    queue = [
        int(c) for pair in zip(by_votes.tolist(), by_score.tolist(), strict=True) for c in pair
    ]

    hyps: list[_Hyp] = []
    lands: list[np.ndarray] = []

    def near(theta: float, where: np.ndarray) -> bool:
        for h, w in zip(hyps, lands, strict=True):
            if (
                abs(float(_wrap(np.array(theta - h.theta)))) <= p.distinct_angle
                and float(np.linalg.norm(where - w)) <= p.distinct_shift
            ):
                return True
        return False

    tried: set[int] = set()
    for c in queue:
        if len(hyps) >= p.refine_top or len(tried) >= 3 * p.refine_top:
            break
        if c in tried or counts[c] < 3:
            continue
        tried.add(c)
        r_ = int(reps[c])
        if near(float(th[r_]), land[r_]):
            continue
        # Seed the refinement with every vertex correspondence the cluster's triangles
        # agree on: with many votes that fit is already close to the final one.
        mem = members[bounds[c] : bounds[c + 1]]
        ta = va[ia[mem]].reshape(-1)
        tb = vb[ib[mem]].reshape(-1)
        th0, t0 = rigid_fit(maps.a[ta], maps.b[tb])
        h = maps.refine(maps.verify(th0, t0, inflate=p.tolerance / 4))
        if h.n >= 3 and not near(h.theta, _rot(h.theta) @ cb + h.t):
            hyps.append(h)
            lands.append(_rot(h.theta) @ cb + h.t)
    if not hyps:
        return None
    hyps.sort(key=lambda h: (-h.quality, -h.n, h.d2sum))
    best = hyps[0]
    # hyps are pairwise distinct by construction: the runner-up is simply the second.
    runner = max(hyps[1].quality, 0) if len(hyps) > 1 else 0
    if not _accept(best, runner, p):
        return None
    return _by_clusters(maps, best, p, runner, int(len(tried)))


def match_known(
    ids_a: np.ndarray,
    lm_a: np.ndarray,
    cov_a: np.ndarray,
    ids_b: np.ndarray,
    lm_b: np.ndarray,
    cov_b: np.ndarray,
    min_landmarks: int = 2,
) -> Match | None:
    """Oracle match: correspondences are the shared truth ids, transform a rigid fit.

    ``ids_*``: truth ids by row (with :class:`KnownAssociator` the local ids are the
    truth ids). The fit is weighted by ``2 / trace(cov_a + cov_b)``. None with fewer than
    ``min_landmarks`` shared ids (2 fix a planar rigid transform).
    """
    ids_a = np.asarray(ids_a, dtype=np.int64)
    ids_b = np.asarray(ids_b, dtype=np.int64)
    _, ra, rb = np.intersect1d(ids_a, ids_b, assume_unique=True, return_indices=True)
    if ra.size < max(2, min_landmarks):
        return None
    a = np.asarray(lm_a, dtype=float)[ra]
    b = np.asarray(lm_b, dtype=float)[rb]
    s = np.asarray(cov_a, dtype=float)[ra] + np.asarray(cov_b, dtype=float)[rb]
    w = 2.0 / np.maximum(np.trace(s, axis1=1, axis2=2), 1e-12)
    theta, t = rigid_fit(a, b, w)
    res = a - (b @ _rot(theta).T + t)
    pairs = np.column_stack((ra, rb)).astype(np.int64)
    rms = float(np.sqrt((res**2).sum(1).mean()))
    return Match(pairs, gtsam.Pose2(float(t[0]), float(t[1]), theta), int(ra.size), -1, 0, rms, 0)
