"""Helpers of the tests that draw their own landmark fields. Not a test module."""

from __future__ import annotations

import numpy as np


def separated_points(rng: np.random.Generator, n: int, size: float, sep: float = 1.0) -> np.ndarray:
    """(n, 2) points uniform in a ``size`` m square, no two closer than ``sep`` m
    (rejection sampling, so the draws depend only on ``rng``)."""
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(0, size, 2)
        if all(np.hypot(*(p - q)) >= sep for q in pts):
            pts.append(p)
    return np.array(pts)
