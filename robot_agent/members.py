"""Cluster members from detections: a Gaussian mixture over projected points.

Where landmarks stand closer together than the range noise (MRCLAM run 6: members
0.18-0.36 m apart, range std 0.178 m), which member a single detection saw is ambiguous,
but many detections from different poses tell the members apart once it is known how many
there are. This module holds the pieces, each on plain arrays:

- :func:`project`: detections ``[bearing rad, range m]`` from a pose ``[x, y, theta]`` to
  points (m, frame of the pose) with the covariance of the bearing and range noise;
- :func:`mixture`: EM for a mixture whose member j explains point i with the point's own
  covariance (means free, weights free), the best of several k-means++ seedings drawn from
  a fixed seed (deterministic);
- :func:`members_seen_at_once`: the number of members of a cluster as the most detections
  of it in one step (a sensor that reports each landmark at most once per step makes that
  a lower bound on the members; on run 6 it equals the true count on every robot and
  cluster: docs/decisions.md, "A cluster's member count");
- :func:`split_cluster`: the two together, with one member per detection within a step;
- :func:`clusters`: landmarks grouped by single linkage (which cluster a landmark is in).

Used by the agents' re-association (``robot_agent/reassociate.py``), member pairing between
maps (``robot_agent/cluster_pairs.py``) and the neighborhood's clusters
(``robot_agent/neighborhood.py``); :func:`point_covariances` also by re-localization. Pure
module (numpy, scipy, gtsam).
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from .local_sam import measurement_points


def point_covariances(
    headings: np.ndarray, z: np.ndarray, sigma_bearing: float,
    sigma_range: float | np.ndarray, extra: float = 0.0,
) -> np.ndarray:
    """(m, 2, 2) covariances [m^2] of the points of bearing-range detections ``z`` (m, 2)
    taken at ``headings`` (m,) rad: the bearing std (rad) across the ray, the range std (m;
    one, or one per detection) along it, plus ``extra`` m isotropic (same frame as the
    headings)."""
    phi = headings + z[:, 0]
    c, s = np.cos(phi), np.sin(phi)
    rr = np.asarray(sigma_range, float) ** 2
    bb = (z[:, 1] * sigma_bearing) ** 2
    cov = np.empty((z.shape[0], 2, 2))
    cov[:, 0, 0] = c * c * rr + s * s * bb + extra**2
    cov[:, 1, 1] = s * s * rr + c * c * bb + extra**2
    cov[:, 0, 1] = cov[:, 1, 0] = c * s * (rr - bb)
    return cov


def project(pose: np.ndarray, z: np.ndarray, sb: float, sr: float | np.ndarray):
    """Points (m, 2) [m, frame of the pose] of detections ``z`` (m, 2) [bearing, range]
    from ``pose`` [x, y, theta] (:func:`robot_agent.local_sam.measurement_points`), and
    their covariances (m, 2, 2) (:func:`point_covariances`)."""
    x, y, th = (float(v) for v in pose)
    pts = measurement_points(gtsam.Pose2(x, y, th), z)
    return pts, point_covariances(np.full(z.shape[0], th), z, sb, sr)


def weighted_mean(pts: np.ndarray, info: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Information-weighted mean of points (n, 2) with informations (n, 2, 2), weights w."""
    w = np.ones(pts.shape[0]) if w is None else w
    a = np.einsum("n,nij->ij", w, info) + 1e-9 * np.eye(2)
    return np.linalg.solve(a, np.einsum("n,nij,nj->i", w, info, pts))


def mixture(pts: np.ndarray, cov: np.ndarray, k: int, restarts: int = 8, seed: int = 0):
    """The best (highest likelihood) of ``restarts`` EM runs from k-means++ seeds drawn
    from ``seed``: ``(means (k, 2), responsibilities (n, k), log-likelihood)``. ``pts``
    (n, 2) m, ``cov`` (n, 2, 2) m^2."""
    # A generator of its own, from a fixed seed, not a stream of the run's seed: the split
    # is then a pure function of the detections (the same detections give the same members
    # in every agent, pool and run); the re-association calls it with the default.
    rng = np.random.default_rng(seed)
    runs = []
    for _ in range(restarts if k > 1 else 1):
        seeds = [int(rng.integers(pts.shape[0]))]
        for _ in range(k - 1):
            d = np.min([((pts - pts[i]) ** 2).sum(1) for i in seeds], axis=0)
            seeds.append(int(rng.choice(pts.shape[0], p=d / d.sum())) if d.sum() > 0
                         else int(rng.integers(pts.shape[0])))
        runs.append(_em(pts, cov, pts[seeds].astype(float)))
    return max(runs, key=lambda r: r[2])


def _e_step(pts, info, logdet, mu, pi):
    """Responsibilities (n, k) and the log-likelihood of the mixture at ``mu``, ``pi``."""
    diff = pts[:, None, :] - mu[None]
    ll = (-0.5 * np.einsum("nki,nij,nkj->nk", diff, info, diff)
          - 0.5 * logdet[:, None] - np.log(2 * np.pi) + np.log(pi)[None])
    top = ll.max(1, keepdims=True)
    tot = np.exp(ll - top).sum(1, keepdims=True)
    return np.exp(ll - top) / tot, float((np.log(tot[:, 0]) + top[:, 0]).sum())


def _em(pts: np.ndarray, cov: np.ndarray, mu: np.ndarray, iters: int = 500, tol: float = 1e-8):
    """EM for a mixture whose member j explains point i with the point's own covariance,
    from means ``mu`` (k, 2), until the log-likelihood gains under ``tol`` (relative)."""
    info = np.linalg.inv(cov)
    logdet = np.log(np.linalg.det(cov))
    k = mu.shape[0]
    pi = np.full(k, 1.0 / k)
    resp, ll = _e_step(pts, info, logdet, mu, pi)
    for _ in range(iters):
        for j in range(k):
            mu[j] = weighted_mean(pts, info, resp[:, j])
        pi = resp.sum(0) / pts.shape[0] + 1e-12
        resp, new = _e_step(pts, info, logdet, mu, pi)
        done = abs(new - ll) <= tol * abs(ll)
        ll = new
        if done:
            break
    return mu, resp, ll


def members_seen_at_once(steps: np.ndarray) -> int:
    """The most detections of one sighting among ``steps`` (n,) (the sighting, a step's
    sensor frame, of each detection of a cluster): a lower bound on the cluster's members
    when each landmark is reported at most once per sighting. 0 for no detections."""
    steps = np.asarray(steps).reshape(-1)
    return int(np.unique(steps, return_counts=True)[1].max()) if steps.size else 0


def split_cluster(
    pts: np.ndarray, cov: np.ndarray, steps: np.ndarray, k: int | None = None,
    more: int = 0, confidence: float | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(member (n,), means (k, 2))``: a cluster's detections (points ``pts`` (n, 2) with
    covariances ``cov`` (n, 2, 2), taken in sightings ``steps`` (n,): a step's sensor
    frame) split into ``k`` members (default :func:`members_seen_at_once`, at most n // 3
    so each member has points) by :func:`mixture`. ``more`` > 0: the member count is chosen
    from k .. k + more by the Bayesian information criterion (``-2 ln L + (3k - 1) ln n``:
    two coordinates and a weight per member), since the most seen at once is only a lower
    bound. Each detection goes to its most responsible member, except that the detections
    of one sighting take distinct members (greedy by responsibility); ``confidence``: a
    detection whose member's responsibility is under it is left out (member -1), ambiguous
    between members."""
    steps = np.asarray(steps).reshape(-1)
    n = pts.shape[0]
    if k is None:
        k = members_seen_at_once(steps)
    cap = max(1, n // 3)
    k = max(1, min(int(k), cap))
    best = None
    for kk in range(k, min(k + max(0, int(more)), cap) + 1):
        mu_k, resp_k, ll = mixture(pts, cov, kk)
        bic = -2.0 * ll + (3 * kk - 1) * np.log(max(n, 1))
        if best is None or bic < best[0]:
            best = (bic, mu_k, resp_k)
    _, mu, resp = best
    k = mu.shape[0]
    member = resp.argmax(1)
    for s in np.unique(steps).tolist():
        idx = np.nonzero(steps == s)[0]
        if idx.size < 2:
            continue
        order = sorted(((resp[i, j], int(i), j) for i in idx for j in range(k)), reverse=True)
        done_i: set[int] = set()
        done_j: set[int] = set()
        for _, i, j in order:
            if i in done_i or j in done_j:
                continue
            member[i] = j
            done_i.add(i)
            done_j.add(j)
    if confidence is not None:
        member = np.where(resp[np.arange(n), member] >= confidence, member, -1)
    return member, mu


def clusters(xy: np.ndarray, radius: float) -> np.ndarray:
    """(n,) cluster index of each point of ``xy`` (n, 2) m: single linkage at ``radius``
    m (the connected components of the pairs at most that far apart), numbered in order
    of their lowest point."""
    xy = np.asarray(xy, float).reshape(-1, 2)
    n = xy.shape[0]
    if n == 0:
        return np.zeros(0, np.int64)
    pairs = cKDTree(xy).query_pairs(radius, output_type="ndarray")
    adj = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    _, lab = connected_components(adj, directed=False)
    # Number by first point explicitly (not an implementation detail of scipy's).
    first: dict[int, int] = {}
    for c in lab.tolist():
        first.setdefault(c, len(first))
    return np.array([first[c] for c in lab.tolist()], np.int64)
