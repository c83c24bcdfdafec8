"""Local SAM against plain gtsam ISAM2 on Victoria Park, stepped side by side in one process.

    python bench/bench_local_sam.py [--data ../shared/data/victoria_park/victoria_park.txt]
                                    [--steps N] [--params default|every-step] [--block 1000]

Victoria Park (6,969 poses, 151 landmarks, 3,640 sightings, known association; a dataset
nobody here made) goes through :class:`robot_agent.local_sam.LocalSAM` and through a plain
``gtsam.ISAM2`` loop building the same factors (prior, BetweenFactorPose2 with the file's
per-axis odometry sigmas, BearingRangeFactor2D with ``load2D``'s sighting noise), the same
keys and the same initial values (the newest pose estimate composed with odometry; a
landmark at its first sighting). Each step both take one update, LocalSAM first, then plain
ISAM2; each is timed alone (CPU, ``time.process_time``), so the machine's drift hits both.

``--params``: ``default`` gtsam's ISAM2Params (relinearize threshold 0.1, every 10th
update), the parameters LocalSAM uses; ``every-step`` threshold 0.05 at every update.

Prints per block of ``--block`` steps and cumulatively: the CPU of each and their ratio
(LocalSAM / plain), then the largest landmark difference between the two (the same graph
and parameters: 0 when LocalSAM adds nothing), and both against a full solve of the same
graph (``calculateBestEstimate``: back-substitution of every variable, no wildfire
threshold) and against batch Levenberg-Marquardt of the whole graph.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import os
import sys
import time
from pathlib import Path

import gtsam
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from robot_agent.local_sam import (  # noqa: E402
    LocalSAM,
    landmark_key,
    measurement_points,
    odometry_pose,
    pose_key,
)
from world_server.victoria_park import load_victoria_park  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared/data/victoria_park/victoria_park.txt"
PRIOR = (1e-3, 1e-3)  # m, rad; the first pose's prior (both loops)


def params(kind: str) -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    if kind == "every-step":
        p.setRelinearizeThreshold(0.05)
        p.relinearizeSkip = 1
    return p


class PlainISAM2:
    """The plain gtsam loop: the same factors, keys and initial values as LocalSAM."""

    def __init__(self, p: gtsam.ISAM2Params, sigma_bearing: float, sigma_range: float) -> None:
        self.isam = gtsam.ISAM2(p)
        self.meas = gtsam.noiseModel.Diagonal.Sigmas(np.array([sigma_bearing, sigma_range]))
        self.prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([PRIOR[0], PRIOR[0], PRIOR[1]]))
        self.seen: set[int] = set()
        self.last: int | None = None

    def update(self, k: int, odo, z: np.ndarray, ids: np.ndarray) -> None:
        f = gtsam.NonlinearFactorGraph()
        v = gtsam.Values()
        xk = pose_key(k)
        if self.last is None:
            pose = gtsam.Pose2()
            f.add(gtsam.PriorFactorPose2(xk, pose, self.prior))
        else:
            u = odometry_pose(odo)
            pose = self.isam.calculateEstimatePose2(pose_key(self.last)).compose(u)
            noise = gtsam.noiseModel.Diagonal.Sigmas(np.array(odo.sigmas()))
            f.add(gtsam.BetweenFactorPose2(pose_key(self.last), xk, u, noise))
        v.insert(xk, pose)
        pts = measurement_points(pose, z)
        for (b, r), lid, pt in zip(z, ids.tolist(), pts, strict=True):
            f.add(gtsam.BearingRangeFactor2D(xk, landmark_key(lid), gtsam.Rot2(b), r, self.meas))
            if lid not in self.seen:
                self.seen.add(lid)
                v.insert(landmark_key(lid), gtsam.Point2(pt[0], pt[1]))
        self.isam.update(f, v)
        self.last = k


def landmarks(values: gtsam.Values, ids: list[int]) -> np.ndarray:
    return np.array([values.atPoint2(landmark_key(i)) for i in ids])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=DATA)
    ap.add_argument("--steps", type=int, default=None, help="steps (default: all)")
    ap.add_argument("--params", choices=("default", "every-step"), default="default")
    ap.add_argument("--block", type=int, default=1000)
    args = ap.parse_args(argv)
    vp = load_victoria_park(args.data)
    steps = vp.steps if args.steps is None else min(args.steps, vp.steps)
    sam = LocalSAM(*PRIOR, params=params(args.params))
    plain = PlainISAM2(params(args.params), vp.sigma_bearing, vp.sigma_range)
    load = os.getloadavg()[0]
    print(f"Victoria Park: {steps} of {vp.steps} steps, ISAM2 parameters {args.params}; "
          f"load average {load:.2f} on {os.cpu_count()} cores")
    print(f"{'steps':>13} {'LocalSAM s':>11} {'plain s':>9} {'ratio':>6}")
    t_l = t_p = b_l = b_p = 0.0
    for k in range(steps):
        z, ids = vp.at(k)
        odo = vp.odometry[k - 1] if k else None
        c0 = time.process_time()
        sam.update(k, odo, z, ids, vp.sigma_bearing, vp.sigma_range)
        c1 = time.process_time()
        plain.update(k, odo, z, ids)
        c2 = time.process_time()
        b_l += c1 - c0
        b_p += c2 - c1
        if (k + 1) % args.block == 0 or k + 1 == steps:
            lo = (k // args.block) * args.block
            print(f"{lo:>6}-{k:<6} {b_l:>11.2f} {b_p:>9.2f} {b_l / b_p:>6.2f}")
            t_l += b_l
            t_p += b_p
            b_l = b_p = 0.0
    print(f"{'all':>13} {t_l:>11.2f} {t_p:>9.2f} {t_l / t_p:>6.2f}")
    ids = sam.landmark_ids.tolist()
    mine = sam.landmark_xy()
    other = landmarks(plain.isam.calculateEstimate(), ids)
    best = landmarks(plain.isam.calculateBestEstimate(), ids)
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(100)
    batch_values = gtsam.LevenbergMarquardtOptimizer(
        plain.isam.getFactorsUnsafe(), plain.isam.calculateBestEstimate(), lm).optimize()
    batch = landmarks(batch_values, ids)

    def far(a: np.ndarray, b: np.ndarray) -> float:
        return float(np.linalg.norm(a - b, axis=1).max())

    print(f"landmarks ({len(ids)}), largest difference: LocalSAM vs plain {far(mine, other):.2e} m;"
          f" vs the full solve (calculateBestEstimate) LocalSAM {far(mine, best):.4f} m, plain "
          f"{far(other, best):.4f} m; vs batch LM LocalSAM {far(mine, batch):.4f} m, plain "
          f"{far(other, batch):.4f} m")
    return 0


if __name__ == "__main__":
    sys.exit(main())
