"""Compiled (numba) pair counting of the scorer: the correspondence counts of one report.

The world scores every robot's neighborhood at every step (50 robots x 400 steps at paper
scale). Its correspondence counts are six pair counts over the neighborhood's members;
in numpy each is a sort of packed keys with a dozen calls of fixed cost around it, on
arrays of a few hundred members, and the six together would be the largest part of the
scorer's time. Here they are one compiled call.

Each column is first replaced by its rank among the column's distinct values, so the
packed key of up to three columns stays below ``n**3`` whatever values a report carries
(robot ids and local ids come from the agents: the world cannot trust their range).

Pure module: numba and numpy only. Compiled once per machine (``cache=True``); the
recorder warms it up (:func:`warm_up`) before the run's clock starts.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Members per report above which three ranks no longer pack into one int64 key (n**3
# must stay below 2**63); the scorer counts such a report in numpy instead.
MAX_MEMBERS = 2**20


@njit(cache=True)
def _ranks(x: np.ndarray) -> tuple[np.ndarray, int]:
    """Each value's rank among the distinct values of ``x``, and how many there are."""
    u = np.unique(x)
    return np.searchsorted(u, x).astype(np.int64), u.shape[0]


@njit(cache=True)
def _pairs(key: np.ndarray) -> int:
    """Pairs of equal entries of ``key`` (the sum of C(count, 2)); sorts ``key``."""
    n = key.shape[0]
    if n < 2:
        return 0
    key.sort()
    total = 0
    run = 1
    for i in range(1, n):
        if key[i] == key[i - 1]:
            run += 1
        else:
            total += run * (run - 1) // 2
            run = 1
    return total + run * (run - 1) // 2


@njit(cache=True)
def correspondence_counts(
    landmark: np.ndarray, robot: np.ndarray, truth: np.ndarray
) -> tuple[int, int, int]:
    """``(asserted, right, true pairs)`` over a neighborhood's members (each (M,) int64:
    the landmark's row, the member's robot, its truth label or -1), as
    :meth:`world_server.scoring.Scorer.correspondence_counts` defines them."""
    if landmark.shape[0] == 0:
        return 0, 0, 0
    lm, _ = _ranks(landmark)
    rb, nr = _ranks(robot)
    asserted = _pairs(lm.copy()) - _pairs(lm * nr + rb)
    lab = truth >= 0
    if not lab.any():
        return asserted, 0, 0
    lm_l, rb_l = lm[lab], rb[lab]
    tr, nt = _ranks(truth[lab])
    lt = lm_l * nt + tr
    right = _pairs(lt.copy()) - _pairs(lt * nr + rb_l)
    true_pairs = _pairs(tr.copy()) - _pairs(tr * nr + rb_l)
    return asserted, right, true_pairs


def warm_up() -> None:
    """Compile (or load from the cache) the kernel for the arrays the scorer passes."""
    z = np.zeros(2, dtype=np.int64)
    correspondence_counts(z, z, z)
