"""Member correspondences between two maps of clustered landmarks, given their frames.

Where landmarks stand in tight clusters (MRCLAM run 6: 2-3 members 0.18-0.36 m apart), a
map-matching transform finds which cluster is which reliably, but gating each landmark
against its nearest neighbour under that transform pairs the wrong members: each map is
off by about 0.1 m, mostly as a smooth distortion that moves a whole cluster together. On
run 6's re-associated maps (``agent.reassociate_every: 100``) 24 of 69 gated pairs are
wrong. Inside one cluster the members' *relative* positions are much better (0.01-0.07 m)
than their absolute ones, so this module pairs members cluster by cluster with a free
translation per cluster:

1. both maps (B moved into A's frame) are clustered by single linkage at ``radius``;
2. clusters are paired by their centroids (optimal assignment, within ``radius``);
3. in each cluster pair, every one-to-one assignment of the members of the smaller side
   to the larger is scored by the RMS of its residuals after removing their mean (the
   cluster's own offset); the best is taken if its RMS is at most ``tolerance`` and the
   next best is clearly worse (``AMBIGUITY_RATIO`` x its RMS + ``AMBIGUITY_SLACK``), else the
   cluster gives no pairs (precision first: a wrong pair pulls two landmarks together in
   every neighborhood, a missing one leaves a duplicate);
4. clusters of one landmark on both sides keep the gated pair, if the gate gave one; one
   landmark against several gives no pair (with a free offset one point fits any member).

On those same maps it gave 39 pairs, all right. Pure module (numpy, scipy).
"""

from __future__ import annotations

import itertools

import numpy as np

from .members import clusters

# The best member assignment of a cluster is taken only when the next best has an RMS
# above this ratio times the best's plus the slack (m): two members 0.2 m apart swapped
# give about 0.2 m, a right assignment on run 6's maps 0.003-0.14 m.
AMBIGUITY_RATIO = 2.0
AMBIGUITY_SLACK = 0.02  # m
MAX_MEMBERS = 6  # a "cluster" larger than this is not a cluster: its pairs are the gated ones


def _best_assignment(a: np.ndarray, b: np.ndarray) -> list[tuple[float, tuple, tuple]]:
    """Every one-to-one assignment of min(len(a), len(b)) members, as (RMS m after
    removing the mean residual, rows of a, rows of b), best first."""
    n = min(a.shape[0], b.shape[0])
    out = []
    for sa in itertools.combinations(range(a.shape[0]), n):
        for sb in itertools.permutations(range(b.shape[0]), n):
            e = a[list(sa)] - b[list(sb)]
            e = e - e.mean(0)
            out.append((float(np.sqrt((e * e).sum(1).mean())), sa, sb))
    out.sort(key=lambda x: x[0])
    return out


def cluster_pairs(
    a: np.ndarray,
    b_in_a: np.ndarray,
    gated: np.ndarray,
    radius: float,
    tolerance: float,
) -> np.ndarray:
    """(c, 2) int64 ``[row in a, row in b]`` member correspondences (module docstring).

    ``a`` (n, 2), ``b_in_a`` (m, 2) m: the two maps' landmarks, B already moved into A's
    frame by the match's transform. ``gated`` (g, 2): the match's own gated pairs (kept
    for clusters of one landmark on both sides, and for oversized clusters). ``radius``
    m: the linkage distance of clusters and the centroid gate; ``tolerance`` m: the
    largest residual RMS of an accepted member assignment.
    """
    a = np.asarray(a, float).reshape(-1, 2)
    b = np.asarray(b_in_a, float).reshape(-1, 2)
    gated = np.asarray(gated, np.int64).reshape(-1, 2)
    if a.shape[0] == 0 or b.shape[0] == 0:
        return np.zeros((0, 2), np.int64)
    ga, gb = clusters(a, radius), clusters(b, radius)
    ca = np.array([a[ga == g].mean(0) for g in range(int(ga.max()) + 1)])
    cb = np.array([b[gb == g].mean(0) for g in range(int(gb.max()) + 1)])
    dc = np.sqrt(((ca[:, None] - cb[None]) ** 2).sum(-1))
    far = 1e6
    # Imported here: scipy.optimize is 0.2-0.4 s of CPU to import, paid by every agent
    # process at start-up, and most runs never pair members.
    from scipy.optimize import linear_sum_assignment

    x, y = linear_sum_assignment(np.where(dc < radius, dc, far))
    gated_of = {int(i): int(j) for i, j in gated.tolist()}
    pairs: list[tuple[int, int]] = []
    for i, j in zip(x.tolist(), y.tolist(), strict=True):
        if dc[i, j] >= radius:
            continue
        rows_a = np.nonzero(ga == i)[0]
        rows_b = np.nonzero(gb == j)[0]
        if (rows_a.size == 1 and rows_b.size == 1) or max(rows_a.size, rows_b.size) > MAX_MEMBERS:
            set_b = set(rows_b.tolist())
            pairs += [(ra, gated_of[ra]) for ra in rows_a.tolist()
                      if gated_of.get(ra) in set_b]
            continue
        ranked = _best_assignment(a[rows_a], b[rows_b])
        rms, sa, sb = ranked[0]
        second = ranked[1][0] if len(ranked) > 1 else np.inf
        if rms <= tolerance and second > AMBIGUITY_RATIO * rms + AMBIGUITY_SLACK:
            pairs += [(int(rows_a[p]), int(rows_b[q])) for p, q in zip(sa, sb, strict=True)]
    return np.array(sorted(pairs), np.int64).reshape(-1, 2)
