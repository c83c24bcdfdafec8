"""In-run re-association of run 6's cluster members, local maps only, vs truth.

    python bench/mrclam_reassociate.py [DATASET_DIR] [--every N] [--config mrclam.yaml]
        [--robots 0,1] [--set SECTION.KEY=VALUE ...]

Each robot runs the unlabeled local SAM of ``Agent.step`` (``LocalAssociator``, no comms)
over the replay, as ``bench/mrclam_local_association.py``. Every ``--every`` steps its
committed detections are associated again, cluster by cluster, and the local graph is
rebuilt with the new associations:

1. the current landmarks are grouped into clusters (single linkage at 0.6 m, own frame);
2. each cluster's detections are projected from the current smoothed poses and split by
   a Gaussian mixture (``robot_agent.members.split_cluster``: EM, the best of 8 k-means++
   seedings) with k = the most detections of the cluster in one step (one detection per
   landmark and step: a lower bound on the members, no truth needed); each detection goes
   to its most responsible member, one member per detection within a step (greedy);
3. the graph (prior, odometry, bearing-range factors with the new landmark ids, the same
   robust noise) is solved in batch (``LocalSAM.rebuild``: Levenberg-Marquardt, from the
   current poses and the member means) and handed to a fresh ISAM2; the robot goes on.

Only what the agent could do: truth is used for scoring only (each landmark labelled with
its detections' majority truth, rigid fit, as the scorer). Printed per robot: local RMSE
with and without re-association, landmarks. The agents do the same in the run with
``agent.reassociate_every`` (``robot_agent/reassociate.py``, which this bench calls);
here it runs on the local maps alone, without comms, to compare settings in 3 minutes
(``--min-detections``, ``--grace``: ``agent.reassociate_min_detections`` and its grace).
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from mrclam_local_association import DEFAULT_DATA  # noqa: E402

from common import config as cfgmod  # noqa: E402
from robot_agent.local_sam import LocalSAM  # noqa: E402
from robot_agent.reassociate import DetectionLog, reassociate  # noqa: E402
from robot_agent.relocalize import LocalAssociator  # noqa: E402
from world_server.replay import ReplayWorld  # noqa: E402
from world_server.scoring import rigid_fit  # noqa: E402


def local_rmse(sam: LocalSAM, log: DetectionLog, truths: list[np.ndarray],
               truth_xy: np.ndarray) -> tuple[float, int]:
    counts: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))
    for (_, _, ids, _), truth in zip(log.rows, truths, strict=True):
        for lid, t in zip(ids.tolist(), truth.tolist(), strict=True):
            if lid >= 0:
                counts[lid][t] += 1
    xy = sam.landmark_xy()
    est, tru = [], []
    for row, lid in enumerate(sam.landmark_ids.tolist()):
        c = counts.get(lid)
        if c:
            est.append(xy[row])
            tru.append(truth_xy[min(c, key=lambda k: (-c[k], k))])
    est_a, tru_a = np.asarray(est), np.asarray(tru)
    rot, t = rigid_fit(est_a, tru_a)
    e = est_a @ rot.T + t - tru_a
    return float(np.sqrt((e**2).sum(1).mean())), len(est)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA))
    ap.add_argument("--config", default="mrclam.yaml")
    ap.add_argument("--every", type=int, default=100, help="steps between re-associations")
    ap.add_argument("--robots", default=None)
    ap.add_argument("--min-detections", type=int, default=1)
    ap.add_argument("--grace", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args(argv)
    cfg = cfgmod.load(args.config, cfgmod.parse_set(args.set))
    robots = ([int(x) for x in args.robots.split(",")] if args.robots
              else list(range(cfg.robots.count)))
    a, s = cfg.agent, cfg.sensing
    out = {}
    for every in (None, args.every):
        world = ReplayWorld(cfg, Path(args.data))
        truth_xy = np.asarray(world.scenario.landmarks)
        sams = {r: LocalSAM(a.prior_sigma_xy, a.prior_sigma_theta, robust_kernel=a.robust_kernel)
                for r in robots}
        assoc = {r: LocalAssociator.from_config(cfg) for r in robots}
        logs = {r: DetectionLog() for r in robots}
        truths: dict[int, list[np.ndarray]] = defaultdict(list)
        t0 = time.perf_counter()
        for _ in range(cfg.run.steps):
            ws = world.step()
            for r in robots:
                z = ws.measurements[r]
                la = assoc[r].step(sams[r], ws.step, ws.odometry[r], z, s.sigma_bearing,
                                   s.sigma_range)
                if np.any(la.ids >= 0):
                    logs[r].record(ws.step, z, la.ids, s.sigma_range)
                    truths[r].append(ws.truth_ids[r])
                if every and ws.step > 0 and ws.step % every == 0 and sams[r].landmark_ids.size:
                    reassociate(sams[r], logs[r], s.sigma_bearing, radius=a.reassociate_radius,
                                min_detections=args.min_detections, grace=args.grace,
                                now=ws.step)
        out[every] = ({r: local_rmse(sams[r], logs[r], truths[r], truth_xy) for r in robots},
                      time.perf_counter() - t0)
    print("| robot | local RMSE, no re-association (landmarks) | every "
          f"{args.every} steps (landmarks) |")
    print("|---|---|---|")
    for r in robots:
        (a0, n0), (a1, n1) = out[None][0][r], out[args.every][0][r]
        print(f"| {r} | {a0:.3f} ({n0}) | {a1:.3f} ({n1}) |")
    m0 = np.mean([out[None][0][r][0] for r in robots])
    m1 = np.mean([out[args.every][0][r][0] for r in robots])
    print(f"mean local RMSE {m0:.3f} -> {m1:.3f} m; wall {out[None][1]:.0f} s / "
          f"{out[args.every][1]:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
