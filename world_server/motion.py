"""Robot motion: a constant-velocity unicycle steered by a random walk on its steering rate.

Per step of ``motion.dt`` s every robot drives ``robots.speed`` m/s with steering rate
``omega`` (rad/s):

- Random walk: ``omega_rw <- clip(omega_rw + N(0, motion.steering_std), +-max_steering_rate)``,
  one normal per step from the robot's own generator ``rng.generator(seed, "motion", i)``
  (adding a robot never changes another robot's path, obstacles aside).
- Circle bias (``exploration.circle_bias``, 1/s): adds ``bias * wrap(psi - theta)``, where
  ``psi`` is the heading of the circle around the robot's start that the robot should
  follow: the tangent direction (each robot circles one way, drawn once from its generator)
  turned inward by ``atan((d - R_c) / (R_c / 2))`` with ``d`` the distance from the start and
  ``R_c`` the circle radius, :data:`CIRCLE_RADIUS_FRACTION` x ``exploration.radius``. With an
  unbounded exploration (radius null) there is no radius to hold: the robot follows the
  tangent at its current distance (a slow outward spiral). The applied rate is clipped to
  ``max_steering_rate`` again.
- Exact unicycle step: heading ``theta + omega dt``, position along the chord of the arc.

Constraints, checked on the straight segment from the old to the new position: never enter
an obstacle grown by :data:`~world_server.scenario.MOTION_MARGIN`, never leave the area shrunk
by that margin, never leave the disc of ``exploration.radius`` around the start. A robot
whose step would break one deflects: its direction of travel is reflected off the wall, the
exploration circle or the obstacle (normal = from the obstacle's nearest point towards the
robot), then, if that is still invalid, turned in steps of :data:`DEFLECT_STEP` (first in the
direction it is steering) until a valid one is found; it then drives straight along it. When
no direction works it stays put and turns to the reflected heading (last resort).

All constraint checks are vectorized over robots (one STRtree query per step, plus one for
the robots that deflect). Frames: world frame, metres, radians.

Pure module.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely import STRtree

from common import rng as rngmod
from common.config import Config
from world_server.scenario import MOTION_MARGIN, Scenario, wrap_angle

CIRCLE_RADIUS_FRACTION = 0.5
"""The biased circle's radius as a fraction of ``exploration.radius``."""

DEFLECT_STEP = math.pi / 12.0
"""rad; heading increment of the deflection sweep."""

# Sweep offsets from the reflected heading: 0, +s, -s, +2s, ..., pi (24 candidates).
_OFFSETS = np.array(
    [0.0]
    + [k * DEFLECT_STEP * sgn for k in range(1, 12) for sgn in (1.0, -1.0)]
    + [math.pi]
)


def relative_motion(prev: np.ndarray, new: np.ndarray) -> np.ndarray:
    """True odometry: the motion from ``prev`` to ``new`` ((N, 3) poses ``[x, y, theta]``,
    world frame) in the previous body frame: (N, 3) ``[dx forward m, dy left m, dtheta rad]``
    with dtheta wrapped to (-pi, pi]."""
    prev = np.asarray(prev, dtype=float)
    new = np.asarray(new, dtype=float)
    d = new[:, :2] - prev[:, :2]
    c, s = np.cos(prev[:, 2]), np.sin(prev[:, 2])
    return np.column_stack(
        [c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], wrap_angle(new[:, 2] - prev[:, 2])]
    )


class MotionModel:
    """Moves all robots of a scenario one step at a time (see the module doc).

    ``step(poses)`` takes and returns (N, 3) true poses ``[x m, y m, theta rad]`` in the
    world frame; the steering-rate state lives here, so call it once per step in order.
    ``last_deflected`` holds which robots deflected in the last step, ``last_stuck`` which
    stayed put.
    """

    def __init__(self, cfg: Config, scenario: Scenario) -> None:
        self.cfg = cfg
        self.scenario = scenario
        n = scenario.robots
        self.speed = float(cfg.robots.speed)
        self.dt = float(cfg.motion.dt)
        self.steering_std = float(cfg.motion.steering_std)
        self.max_rate = float(cfg.motion.max_steering_rate)
        self.bias = float(cfg.exploration.circle_bias)
        self.radius = cfg.exploration.radius
        self.circle_radius = (
            None if self.radius is None else CIRCLE_RADIUS_FRACTION * float(self.radius)
        )
        self.lo = MOTION_MARGIN
        self.hi = scenario.size - MOTION_MARGIN
        self.starts = np.asarray(scenario.starts[:, :2], dtype=float)
        self._gens = [rngmod.generator(cfg.run.seed, "motion", i) for i in range(n)]
        # Circling direction (+1 counter-clockwise, -1 clockwise), drawn first and always so
        # the later random-walk draws do not depend on whether the bias is on.
        self.circle_dir = np.array([1.0 if g.random() < 0.5 else -1.0 for g in self._gens])
        self.omega = np.zeros(n)
        self.last_deflected = np.zeros(n, dtype=bool)
        self.last_stuck = np.zeros(n, dtype=bool)
        # Obstacles grown by the margin, in one tree built once.
        self._grown = [p.buffer(MOTION_MARGIN) for p in scenario.obstacles]
        self._tree = STRtree(self._grown) if self._grown else None
        self._obstacles = list(scenario.obstacles)

    # --- constraints -----------------------------------------------------------------

    def _hits(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(n,) index of a grown obstacle the segment a->b meets, -1 when none."""
        out = np.full(a.shape[0], -1, dtype=np.int64)
        if self._tree is None or a.shape[0] == 0:
            return out
        real = np.flatnonzero(np.any(a != b, axis=1))
        pts = np.flatnonzero(~np.any(a != b, axis=1))
        if real.size:
            lines = shapely.linestrings(np.stack([a[real], b[real]], axis=1))
            hit = self._tree.query(lines, predicate="intersects")
            # Reverse so that, per segment, the lowest obstacle index is written last.
            out[real[hit[0][::-1]]] = hit[1][::-1]
        if pts.size:
            hit = self._tree.query(shapely.points(a[pts]), predicate="intersects")
            out[pts[hit[0][::-1]]] = hit[1][::-1]
        return out

    def _valid(self, a: np.ndarray, b: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """(n,) bool: moving a->b keeps every constraint."""
        ok = np.all((b >= self.lo) & (b <= self.hi), axis=1)
        if self.radius is not None:
            ok &= np.sum((b - starts) ** 2, axis=1) <= self.radius**2
        idx = np.flatnonzero(ok)
        ok[idx] = self._hits(a[idx], b[idx]) < 0
        return ok

    # --- steering ----------------------------------------------------------------------

    def _bias_rate(self, poses: np.ndarray) -> np.ndarray:
        rel = poses[:, :2] - self.starts
        d = np.hypot(rel[:, 0], rel[:, 1])
        phi = np.arctan2(rel[:, 1], rel[:, 0])
        if self.circle_radius is not None:
            lead = 0.5 * self.circle_radius
            inward = np.arctan((d - self.circle_radius) / lead)
        else:
            inward = np.zeros_like(d)
        psi = phi + self.circle_dir * (0.5 * np.pi + inward)
        rate = self.bias * wrap_angle(psi - poses[:, 2])
        # At the start itself there is no circle direction yet.
        return np.where(d > 1e-9, rate, 0.0)

    def step(self, poses: np.ndarray) -> np.ndarray:
        """Advance every robot one step of ``motion.dt`` s; returns the new (N, 3) poses."""
        poses = np.asarray(poses, dtype=float)
        n = poses.shape[0]
        noise = np.array([g.normal() for g in self._gens]) * self.steering_std
        self.omega = np.clip(self.omega + noise, -self.max_rate, self.max_rate)
        omega = self.omega
        if self.bias > 0:
            omega = np.clip(omega + self._bias_rate(poses), -self.max_rate, self.max_rate)
        th = poses[:, 2]
        dth = omega * self.dt
        step_len = self.speed * self.dt
        # Exact unicycle endpoint: the arc's chord, 2 v / omega sin(omega dt / 2), at the
        # mean heading (np.sinc(x) = sin(pi x) / (pi x) keeps omega = 0 exact).
        chord = step_len * np.sinc(dth / (2.0 * np.pi))
        mid = th + dth / 2.0
        p = poses[:, :2]
        q = p + chord[:, None] * np.column_stack([np.cos(mid), np.sin(mid)])
        new = np.column_stack([q, wrap_angle(th + dth)])
        self.last_deflected = np.zeros(n, dtype=bool)
        self.last_stuck = np.zeros(n, dtype=bool)
        if step_len <= 0:
            return new  # standing robots only turn
        ok = self._valid(p, q, self.starts)
        bad = np.flatnonzero(~ok)
        if bad.size:
            self.last_deflected[bad] = True
            new[bad] = self._deflect(poses[bad], q[bad], mid[bad], omega[bad], self.starts[bad])
            self.last_stuck[bad] = np.all(new[bad, :2] == p[bad], axis=1)
        return new

    def _deflect(
        self, poses: np.ndarray, q: np.ndarray, mid: np.ndarray, omega: np.ndarray,
        starts: np.ndarray,
    ) -> np.ndarray:
        """New poses for robots whose proposed step p->q is invalid."""
        p = poses[:, :2]
        u = np.column_stack([np.cos(mid), np.sin(mid)])
        # Reflect off the walls that q leaves.
        for ax in (0, 1):
            out_lo = (q[:, ax] < self.lo) & (u[:, ax] < 0)
            out_hi = (q[:, ax] > self.hi) & (u[:, ax] > 0)
            u[out_lo | out_hi, ax] *= -1.0
        # Reflect off the exploration circle (normal = radial direction at q).
        if self.radius is not None:
            rel = q - starts
            dist = np.hypot(rel[:, 0], rel[:, 1])
            out = dist > self.radius
            nrm = rel[out] / dist[out, None]
            u[out] = _reflect(u[out], nrm)
        # Reflect off the obstacle the segment meets (normal = nearest point -> robot).
        hit = self._hits(p, q)
        hi = np.flatnonzero(hit >= 0)
        if hi.size:
            obst = np.asarray(self._obstacles, dtype=object)[hit[hi]]
            near = shapely.get_coordinates(
                shapely.shortest_line(obst, shapely.points(p[hi]))
            ).reshape(-1, 2, 2)[:, 0]
            nrm = p[hi] - near
            ln = np.hypot(nrm[:, 0], nrm[:, 1])
            good = ln > 1e-12
            nrm[good] /= ln[good, None]
            u[hi[good]] = _reflect(u[hi[good]], -nrm[good])
        psi0 = np.arctan2(u[:, 1], u[:, 0])
        # Sweep around the reflected heading, first towards the side it is steering.
        sgn = np.where(omega < 0, -1.0, 1.0)
        cand = psi0[:, None] + sgn[:, None] * _OFFSETS[None, :]  # (m, K)
        m, k = cand.shape
        step_len = self.speed * self.dt
        a = np.repeat(p, k, axis=0)
        b = a + step_len * np.column_stack([np.cos(cand.ravel()), np.sin(cand.ravel())])
        ok = self._valid(a, b, np.repeat(starts, k, axis=0)).reshape(m, k)
        first = np.argmax(ok, axis=1)
        found = ok[np.arange(m), first]
        out = np.empty((m, 3))
        chosen = cand[np.arange(m), first]
        bb = b.reshape(m, k, 2)[np.arange(m), first]
        out[:, :2] = np.where(found[:, None], bb, p)
        out[:, 2] = wrap_angle(np.where(found, chosen, psi0))
        return out


def _reflect(u: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Reflect directions u (m, 2) moving along the outward unit normal n (only those)."""
    dot = np.sum(u * n, axis=1)
    fix = dot > 0
    u = u.copy()
    u[fix] -= 2.0 * dot[fix, None] * n[fix]
    return u

