"""Robot-to-robot map matching on the MRCLAM replay, checked against truth.

    PYTHONPATH=. python3 bench/mrclam_match_maps.py [DATASET_DIR] [--config mrclam.yaml]
        [--set section.key=value ...] [--every 150] [--snapshots FILE]

Part 1 (costly, ~40 s; cached in ``--snapshots`` when given): every robot runs LocalSAM
with the agent's local association (as bench/mrclam_local_association.py, no comms) and
at every ``--every``-th step its local map (means, marginal covariances, and the truth id
most of each landmark's measurements came from: scoring only) is stored. Part 2: every
ordered pair of robots' maps of a snapshot is matched with ``MatchParams.from_config``
(``--set association.match_...`` to try values) and the match judged against truth:
right pairs (both landmarks labelled with one truth id) / wrong pairs, and whether the
transform is right (B's landmarks moved into A within 0.5 m RMS of where their truth
lies in A's truth fit). Printed: matches accepted, right, wrong, refused.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import pickle
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.mrclam_local_association import clusters  # noqa: E402
from common import config as cfgmod  # noqa: E402
from robot_agent.association import MatchParams, match_maps  # noqa: E402
from robot_agent.local_sam import LocalSAM  # noqa: E402
from robot_agent.relocalize import LocalAssociator  # noqa: E402
from world_server.replay import ReplayWorld  # noqa: E402
from world_server.scoring import rigid_fit  # noqa: E402

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"


def snapshots(cfg, data: Path, every: int) -> tuple[np.ndarray, list[dict]]:
    world = ReplayWorld(cfg, data)
    truth_xy = np.asarray(world.scenario.landmarks)
    a, s = cfg.agent, cfg.sensing
    robots = list(range(cfg.robots.count))
    sams = {r: LocalSAM(a.prior_sigma_xy, a.prior_sigma_theta, robust_kernel=a.robust_kernel)
            for r in robots}
    assoc = {r: LocalAssociator.from_config(cfg) for r in robots}
    counts = {r: defaultdict(lambda: defaultdict(int)) for r in robots}
    out = []
    for k in range(cfg.run.steps):
        ws = world.step()
        for r in robots:
            z = ws.measurements[r]
            la = assoc[r].step(sams[r], ws.step, ws.odometry[r], z, s.sigma_bearing, s.sigma_range)
            for t, lid in zip(np.asarray(ws.truth_ids[r]).tolist(), la.ids.tolist(), strict=True):
                if lid >= 0:
                    counts[r][lid][t] += 1
        if (k + 1) % every == 0 or k + 1 == cfg.run.steps:
            snap = {"step": k + 1, "maps": {}}
            for r in robots:
                sam = sams[r]
                ids = sam.landmark_ids
                if ids.shape[0] == 0:
                    continue
                lab = []
                for lid in ids.tolist():
                    c = counts[r].get(lid)
                    lab.append(min(c, key=lambda t: (-c[t], t)) if c else -1)
                cov = np.stack([sam.landmark_covariance(int(i)) for i in ids.tolist()])
                snap["maps"][r] = (sam.landmark_xy(), cov, np.asarray(lab))
            out.append(snap)
    return truth_xy, out


def judge(truth_xy, ma, mb, m) -> tuple[int, int, int, bool, float]:
    """(right pairs, pairs in the right cluster but wrong, wrong pairs, transform right,
    transform error m)."""
    xa, _, la = ma
    xb, _, lb = mb
    cl = clusters(truth_xy)
    right = near = wrong = 0
    for ia, ib in m.pairs.tolist():
        if la[ia] >= 0 and la[ia] == lb[ib]:
            right += 1
        elif la[ia] >= 0 and lb[ib] >= 0 and cl[la[ia]] == cl[lb[ib]]:
            near += 1
        else:
            wrong += 1
    # Truth transform B -> A: A's truth fit and B's truth fit (labelled landmarks).
    sa, sb = la >= 0, lb >= 0
    ra, ta = rigid_fit(xa[sa], truth_xy[la[sa]])  # world <- A: x_w = R x_a + t
    rb, tb = rigid_fit(xb[sb], truth_xy[lb[sb]])
    # Points of B into the world, into A by the truth fits, vs by the match.
    w = xb @ rb.T + tb
    in_a_truth = (w - ta) @ ra
    th, t = m.transform.theta(), np.array([m.transform.x(), m.transform.y()])
    c, s_ = np.cos(th), np.sin(th)
    in_a_match = xb @ np.array([[c, -s_], [s_, c]]).T + t
    err = float(np.sqrt(((in_a_truth - in_a_match) ** 2).sum(1).mean()))
    return right, near, wrong, err < 0.5, err


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", nargs="?", default=str(DEFAULT_DATA))
    ap.add_argument("--config", default="mrclam.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--every", type=int, default=150)
    ap.add_argument("--snapshots", default=None, help="pickle cache of part 1")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args(argv)
    cfg = cfgmod.load(args.config, cfgmod.parse_set(args.set) or None)
    t0 = time.perf_counter()
    cache = Path(args.snapshots) if args.snapshots else None
    if cache is not None and cache.exists():
        truth_xy, snaps = pickle.loads(cache.read_bytes())
    else:
        truth_xy, snaps = snapshots(cfg, Path(args.data), args.every)
        if cache is not None:
            cache.write_bytes(pickle.dumps((truth_xy, snaps)))
    t1 = time.perf_counter()
    p = MatchParams.from_config(cfg.association)
    rng = np.random.default_rng(0)
    tot = defaultdict(int)
    for snap in snaps:
        maps = snap["maps"]
        for ra in sorted(maps):
            for rb in sorted(maps):
                if rb <= ra:
                    continue
                ma, mb = maps[ra], maps[rb]
                shared = len(set(ma[2][ma[2] >= 0].tolist()) & set(mb[2][mb[2] >= 0].tolist()))
                m = match_maps(ma[0], ma[1], mb[0], mb[1], p, rng)
                tot["pairs"] += 1
                if m is None:
                    tot["refused"] += 1
                    if args.verbose:
                        print(f"step {snap['step']} {ra}<-{rb}: refused (shared truths {shared}, "
                              f"sizes {ma[0].shape[0]}/{mb[0].shape[0]})")
                    continue
                right, near, wrong, ok, err = judge(truth_xy, ma, mb, m)
                tot["accepted"] += 1
                tot["right_pairs"] += right
                tot["cluster_pairs"] += near
                tot["wrong_pairs"] += wrong
                tot["transform_ok" if ok else "transform_bad"] += 1
                if args.verbose or not ok:
                    print(f"step {snap['step']} {ra}<-{rb}: {m.inliers} inliers ({right} right, "
                          f"{near} cluster-mates, {wrong} wrong), {m.conflicts} conflicts, "
                          f"rms {m.rms:.3f}, runner-up "
                          f"{m.runner_up}, transform error {err:.2f} m (shared truths {shared})")
    print(dict(tot), f"snapshots {t1 - t0:.1f} s, matching {time.perf_counter() - t1:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
