"""Compiled (numba) inner loops of map matching: the gate, its refinement, batch scoring.

Map matching (:mod:`robot_agent.association`) verifies a transform hypothesis between two
constellations thousands of times a run. At paper scale the maps hold tens of landmarks,
so in numpy each verification is a few dozen calls of fixed cost on tiny arrays; these
loops do the same arithmetic in one compiled call (docs/decisions.md, "Map matching
compiled"). Nearest neighbours are
by brute force over A: a B landmark whose nearest A landmark is beyond the gate is no
inlier and no conflict whichever A landmark that is, so no search radius is needed.

Frames and units: A and B are each in their own map frame (m); a hypothesis (theta rad,
tx, ty m) maps B into A: ``a ~ R(theta) b + t``. Covariances (k, 2, 2) m^2. B's
covariance enters in double-angle form (``hs``, ``hd``, ``cbq``: see ``_Maps``) so that
``R cov_b R'`` is closed form.

Pure module: numba and numpy only. Compiled once per machine (``cache=True`` keeps the
machine code next to this file's bytecode). Division follows numpy (``error_model="numpy"``:
a singular gate covariance gives inf or NaN, which no gate passes, not an exception).
numba compiles one version per array layout and writability: callers pass arrays through
:func:`robot_agent.kernels.arg` (C-contiguous, writable), the only versions
:func:`warm_up` compiles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def rigid_fit(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> tuple[float, float, float]:
    """Weighted least-squares rigid transform ``a ~ R(theta) b + t`` (2-D Procrustes, no
    reflection): ``a``, ``b`` (k, 2) m, ``w`` (k,) weights; returns (theta, tx, ty)."""
    k = a.shape[0]
    ws = 0.0
    cax = cay = cbx = cby = 0.0
    for i in range(k):
        ws += w[i]
        cax += w[i] * a[i, 0]
        cay += w[i] * a[i, 1]
        cbx += w[i] * b[i, 0]
        cby += w[i] * b[i, 1]
    cax, cay, cbx, cby = cax / ws, cay / ws, cbx / ws, cby / ws
    sxx = sxy = 0.0
    for i in range(k):
        ax, ay = a[i, 0] - cax, a[i, 1] - cay
        bx, by = b[i, 0] - cbx, b[i, 1] - cby
        sxx += w[i] * (bx * ax + by * ay)
        sxy += w[i] * (bx * ay - by * ax)
    theta = math.atan2(sxy, sxx)
    c, s = math.cos(theta), math.sin(theta)
    return theta, cax - (c * cbx - s * cby), cay - (s * cbx + c * cby)


@njit(cache=True, error_model="numpy")
def _gate_one(a, cov_a, hs, hd, cbq, c2, s2, infl, j, x, y):
    """B landmark ``j`` at (x, y) in A's frame: (nearest A row, squared distance m^2,
    Mahalanobis d2 of the pair under ``cov_a + R cov_b R' + infl I``)."""
    n = a.shape[0]
    best, bd = 0, np.inf
    for i in range(n):
        dx, dy = x - a[i, 0], y - a[i, 1]
        d = dx * dx + dy * dy
        if d < bd:
            best, bd = i, d
    ux, uy = x - a[best, 0], y - a[best, 1]
    sxx = hs[j] + hd[j] * c2 - cbq[j] * s2 + cov_a[best, 0, 0] + infl
    syy = hs[j] - hd[j] * c2 + cbq[j] * s2 + cov_a[best, 1, 1] + infl
    sxy = hd[j] * s2 + cbq[j] * c2 + cov_a[best, 0, 1]
    d2 = (syy * ux * ux - 2 * sxy * ux * uy + sxx * uy * uy) / (sxx * syy - sxy * sxy)
    return best, bd, d2


@njit(cache=True, error_model="numpy")
def verify(a, cov_a, b, hs, hd, cbq, theta, tx, ty, inflate, chi2, conflict_radius):
    """Gate every B landmark against its nearest A landmark under (theta, tx, ty).

    One-to-one: an A landmark keeps the B landmark of smallest d2 (the lower B index on a
    tie). ``inflate`` m is added as an isotropic std to the gate covariance. Returns
    (pairs (k, 2) int64 rows (A row, B row) in B order, sum of the inliers' d2, their RMS
    distance m, conflicts: B landmarks not inliers within ``conflict_radius`` m of their
    nearest A landmark)."""
    n, m = a.shape[0], b.shape[0]
    c, s = math.cos(theta), math.sin(theta)
    c2, s2 = c * c - s * s, 2.0 * s * c
    infl = inflate * inflate if inflate > 0 else 0.0
    nn = np.empty(m, dtype=np.int64)
    dist2 = np.empty(m)
    d2 = np.empty(m)
    owner = np.full(n, -1, dtype=np.int64)  # A row -> its best gated B row
    for j in range(m):
        x = c * b[j, 0] - s * b[j, 1] + tx
        y = s * b[j, 0] + c * b[j, 1] + ty
        nn[j], dist2[j], d2[j] = _gate_one(a, cov_a, hs, hd, cbq, c2, s2, infl, j, x, y)
        if d2[j] < chi2:
            o = owner[nn[j]]
            if o < 0 or d2[j] < d2[o]:
                owner[nn[j]] = j
    k = 0
    for j in range(m):
        if d2[j] < chi2 and owner[nn[j]] == j:
            k += 1
    pairs = np.empty((k, 2), dtype=np.int64)
    r2 = conflict_radius * conflict_radius
    d2sum = dsum = 0.0
    conflicts = 0
    k = 0
    for j in range(m):
        if d2[j] < chi2 and owner[nn[j]] == j:
            pairs[k, 0], pairs[k, 1] = nn[j], j
            d2sum += d2[j]
            dsum += dist2[j]
            k += 1
        elif dist2[j] < r2:
            conflicts += 1
    rms = math.sqrt(dsum / k) if k else 0.0
    return pairs, d2sum, rms, conflicts


@njit(cache=True, error_model="numpy")
def refine(a, cov_a, b, cov_b, hs, hd, cbq, theta, tx, ty, pairs, chi2, conflict_radius,
           iterations):
    """Weighted rigid fit on the inliers ``pairs``, regate strictly, repeat until the set is
    stable (at most ``iterations`` fits). Weights ``2 / trace(cov_a + R cov_b R')``.
    Returns (theta, tx, ty, pairs, d2sum, rms, conflicts) as :func:`verify`, or the input
    hypothesis with ``d2sum`` NaN when no fit was made (fewer than 2 pairs, or none asked
    for): the caller keeps its own gate's statistics then."""
    d2sum, rms, conflicts = np.nan, 0.0, 0
    for _ in range(iterations):
        k = pairs.shape[0]
        if k < 2:
            break
        pa = np.empty((k, 2))
        pb = np.empty((k, 2))
        w = np.empty(k)
        for r in range(k):
            i, j = pairs[r, 0], pairs[r, 1]
            pa[r, 0], pa[r, 1] = a[i, 0], a[i, 1]
            pb[r, 0], pb[r, 1] = b[j, 0], b[j, 1]
            tr = cov_a[i, 0, 0] + cov_a[i, 1, 1] + cov_b[j, 0, 0] + cov_b[j, 1, 1]
            w[r] = 2.0 / max(tr, 1e-12)
        theta, tx, ty = rigid_fit(pa, pb, w)
        new, d2sum, rms, conflicts = verify(a, cov_a, b, hs, hd, cbq, theta, tx, ty, 0.0,
                                            chi2, conflict_radius)
        stable = new.shape[0] == k and np.all(new == pairs)
        pairs = new
        if stable:
            break
    return theta, tx, ty, pairs, d2sum, rms, conflicts


@njit(cache=True, error_model="numpy")
def score(a, cov_a, b, hs, hd, cbq, th, t, inflate, chi2):
    """Inlier counts of many hypotheses (h,): per hypothesis the distinct A landmarks that
    some B landmark gates to (its nearest, inflated by ``inflate`` m as in :func:`verify`)."""
    n, m, h = a.shape[0], b.shape[0], th.shape[0]
    out = np.zeros(h, dtype=np.int64)
    if n == 0:
        return out
    infl = inflate * inflate
    seen = np.full(n, -1, dtype=np.int64)  # A row -> the last hypothesis that counted it
    for q in range(h):
        c, s = math.cos(th[q]), math.sin(th[q])
        c2, s2 = c * c - s * s, 2 * s * c
        for j in range(m):
            x = c * b[j, 0] - s * b[j, 1] + t[q, 0]
            y = s * b[j, 0] + c * b[j, 1] + t[q, 1]
            i, _, d2 = _gate_one(a, cov_a, hs, hd, cbq, c2, s2, infl, j, x, y)
            if d2 < chi2 and seen[i] != q:
                seen[i] = q
                out[q] += 1
    return out


@njit(cache=True, error_model="numpy")
def triangle_pairs(sa: np.ndarray, sb: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (ia, ib) of triangles whose sorted sides (t, 3) m agree within ``tol``
    m on all three, ordered by ib, then ia. A's triangles are sorted by their longest side,
    so each B triangle scans only those within ``tol`` of its own."""
    na, nb = sa.shape[0], sb.shape[0]
    order = np.argsort(sa[:, 2], kind="mergesort")
    longest = sa[order, 2]
    cap = 64
    ia = np.empty(cap, dtype=np.int64)
    ib = np.empty(cap, dtype=np.int64)
    k = 0
    for j in range(nb):
        start = k
        r = np.searchsorted(longest, sb[j, 2] - tol)
        while r < na and longest[r] <= sb[j, 2] + tol:
            i = order[r]
            r += 1
            if (abs(sa[i, 2] - sb[j, 2]) <= tol and abs(sa[i, 1] - sb[j, 1]) <= tol
                    and abs(sa[i, 0] - sb[j, 0]) <= tol):
                if k == cap:
                    cap *= 2
                    ia = np.concatenate((ia, np.empty(cap - k, dtype=np.int64)))
                    ib = np.concatenate((ib, np.empty(cap - k, dtype=np.int64)))
                ia[k], ib[k] = i, j
                k += 1
        ia[start:k] = np.sort(ia[start:k])
    return ia[:k], ib[:k]


@njit(cache=True, error_model="numpy")
def triangles(xy: np.ndarray, neighbors: int, min_side: float, max_side: float):
    """Triangles of each landmark (n, 2) m with two of its ``neighbors`` nearest (by
    distance, the lower index first on a tie), each once: vertices (t, 3) ordered by their
    opposite side's length (shortest first, stably) and those sorted side lengths (t, 3) m,
    in the lexicographic order of the triangles' sorted vertex triples; only triangles with
    every side in [``min_side``, ``max_side``]."""
    n = xy.shape[0]
    d = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            dx, dy = xy[i, 0] - xy[j, 0], xy[i, 1] - xy[j, 1]
            d[i, j] = math.sqrt(dx * dx + dy * dy)
    k = min(neighbors, n - 1)
    keys = np.empty(n * (k * (k - 1) // 2), dtype=np.int64)
    q = 0
    for i in range(n):
        near = np.argsort(d[i], kind="mergesort")[1 : k + 1]  # self (distance 0) first
        for u in range(k):
            for w in range(u + 1, k):
                a, b, c = i, near[u], near[w]
                if a > b:
                    a, b = b, a
                if b > c:
                    b, c = c, b
                if a > b:
                    a, b = b, a
                keys[q] = (a * n + b) * n + c
                q += 1
    keys = np.unique(keys[:q])
    verts = np.empty((keys.shape[0], 3), dtype=np.int64)
    sides = np.empty((keys.shape[0], 3))
    t = 0
    for key in keys:
        v = np.array([key // (n * n), (key // n) % n, key % n])
        s = np.array([d[v[1], v[2]], d[v[0], v[2]], d[v[0], v[1]]])  # side opposite each
        rank = np.argsort(s, kind="mergesort")
        if s[rank[0]] >= min_side and s[rank[2]] <= max_side:
            for c in range(3):
                verts[t, c] = v[rank[c]]
                sides[t, c] = s[rank[c]]
            t += 1
    return verts[:t], sides[:t]


def warm_up() -> None:
    """Compile (or load from the cache) every kernel here on tiny inputs, so the first
    match of a run does not stall for the compilation (about 20 s on a cold cache)."""
    a = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    cov = np.tile(np.eye(2) * 0.01, (3, 1, 1))
    h = np.full(3, 0.01)
    z = np.zeros(3)
    pairs, *_ = verify(a, cov, a, h, z, z, 0.0, 0.0, 0.0, 0.0, 9.0, 1.0)
    refine(a, cov, a, cov, h, z, z, 0.0, 0.0, 0.0, pairs, 9.0, 1.0, 1)
    score(a, cov, a, h, z, z, np.zeros(1), np.zeros((1, 2)), 0.0, 9.0)
    rigid_fit(a, a, np.ones(3))
    _, sides = triangles(a, 6, 0.5, 12.0)
    triangle_pairs(sides, sides, 0.1)
