"""Run 6's cluster members told apart from perfect poses: a diagnostic, not a bound.

    python bench/mrclam_member_ceiling.py [DATASET_DIR] [--config mrclam.yaml]
        [--poses vicon|smoothed] [--range-sigma-per-m S] [--min-separation M]
        [--min-weight W]

Issue 6's unlabeled target asks the neighborhood maps to reach 2 x the centralized
known-association RMSE. Run 6's 15 landmarks stand in 6 tight clusters whose members are
0.18-0.36 m apart, one to two range-noise sigmas (0.178 m), and every local map the agents
build blends the members of a cluster. This diagnostic takes the trajectory out of the
question: every detection is projected from the robot's *Vicon* pose at its step (truth:
a scoring-side diagnostic; no agent ever sees it), and each robot's landmarks are
estimated from its own detections alone (the information-weighted mean of the projected
points, each with the covariance of its bearing and range noise: no smoothing, no other
robot) under these association rules:

- ``barcodes``: the dataset's ids (what this estimator reaches when association is right);
- ``nearest surveyed``: the nearest surveyed landmark by chi2 under the measurement noise.
  It knows the true map as well as the pose, so it is biased toward truth (it can beat the
  barcodes): an upper reference, not a rule an agent could run;
- ``mixture, k by BIC``: the detections of each true *cluster* (cluster-level association
  given: the agents reach 0.99 there) split by a Gaussian mixture over the points (EM, the
  best of 8 k-means++ seedings from a fixed seed, to convergence), the number of members
  chosen by BIC (1-4); each member labelled with its detections' majority truth;
- ``mixture, true k``: the same, told the number of members that hold at least 5 % of the
  cluster's detections;
- ``mixture, k seen at once``: the same with k the most detections of the cluster in one
  step (run 6 delivers one detection per landmark and step, so that is a lower bound on
  the members, and it needs no truth).

``--poses smoothed`` projects from the agents' own trajectories instead: each robot runs
the unlabeled local SAM of ``Agent.step`` (``LocalAssociator``, no comms) over the replay,
and every detection it committed (not those it discarded, e.g. while lost) is projected
from the final smoothed estimate of its step's pose (own frame: the nearest-surveyed rule,
which needs the world frame, is left out). That is a
one-shot re-association of the whole run at its end.

Every rule sees the same points: those farther than 1 m from their cluster's median point
(the 0.1 % gross outliers, range off by ~3 m) are left out under every rule. Printed per robot:
landmark RMSE after a rigid fit to truth (as the scorer) and the estimated landmarks; for
the mixtures also the share of points whose member's label is their truth (it rises with
over-splitting, so read it beside the member count). ``--range-sigma-per-m``: range std
this times the range (at least 0.05 m) instead of sensing.sigma_range; ``--min-separation``
/ ``--min-weight``: BIC may not choose a k whose members come closer than M metres or hold
under a share W of the points. About 30 s (Vicon), 70 s (smoothed).

It is not a ceiling on what the agents can do: the mixture models one Gaussian per member
with the configured noise, which the real range errors (growing with range, quantized)
do not follow, and it uses one robot's detections without smoothing; on robots 2-4 the
agents' own local maps (bench/mrclam_local_association.py) are already better than its
BIC row.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mrclam_local_association import DEFAULT_DATA, clusters  # noqa: E402

from common import config as cfgmod  # noqa: E402
from robot_agent.local_sam import LocalSAM  # noqa: E402
from robot_agent.members import mixture, project, weighted_mean  # noqa: E402
from robot_agent.relocalize import LocalAssociator  # noqa: E402
from world_server.replay import ReplayWorld  # noqa: E402
from world_server.scoring import rigid_fit  # noqa: E402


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
    ap.add_argument("--range-sigma-per-m", type=float, default=None)
    ap.add_argument("--min-separation", type=float, default=0.0, help="m")
    ap.add_argument("--min-weight", type=float, default=0.0, help="share of the points")
    ap.add_argument("--poses", choices=["vicon", "smoothed"], default="vicon",
                    help="project from the Vicon poses or the agents' smoothed local ones")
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
    stp: dict[int, list] = defaultdict(list)
    sams, assoc, raw = {}, {}, defaultdict(list)
    if args.poses == "smoothed":
        a = cfg.agent
        sams = {r: LocalSAM(a.prior_sigma_xy, a.prior_sigma_theta, robust_kernel=a.robust_kernel)
                for r in robots}
        assoc = {r: LocalAssociator.from_config(cfg) for r in robots}
    for _ in range(cfg.run.steps):
        ws = world.step()
        for r in robots:
            z = ws.measurements[r]
            t = ws.truth_ids[r]
            if sams:  # the agents' unlabeled local SAM, exactly as Agent.step runs it
                used = assoc[r].step(sams[r], ws.step, ws.odometry[r], z, sb, sr).ids >= 0
                z, t = z[used], t[used]  # only what the agent committed (not while lost)
            if z.shape[0]:
                raw[r].append((ws.step, z, ws.poses[r]))
                tru[r].append(t)
                stp[r].append(np.full(z.shape[0], ws.step))
    for r in robots:  # project from Vicon, or from the final smoothed local trajectory
        for k, z, vicon in raw[r]:
            pose = vicon
            if sams:
                q = sams[r].pose_at(k)
                pose = np.array([q.x(), q.y(), q.theta()])
            rs = (sr if args.range_sigma_per_m is None
                  else np.maximum(0.05, args.range_sigma_per_m * z[:, 1]))
            p, c = project(pose, z, sb, rs)
            pts[r].append(p)
            covs[r].append(c)
    print("| robot | points | barcodes: RMSE m | nearest surveyed: RMSE m | mixture, k by BIC: "
          "RMSE m (members; labels right) | mixture, true k: RMSE m (members; labels right) "
          "| mixture, k seen at once: RMSE m (members; labels right) |")
    print("|---|---|---|---|---|---|---|")
    means = defaultdict(list)
    for r in robots:
        p, c, t = np.concatenate(pts[r]), np.concatenate(covs[r]), np.concatenate(tru[r])
        k_of = np.concatenate(stp[r])
        # The same points for every rule: gross outliers (farther than 1 m from their
        # cluster's median point) would each seed a member or drag a mean.
        keep = np.zeros(t.shape[0], dtype=bool)
        for g in set(cluster_of[t].tolist()):
            sel = cluster_of[t] == g
            keep[sel] = np.hypot(*(p[sel] - np.median(p[sel], axis=0)).T) < 1.0
        p, c, t, k_of = p[keep], c[keep], t[keep], k_of[keep]
        info = np.linalg.inv(c)
        ids = sorted(set(t.tolist()))
        exact = score([weighted_mean(p[t == i], info[t == i]) for i in ids], ids, truth_xy)
        row = [f"{exact:.3f}", "-"]
        means["barcodes"].append(exact)
        if not sams:  # the surveyed map is in the world frame, as the Vicon poses
            diff = p[:, None, :] - truth_xy[None]
            near = np.einsum("nki,nij,nkj->nk", diff, info, diff).argmin(1)
            got = sorted(set(near.tolist()))
            nearest = score([weighted_mean(p[near == i], info[near == i]) for i in got], got,
                            truth_xy)
            row[1] = f"{nearest:.3f}"
            means["nearest surveyed"].append(nearest)
        for rule in ("k by BIC", "true k", "k seen at once"):
            xy, lab, right = [], [], 0
            for g in sorted(set(cluster_of[t].tolist())):
                sel = cluster_of[t] == g
                pg, cg, tg, kg = p[sel], c[sel], t[sel], k_of[sel]
                _, cnt = np.unique(tg, return_counts=True)
                if rule == "true k":
                    ks = [max(1, int((cnt >= 0.05 * tg.shape[0]).sum()))]
                elif rule == "k seen at once":
                    # One detection per landmark and step: the most detections of the
                    # cluster in one step is a lower bound on its members (no truth used).
                    ks = [int(np.unique(kg, return_counts=True)[1].max())]
                else:
                    ks = [k for k in range(1, 5) if k == 1 or pg.shape[0] >= 3 * k]
                best = None
                for k in ks:
                    mu, resp, ll = mixture(pg, cg, k)
                    if rule == "k by BIC" and k > 1:
                        sep = np.where(np.eye(k, dtype=bool), np.inf,
                                       np.sqrt(((mu[:, None] - mu[None]) ** 2).sum(-1)))
                        if (sep.min() < args.min_separation
                                or resp.sum(0).min() < args.min_weight * pg.shape[0]):
                            continue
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
            row.append(f"{rm:.3f} ({len(xy)}; {right / t.shape[0]:.3f})")
        print(f"| {r} | {t.shape[0]} | " + " | ".join(row) + " |")
    print("mean RMSE m: " + ", ".join(f"{k} {np.mean(v):.3f}" for k, v in means.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
