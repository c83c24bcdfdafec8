"""Helpers of the tests that build wire messages by hand. Not a test module."""

from __future__ import annotations

import numpy as np

from common.messages import Array, CondensedMap, pack_upper


def random_condensed_map(robot: int = 1, n: int = 3, seed: int = 0) -> CondensedMap:
    """A valid condensed map of ``n`` landmarks (ids 0..n-1, version 7): a random positive
    definite information matrix, lin point and vector drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(2 * n, 2 * n))
    h = a @ a.T + np.eye(2 * n)
    return CondensedMap(
        robot=robot,
        version=7,
        landmark_ids=Array.of(np.arange(n), "<i8"),
        lin_point=Array.of(rng.normal(size=(n, 2))),
        information_upper=Array.of(pack_upper(h)),
        information_vector=Array.of(rng.normal(size=2 * n)),
    )
