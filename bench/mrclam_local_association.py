"""Local (per-robot, no comms) unlabeled association on the MRCLAM replay, against truth.

    PYTHONPATH=. python3 bench/mrclam_local_association.py [DATASET_DIR]
        [--config mrclam.yaml] [--set section.key=value ...] [--steps N] [--robots 0,1]

Each robot runs LocalSAM with the agent's local association (exactly as ``Agent.step`` in
``association.mode: unlabeled``: :class:`robot_agent.relocalize.LocalAssociator`) on the
replay's odometry and detections; nothing is exchanged. Printed per robot: landmarks in
the local map, local-map RMSE after a rigid fit to truth (each local landmark labelled
with the truth id most of its measurements came from, as the scorer does), association
precision / recall (pair counting, as the scorer), measurements discarded, time. Truth
ids are used for scoring only. About 20-40 s for the 1890 steps of run 6.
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

from common import config as cfgmod  # noqa: E402
from robot_agent.local_sam import LocalSAM  # noqa: E402
from robot_agent.relocalize import LocalAssociator  # noqa: E402
from world_server.replay import ReplayWorld  # noqa: E402
from world_server.scoring import association_pair_counts, rigid_fit  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"


def pair_scores(log: np.ndarray) -> tuple[float, float]:
    """(precision, recall) by pair counting over (truth, local id) rows (-1 = discarded),
    as the scorer counts them."""
    tp, fp_tp, fn_tp = association_pair_counts(log)
    return (tp / fp_tp if fp_tp else 1.0), (tp / fn_tp if fn_tp else 1.0)


def clusters(xy: np.ndarray, radius: float = 0.5) -> np.ndarray:
    """(n,) cluster index of each landmark: single linkage at ``radius`` m."""
    lab = np.arange(xy.shape[0])
    d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
    for _ in range(xy.shape[0]):
        lab = np.array([lab[d[i] < radius].min() for i in range(xy.shape[0])])
    return np.unique(lab, return_inverse=True)[1]


def run(cfg, data: Path, steps: int, robots: list[int], trace: bool = False) -> list[dict]:
    world = ReplayWorld(cfg, data)
    truth_xy = np.asarray(world.scenario.landmarks)
    cluster_of = clusters(truth_xy)
    a = cfg.agent
    s = cfg.sensing
    sams = {r: LocalSAM(a.prior_sigma_xy, a.prior_sigma_theta, robust_kernel=a.robust_kernel)
            for r in robots}
    assoc = {r: LocalAssociator.from_config(cfg) for r in robots}
    logs: dict[int, list[np.ndarray]] = defaultdict(list)
    times = defaultdict(float)
    for _ in range(steps):
        ws = world.step()
        for r in robots:
            t0 = time.perf_counter()
            z = ws.measurements[r]
            la = assoc[r].step(sams[r], ws.step, ws.odometry[r], z, s.sigma_bearing, s.sigma_range)
            times[r] += time.perf_counter() - t0
            if z.shape[0]:
                logs[r].append(np.column_stack([ws.truth_ids[r], la.ids]))
                if trace:
                    bad = [(int(t), int(i)) for t, i in zip(ws.truth_ids[r], la.ids, strict=True)]
                    print(f"r{r} k{ws.step} {bad} d2={np.round(la.d2, 1).tolist()}")
    out = []
    for r in robots:
        if trace:
            for k, rel in assoc[r].relocalizations:
                print(f"r{r} k{k} relocalized theta {rel.theta:+.3f} t {np.round(rel.t, 2)} "
                      f"cost {rel.cost:.1f} runner-up {rel.runner_up:.1f} lm {rel.landmarks} "
                      f"det {rel.detections} prior {rel.prior:.2f} span {rel.span:.2f}")
        log = np.concatenate(logs[r]) if logs[r] else np.zeros((0, 2), np.int64)
        counts: dict[int, dict[int, int]] = defaultdict(lambda: defaultdict(int))
        for t, lid in log.tolist():
            if lid >= 0:
                counts[lid][t] += 1
        sam = sams[r]
        xy = sam.landmark_xy()
        est_by_truth: dict[int, list[np.ndarray]] = defaultdict(list)
        pts, tru = [], []
        for row, lid in enumerate(sam.landmark_ids.tolist()):
            c = counts.get(lid)
            if not c:
                continue
            t = min(c, key=lambda k: (-c[k], k))
            pts.append(xy[row])
            tru.append(truth_xy[t])
            est_by_truth[t].append(xy[row])
        rmse = float("nan")
        if len(pts) >= 3:
            rot, trans = rigid_fit(np.asarray(pts), np.asarray(tru))
            e = np.asarray(pts) @ rot.T + trans - np.asarray(tru)
            rmse = float(np.sqrt(np.mean((e**2).sum(1))))
            if trace:
                labs = [lid for lid in sam.landmark_ids.tolist() if counts.get(lid)]
                for lid, err in zip(labs, np.sqrt((e**2).sum(1)), strict=True):
                    print(f"r{r} landmark {lid}: error {err:.3f} m, truth counts "
                          f"{dict(sorted(counts[lid].items()))}")
        p, rc = pair_scores(log) if log.size else (1.0, 1.0)
        cl = np.column_stack([cluster_of[log[:, 0]], log[:, 1]]) if log.size else log
        cp = pair_scores(cl)[0] if log.size else 1.0
        out.append(dict(
            robot=r, landmarks=int(sam.landmark_ids.shape[0]), labelled=len(pts),
            truths=len(est_by_truth), rmse=rmse, precision=p, recall=rc, cluster_precision=cp,
            measurements=int(log.shape[0]), discarded=int((log[:, 1] < 0).sum()),
            time_s=times[r], relocalizations=len(assoc[r].relocalizations),
        ))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA))
    ap.add_argument("--config", default="mrclam.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--steps", type=int, default=None)
    ap.add_argument("--robots", default=None, help="comma-separated robot indices")
    ap.add_argument("--trace", action="store_true", help="print every step's associations")
    args = ap.parse_args(argv)
    cfg = cfgmod.load(args.config, cfgmod.parse_set(args.set) or None)
    steps = args.steps if args.steps is not None else cfg.run.steps
    robots = ([int(x) for x in args.robots.split(",")] if args.robots
              else list(range(cfg.robots.count)))
    t0 = time.perf_counter()
    res = run(cfg, Path(args.data), steps, robots, trace=args.trace)
    print("| robot | landmarks | labelled (truths) | local RMSE m | precision | recall "
          "| cluster precision | discarded / meas | relocalized | time s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for d in res:
        print(f"| {d['robot']} | {d['landmarks']} | {d['labelled']} ({d['truths']}) | "
              f"{d['rmse']:.3f} | {d['precision']:.3f} | {d['recall']:.3f} | "
              f"{d['cluster_precision']:.3f} | "
              f"{d['discarded']} / {d['measurements']} | {d['relocalizations']} | "
              f"{d['time_s']:.1f} |")
    rm = np.array([d["rmse"] for d in res])
    print(f"mean local RMSE {np.nanmean(rm):.3f} m, wall {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
