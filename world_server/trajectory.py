"""Trajectory error, world side: each robot's online pose estimates against the true poses.

Every StepReport carries ``pose``: the agent's estimate of its newest pose, in its own
frame, at that step (the online, filtered trajectory: later smoothing does not revise what
was reported). This module keeps those estimates and the world's true poses of the same
steps, and scores them once the run is over:

- *Alignment*: each robot's estimates are mapped into the world frame through the robot's
  scoring transform ``frame_to_world`` (the scorer's: the rigid fit of its neighborhood map
  onto the true landmarks, or the identity under ``agent.known_start``), the transform that
  ``final_estimates.json`` records. No separate fit of the trajectory itself: a trajectory
  that disagrees with the robot's own map is an error worth seeing, and the number stays
  comparable between simulated and replayed runs.
- *Trajectory RMSE* (the absolute trajectory error, ATE): root mean square of the aligned
  position errors over every step the robot reported. Headings are not part of it.
- *Trajectory RMSE after its own fit* (``trajectory_rmse_fit_m``, evo's ``ape --align``):
  the same after the least-squares rigid 2D fit of the trajectory itself onto the truth;
  the shape error alone, without the error of the frame the map was fitted in.

Works for any world (simulated or a dataset replay): only ``WorldStep.poses`` (the true
poses, world frame) and the reports are used. :class:`TrajectoryLog` has the recorder
sink's interface (``record_step`` / ``finish``), so it can ride along as a sink or be
called from the recorder directly.

Pure module (numpy).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from common.messages import StepReport
from world_server.scoring import rigid_fit


def se2_apply(transform: tuple[float, float, float], xy: np.ndarray) -> np.ndarray:
    """Points (n, 2) of a frame mapped through ``transform`` = that frame's pose
    ``[x, y, theta]`` in the target frame."""
    x, y, th = (float(v) for v in transform)
    c, s = math.cos(th), math.sin(th)
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.column_stack([c * xy[:, 0] - s * xy[:, 1] + x, s * xy[:, 0] + c * xy[:, 1] + y])


def trajectory_rmse(
    estimates: np.ndarray, truth: np.ndarray, frame_to_world: tuple[float, float, float]
) -> float:
    """ATE of one robot: RMSE [m] of ``estimates`` (n, >=2, own frame) mapped through
    ``frame_to_world`` against ``truth`` (n, >=2, world frame). NaN rows (steps the robot
    did not report) are skipped; NaN if none is left."""
    est = np.asarray(estimates, float).reshape(len(estimates), -1)[:, :2]
    tru = np.asarray(truth, float).reshape(len(truth), -1)[:, :2]
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(tru), axis=1)
    if not ok.any():
        return float("nan")
    err = se2_apply(frame_to_world, est[ok]) - tru[ok]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


def trajectory_rmse_fit(estimates: np.ndarray, truth: np.ndarray) -> float:
    """ATE after the least-squares rigid 2D fit of ``estimates`` onto ``truth`` (as
    :func:`trajectory_rmse`, NaN rows skipped); NaN with fewer than 3 rows."""
    est = np.asarray(estimates, float).reshape(len(estimates), -1)[:, :2]
    tru = np.asarray(truth, float).reshape(len(truth), -1)[:, :2]
    ok = np.all(np.isfinite(est), axis=1) & np.all(np.isfinite(tru), axis=1)
    if ok.sum() < 3:
        return float("nan")
    rot, trans = rigid_fit(est[ok], tru[ok])
    err = est[ok] @ rot.T + trans - tru[ok]
    return float(np.sqrt(np.mean(np.sum(err**2, axis=1))))


class TrajectoryLog:
    """Every robot's reported poses and true poses, step by step; scored at the end.

    ``record_step(ws, reports, scores=None, rows=None)``: keep each report's ``pose`` (own
    frame) with the reporting robot's true pose of the same step (``ws.poses``, world
    frame); ``scores`` (robot -> :class:`~world_server.scoring.RobotScore`), when given,
    keeps each robot's newest scoring transform. ``summary(transforms=None)`` gives the
    summary.json entries; ``finish(summary)`` adds them to a summary dict in place (the
    sink interface). Memory: 5 floats per robot and step.
    """

    def __init__(self) -> None:
        # robot -> rows [step, est x, est y, true x, true y]
        self._rows: dict[int, list[tuple[int, float, float, float, float]]] = {}
        self._transforms: dict[int, tuple[float, float, float]] = {}

    def record_step(
        self,
        ws,
        reports: Mapping[int, StepReport],
        scores: Mapping[int, Any] | None = None,
        rows: list | None = None,
    ) -> None:
        poses = np.asarray(ws.poses, float)
        for rid, rep in reports.items():
            if rep.pose is not None:
                tx, ty = poses[int(rid), :2]
                self._rows.setdefault(int(rid), []).append(
                    (int(ws.step), float(rep.pose[0]), float(rep.pose[1]), float(tx), float(ty))
                )
        for rid, sc in (scores or {}).items():
            if getattr(sc, "alignment", "none") != "none":
                self._transforms[int(rid)] = tuple(float(v) for v in sc.transform)

    def arrays(self, robot: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(steps (n,), estimates (n, 2) own frame, truth (n, 2) world frame)`` of the
        steps ``robot`` reported a pose."""
        a = np.asarray(self._rows.get(int(robot), []), float).reshape(-1, 5)
        return a[:, 0].astype(np.int64), a[:, 1:3], a[:, 3:5]

    def rmse(
        self, transforms: Mapping[int, tuple[float, float, float]] | None = None
    ) -> dict[int, float]:
        """Robot -> trajectory RMSE [m] (NaN when the robot has no aligned frame).

        ``transforms``: robot -> frame_to_world (default: the newest scoring transforms
        seen by :meth:`record_step`)."""
        tfs = self._transforms if transforms is None else transforms
        out = {}
        for rid in sorted(self._rows):
            tf = tfs.get(rid)
            if tf is None:
                out[rid] = float("nan")
                continue
            _, est, tru = self.arrays(rid)
            out[rid] = trajectory_rmse(est, tru, tf)
        return out

    def summary(
        self, transforms: Mapping[int, tuple[float, float, float]] | None = None
    ) -> dict[str, Any]:
        """``trajectory_rmse_m`` (mean over robots with an aligned frame, or None),
        ``trajectory_rmse_m_per_robot`` (robot id as a string -> m or None) and
        ``trajectory_rmse_fit_m`` (mean over robots, each trajectory fitted itself)."""
        per = self.rmse(transforms)
        fit = [trajectory_rmse_fit(*self.arrays(r)[1:]) for r in sorted(self._rows)]
        return {
            "trajectory_rmse_m": _mean(per.values()),
            "trajectory_rmse_m_per_robot": {
                str(r): (v if math.isfinite(v) else None) for r, v in per.items()
            },
            "trajectory_rmse_fit_m": _mean(fit),
        }

    def finish(self, summary: dict) -> None:
        """Add :meth:`summary`'s entries to ``summary`` (in place), unless the recorder
        already put a ``trajectory_rmse_m`` there (then its numbers are kept)."""
        if "trajectory_rmse_m" not in summary:
            summary.update(self.summary())


def _mean(values) -> float | None:
    ok = [float(v) for v in values if math.isfinite(v)]
    return float(np.mean(ok)) if ok else None
