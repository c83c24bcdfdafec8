"""Sensing: noisy odometry and bearing-range detections of the unlabeled point landmarks.

Odometry: the true relative motion (previous body frame, :func:`motion.relative_motion`)
plus independent N(0, ``motion.odometry_sigma_xy``) on dx, N(0, ``motion.odometry_sigma_y``
(null: the same)) on dy and
N(0, ``motion.odometry_sigma_theta``) on dtheta, from ``rng.generator(seed, "odometry", i)``;
the reported turn is ``motion.odometry_turn_scale`` x the true one plus
``motion.odometry_turn_bias`` (systematic errors the agents do not model; 1 and 0 by
default).

Detections: robot i detects landmark l when the true range is <= ``sensing.range``, the true
bearing lies in the field of view (``sensing.fov``: full angle centred on the heading,
boundary included; null = all round), and, with ``sensing.line_of_sight``, the segment from
the robot to the landmark passes through no obstacle interior (see
:class:`scenario.LineOfSight`: a landmark at an obstacle's own corner stays visible from
the outside). A measurement is ``[bearing rad, range m]``: bearing relative to the heading
(counter-clockwise), wrapped to (-pi, pi] after adding N(0, ``sensing.sigma_bearing``);
range plus N(0, ``sensing.sigma_range``) (not clipped, so the noise is exactly the Gaussian
the agents model; a landmark closer than a few sigma may read a negative range).

Frames (``sensing.frames`` > 1 or ``sensing.frame_detection`` < 1): each of the step's
frames reports each landmark in view with probability ``frame_detection`` (Bernoulli draws
from ``rng.generator(seed, "sensing_frames", i)``), every report with its own noise, all at
the step's pose; the StepInput carries each measurement's frame. One frame with detection
1 is the single sweep above, drawing the same random numbers as without frames.
``sensing.detection_probability`` < 1 or a ``detection_range_50`` thin this per step: a
landmark in view is detectable in a step with :meth:`Sensor.detectable` of its true range
(draws from ``rng.generator(seed, "sensing_detectable", i)``), and only a detectable one
can be reported by a frame (a real camera's detections come in runs, MRCLAM's both frames of
a step or neither more often than independent frames would).

Order: the measurements of one robot and step are shuffled with the robot's own generator
``rng.generator(seed, "sensing_order", i)`` so agents cannot read identities from the order
(truth ids sorted would leak them); noise comes from ``rng.generator(seed, "sensing", i)``.
Both are deterministic from the seed. Truth ids (rows of ``Scenario.landmarks``) stay in the
world except in the ``association: known`` oracle mode.

Visibility is vectorized: all robot-landmark distances in one array, then one STRtree query
for the line-of-sight segments of every candidate pair.

Pure module.
"""

from __future__ import annotations

import numpy as np

from common import rng as rngmod
from common.config import Config
from common.messages import Odometry
from world_server.scenario import Scenario, wrap_angle


class Sensor:
    """Odometry and landmark sensing of every robot of ``scenario`` under ``cfg``."""

    def __init__(self, cfg: Config, scenario: Scenario) -> None:
        self.cfg = cfg
        self.scenario = scenario
        s, m = cfg.sensing, cfg.motion
        self.range = float(s.range)
        self.half_fov = None if s.fov is None else 0.5 * float(s.fov)
        self.line_of_sight = bool(s.line_of_sight)
        self.sigma_range = float(s.sigma_range)
        self.sigma_range_per_m = None if s.sigma_range_per_m is None \
            else float(s.sigma_range_per_m)
        self.sigma_bearing = float(s.sigma_bearing)
        self.sigma_xy = float(m.odometry_sigma_xy)
        self.sigma_y = None if m.odometry_sigma_y is None else float(m.odometry_sigma_y)
        self.sigma_theta = float(m.odometry_sigma_theta)
        self.turn_scale = float(m.odometry_turn_scale)
        self.turn_bias = float(m.odometry_turn_bias)
        n = scenario.robots
        seed = cfg.run.seed
        self._odo = [rngmod.generator(seed, "odometry", i) for i in range(n)]
        self._noise = [rngmod.generator(seed, "sensing", i) for i in range(n)]
        self._order = [rngmod.generator(seed, "sensing_order", i) for i in range(n)]
        self.frames = int(s.frames)
        self.frame_detection = float(s.frame_detection)
        self._frames = [rngmod.generator(seed, "sensing_frames", i) for i in range(n)]
        self.detection_probability = float(s.detection_probability)
        self.detection_range_50 = None if s.detection_range_50 is None \
            else float(s.detection_range_50)
        self.detection_range_width = float(s.detection_range_width)
        # Its own streams: with or without the step-level thinning, every other draw is the
        # same.
        self._detectable = [rngmod.generator(seed, "sensing_detectable", i) for i in range(n)]
        self._landmarks = np.asarray(scenario.landmarks, dtype=float)

    def odometry(self, true_motion: np.ndarray) -> list[Odometry]:
        """Noisy odometry of every robot from the true (N, 3) ``[dx, dy, dtheta]`` motion in
        each previous body frame (m, m, rad)."""
        sy = self.sigma_xy if self.sigma_y is None else self.sigma_y
        sig = np.array([self.sigma_xy, sy, self.sigma_theta])
        e = np.array([g.normal(size=3) for g in self._odo]).reshape(-1, 3) * sig
        z = np.asarray(true_motion, dtype=float) + e
        if self.turn_scale != 1.0 or self.turn_bias != 0.0:
            z[:, 2] += (self.turn_scale - 1.0) * np.asarray(true_motion)[:, 2] + self.turn_bias
        z[:, 2] = wrap_angle(z[:, 2])
        sx, st = self.sigma_xy, self.sigma_theta
        return [
            Odometry(dx=dx, dy=dy, dtheta=dth, sigma_xy=sx, sigma_theta=st, sigma_y=self.sigma_y)
            for dx, dy, dth in z.tolist()
        ]

    def visible(self, poses: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noise-free detections of all robots at (N, 3) world poses.

        Returns ``(robot, landmark, bearing_range)``: (K,) robot indices, (K,) truth ids and
        (K, 2) true ``[bearing rad, range m]``, sorted by robot then landmark id.
        """
        poses = np.asarray(poses, dtype=float)
        rel = self._landmarks[None, :, :] - poses[:, None, :2]  # (N, L, 2)
        rng2 = np.einsum("nlk,nlk->nl", rel, rel)
        cand = rng2 <= self.range * self.range
        r_idx, l_idx = np.nonzero(cand)
        d = rel[r_idx, l_idx]
        bearing = wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - poses[r_idx, 2])
        keep = np.ones(r_idx.size, dtype=bool)
        if self.half_fov is not None:
            keep &= np.abs(bearing) <= self.half_fov
        if self.line_of_sight and self.scenario.obstacles:
            sel = np.flatnonzero(keep)
            keep[sel] = ~self.scenario.line_of_sight.blocked(
                poses[r_idx[sel], :2], self._landmarks[l_idx[sel]]
            )
        r_idx, l_idx, bearing = r_idx[keep], l_idx[keep], bearing[keep]
        ranges = np.sqrt(rng2[r_idx, l_idx])
        return r_idx, l_idx, np.column_stack([bearing, ranges])

    def measure(
        self, poses: np.ndarray, noise: bool = True
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Per robot: (m, 2) ``[bearing rad, range m]`` measurements and the (m,) int64 truth
        ids, in a seeded shuffled order. ``noise=False`` gives the true values in the same
        order and consumes the same random numbers (so it can shadow a noisy run)."""
        r_idx, l_idx, br = self.visible(poses)
        n = np.asarray(poses).shape[0]
        bounds = np.searchsorted(r_idx, np.arange(n + 1))
        sig = np.array([self.sigma_bearing, self.sigma_range])
        perm = np.empty(r_idx.size, dtype=np.int64)
        e = np.empty((r_idx.size, 2))
        for i in range(n):
            lo, hi = bounds[i], bounds[i + 1]
            perm[lo:hi] = lo + self._order[i].permutation(hi - lo)
            e[lo:hi] = self._noise[i].normal(size=(hi - lo, 2))
        z = br[perm]
        if noise:
            if self.sigma_range_per_m is not None:
                e[:, 1] *= self.range_sigma(z[:, 1]) / self.sigma_range
            z += e * sig
            z[:, 0] = wrap_angle(z[:, 0])
        ids = l_idx[perm].astype(np.int64)
        return (
            [z[bounds[i] : bounds[i + 1]].copy() for i in range(n)],
            [ids[bounds[i] : bounds[i + 1]].copy() for i in range(n)],
        )

    def range_sigma(self, ranges: np.ndarray) -> np.ndarray:
        """The range noise std (m) at true ``ranges`` (m): ``sigma_range``, or with
        ``sigma_range_per_m`` k, ``sqrt(sigma_range^2 + (k r)^2)``."""
        r = np.asarray(ranges, dtype=float)
        if self.sigma_range_per_m is None:
            return np.full(r.shape, self.sigma_range)
        return np.hypot(self.sigma_range, self.sigma_range_per_m * r)

    def detectable(self, ranges: np.ndarray) -> np.ndarray:
        """The probability a landmark in view at true ``ranges`` (m) is detectable in a
        step: ``detection_probability / (1 + exp((r - detection_range_50) / width))``
        (without a detection_range_50, ``detection_probability``)."""
        p = np.full(np.shape(ranges), self.detection_probability)
        if self.detection_range_50 is not None:
            p = p / (1.0 + np.exp((np.asarray(ranges) - self.detection_range_50)
                                  / self.detection_range_width))
        return p

    def measure_frames(
        self, poses: np.ndarray
    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray] | None]:
        """:meth:`measure` with ``sensing.frames`` (module doc): per robot the measurements,
        truth ids and (m,) int64 frame of each, shuffled together; frames None (and exactly
        :meth:`measure`) with one frame that always detects."""
        thin = self.detection_probability < 1.0 or self.detection_range_50 is not None
        if self.frames == 1 and self.frame_detection >= 1.0 and not thin:
            z, ids = self.measure(poses)
            return z, ids, None
        r_idx, l_idx, br = self.visible(poses)
        n = np.asarray(poses).shape[0]
        bounds = np.searchsorted(r_idx, np.arange(n + 1))
        sig = np.array([self.sigma_bearing, self.sigma_range])
        zs, idss, frs = [], [], []
        for i in range(n):
            lo, hi = bounds[i], bounds[i + 1]
            hit = self._frames[i].random((self.frames, hi - lo)) < self.frame_detection
            if thin:
                # Detectable this step (all frames or none), by range.
                hit &= (self._detectable[i].random(hi - lo)
                        < self.detectable(br[lo:hi, 1]))[None, :]
            f_idx, v_idx = np.nonzero(hit)  # frame-major
            e = self._noise[i].normal(size=(v_idx.size, 2))
            if self.sigma_range_per_m is not None:
                e[:, 1] *= self.range_sigma(br[lo + v_idx, 1]) / self.sigma_range
            z = br[lo + v_idx] + e * sig
            z[:, 0] = wrap_angle(z[:, 0])
            perm = self._order[i].permutation(v_idx.size)
            zs.append(z[perm])
            idss.append(l_idx[lo + v_idx][perm].astype(np.int64))
            frs.append(f_idx[perm].astype(np.int64))
        return zs, idss, frs
