"""Scoring, world side: only the world knows truth, so only it grades the agents.

What is scored and how (all distances in metres, world frame unless said otherwise):

- *Truth of a local landmark*: every measurement the world produced carries a truth id;
  each StepReport says which local id the agent gave each of its measurements. A local
  landmark's truth is the majority truth id of the measurements assigned to it.
- *Frame alignment*: with ``agent.known_start`` every robot frame is the world frame
  (alignment ``known_start``). Otherwise each robot's frame is aligned by a least-squares
  rigid 2D fit (rotation + translation, no scale) of its neighborhood map (which contains
  its own landmarks) onto truth (alignment ``rigid_fit``); that transform scores the
  neighborhood map and is the robot frame's placement (``RobotScore.transform``: the pose,
  the drawn maps and the trajectory error go through it). The local map's RMSE uses its
  own rigid fit (``RobotScore.local_transform``) once its labelled landmarks carry three
  distinct truths, else the neighborhood's transform: in the neighborhood's, a
  neighborhood broken by one wrong match made a sound local map read broken too.
- *Landmark RMSE*: root mean square of the aligned position errors over the map's
  landmarks with a truth.
- *NEES*: mean over neighborhood landmarks of ``e' P^-1 e`` (2 dof: 2.0 when consistent),
  with ``P`` the reported covariance and ``e`` the error in the robot's own frame, the
  truth brought into it by the robot's true start pose: the frame its start prior defines,
  the one ``P`` is relative to (the world frame with ``agent.known_start``). Not through
  the rigid fit, which would remove the frame error the covariance describes. Over ``n``
  landmarks a consistent map's NEES is chi2(2n) / n: :func:`nees_band`.
- *Local association precision / recall*: pair counting over one robot's measurements
  (the standard clustering measure): a pair with the same truth and the same local id is a
  true positive, same local id but different truth a false positive, same truth but
  different (or discarded) local id a false negative.
- *Correspondence precision / recall*: over the (robot, local id) members of each
  neighborhood: a pair of members from different robots that the agent fused into one
  landmark is asserted; it is right when both have the same truth. Recall counts the pairs
  with the same truth among all members of the neighborhood.
- *Centralized reference*: all robots' raw odometry and measurements with true
  associations in one gtsam graph, solved in batch (Levenberg-Marquardt) at every
  checkpoint from the previous checkpoint's solution; the gauge is a prior on robot 0's
  true start only (the others' starts get a 100 m prior, so robots no landmark ties
  together stay solvable): no information the agents lack, beyond knowing every
  association. With ``agent.known_start`` every robot's start gets the agents' tight prior
  and no rigid fit is applied, as for the agents.

Pure module (numpy, gtsam).
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass, field

import gtsam
import numpy as np

from common.messages import StepReport
from world_server import scoring_kernels


def rigid_fit(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with ``dst ~= R @ src + t`` (2D, no scale).

    Closed form (2-D Procrustes): with both point sets centred, the angle is
    ``atan2(sum of cross products, sum of dot products)``, the rotation an SVD of their
    cross-covariance gives (no reflection), without the SVD's fixed cost: the world fits
    every robot's maps at every step. Needs at least two non-coincident points; with fewer
    returns the identity.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    if len(src) < 2:
        return np.eye(2), (dst - src).mean(axis=0) if len(src) else np.zeros(2)
    # Sums over the count: np.mean's own arithmetic, without its per-call overhead (the
    # world fits two maps of every robot at every step).
    ms, md = src.sum(axis=0) / len(src), dst.sum(axis=0) / len(dst)
    a, b = src - ms, dst - md
    dot = float(a[:, 0] @ b[:, 0] + a[:, 1] @ b[:, 1])
    cross = float(a[:, 0] @ b[:, 1] - a[:, 1] @ b[:, 0])
    th = math.atan2(cross, dot)
    c, s = math.cos(th), math.sin(th)
    r = np.array([[c, -s], [s, c]])
    return r, md - r @ ms


def _rms(sq: np.ndarray) -> float:
    """Root mean over rows of ``sq`` (m, 2) of their sums: an RMSE from squared
    components. The same arithmetic as ``np.sqrt(np.mean(np.sum(sq, axis=1)))``."""
    return math.sqrt(float(sq.sum(axis=1).sum() / sq.shape[0]))


def _distinct_at_least_three(v: np.ndarray) -> bool:
    """Whether 1-D integer ``v`` holds three distinct values (``np.unique(v).size >= 3``
    without the sort)."""
    if v.size < 3:
        return False
    rest = v[v != v[0]]
    return bool(rest.size) and bool((rest != rest[0]).any())


def pose_of(r: np.ndarray, t: np.ndarray) -> tuple[float, float, float]:
    """``[x, y, theta]`` of a 2D rigid transform."""
    return float(t[0]), float(t[1]), float(np.arctan2(r[1, 0], r[0, 0]))


def _pair_count(*cols: np.ndarray) -> int:
    """Pairs of rows equal in every column (the sum of C(count, 2) over groups).

    The integer columns are packed (offset by their minimum) into one int64 key per row, mixed
    radix, and counted with a 1-D sort: ``np.unique(..., axis=0)`` sorts structured rows,
    which costs many times more, and the scorer counts pairs 60 times a step at paper
    scale. Columns whose ranges would overflow 63 bits fall back to it.
    """
    if cols[0].size == 0:
        return 0
    key = np.zeros(cols[0].shape[0], dtype=np.int64)
    span = 1
    for c in cols:
        c = np.asarray(c, dtype=np.int64)
        lo, hi = int(c.min()), int(c.max())
        width = hi - lo + 1
        if span * width >= 2**62:
            _, counts = np.unique(np.stack(cols, axis=1), axis=0, return_counts=True)
            return int((counts * (counts - 1) // 2).sum())
        key = key * width + (c - lo)
        span *= width
    counts = np.unique(key, return_counts=True)[1]
    return int((counts * (counts - 1) // 2).sum())


def association_pair_counts(pairs: np.ndarray) -> tuple[int, int, int]:
    """Pair counts of local association over ``(truth id, local id)`` rows (local -1 =
    discarded): pairs of measurements given one local id that share their truth, pairs
    given one local id, pairs sharing a truth. Precision and recall are the first over
    each of the others. Truth -1 (a detection of no known landmark, e.g. a misread barcode)
    shares its truth with no other detection."""
    truth, local = pairs[:, 0], pairs[:, 1]
    unknown = truth < 0
    if unknown.any():
        truth = truth.copy()
        truth[unknown] = -2 - np.arange(int(unknown.sum()))
    kept = local >= 0
    return (_pair_count(truth[kept], local[kept]), _pair_count(local[kept]),
            _pair_count(truth))


@dataclass(frozen=True)
class _Members:
    """The members of a report's neighborhood landmarks, flat and in report order:
    ``landmark`` (row of the landmark), ``robot``, ``truth`` (the member's majority truth
    label, -1 when it has none), each (M,) int64."""

    landmark: np.ndarray
    robot: np.ndarray
    truth: np.ndarray


def _landmark_truths(members: _Members) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, truths)``: each neighborhood landmark with a labelled member and its truth,
    the label most of its labelled members carry (a tie: the first of them in report
    order). A landmark that merged members of different truths (an association error) is
    the landmark most of them saw, so it is scored against that one."""
    lm, truth = members.landmark, members.truth
    lab = np.nonzero(truth >= 0)[0]  # in report order, so grouped by landmark
    if lab.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    start = np.concatenate(([0], np.nonzero(lm[lab][1:] != lm[lab][:-1])[0] + 1))
    t = truth[lab]
    out = t[start].copy()
    mixed = np.nonzero(np.minimum.reduceat(t, start) != np.maximum.reduceat(t, start))[0]
    ends = np.append(start[1:], t.size)
    for g in mixed.tolist():
        labs = t[start[g]:ends[g]].tolist()
        out[g] = max(labs, key=lambda x: (labs.count(x), -labs.index(x)))
    return lm[lab][start], out


@dataclass
class RobotScore:
    """One robot's scores at one step."""

    rmse_local_m: float = float("nan")
    rmse_neighborhood_m: float = float("nan")
    nees_neighborhood: float = float("nan")
    # Landmarks the NEES is the mean over (those with a truth and a positive-definite
    # covariance).
    nees_landmarks: int = 0
    transform: tuple[float, float, float] = (0.0, 0.0, 0.0)  # robot frame in world [x, y, th]
    alignment: str = "none"
    # The local map's own fit [x, y, th] that scored rmse_local_m (= transform when the
    # local map has fewer than three distinct truths, or with known_start).
    local_transform: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Scorer:
    """Grades agents' reports against truth, step by step.

    ``landmarks``: (L, 2) true landmark positions; ``known_start``: frames equal the world.
    ``starts``: (N, 3) true start poses ``[x, y, theta]`` (world frame), where each robot's
    start prior puts its frame; without them (and without ``known_start``) no NEES.
    """

    landmarks: np.ndarray
    known_start: bool
    starts: np.ndarray | None = None
    # robot -> local id -> truth id -> count
    _counts: dict[int, dict[int, dict[int, int]]] = field(
        default_factory=lambda: defaultdict(lambda: defaultdict(lambda: defaultdict(int)))
    )
    # robot -> local id -> truth label; written only through set_label
    _labels: dict[int, dict[int, int]] = field(default_factory=dict)
    # robot -> the same labels as (sorted local ids, their truths), for vectorized lookup;
    # built on first lookup after a change (ids are sparse: a robot that started over
    # numbers from 2**31, robot_agent/agent.py)
    _label_arr: dict[int, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)
    # robot -> (truth id, local id or -1) of every measurement, for association scores
    _pairs_log: dict[int, list[np.ndarray]] = field(default_factory=lambda: defaultdict(list))
    _log_row: dict[int, dict[int, int]] = field(default_factory=dict)  # robot -> step -> row
    # (robot, step) -> true pose [x, y, theta] at that step, for a robot whose frame begins
    # there (StepReport.frame_step: it started over); set by the recorder at that step.
    frame_poses: dict[tuple[int, int], tuple[float, float, float]] = field(default_factory=dict)
    _frame_step: dict[int, int] = field(default_factory=dict)  # robot -> of its last report
    last: dict[int, RobotScore] = field(default_factory=dict)
    last_corr: dict[int, tuple[int, int, int]] = field(default_factory=dict)
    relabels: int = 0  # measurements whose id a report's relabels changed
    # Relabel rows naming no measurement this robot reported (dropped, counted).
    bad_relabels: int = 0

    def observe(self, robot: int, truth_ids: np.ndarray, report: StepReport) -> None:
        """Record which local id the agent gave each measurement of this step, then apply
        the report's relabels (earlier measurements, and this step's, whose id changed)."""
        assoc = report.associations.numpy()
        truth_ids = np.asarray(truth_ids, dtype=np.int64)
        if assoc.shape != truth_ids.shape:
            raise ValueError(
                f"robot {robot} step {report.step}: {assoc.shape[0]} associations for "
                f"{truth_ids.shape[0]} measurements"
            )
        counts = self._counts[robot]
        changed = set()
        for t, a in zip(truth_ids.tolist(), assoc.tolist(), strict=True):
            if a >= 0 and t >= 0:  # truth -1 (no known landmark) labels nothing
                counts[a][t] += 1
                changed.add(a)
        self._log_row.setdefault(robot, {})[int(report.step)] = len(self._pairs_log[robot])
        self._pairs_log[robot].append(np.stack([truth_ids, assoc], axis=1))
        if report.relabels is not None:
            changed |= self._relabel(robot, report.relabels.numpy())
        for a in changed:
            c = counts[a]
            # Majority; ties to the lowest truth id, so the label never depends on order.
            # None: every measurement of it went to other ids.
            self.set_label(robot, a, min(c, key=lambda t: (-c[t], t)) if c else None)

    def set_label(self, robot: int, local_id: int, truth: int | None) -> None:
        """Set (None: clear) the truth label of ``robot``'s local landmark ``local_id``
        (>= 0), in the dict and in the array the vectorized lookups read."""
        labels = self._labels.setdefault(robot, {})
        self._label_arr.pop(robot, None)
        if truth is None:
            labels.pop(local_id, None)
        else:
            labels[local_id] = int(truth)

    def _relabel(self, robot: int, rows: np.ndarray) -> set[int]:
        """Apply ``[step, measurement index, new local id]`` rows to the logged
        associations and the label counts; returns the local ids whose counts changed. A
        row naming no reported measurement, or an id below -1, is dropped and counted in
        :attr:`bad_relabels`. New id -1: the measurement is now discarded; a discarded one
        may be given an id later (a re-association that considers it again)."""
        counts = self._counts[robot]
        where = self._log_row.get(robot, {})
        log = self._pairs_log[robot]
        changed: set[int] = set()
        for step, i, new in rows.tolist():
            row = where.get(int(step))
            if row is None or not 0 <= i < log[row].shape[0] or new < -1:
                self.bad_relabels += 1
                continue
            t, old = (int(v) for v in log[row][i])
            if old == new:
                continue
            log[row][i, 1] = new
            self.relabels += 1
            if t < 0:
                continue  # truth -1 labels nothing (observe)
            if old >= 0:
                c = counts[old]
                c[t] -= 1
                if c[t] == 0:
                    del c[t]
                if not c:
                    del counts[old]
                changed.add(old)
            if new >= 0:
                counts[new][t] += 1
                changed.add(new)
        return changed

    def truth_of(self, robot: int, local_id: int) -> int | None:
        return self._labels.get(robot, {}).get(int(local_id))

    def _truths(self, robot: int, local_ids: np.ndarray) -> np.ndarray:
        """The truth label of each of ``robot``'s ``local_ids`` (-1: none), vectorized."""
        out = np.full(local_ids.shape[0], -1, np.int64)
        labels = self._labels.get(robot)
        if not labels or not out.size:
            return out
        arr = self._label_arr.get(robot)
        if arr is None:
            ids = np.fromiter(labels.keys(), np.int64, len(labels))
            order = np.argsort(ids)
            truth = np.fromiter(labels.values(), np.int64, len(labels))
            arr = self._label_arr[robot] = (ids[order], truth[order])
        ids, truth = arr
        at = np.minimum(np.searchsorted(ids, local_ids), ids.shape[0] - 1)
        hit = ids[at] == local_ids
        out[hit] = truth[at[hit]]
        return out

    def score(self, robot: int, report: StepReport) -> RobotScore:
        """RMSEs and NEES of this report's maps (after :meth:`observe` of the same step)."""
        self._frame_step[robot] = int(report.frame_step)
        ids = report.local_ids.numpy()
        xy = report.local_xy.numpy()
        members = self._members(report)
        rows, n_truth_a = _landmark_truths(members)
        n_truth = n_truth_a.tolist()
        nbl = report.neighborhood
        n_xy = nbl.xy.numpy(check=False)[rows]
        n_cov = nbl.cov.numpy(check=False)[rows]
        # The local landmarks with a truth, and their truths.
        local_truth = self._truths(robot, ids.astype(np.int64, copy=False))
        sel = np.nonzero(local_truth >= 0)[0]
        sel_truth = local_truth[sel]
        out = RobotScore()
        if self.known_start:
            rot, trans, out.alignment = np.eye(2), np.zeros(2), "known_start"
        else:
            if len(n_truth) >= 3:
                src, dst = np.asarray(n_xy), self.landmarks[np.asarray(n_truth)]
            else:
                src = xy[sel]
                dst = self.landmarks[sel_truth] if sel.size else src
            if len(src) < 3:
                self.last[robot] = out
                return out
            rot, trans = rigid_fit(src, dst)
            out.alignment = "rigid_fit"
        out.transform = pose_of(rot, trans)
        if sel.size:
            tru = self.landmarks[sel_truth]
            rot_l, trans_l = rot, trans
            if not self.known_start and _distinct_at_least_three(sel_truth):
                rot_l, trans_l = rigid_fit(xy[sel], tru)
            out.local_transform = pose_of(rot_l, trans_l)
            est = xy[sel] @ rot_l.T + trans_l
            out.rmse_local_m = _rms((est - tru) ** 2)
        if n_truth:
            nxy = np.asarray(n_xy)
            tru = self.landmarks[np.asarray(n_truth)]
            err_w = nxy @ rot.T + trans - tru
            out.rmse_neighborhood_m = _rms(err_w**2)
            frame = self._own_frame(robot)
            if frame is not None:
                # Truth in the robot's own frame (placed by its true start), where the
                # covariance is expressed: err = estimate - R_s' (truth - t_s).
                r_s, t_s = frame
                err_r = nxy - (tru - t_s) @ r_s
                cov = np.asarray(n_cov).reshape(-1, 2, 2)
                # Only positive-definite covariances have a NEES (a report may carry others).
                pd = (cov[:, 0, 0] > 0) & (np.linalg.det(cov) > 0)
                if pd.any():
                    sol = np.linalg.solve(cov[pd], err_r[pd][:, :, None])[:, :, 0]
                    per = (err_r[pd] * sol).sum(axis=1)
                    out.nees_neighborhood = float(per.sum() / per.shape[0])
                    out.nees_landmarks = int(per.shape[0])
        self.last[robot] = out
        self.last_corr[robot] = self.correspondence_counts(report, members)
        return out

    def condensed_nees(self, robot: int, cm) -> tuple[float, int]:
        """NEES of ``robot``'s own condensed map ``cm`` (a :class:`~common.messages.
        CondensedMap`: its local map with the poses marginalized, as it gossips it), in
        the robot's own frame placed by its true start, over the landmarks that have a
        truth: (mean of e' P^-1 e, landmarks), (nan, 0) when none. Mean and covariance
        are the Gaussian's own: ``lin_point + H^-1 eta`` and the 2x2 blocks of ``H^-1``."""
        from common.messages import unpack_upper

        frame = self._own_frame(robot)
        ids = cm.landmark_ids.numpy().astype(np.int64, copy=False)
        n = ids.shape[0]
        if frame is None or n == 0:
            return float("nan"), 0
        truth = self._truths(robot, ids)
        keep = np.nonzero(truth >= 0)[0]
        if keep.size == 0:
            return float("nan"), 0
        h = unpack_upper(cm.information_upper.numpy(), 2 * n)
        try:
            cov = np.linalg.inv(h)
        except np.linalg.LinAlgError:
            return float("nan"), 0
        mean = cm.lin_point.numpy().reshape(n, 2) + (cov @ cm.information_vector.numpy()
                                                    ).reshape(n, 2)
        r_s, t_s = frame
        err = mean[keep] - (self.landmarks[truth[keep]] - t_s) @ r_s
        blocks = cov.reshape(n, 2, n, 2)[keep, :, keep, :]
        pd = (blocks[:, 0, 0] > 0) & (np.linalg.det(blocks) > 0)
        if not pd.any():
            return float("nan"), 0
        sol = np.linalg.solve(blocks[pd], err[pd][:, :, None])[:, :, 0]
        per = (err[pd] * sol).sum(axis=1)
        return float(per.mean()), int(per.shape[0])

    def _own_frame(self, robot: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Rotation and translation of robot ``robot``'s own frame in the world (its true
        start pose, or its true pose at the step its last report's frame begins at; the
        identity with ``known_start``), or None without them."""
        if self.known_start:
            return np.eye(2), np.zeros(2)
        frame_step = self._frame_step.get(robot, 0)
        if frame_step:
            pose = self.frame_poses.get((robot, frame_step))
            if pose is None:
                return None
            x, y, th = pose
        elif self.starts is None or not 0 <= robot < len(self.starts):
            return None
        else:
            x, y, th = (float(v) for v in self.starts[robot])
        c, s_ = math.cos(th), math.sin(th)
        return np.array([[c, -s_], [s_, c]]), np.array([x, y])

    def _members(self, report: StepReport) -> _Members:
        """Every member of the report's neighborhood landmarks, flat, with its label."""
        flat = report.neighborhood.members.numpy(check=False)
        robot, lid = flat[:, 1], flat[:, 2]
        truth = np.full(robot.shape[0], -1, np.int64)
        for r in np.unique(robot).tolist():  # the few robots of one neighborhood
            of_r = robot == r
            truth[of_r] = self._truths(r, lid[of_r])
        return _Members(flat[:, 0].copy(), robot.copy(), truth)  # writable: numba kernel args

    def correspondence_counts(
        self, report: StepReport, members: _Members | None = None
    ) -> tuple[int, int, int]:
        """(asserted pairs, right asserted pairs, true pairs) of this neighborhood.

        Asserted: pairs of members of one neighborhood landmark from different robots;
        right: those whose two members carry the same truth label; true: pairs of labelled
        members anywhere in the neighborhood from different robots with the same label.
        Each is a count of pairs agreeing on some columns minus those agreeing on the
        robot too (pair counting over sorted keys, no loop over pairs): one compiled call
        (:mod:`world_server.scoring_kernels`), numpy for a report too large for its keys.
        """
        m = self._members(report) if members is None else members
        if m.landmark.shape[0] < scoring_kernels.MAX_MEMBERS:
            a, r, t = scoring_kernels.correspondence_counts(m.landmark, m.robot, m.truth)
            return int(a), int(r), int(t)
        lab = m.truth >= 0
        lm, rb, tr = m.landmark[lab], m.robot[lab], m.truth[lab]
        asserted = _pair_count(m.landmark) - _pair_count(m.landmark, m.robot)
        right = _pair_count(lm, tr) - _pair_count(lm, tr, rb)
        true_pairs = _pair_count(tr) - _pair_count(tr, rb)
        return asserted, right, true_pairs

    def association_scores(self) -> tuple[float, float]:
        """Local association (precision, recall) by pair counting, pooled over robots."""
        tp = fp_tp = fn_tp = 0.0
        for logs in self._pairs_log.values():
            if not logs:
                continue
            t, a, f = association_pair_counts(np.concatenate(logs))
            tp += t
            fp_tp += a
            fn_tp += f
        precision = tp / fp_tp if fp_tp else 1.0
        recall = tp / fn_tp if fn_tp else 1.0
        return precision, recall

    def correspondence_scores(self) -> tuple[float, float]:
        """Correspondence (precision, recall) over every robot's last neighborhood."""
        asserted = sum(c[0] for c in self.last_corr.values())
        right = sum(c[1] for c in self.last_corr.values())
        true = sum(c[2] for c in self.last_corr.values())
        return (right / asserted if asserted else 1.0), (right / true if true else 1.0)


class CentralizedReference:
    """All robots' raw measurements with true associations, in one gtsam graph.

    Poses ``X(robot, step)`` and landmarks ``L(truth id)`` in the world frame. Each
    :meth:`checkpoint` is one batch Levenberg-Marquardt solve of the whole graph so far,
    started from the last checkpoint's solution (the poses added since dead-reckoned from
    it, new landmarks placed from their first sighting): the centralized optimum at that
    step. A batch solve, not ISAM2: ISAM2 brought up to date only at checkpoints lags the
    optimum in between, so its curve would not be the centralized optimum, and its final
    batch solve would cost as much as all the checkpoints (docs/decisions.md, "The
    centralized reference: a batch solve at every checkpoint"). :meth:`solve` is the
    checkpoint of everything added.
    """

    def __init__(
        self,
        starts: np.ndarray,
        prior_sigma_xy: float,
        prior_sigma_theta: float,
        robust_kernel: float | None = None,
        known_start: bool = False,
    ):
        self.starts = np.asarray(starts, float)
        # With agent.known_start every robot's prior sits on its true start, as the agents'.
        self.known_start = known_start
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()  # every variable's first guess (dead reckoning)
        self.estimate = gtsam.Values()  # the last checkpoint's solution
        self._new_values = gtsam.Values()  # the variables added since it
        self.robust_kernel = robust_kernel
        # The newest pose of each robot as the next one is dead-reckoned from: the
        # checkpoint's solution once there is one.
        self._last_pose: dict[int, gtsam.Pose2] = {}
        self._last_step: dict[int, int] = {}
        self._seen: set[int] = set()
        self._prior = gtsam.noiseModel.Diagonal.Sigmas(
            np.array([prior_sigma_xy, prior_sigma_xy, prior_sigma_theta])
        )
        self._loose = gtsam.noiseModel.Diagonal.Sigmas(np.array([100.0, 100.0, np.pi]))

    @staticmethod
    def pose_key(robot: int, step: int) -> int:
        return gtsam.symbol("x", robot * 10_000_000 + step)

    @staticmethod
    def landmark_key(truth: int) -> int:
        return gtsam.symbol("l", truth)

    def _add(self, factor) -> None:
        self.graph.add(factor)

    def _insert(self, key: int, value) -> None:
        self.values.insert(key, value)
        self._new_values.insert(key, value)

    def add(
        self,
        robot: int,
        step: int,
        odometry,
        measurements: np.ndarray,
        truth_ids: np.ndarray,
        sigma_bearing: float,
        sigma_range: float,
        sigma_range_per_m: float | None = None,
    ) -> None:
        """Add one robot's step: its odometry (None at its first step) and measurements.
        ``sigma_range_per_m``: the sensor's range std grows with range
        (``sensing.sigma_range_per_m``), each factor's from its measured range."""
        key = self.pose_key(robot, step)
        if robot not in self._last_pose:
            start = gtsam.Pose2(*self.starts[robot])
            tight = robot == 0 or self.known_start
            self._add(gtsam.PriorFactorPose2(key, start, self._prior if tight else self._loose))
            pose = start
        else:
            odo = gtsam.Pose2(odometry.dx, odometry.dy, odometry.dtheta)
            noise = gtsam.noiseModel.Diagonal.Sigmas(
                np.array(odometry.sigmas())
            )
            self._add(gtsam.BetweenFactorPose2(self.pose_key(robot, step - 1), key, odo, noise))
            pose = self._last_pose[robot].compose(odo)
        self._insert(key, pose)
        self._last_pose[robot] = pose
        self._last_step[robot] = int(step)
        def model(sr: float):
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_bearing, sr]))
            if self.robust_kernel is not None:
                # The agents' own measurement model (agent.robust_kernel), for a fair
                # reference.
                noise = gtsam.noiseModel.Robust.Create(
                    gtsam.noiseModel.mEstimator.Huber.Create(self.robust_kernel), noise
                )
            return noise

        noise = model(sigma_range)
        for (bearing, rng), t in zip(np.asarray(measurements), np.asarray(truth_ids), strict=True):
            if t < 0:
                continue  # a detection of no known landmark (a misread barcode)
            if sigma_range_per_m is not None:
                noise = model(float(np.hypot(sigma_range, sigma_range_per_m * rng)))
            lk = self.landmark_key(int(t))
            if int(t) not in self._seen:
                self._seen.add(int(t))
                guess = pose.transformFrom(
                    gtsam.Point2(rng * np.cos(bearing), rng * np.sin(bearing))
                )
                self._insert(lk, gtsam.Point2(guess))
            self._add(gtsam.BearingRangeFactor2D(key, lk, gtsam.Rot2(bearing), rng, noise))

    def checkpoint(self) -> gtsam.Values:
        """Solve everything added so far (see the class docstring); returns the solution,
        also :attr:`estimate`. Nothing added since the last checkpoint: that one's."""
        if self._new_values.size() == 0:
            return self.estimate
        start = gtsam.Values(self.estimate)
        start.insert(self._new_values)
        self.estimate = self._batch(start)
        self._new_values = gtsam.Values()
        for robot, step in self._last_step.items():
            self._last_pose[robot] = self.estimate.atPose2(self.pose_key(robot, step))
        return self.estimate

    def landmarks(self, estimate: gtsam.Values | None = None) -> dict[int, np.ndarray]:
        """Truth id -> estimated [x, y] (world frame) of every landmark anybody observed
        (of ``estimate``, default the last checkpoint's)."""
        est = estimate if estimate is not None else self.estimate
        return {t: np.asarray(est.atPoint2(self.landmark_key(t))) for t in sorted(self._seen)}

    SOLVE_MAX_ITERATIONS = 100
    # Relative (and absolute) error decrease at which a solve stops: gtsam's default. A
    # tighter tolerance gives the same landmark RMSE at every checkpoint (5-6 digits) for
    # about twice the time, and no nearer the optimum: it ends where Levenberg-Marquardt's
    # lambda has climbed to 1e3-1e5 on the ill-conditioned system (robots held only by
    # their loose start priors). docs/decisions.md, "The reference's tolerance and solver".
    SOLVE_TOLERANCE = 1e-5

    def solve(self) -> gtsam.Values:
        """The final solve: the checkpoint of everything added (:meth:`checkpoint`)."""
        return self.checkpoint()

    def _lm(self, solver: str,
            init: gtsam.Values) -> tuple[gtsam.LevenbergMarquardtOptimizer, float]:
        """Levenberg-Marquardt over the whole graph from ``init`` with linear ``solver``,
        run to convergence: the optimizer (for its error, lambda and iterations) and the
        error at ``init`` (the optimizer's own, not evaluated again: 62 ms at paper_50's
        last checkpoint)."""
        params = gtsam.LevenbergMarquardtParams()
        params.setLinearSolverType(solver)
        params.setMaxIterations(self.SOLVE_MAX_ITERATIONS)
        params.setRelativeErrorTol(self.SOLVE_TOLERANCE)
        params.setAbsoluteErrorTol(self.SOLVE_TOLERANCE)
        opt = gtsam.LevenbergMarquardtOptimizer(self.graph, init, params)
        initial = opt.error()
        opt.optimize()
        return opt, initial

    def _batch(self, start: gtsam.Values) -> gtsam.Values:
        """One batch Levenberg-Marquardt solve of the whole graph from ``start``.

        Cholesky first; QR where gtsam finds the normal equations indeterminate, or where
        Cholesky did not converge within ``SOLVE_MAX_ITERATIONS``, or gave up at LM's
        largest lambda without lowering the error at all. Cholesky because it is the cheaper:
        on paper_50 at 400 steps (20,000 poses) QR takes about 1.6 times as long to the same
        error and landmark RMSE; from the checkpoint 50 steps before, the solve takes about
        4 iterations.

        Giving up at the largest lambda after lowering the error is how these solves end
        once converged: the last iteration finds no smaller error at any damping (on a
        system this ill-conditioned, some Cholesky solves fail). Every paper_50 checkpoint
        from step 100 on ends so, and QR from there changes neither the error nor the
        landmark RMSE in their 6 digits while it doubles the checkpoints' time (the
        measurement is in docs/decisions.md, "The reference's tolerance and solver"): it
        runs only when Cholesky made no progress."""
        if self.graph.size() == 0:
            return gtsam.Values(start)
        try:
            opt, initial = self._lm("MULTIFRONTAL_CHOLESKY", start)
            upper = gtsam.LevenbergMarquardtParams().getlambdaUpperBound()
            progressed = opt.error() < initial * (1.0 - self.SOLVE_TOLERANCE)
            if opt.iterations() < self.SOLVE_MAX_ITERATIONS and (
                    opt.lambda_() < upper or progressed):
                return opt.values()
            # Not converged, or given up at the largest lambda where it started: LM takes a
            # failed (indeterminate) Cholesky solve as a reason to raise lambda, so a system
            # too ill-conditioned for it crawls or stops instead of failing.
            start = opt.values()
        except RuntimeError:
            # gtsam's IndeterminantLinearSystemException: robots tied to the gauge only by
            # their loose start prior can make the normal equations too ill-conditioned for
            # Cholesky; QR works on the Jacobian.
            pass
        return self._lm("MULTIFRONTAL_QR", start)[0].values()


def nees_band(landmarks: int, dof: int = 2, level: float = 0.95) -> tuple[float, float]:
    """Central ``level`` interval of the mean NEES over ``landmarks`` consistent estimates of
    ``dof`` dimensions each, chi2(dof * landmarks) / landmarks, treating them as independent
    (landmarks of one map are correlated, so read it as a guide); (nan, nan) for none."""
    if landmarks <= 0:
        return float("nan"), float("nan")
    from scipy.stats import chi2

    k = dof * landmarks
    tail = (1.0 - level) / 2.0
    return float(chi2.ppf(tail, k) / landmarks), float(chi2.ppf(1.0 - tail, k) / landmarks)


def landmark_rmse(est: dict[int, np.ndarray], truth: np.ndarray, fit: bool) -> float:
    """RMSE of estimated landmarks (truth id -> xy) against truth, after a rigid fit if asked."""
    if not est:
        return float("nan")
    ids = np.asarray(sorted(est))
    xy = np.asarray([est[i] for i in ids])
    tru = truth[ids]
    if fit and len(ids) >= 3:
        rot, trans = rigid_fit(xy, tru)
        xy = xy @ rot.T + trans
    return _rms((xy - tru) ** 2)
