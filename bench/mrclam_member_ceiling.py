"""How well can run 6's cluster members be told apart at all? Ceilings with perfect poses.

    python bench/mrclam_member_ceiling.py [DATASET_DIR] [--config mrclam.yaml]

Issue 6's unlabeled target asks the neighborhood maps to reach 2 x the centralized
known-association RMSE. Run 6's 15 landmarks stand in 6 tight clusters whose members are
closer (0.18-0.36 m) than the range noise (0.178 m), and every local map the agents build
blends the members of a cluster. This diagnostic takes the agents out of the question:
every detection is projected from the robot's *Vicon* pose at its step (truth: a
scoring-side diagnostic; no agent ever sees it), and each robot's landmarks are estimated
from its own detections (the information-weighted mean of the projected points, each with
the covariance of its bearing and range noise) under four association rules:

- ``true ids``: the dataset's barcodes (the floor of this estimator);
- ``nearest surveyed``: the nearest surveyed landmark by chi2 under the measurement noise
  (association knowing both the pose and the map);
- ``mixture, k by BIC``: the detections of each true *cluster* (cluster-level association
  given: the agents reach 0.99 there) split by a Gaussian mixture over the points, EM (best of 8
  farthest-point seedings), the number of members chosen by BIC (1-4); each member labelled
  with its detections' majority truth for scoring (points farther than 1 m from the
  cluster's median point, the gross outliers, left out);
- ``mixture, true k``: the same with the true number of members that hold at least 5 % of
  the cluster's detections.

(Also tried: refusing a k whose members come closer than 0.15 m or hold under 5 % of the
points: mean RMSE 0.187 m against 0.213 m for plain BIC; still 17-20 members for 15.)

Printed per robot: landmark RMSE after a rigid fit to truth (as the scorer), the
per-detection precision of the rule (its detection's landmark has its truth), estimated
landmarks. About 30 s.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mrclam_local_association import DEFAULT_DATA, clusters  # noqa: E402

from common import config as cfgmod  # noqa: E402
from world_server.replay import ReplayWorld  # noqa: E402
from world_server.scoring import rigid_fit  # noqa: E402


def project(pose: np.ndarray, z: np.ndarray, sb: float, sr: float):
    """Points (m, 2) [m, world] of detections ``z`` (m, 2) [bearing, range] from ``pose``
    [x, y, theta], and their covariances (m, 2, 2) from the bearing / range stds."""
    x, y, th = pose
    ang = th + z[:, 0]
    c, s = np.cos(ang), np.sin(ang)
    pts = np.column_stack([x + z[:, 1] * c, y + z[:, 1] * s])
    jac = np.empty((z.shape[0], 2, 2))
    jac[:, 0, 0], jac[:, 0, 1] = -z[:, 1] * s, c
    jac[:, 1, 0], jac[:, 1, 1] = z[:, 1] * c, s
    cov = jac @ np.diag([sb**2, sr**2]) @ jac.transpose(0, 2, 1)
    return pts, cov


def weighted_mean(pts: np.ndarray, info: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Information-weighted mean of points (n, 2) with informations (n, 2, 2), weights w."""
    w = np.ones(pts.shape[0]) if w is None else w
    a = np.einsum("n,nij->ij", w, info) + 1e-9 * np.eye(2)
    return np.linalg.solve(a, np.einsum("n,nij,nj->i", w, info, pts))


def mixture(pts: np.ndarray, cov: np.ndarray, k: int, restarts: int = 8):
    """The best (highest likelihood) of ``restarts`` EM runs from farthest-point seeds
    begun at evenly spaced points: ``(means (k, 2), responsibilities (n, k), log-lik)``."""
    starts = np.linspace(0, pts.shape[0] - 1, restarts if k > 1 else 1).astype(int)
    return max((_em(pts, cov, k, int(s)) for s in starts), key=lambda r: r[2])


def _em(pts: np.ndarray, cov: np.ndarray, k: int, first: int, iters: int = 60):
    """EM for a k-member Gaussian mixture whose member j explains point i with the point's
    own covariance: ``(means (k, 2), responsibilities (n, k), log-likelihood)``."""
    info = np.linalg.inv(cov)
    mu = [pts[first]]
    for _ in range(k - 1):  # farthest-point seeds (deterministic)
        d = np.min([((pts - m) ** 2).sum(1) for m in mu], axis=0)
        mu.append(pts[int(np.argmax(d))])
    mu_a = np.array(mu, dtype=float)
    pi = np.full(k, 1.0 / k)
    logdet = np.log(np.linalg.det(cov))
    for _ in range(iters):
        diff = pts[:, None, :] - mu_a[None]
        ll = (-0.5 * np.einsum("nki,nij,nkj->nk", diff, info, diff)
              - 0.5 * logdet[:, None] - np.log(2 * np.pi) + np.log(pi)[None])
        top = ll.max(1, keepdims=True)
        tot = np.exp(ll - top).sum(1, keepdims=True)
        resp = np.exp(ll - top) / tot
        for j in range(k):
            mu_a[j] = weighted_mean(pts, info, resp[:, j])
        pi = resp.sum(0) / pts.shape[0] + 1e-12
    return mu_a, resp, float((np.log(tot[:, 0]) + top[:, 0]).sum())


def score(xy: list, labels: list, truth_xy: np.ndarray) -> float:
    """Landmark RMSE [m] after a rigid fit to truth (as the scorer)."""
    est, tru = np.asarray(xy), truth_xy[np.asarray(labels)]
    rot, t = rigid_fit(est, tru)
    e = est @ rot.T + t - tru
    return float(np.sqrt((e**2).sum(1).mean()))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA))
    ap.add_argument("--config", default="mrclam.yaml")
    args = ap.parse_args(argv)
    cfg = cfgmod.load(args.config)
    world = ReplayWorld(cfg, Path(args.data))
    truth_xy = np.asarray(world.scenario.landmarks)
    cluster_of = clusters(truth_xy)
    sb, sr = cfg.sensing.sigma_bearing, cfg.sensing.sigma_range
    robots = range(cfg.robots.count)
    pts: dict[int, list] = defaultdict(list)
    covs: dict[int, list] = defaultdict(list)
    tru: dict[int, list] = defaultdict(list)
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in robots:
            z = ws.measurements[r]
            if z.shape[0]:
                p, c = project(ws.poses[r], z, sb, sr)
                pts[r].append(p)
                covs[r].append(c)
                tru[r].append(ws.truth_ids[r])
    print("| robot | detections | true ids RMSE m | nearest surveyed: precision, RMSE m "
          "| mixture, k by BIC: precision, RMSE m (landmarks) | mixture, true k: precision, "
          "RMSE m (landmarks) |")
    print("|---|---|---|---|---|---|")
    means = defaultdict(list)
    for r in robots:
        p, c, t = np.concatenate(pts[r]), np.concatenate(covs[r]), np.concatenate(tru[r])
        info = np.linalg.inv(c)
        ids = sorted(set(t.tolist()))
        exact = score([weighted_mean(p[t == i], info[t == i]) for i in ids], ids, truth_xy)
        # Nearest surveyed landmark, chi2 with each point's covariance.
        diff = p[:, None, :] - truth_xy[None]
        near = np.einsum("nki,nij,nkj->nk", diff, info, diff).argmin(1)
        got = sorted(set(near.tolist()))
        nearest = score([weighted_mean(p[near == i], info[near == i]) for i in got], got,
                        truth_xy)
        row = [f"{(near == t).mean():.3f}, {nearest:.3f}"]
        means["exact"].append(exact)
        means["nearest"].append(nearest)
        for rule in ("bic", "true_k"):
            xy, lab, right = [], [], 0
            for g in sorted(set(cluster_of[t].tolist())):
                sel = cluster_of[t] == g
                # Gross outliers (0.1 %, range off by ~3 m) would each seed a member: the
                # points farther than 1 m from the cluster's median point are left out.
                sel &= np.hypot(*(p - np.median(p[sel], axis=0)).T) < 1.0
                pg, cg, tg = p[sel], c[sel], t[sel]
                vals, cnt = np.unique(tg, return_counts=True)
                if rule == "true_k":
                    ks = [max(1, int((cnt >= 0.05 * tg.shape[0]).sum()))]
                else:
                    ks = [k for k in range(1, 5) if k == 1 or pg.shape[0] >= 3 * k]
                best = None
                for k in ks:
                    mu, resp, ll = mixture(pg, cg, k)
                    bic = -2.0 * ll + (3 * k - 1) * np.log(pg.shape[0])
                    if best is None or bic < best[0]:
                        best = (bic, mu, resp)
                assert best is not None
                hard = best[2].argmax(1)
                for j in range(best[1].shape[0]):
                    tj = tg[hard == j]
                    if tj.shape[0] == 0:
                        continue
                    v, n = np.unique(tj, return_counts=True)
                    xy.append(best[1][j])
                    lab.append(int(v[np.argmax(n)]))
                    right += int(n.max())
            rm = score(xy, lab, truth_xy)
            means[rule].append(rm)
            row.append(f"{right / t.shape[0]:.3f}, {rm:.3f} ({len(xy)})")
        print(f"| {r} | {t.shape[0]} | {exact:.3f} | " + " | ".join(row) + " |")
    print("mean RMSE m: " + ", ".join(f"{k} {np.mean(v):.3f}" for k, v in means.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
