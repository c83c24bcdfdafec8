"""Random scenario generation: the square area, polygonal obstacles, landmarks, robot starts.

Follows the paper's section 4: the area is the square ``[0, size]^2`` (world frame: x east,
y north, metres; angles in radians counter-clockwise from x) with a landmark at each of its
four corners. Then, in this order and each from one generator ``rng.generator(seed,
"scenario")``:

1. ``world.obstacles`` obstacles, triangles and rectangles (share
   ``world.rectangle_fraction``), edge lengths ~ N(``obstacle_edge_mean``,
   ``obstacle_edge_std``), triangle corner angles ~ N(60 deg, ``obstacle_angle_std``),
   uniform rotation and position, fully inside the area. Every obstacle corner is a
   landmark. An obstacle is rejected and drawn again when it would come closer than
   :data:`OBSTACLE_GAP` to a wall or another obstacle (so obstacles never overlap and no
   obstacle ever contains a landmark), or when one of its corners would be closer than
   ``world.min_landmark_separation`` to any landmark (its own corners included).
2. ``world.landmarks`` free landmarks, uniform, rejected inside or within
   :data:`FREE_LANDMARK_MARGIN` of an obstacle or closer than the minimum separation to any
   landmark.
3. ``robots.count`` starts ``[x, y, theta]``: at least ``robots.clearance`` (and at least
   :data:`MIN_START_CLEARANCE`) from walls and obstacles, pairwise at least
   ``robots.start_distance_min`` apart, each within ``robots.start_distance_max`` of the
   first start, uniform heading (from ``rng.generator(seed, "start_heading", i)``, so adding
   a robot leaves the other robots' starts unchanged).

Every placement loop makes at most ``world.placement_tries`` attempts per object; running out
raises :class:`PlacementError`, a :class:`~common.config.ConfigError` (CLI exit code 2) with
one line naming the config key to change.

Also the scenario geometry shared by motion, sensing and comms: :func:`wrap_angle` and
:class:`LineOfSight` / :func:`segments_blocked`.

Pure module: numpy and shapely only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import shapely
from shapely import Polygon, STRtree

from common import rng as rngmod
from common.config import Config, ConfigError

# Landmark kinds (values of Scenario.landmark_kinds).
AREA_CORNER = 0
OBSTACLE_CORNER = 1
FREE = 2
KIND_NAMES = ("area_corner", "obstacle_corner", "free")

OBSTACLE_GAP = 0.05
"""m; minimum distance between two obstacles and between an obstacle and a wall.

Keeps every obstacle corner strictly off every other polygon, so "no obstacle contains a
landmark" holds robustly, not just up to rounding."""

FREE_LANDMARK_MARGIN = 0.05
"""m; a free landmark is at least this far from every obstacle (a landmark grazing an edge
would make line of sight hinge on rounding)."""

MOTION_MARGIN = 0.02
"""m; robots keep this distance from walls and obstacles (motion.py)."""

MIN_START_CLEARANCE = 2 * MOTION_MARGIN
"""m; starts keep at least this clearance even when ``robots.clearance`` is 0, so the motion
invariant (outside every margin) already holds at step 0."""

MIN_EDGE_FRACTION = 0.1
"""Obstacle edge lengths are clipped to at least this fraction of ``obstacle_edge_mean``."""

MIN_TRIANGLE_ANGLE = math.radians(10.0)
"""rad; a sampled triangle with a smaller corner angle is rejected (counts as a try)."""

_BATCH = 256  # candidates drawn per vectorized batch in the point-placement loops


class PlacementError(ConfigError):
    """A scenario that cannot be placed within ``world.placement_tries``; names the key."""


def wrap_angle(a: Any) -> Any:
    """Angle(s) in rad wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2.0 * np.pi)


LOS_EPS = 1e-7
"""m; line of sight is cut only by a segment that gets deeper than this into an obstacle."""


class LineOfSight:
    """Which segments pass through an obstacle's interior (line of sight, links).

    A segment is blocked when it meets an obstacle shrunk by :data:`LOS_EPS`. Every point
    outside an obstacle's open interior is at least LOS_EPS from the shrunk polygon, so a
    segment that only touches a boundary is never blocked: one that ends at an obstacle's
    own corner from outside, grazes a corner or runs along an edge. Only a segment cutting
    less than LOS_EPS (0.1 um) deep into an obstacle passes, which no sensor could resolve.
    This equals the exact DE-9IM test "the open segment meets the interior" (``crosses``)
    up to that depth, and is about 8 times faster: ``intersects`` on the tree's prepared
    polygons instead of a full relate per touching pair. Built once per scenario.
    """

    def __init__(self, obstacles: Any) -> None:
        polys = list(obstacles or [])
        self.obstacles = polys
        shrunk = [p.buffer(-LOS_EPS, join_style="mitre") for p in polys]
        self.tree = STRtree(shrunk) if shrunk else None

    def blocked(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """(n,) bool for the segments ``a[i] -> b[i]`` ((n, 2) each, m, world frame)."""
        a = np.asarray(a, dtype=float).reshape(-1, 2)
        b = np.asarray(b, dtype=float).reshape(-1, 2)
        out = np.zeros(a.shape[0], dtype=bool)
        if self.tree is None or a.shape[0] == 0:
            return out
        # A zero-length segment is not a valid linestring; test it as a point.
        real = np.any(a != b, axis=1)
        idx = np.flatnonzero(real)
        if idx.size:
            lines = shapely.linestrings(np.stack([a[idx], b[idx]], axis=1))
            out[idx[self.tree.query(lines, predicate="intersects")[0]]] = True
        idx = np.flatnonzero(~real)
        if idx.size:
            out[idx[self.tree.query(shapely.points(a[idx]), predicate="intersects")[0]]] = True
        return out


def segments_blocked(obstacles: Any, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) bool: which segments ``a[i] -> b[i]`` pass through an obstacle interior.

    ``obstacles``: a :class:`LineOfSight` (fast, build it once), an STRtree over the
    obstacle polygons or a sequence of polygons (a LineOfSight is built per call), or None.
    """
    if obstacles is None:
        return np.zeros(np.asarray(a).reshape(-1, 2).shape[0], dtype=bool)
    if not isinstance(obstacles, LineOfSight):
        geoms = obstacles.geometries if isinstance(obstacles, STRtree) else obstacles
        obstacles = LineOfSight(list(geoms))
    return obstacles.blocked(a, b)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Scenario:
    """Ground truth of one world (world frame, metres, radians).

    ``obstacles``: shapely Polygons (counter-clockwise shells); ``obstacle_corners``: the
    same as (k, 2) corner arrays (not closed). ``landmarks``: (L, 2) float64, their truth
    ids are the row indices: first the 4 area corners, then every obstacle's corners in
    obstacle order, then the free landmarks. ``landmark_kinds``: (L,) int8, one of
    :data:`AREA_CORNER`, :data:`OBSTACLE_CORNER`, :data:`FREE`. ``landmark_obstacle``:
    (L,) int64, the obstacle whose corner it is, -1 otherwise. ``starts``: (N, 3)
    ``[x, y, theta]``. ``exploration_radius``: m or None (unbounded). Arrays are read-only.
    """

    size: float
    obstacles: tuple[Polygon, ...]
    obstacle_corners: tuple[np.ndarray, ...]
    landmarks: np.ndarray
    landmark_kinds: np.ndarray
    landmark_obstacle: np.ndarray
    starts: np.ndarray
    min_landmark_separation: float
    exploration_radius: float | None

    @property
    def robots(self) -> int:
        """Number of robots."""
        return int(self.starts.shape[0])

    @cached_property
    def tree(self) -> STRtree | None:
        """STRtree over :attr:`obstacles` (None without obstacles), built once."""
        return STRtree(list(self.obstacles)) if self.obstacles else None

    @cached_property
    def line_of_sight(self) -> LineOfSight:
        """The :class:`LineOfSight` of :attr:`obstacles`, built once."""
        return LineOfSight(self.obstacles)

    @cached_property
    def obstacle_union(self) -> Any:
        """The union of all obstacles as one (prepared) geometry, or None."""
        if not self.obstacles:
            return None
        u = shapely.union_all(list(self.obstacles))
        shapely.prepare(u)
        return u

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able description (what ``ddfsim scenario`` writes)."""
        return {
            "size": float(self.size),
            "obstacles": [c.tolist() for c in self.obstacle_corners],
            "landmarks": self.landmarks.tolist(),
            "landmark_kinds": [KIND_NAMES[k] for k in self.landmark_kinds.tolist()],
            "min_landmark_separation": float(self.min_landmark_separation),
            "exploration_radius": (
                None if self.exploration_radius is None else float(self.exploration_radius)
            ),
            "starts": self.starts.tolist(),
        }


# --- obstacle shapes ---------------------------------------------------------------------


def _edge(g: np.random.Generator, mean: float, std: float) -> float:
    return max(float(g.normal(mean, std)), MIN_EDGE_FRACTION * mean)


def _sample_shape(g: np.random.Generator, w) -> np.ndarray | None:
    """Corners (k, 2) of one obstacle centred at its centroid, before rotation; None when the
    sampled triangle is degenerate. Counter-clockwise; for a triangle, corners 0 and 1 span
    the sampled base and carry the two sampled angles."""
    if g.random() < w.rectangle_fraction:
        a = _edge(g, w.obstacle_edge_mean, w.obstacle_edge_std)
        b = _edge(g, w.obstacle_edge_mean, w.obstacle_edge_std)
        c = np.array([[-a, -b], [a, -b], [a, b], [-a, b]]) / 2.0
        return c
    # Triangle: base c between the corners with angles A and B; C = pi - A - B.
    base = _edge(g, w.obstacle_edge_mean, w.obstacle_edge_std)
    ang_a, ang_b = g.normal(math.pi / 3.0, w.obstacle_angle_std, size=2)
    ang_c = math.pi - ang_a - ang_b
    if min(ang_a, ang_b, ang_c) < MIN_TRIANGLE_ANGLE:
        return None
    side_b = base * math.sin(ang_b) / math.sin(ang_c)  # law of sines: edge opposite B
    c = np.array(
        [[0.0, 0.0], [base, 0.0], [side_b * math.cos(ang_a), side_b * math.sin(ang_a)]]
    )
    return c - c.mean(axis=0)


def _rotate(c: np.ndarray, th: float) -> np.ndarray:
    ct, st = math.cos(th), math.sin(th)
    return c @ np.array([[ct, st], [-st, ct]])


def _min_pair_distance(c: np.ndarray) -> float:
    d = np.linalg.norm(c[:, None, :] - c[None, :, :], axis=-1)
    d[np.diag_indices(len(c))] = np.inf
    return float(d.min())


def _place_obstacles(
    g: np.random.Generator, cfg: Config, landmarks: list[np.ndarray]
) -> tuple[list[Polygon], list[np.ndarray]]:
    w = cfg.world
    size, sep, tries = w.size, w.min_landmark_separation, w.placement_tries
    polys: list[Polygon] = []
    corners: list[np.ndarray] = []
    for placed in range(w.obstacles):
        for _ in range(tries):
            shape = _sample_shape(g, w)
            rot = g.uniform(0.0, 2.0 * math.pi)
            centre = g.uniform(0.0, size, size=2)
            if shape is None:
                continue
            c = _rotate(shape, rot) + centre
            # Fully inside the area, OBSTACLE_GAP from the walls.
            if c.min() < OBSTACLE_GAP or c.max() > size - OBSTACLE_GAP:
                continue
            if sep > 0 and _min_pair_distance(c) < sep:
                continue
            existing = np.concatenate(landmarks, axis=0)
            if sep > 0:
                d = np.linalg.norm(c[:, None, :] - existing[None, :, :], axis=-1)
                if d.min() < sep:
                    continue
            poly = Polygon(c)
            if not poly.is_valid or poly.area <= 0:
                continue
            if polys and np.any(shapely.dwithin(poly, polys, OBSTACLE_GAP)):
                continue
            polys.append(poly)
            corners.append(c)
            landmarks.append(c)
            break
        else:
            raise PlacementError(
                f"world.obstacles: placed {placed} of {w.obstacles} obstacles after {tries} "
                f"tries; lower world.obstacles, world.obstacle_edge_mean or "
                f"world.min_landmark_separation, or raise world.size"
            )
    return polys, corners


def _near_obstacles(union: Any, pts: np.ndarray, margin: float) -> np.ndarray:
    """(n,) bool: points inside or within ``margin`` m of the obstacle union."""
    if union is None:
        return np.zeros(len(pts), dtype=bool)
    return shapely.dwithin(union, shapely.points(pts), margin)


def _place_free_landmarks(
    g: np.random.Generator, cfg: Config, union: Any, landmarks: np.ndarray
) -> np.ndarray:
    w = cfg.world
    size, sep, tries = w.size, w.min_landmark_separation, w.placement_tries
    out = np.empty((landmarks.shape[0] + w.landmarks, 2))
    out[: landmarks.shape[0]] = landmarks
    n = landmarks.shape[0]
    placed = 0
    used = 0  # tries spent on the landmark being placed
    while placed < w.landmarks:
        cand = g.uniform(0.0, size, size=(_BATCH, 2))
        bad = _near_obstacles(union, cand, FREE_LANDMARK_MARGIN)
        for p, is_bad in zip(cand, bad, strict=True):
            used += 1
            if not is_bad and (
                sep <= 0 or np.min(np.sum((out[:n] - p) ** 2, axis=1)) >= sep * sep
            ):
                out[n] = p
                n += 1
                placed += 1
                used = 0
                if placed == w.landmarks:
                    break
            elif used >= tries:
                raise PlacementError(
                    f"world.landmarks: placed {placed} of {w.landmarks} free landmarks after "
                    f"{tries} tries; lower world.landmarks or world.min_landmark_separation"
                )
    return out


def _place_clustered_landmarks(
    g: np.random.Generator, cfg: Config, union: Any, landmarks: np.ndarray, first: int
) -> np.ndarray:
    """``landmarks`` then ``world.landmarks`` free ones in ``world.landmark_clusters``
    clusters: centres uniform in the free space, ``cluster_separation`` m apart and
    ``min_landmark_separation`` from the landmarks before (rows from ``first``); each further
    member ``cluster_spacing_min``..``max`` m from a random member of its cluster and at
    least ``cluster_spacing_min`` from every landmark."""
    w = cfg.world
    size, tries, k = w.size, w.placement_tries, w.landmark_clusters
    lo_s, hi_s = w.cluster_spacing_min, w.cluster_spacing_max
    sizes = [w.landmarks // k + (1 if c < w.landmarks % k else 0) for c in range(k)]
    before = landmarks[first:]
    centres: list[np.ndarray] = []
    for placed in range(k):
        for _ in range(tries):
            p = g.uniform(1.0, size - 1.0, size=2)
            if _near_obstacles(union, p[None], FREE_LANDMARK_MARGIN)[0]:
                continue
            if centres and np.min(np.linalg.norm(np.array(centres) - p, axis=1)) < (
                    w.cluster_separation):
                continue
            if before.size and np.min(np.linalg.norm(before - p, axis=1)) < (
                    w.min_landmark_separation):
                continue
            centres.append(p)
            break
        else:
            raise PlacementError(
                f"world.landmark_clusters: placed {placed} of {k} cluster centres after {tries} "
                "tries; lower world.landmark_clusters or world.cluster_separation"
            )
    pts = [landmarks]
    allp = list(landmarks)
    for c, centre in enumerate(centres):
        members = [centre]
        allp.append(centre)
        for placed in range(1, sizes[c]):
            for _ in range(tries):
                base = members[int(g.integers(len(members)))]
                ang = g.uniform(0.0, 2.0 * math.pi)
                p = base + g.uniform(lo_s, hi_s) * np.array([math.cos(ang), math.sin(ang)])
                if np.min(np.linalg.norm(np.array(allp) - p, axis=1)) < lo_s:
                    continue
                if _near_obstacles(union, p[None], FREE_LANDMARK_MARGIN)[0]:
                    continue
                if p.min() < 0.0 or p.max() > size:
                    continue
                members.append(p)
                allp.append(p)
                break
            else:
                raise PlacementError(
                    f"world.cluster_spacing_max: placed {placed} of {sizes[c]} members of "
                    f"cluster {c} after {tries} tries; raise it or lower world.landmarks"
                )
        pts.append(np.array(members))
    return np.concatenate(pts, axis=0)


def _place_starts(g: np.random.Generator, cfg: Config, union: Any) -> np.ndarray:
    """(N, 3) starts; positions from ``g`` in robot order, headings per robot."""
    r, size, tries = cfg.robots, cfg.world.size, cfg.world.placement_tries
    clear = max(r.clearance, MIN_START_CLEARANCE)
    lo, hi = clear, size - clear
    if hi <= lo:
        raise PlacementError(f"robots.clearance: {r.clearance} m leaves no free space")
    starts = np.empty((r.count, 3))

    def free(pts: np.ndarray) -> np.ndarray:
        inside = np.all((pts >= lo) & (pts <= hi), axis=1)
        return inside & ~_near_obstacles(union, pts, clear)

    # The first start: anywhere in free space.
    first = None
    for used in range(0, tries, _BATCH):
        cand = g.uniform(lo, hi, size=(min(_BATCH, tries - used), 2))
        ok = np.flatnonzero(free(cand))
        if ok.size:
            first = cand[ok[0]]
            break
    if first is None:
        raise PlacementError(
            f"robots.clearance: no free start found after {tries} tries; lower "
            f"robots.clearance or world.obstacles"
        )
    starts[:, :2] = first
    placed = 1
    if r.count > 1 and r.start_distance_max > 0:
        dmin2 = r.start_distance_min**2
        used = 0
        while placed < r.count:
            # Uniform in the disc of radius start_distance_max around the first start.
            rad = r.start_distance_max * np.sqrt(g.random(_BATCH))
            ang = g.uniform(0.0, 2.0 * math.pi, _BATCH)
            cand = first + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
            ok = free(cand)
            for p, good in zip(cand, ok, strict=True):
                used += 1
                if good and np.min(np.sum((starts[:placed, :2] - p) ** 2, axis=1)) >= dmin2:
                    starts[placed, :2] = p
                    placed += 1
                    used = 0
                    if placed == r.count:
                        break
                elif used >= tries:
                    raise PlacementError(
                        f"robots.count: placed {placed} of {r.count} robot starts after "
                        f"{tries} tries; lower robots.count or robots.start_distance_min, or "
                        f"raise robots.start_distance_max"
                    )
    # Headings from per-robot generators: adding a robot keeps the others' starts (the
    # positions above only append to the candidate stream).
    starts[:, 2] = [
        rngmod.generator(cfg.run.seed, "start_heading", i).uniform(-math.pi, math.pi)
        for i in range(r.count)
    ]
    return starts


def make_scenario(cfg: Config, source: str | None = None) -> Scenario:
    """The scenario of ``cfg``, deterministic from ``cfg.run.seed``.

    ``source`` (e.g. the config file name) prefixes a :class:`PlacementError`'s message so
    it names the file as well as the key.
    """
    try:
        return _make(cfg)
    except PlacementError as exc:
        if source:
            raise PlacementError(f"{source}: {exc}") from None
        raise


def _make(cfg: Config) -> Scenario:
    g = rngmod.generator(cfg.run.seed, "scenario")
    size = cfg.world.size
    area = np.array([[0.0, 0.0], [size, 0.0], [size, size], [0.0, size]])
    groups: list[np.ndarray] = [area]
    polys, corners = _place_obstacles(g, cfg, groups)
    fixed = np.concatenate(groups, axis=0)
    union = None
    if polys:
        union = shapely.union_all(polys)
        shapely.prepare(union)
    first = 0 if cfg.world.corner_landmarks else 4  # rows of fixed that are landmarks
    if cfg.world.landmark_clusters:
        landmarks = _place_clustered_landmarks(g, cfg, union, fixed, first)
    else:
        landmarks = _place_free_landmarks(g, cfg, union, fixed)
    landmarks = landmarks[first:]
    kinds = np.full(landmarks.shape[0], FREE, dtype=np.int8)
    kinds[: 4 - first] = AREA_CORNER
    kinds[4 - first : fixed.shape[0] - first] = OBSTACLE_CORNER
    owner = np.full(landmarks.shape[0], -1, dtype=np.int64)
    i = 4 - first
    for j, c in enumerate(corners):
        owner[i : i + len(c)] = j
        i += len(c)
    starts = _place_starts(g, cfg, union)
    return Scenario(
        size=float(size),
        obstacles=tuple(polys),
        obstacle_corners=tuple(_readonly(c) for c in corners),
        landmarks=_readonly(landmarks),
        landmark_kinds=_readonly(kinds),
        landmark_obstacle=_readonly(owner),
        starts=_readonly(starts),
        min_landmark_separation=float(
            min(cfg.world.min_landmark_separation, cfg.world.cluster_spacing_min)
            if cfg.world.landmark_clusters else cfg.world.min_landmark_separation),
        exploration_radius=cfg.exploration.radius,
    )
