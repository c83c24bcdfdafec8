"""The pure world: ground truth stepping, sensing and links, and the agents' StepInputs.

``World(cfg)`` holds the :class:`~world_server.scenario.Scenario`, the
:class:`~world_server.motion.MotionModel` and the :class:`~world_server.sensing.Sensor`.
Each :meth:`World.step` returns a :class:`WorldStep`: the first call is step 0 (robots at
their starts, no odometry, measurements taken at the starts); every later call moves all
robots one step, then senses and computes the links at the new poses.

The same seed gives the same scenario, trajectories, noise and links, bit for bit; the
world never reads the clock. Message transport (delay, drops, budget) is
:class:`~world_server.comms.MessageQueue`, driven by the server.

Pure module.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.config import Config
from common.messages import SCHEMA_VERSION, Array, MapMessage, Odometry, StepInput
from world_server.comms import links as compute_links
from world_server.motion import MotionModel, relative_motion
from world_server.scenario import Scenario, make_scenario
from world_server.sensing import Sensor


@dataclass(frozen=True, eq=False)
class WorldStep:
    """Ground truth and sensing of one step (world frame, metres, radians).

    ``poses``: (N, 3) true ``[x, y, theta]``. Per robot i: ``odometry[i]`` the noisy motion
    since the previous step in the previous body frame (None at step 0), ``true_motion`` the
    same without noise ((N, 3) ``[dx, dy, dtheta]``, None at step 0), ``measurements[i]``
    (m_i, 2) ``[bearing rad, range m]``, ``truth_ids[i]`` (m_i,) int64 landmark ids (world
    only). ``links``: (L, 2) int64 pairs i < j, sorted. ``deflected``: (N,) bool, robots
    that deflected into this step. ``frames[i]``: (m_i,) int64 sensor frame of each
    measurement within the step (:class:`common.messages.StepInput`), None when every
    measurement of the step is one frame (the simulated sensor).
    """

    step: int
    poses: np.ndarray
    odometry: tuple[Odometry | None, ...]
    measurements: tuple[np.ndarray, ...]
    truth_ids: tuple[np.ndarray, ...]
    links: np.ndarray
    true_motion: np.ndarray | None = None
    deflected: np.ndarray | None = None
    frames: tuple[np.ndarray, ...] | None = None

    def contacts(self, robot: int) -> list[int]:
        """Robots linked to ``robot`` at this step, sorted."""
        lk = self.links
        out = np.concatenate([lk[lk[:, 0] == robot, 1], lk[lk[:, 1] == robot, 0]])
        return sorted(int(x) for x in out)


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


class World:
    """Ground truth of one run. ``source`` (the config file) prefixes placement errors."""

    def __init__(self, cfg: Config, source: str | None = None) -> None:
        self.cfg = cfg
        self.scenario: Scenario = make_scenario(cfg, source)
        self.motion = MotionModel(cfg, self.scenario)
        self.sensor = Sensor(cfg, self.scenario)
        self.poses: np.ndarray | None = None
        self.k = -1

    @property
    def robots(self) -> int:
        return self.scenario.robots

    def _links(self, poses: np.ndarray) -> np.ndarray:
        c = self.cfg.comms
        return compute_links(poses[:, :2], self.scenario.line_of_sight, c.range, c.line_of_sight)

    def step(self) -> WorldStep:
        """Step 0 on the first call, then advance every robot one step and sense."""
        n = self.robots
        if self.poses is None:
            poses = np.array(self.scenario.starts, dtype=float)
            odo: tuple[Odometry | None, ...] = (None,) * n
            true_motion = None
            deflected = np.zeros(n, dtype=bool)
        else:
            poses = self.motion.step(self.poses)
            true_motion = relative_motion(self.poses, poses)
            odo = tuple(self.sensor.odometry(true_motion))
            deflected = self.motion.last_deflected.copy()
            true_motion = _ro(true_motion)
        self.k += 1
        self.poses = poses
        meas, ids, frames = self.sensor.measure_frames(poses)
        for a in (*meas, *ids, *(frames or ())):
            a.setflags(write=False)
        return WorldStep(
            step=self.k,
            poses=_ro(poses.copy()),
            odometry=odo,
            measurements=tuple(meas),
            truth_ids=tuple(ids),
            links=_ro(self._links(poses)),
            true_motion=true_motion,
            deflected=_ro(deflected),
            frames=None if frames is None else tuple(frames),
        )

    def step_input(
        self,
        ws: WorldStep,
        robot: int,
        delivered: list[MapMessage],
        known_association: bool,
        known_start: bool,
    ) -> StepInput:
        """The StepInput of ``robot`` for ``ws``: its odometry and measurements, the robots
        it is linked to now (sorted), the messages delivered to it. Truth landmark ids only
        with ``known_association`` (the oracle mode), the true start only with
        ``known_start``."""
        s = self.cfg.sensing
        return StepInput(
            v=SCHEMA_VERSION,
            robot=int(robot),
            step=int(ws.step),
            odometry=ws.odometry[robot],
            measurements=Array.of(ws.measurements[robot]),
            sigma_bearing=float(s.sigma_bearing),
            sigma_range=float(s.sigma_range),
            contacts=ws.contacts(robot),
            delivered=list(delivered),
            landmark_ids=Array.of(ws.truth_ids[robot], "<i8") if known_association else None,
            start=[float(x) for x in self.scenario.starts[robot]] if known_start else None,
            frames=None if ws.frames is None else Array.of(ws.frames[robot], "<i8"),
        )
