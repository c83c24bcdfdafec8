"""The Victoria Park planar landmark dataset in gtsam's ``load2D`` text format.

One robot, known association (landmark ids in the file). Lines (see
``../shared/data/victoria_park/README.md``):

- ``ODOMETRY id1 id2 dx dy dtheta c00 c01 c02 c11 c12 c22``: the Pose2 from pose id1 to
  id2 (m, m, rad, body frame of id1) and the upper triangle of its covariance;
- ``LANDMARK pose lm dx dy v1 v2 v3``: a sighting of landmark ``lm`` from ``pose`` in its
  body frame (m); as ``load2D`` reads it, bearing ``atan2(dy, dx)``, range
  ``hypot(dx, dy)``, bearing std ``sqrt(v1 / 10)`` rad, range std ``sqrt(v1)`` m.

:func:`load_victoria_park` turns the file into steps: step 0 is the chain's first pose,
step k the pose the k-th odometry row reaches; each step carries the sightings from its
pose. The odometry rows must form one chain in file order and their covariances be
diagonal (per-axis noise, :class:`common.messages.Odometry`); anything else is refused
with a :class:`~world_server.mrclam.DatasetError` naming the file and line.

Pure module: numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.messages import Odometry
from world_server.mrclam import DatasetError

MAX_LINES = 10_000_000
"""Lines read at most: a bound on what a hostile file can make the loader allocate."""


@dataclass(frozen=True)
class VictoriaPark:
    """The dataset as steps. ``pose_ids`` (K,) the file's pose id of each step;
    ``odometry`` K-1 Odometry (from step k-1 to k, per-axis sigmas); ``sightings`` (S, 5)
    ``[step, landmark id, bearing rad, range m, v1]``, by step; ``sigma_bearing`` rad and
    ``sigma_range`` m (one pair for the file: ``load2D``'s fixed sighting noise)."""

    pose_ids: np.ndarray
    odometry: tuple[Odometry, ...]
    sightings: np.ndarray
    sigma_bearing: float
    sigma_range: float

    @property
    def steps(self) -> int:
        return int(self.pose_ids.shape[0])

    def at(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """``(z (m, 2) [bearing rad, range m], landmark ids (m,) int64)`` of step k."""
        s = self.sightings
        lo, hi = np.searchsorted(s[:, 0], [k, k + 1])
        return s[lo:hi, 2:4].copy(), s[lo:hi, 1].astype(np.int64)


def _floats(path: Path, n: int, parts: list[str], count: int) -> list[float]:
    if len(parts) != count:
        raise DatasetError(f"{path}:{n}: {parts[0]}: expected {count - 1} values, got "
                           f"{len(parts) - 1}")
    try:
        vals = [float(x) for x in parts[1:]]
    except ValueError:
        raise DatasetError(f"{path}:{n}: {parts[0]}: not a number in {' '.join(parts)!r}") from None
    if not all(math.isfinite(v) for v in vals):
        raise DatasetError(f"{path}:{n}: {parts[0]}: non-finite value")
    return vals


def load_victoria_park(path: str | Path) -> VictoriaPark:
    """Parse a Victoria Park file (module doc). Raises DatasetError (one line)."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: no such file")
    chain: list[int] = []
    odo: list[Odometry] = []
    sightings: list[tuple[int, int, float, float, float]] = []
    v1s: set[float] = set()
    with path.open(encoding="utf-8", errors="replace") as f:
        for n, line in enumerate(f, start=1):
            if n > MAX_LINES:
                raise DatasetError(f"{path}: more than {MAX_LINES} lines")
            parts = line.split()
            if not parts:
                continue
            if parts[0] == "ODOMETRY":
                v = _floats(path, n, parts, 12)
                a, b = int(v[0]), int(v[1])
                c00, c01, c02, c11, c12, c22 = v[5:]
                if c01 or c02 or c12 or min(c00, c11, c22) <= 0:
                    raise DatasetError(f"{path}:{n}: ODOMETRY: covariance must be diagonal "
                                       "and positive (per-axis noise)")
                if not chain:
                    chain.append(a)
                if a != chain[-1]:
                    raise DatasetError(f"{path}:{n}: ODOMETRY from pose {a}, but the chain is "
                                       f"at pose {chain[-1]}")
                chain.append(b)
                odo.append(Odometry(dx=v[2], dy=v[3], dtheta=v[4], sigma_xy=math.sqrt(c00),
                                    sigma_y=math.sqrt(c11), sigma_theta=math.sqrt(c22)))
            elif parts[0] == "LANDMARK":
                v = _floats(path, n, parts, 8)
                if v[4] <= 0:
                    raise DatasetError(f"{path}:{n}: LANDMARK: v1 must be > 0")
                sightings.append((int(v[0]), int(v[1]), math.atan2(v[3], v[2]),
                                  math.hypot(v[2], v[3]), v[4]))
                v1s.add(v[4])
            else:
                raise DatasetError(f"{path}:{n}: unknown record {parts[0][:20]!r}")
    if not chain:
        raise DatasetError(f"{path}: no ODOMETRY rows")
    if len(v1s) > 1:
        raise DatasetError(f"{path}: sightings with {len(v1s)} different v1; one is supported")
    step_of = {p: k for k, p in enumerate(chain)}
    if len(step_of) != len(chain):
        raise DatasetError(f"{path}: the odometry chain visits a pose twice")
    rows = []
    for pose, lm, b, r, v1 in sightings:
        k = step_of.get(pose)
        if k is None:
            raise DatasetError(f"{path}: a LANDMARK row names pose {pose}, not in the chain")
        rows.append((k, lm, b, r, v1))
    s = np.array(sorted(rows, key=lambda row: row[0]), float).reshape(-1, 5)
    v1 = v1s.pop() if v1s else 1.0
    return VictoriaPark(pose_ids=np.array(chain, np.int64), odometry=tuple(odo), sightings=s,
                        sigma_bearing=math.sqrt(v1 / 10.0), sigma_range=math.sqrt(v1))
