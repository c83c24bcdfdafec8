"""The best local association any per-detection associator can reach on a config.

    python bench/association_bound.py [--config launch_configs/mrclam_like.yaml]
                                      [--seeds 3] [--first 0] [--confidence 0.9]
    python bench/association_bound.py --mrclam PATH   # a real run, against its Vicon truth
    python bench/association_bound.py --set sensing.range=7.1   # any config override

An oracle, not an agent: every detection of every robot is assigned by maximum likelihood
to a true landmark from the robot's *true* pose and the *true* map (chi2 of the innovation
under the sensor noise, one landmark per sensor frame: Hungarian assignment per frame), and
scored by the scorer's pair counting (``world_server.scoring.association_pair_counts``).
An associator that must also estimate the pose and the map does no better. Where landmarks
stand closer together than the range noise (mrclam_like.yaml: members 0.18-0.36 m apart,
range std 0.178 m) this bound is well under 1. The second figure keeps only detections
whose chosen landmark has posterior >= ``--confidence`` against the runner-up (chi2 margin
2 ln(c / (1 - c)), equal priors): the precision a "discard the ambiguous" rule buys and the
recall it costs. Prints one line per seed with the running totals.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common import config  # noqa: E402
from world_server.scoring import association_pair_counts  # noqa: E402
from world_server.world import World  # noqa: E402


def sensor_range_sigma(cfg):
    """The simulated sensor's range std: a number, or a function of the true range."""
    s = cfg.sensing
    if s.sigma_range_per_m is None:
        return s.sigma_range
    return lambda r: np.hypot(s.sigma_range, s.sigma_range_per_m * r)


def oracle_labels(ws, robot: int, landmarks: np.ndarray, sb: float, sr,
                  margin: float) -> np.ndarray:
    """(m, 3) ``[truth, ML landmark, ML landmark or -1 when within margin]`` of one robot's
    detections of one step. ``sr``: the range std (m), or a function of the true range
    giving it (the sensor's, with ``sensing.sigma_range_per_m``)."""
    z, tid = ws.measurements[robot], ws.truth_ids[robot]
    x, y, th = ws.poses[robot]
    d = landmarks - [x, y]
    bearing = np.arctan2(d[:, 1], d[:, 0]) - th
    nb = (z[:, None, 0] - bearing[None] + np.pi) % (2 * np.pi) - np.pi
    true_range = np.hypot(d[:, 0], d[:, 1])
    nr = z[:, None, 1] - true_range[None]
    sr = sr(true_range)[None] if callable(sr) else sr
    c2 = (nb / sb) ** 2 + (nr / sr) ** 2
    frames = ws.frames[robot] if ws.frames is not None else np.zeros(len(z), np.int64)
    lab = np.empty(len(z), np.int64)
    for f in np.unique(frames):
        i = np.nonzero(frames == f)[0]
        rows, cols = linear_sum_assignment(c2[i])
        lab[i[rows]] = cols
    runner = np.sort(c2, axis=1)[:, 1] if c2.shape[1] > 1 else np.full(len(z), np.inf)
    sure = np.where(runner - c2[np.arange(len(z)), lab] >= margin, lab, -1)
    return np.column_stack([tid, lab, sure])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default="launch_configs/mrclam_like.yaml")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--confidence", type=float, default=0.9)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="config override (repeatable)")
    ap.add_argument("--mrclam", type=Path, default=None,
                    help="an MRCLAM run folder: its replay (mrclam.yaml) instead of seeds")
    args = ap.parse_args()
    if args.mrclam is not None:
        from ddfsim.cmd_replay import build_world

        args.config, args.seeds = "launch_configs/mrclam.yaml", 1
    margin = 2.0 * math.log(args.confidence / (1.0 - args.confidence))
    full, sure = np.zeros(3), np.zeros(3)
    for seed in range(args.first, args.first + args.seeds):
        cfg = config.load(args.config, {**config.parse_set(args.set), "run.seed": seed})
        if args.mrclam is not None:
            cfg, world = build_world("mrclam", cfg, args.mrclam)
        else:
            world = World(cfg)
        lms = np.asarray(world.scenario.landmarks, float)
        rows: dict[int, list[np.ndarray]] = {r: [] for r in range(cfg.robots.count)}
        for _ in range(cfg.run.steps):
            ws = world.step()
            for r in range(cfg.robots.count):
                if len(ws.measurements[r]):
                    rows[r].append(oracle_labels(ws, r, lms, cfg.sensing.sigma_bearing,
                                                 sensor_range_sigma(cfg), margin))
        for rr in rows.values():
            if rr:
                a = np.concatenate(rr)
                full += association_pair_counts(a[:, :2])
                sure += association_pair_counts(a[:, [0, 2]])
        print(f"seeds {args.first}-{seed}: every detection P {full[0] / full[1]:.3f} "
              f"R {full[0] / full[2]:.3f}; posterior >= {args.confidence:g} only "
              f"P {sure[0] / sure[1]:.3f} R {sure[0] / sure[2]:.3f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
