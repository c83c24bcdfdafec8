"""In-run re-association of a robot's detections (``agent.reassociate_every``).

Nearest neighbour commits each detection to a landmark at the step it arrives, from the
pose estimate of that moment. Where landmarks stand closer together than the range noise
(MRCLAM run 6: members 0.18-0.36 m apart, range std 0.178 m) those commitments blend
members and duplicate others, and no later smoothing undoes them. Every few steps this
module associates every committed detection again, cluster by cluster, from the current
smoothed trajectory, and rebuilds the local graph with the new associations:

1. the landmarks are grouped into clusters: single linkage at ``radius`` m (own frame);
   with ``join_gate`` (``agent.reassociate_discarded``) each detection the online
   association discarded joins the cluster of the landmark whose point it lies within
   that chi2 of: a member first seen near a blend is discarded at every step, so without
   them the blend is never seen as two;
2. each cluster's detections are projected from the smoothed poses and split by the
   Gaussian mixture of :func:`robot_agent.members.split_cluster`, with k = the most
   detections of the cluster in one sensor frame (a frame reports each landmark at most
   once: a lower bound on the members that needs no truth; ``more``: up to that many
   more, chosen by BIC; ``confidence``: an ambiguous detection is left out);
3. each member keeps the old id most of its detections had (greedy by count), so a map
   that did not change keeps its ids; the other members get fresh ids;
4. :meth:`robot_agent.local_sam.LocalSAM.rebuild` solves the new graph in batch and hands
   it to a fresh ISAM2.

The changed associations come back as ``[step, index, new id]`` rows (``StepReport.
relabels``), so the world's scorer counts the labels of the map the robot now has; a
discarded detection may get an id this way. The agent may run it several times in a row
(``agent.reassociate_rounds``), each from the trajectory the last rebuild solved. What each
option did on run 6 and the simulated MRCLAM: docs/decisions.md. Pure module (numpy,
gtsam).
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

import numpy as np

from .association import frame_groups
from .local_sam import LocalSAM
from .members import clusters, project, split_cluster

# A cluster whose landmarks span more than this times the linkage radius is a chain, not
# a cluster of close members: it keeps its associations (see :func:`reassociate`).
MAX_EXTENT = 2.0


@dataclass
class DetectionLog:
    """Every step's detections and their associations, as the local graph holds them.

    Rows ``(step, z (m, 2) [bearing rad, range m], ids (m,) local ids, -1 = not used,
    range std m: scalar or (m,))``; ``ids`` are updated in place by :func:`reassociate`.
    Indices into ``z`` are those of the step's measurements (``StepReport.associations``).
    ``frames``: per row, (m,) the sensor frame of each detection (0..F-1).
    """

    rows: list[tuple[int, np.ndarray, np.ndarray, float | np.ndarray]] = field(
        default_factory=list)
    frames: list[np.ndarray] = field(default_factory=list)

    def record(self, step: int, z: np.ndarray, ids: np.ndarray,
               sigma_range: float | np.ndarray, frames: np.ndarray | None = None) -> None:
        ids = np.asarray(ids, np.int64).reshape(-1)
        if ids.size:
            self.rows.append((int(step), np.asarray(z, float).reshape(-1, 2).copy(), ids.copy(),
                              sigma_range))
            self.frames.append(frame_groups(frames, ids.shape[0]))


@dataclass(frozen=True)
class Reassociation:
    """What one re-association did: ``relabels`` (r, 3) int64 ``[step, index, new id]``
    for every detection whose id changed, and the landmarks before and after."""

    relabels: np.ndarray
    landmarks_before: int
    landmarks_after: int


def last_relabels(rows: np.ndarray) -> np.ndarray:
    """Relabel rows ``[step, index, new id]`` with only the last row of each (step, index),
    in their first order: what several re-associations in a row did, as one."""
    last: dict[tuple[int, int], int] = {}
    for st, i, new in rows.tolist():
        last[(st, i)] = new
    return np.array([(st, i, new) for (st, i), new in last.items()], np.int64).reshape(-1, 3)


def _keep_old_ids(member: np.ndarray, old: np.ndarray, k: int) -> dict[int, int]:
    """Member -> old id, greedy by how many of the member's detections had that id (ties
    to the lower member, then the lower id); members left over are absent."""
    pairs: dict[tuple[int, int], int] = defaultdict(int)
    for j, o in zip(member.tolist(), old.tolist(), strict=True):
        pairs[(j, o)] += 1
    out: dict[int, int] = {}
    taken: set[int] = set()
    for (j, o), _ in sorted(pairs.items(), key=lambda kv: (-kv[1], kv[0])):
        if j >= 0 and o >= 0 and j not in out and o not in taken and len(out) < k:
            out[j] = o
            taken.add(o)
    return out


def reassociate(
    sam: LocalSAM, log: DetectionLog, sigma_bearing: float, radius: float,
    iterations: int = 10, min_detections: int = 1, grace: int = 0, now: int | None = None,
    join_gate: float | None = None, more: int = 0, confidence: float | None = None,
    max_range: float | None = None,
) -> Reassociation:
    """Associate every detection of ``log`` again and rebuild ``sam`` (module docstring).

    ``sigma_bearing`` rad: the bearing std; range stds come from the log. ``radius`` m:
    the clusters' linkage distance (``agent.reassociate_radius``). ``iterations``: the
    rebuild's Levenberg-Marquardt iterations. ``min_detections``: a member given fewer
    detections is dropped, its detections discarded (id -1; ``agent.
    reassociate_min_detections``), unless its first detection is within ``grace`` steps
    of ``now`` (the current step; default the newest logged one): it has had no time to
    be seen again. A cluster wider than ``MAX_EXTENT`` x ``radius`` (single linkage
    chains landmarks that are never seen together, so the most seen at once would merge
    distinct ones) keeps its associations. ``join_gate`` (chi2, 2 dof; None = committed
    detections only): discarded detections (id -1) within it of the nearest landmark,
    under their own point covariance, join that landmark's cluster (``max_range`` m: none
    farther, as the online association); ``more`` / ``confidence``: the member count and
    the leaving out of ambiguous detections of :func:`robot_agent.members.split_cluster`.
    ``log``'s ids are updated in place.
    """
    lids = sam.landmark_ids
    before = int(lids.shape[0])
    xy = sam.landmark_xy()
    row_of = {lid: i for i, lid in enumerate(lids.tolist())}
    group = dict(zip(lids.tolist(), clusters(xy, radius).tolist(), strict=True))
    # Every committed detection (and with join_gate the discarded ones that join): (row,
    # index, point, covariance, step, old id or -1, frame), by cluster.
    by_group: dict[int, list[tuple]] = defaultdict(list)
    joining = join_gate is not None and lids.size > 0
    reach = np.inf if max_range is None else max_range  # m; none farther joins
    for ri, (k, z, ids, sr) in enumerate(log.rows):
        fr = log.frames[ri] if ri < len(log.frames) else np.zeros(ids.shape[0], np.int64)
        pose = sam.pose_at(k)
        sel = np.nonzero((ids >= 0) | (joining & (z[:, 1] <= reach)))[0]
        if sel.size == 0:
            continue
        srs = np.broadcast_to(np.asarray(sr, float), ids.shape)[sel]
        p, c = project(np.array([pose.x(), pose.y(), pose.theta()]), z[sel], sigma_bearing, srs)
        for n, i in enumerate(sel.tolist()):
            lid = int(ids[i])
            if lid < 0:
                # A discarded detection joins the cluster of the landmark nearest to its
                # point (Euclidean) when that one is inside the gate under the point's
                # covariance; one whose covariance is singular (range 0) joins none.
                d = xy - p[n]
                near = int(np.argmin((d * d).sum(1)))
                if np.linalg.det(c[n]) > 0 and float(
                        d[near] @ np.linalg.solve(c[n], d[near])) < join_gate:
                    by_group[group[int(lids[near])]].append(
                        (ri, i, p[n], c[n], k, -1, int(fr[i])))
            elif lid in group:
                by_group[group[lid]].append((ri, i, p[n], c[n], k, lid, int(fr[i])))
    newest = max((k for k, *_ in log.rows), default=0) if now is None else int(now)
    fresh = sam.next_landmark_id()
    init: dict[int, np.ndarray] = {}
    relabels: list[tuple[int, int, int]] = []
    for g in sorted(by_group):
        rs = by_group[g]
        pts = xy[[row_of[lid] for lid in sorted({r[5] for r in rs} - {-1})]]
        if pts.shape[0] == 0:
            continue  # (only discarded detections near it: none of its landmarks' own)
        if np.sqrt(((pts[:, None] - pts[None]) ** 2).sum(-1)).max() > MAX_EXTENT * radius:
            for r in rs:
                if r[5] >= 0:
                    init[r[5]] = xy[row_of[r[5]]]
            continue
        steps = np.array([r[4] for r in rs], np.int64)
        # One sighting group per (step, frame): each reports a landmark at most once.
        sighting = np.unique(np.array([(r[4], r[6]) for r in rs], np.int64), axis=0,
                             return_inverse=True)[1].reshape(-1)
        member, mu = split_cluster(np.array([r[2] for r in rs]), np.array([r[3] for r in rs]),
                                   sighting, more=more, confidence=confidence)
        keep = _keep_old_ids(member, np.array([r[5] for r in rs]), mu.shape[0])
        new_id = {}
        got = member >= 0
        support = np.bincount(member[got], minlength=mu.shape[0])
        first = np.full(mu.shape[0], np.iinfo(np.int64).max)
        np.minimum.at(first, member[got], steps[got])
        new_id[-1] = -1
        for j in range(mu.shape[0]):
            # No detection left (all ambiguous), or too few and not new: dropped.
            if support[j] == 0 or (support[j] < min_detections and first[j] <= newest - grace):
                new_id[j] = -1
                continue
            if j in keep:
                new_id[j] = keep[j]
            else:
                new_id[j] = fresh
                fresh += 1
            init[new_id[j]] = mu[j]
        for (ri, i, *_), j in zip(rs, member.tolist(), strict=True):
            step, _, ids, _ = log.rows[ri]
            if int(ids[i]) != new_id[j]:
                ids[i] = new_id[j]
                relabels.append((step, i, new_id[j]))
    sam.rebuild(log.rows, init, sigma_bearing, iterations=iterations)
    rl = np.array(relabels, np.int64).reshape(-1, 3)
    return Reassociation(rl, before, int(sam.landmark_ids.shape[0]))
