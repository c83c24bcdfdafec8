"""Compiled (numba) arithmetic of the neighborhood solve's transform factor.

gtsam calls the transform factor's Python callback (``neighborhood._transform_factor``) at
every linearization and error evaluation of Levenberg-Marquardt, about ten times a solve;
on maps of tens of landmarks the same arithmetic in numpy expressions is mostly fixed cost
per call. This does it in one compiled call.

Frames and units: ``flat`` holds the map's landmarks in the owner's frame (m), stacked
``[x0, y0, x1, y1, ...]`` in the variables' point order; ``(tx, ty, theta)`` (m, rad) is the
pose of the map's frame in the owner's frame. Pure module: numba and numpy only.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, error_model="numpy")
def transform_residual(flat, tx, ty, theta, rv, x0, b, jt_xy, with_jacobians):
    """Whitened residual ``e = R (T^-1 l - x0) - b`` (2n,) of one condensed map, and when
    asked its Jacobians: ``jt`` (2n, 3) on T (gtsam's body-frame Pose2 tangent) and ``jl``
    (2n, 2n) on the landmarks (block p = ``R[:, p] Rot^T``); empty arrays otherwise.

    ``rv`` (2n, 2n): the square-root information with its columns in the variables' point
    order; ``x0`` (2n,) the linearization point in that order; ``jt_xy`` (2n, 2): the
    state-independent translation columns of ``jt`` (``-R`` summed over x, over y columns).
    """
    m = flat.shape[0]
    c, s = math.cos(theta), math.sin(theta)
    q = np.empty(m)
    for p in range(0, m, 2):
        dx, dy = flat[p] - tx, flat[p + 1] - ty
        q[p] = c * dx + s * dy
        q[p + 1] = -s * dx + c * dy
    e = rv @ (q - x0) - b
    if not with_jacobians:
        return e, np.empty((0, 3)), np.empty((0, 0))
    jt = np.empty((m, 3))
    jl = np.empty((m, m))
    for i in range(m):
        jt[i, 0] = jt_xy[i, 0]
        jt[i, 1] = jt_xy[i, 1]
        acc = 0.0
        for p in range(0, m, 2):
            rx, ry = rv[i, p], rv[i, p + 1]
            acc += rx * q[p + 1] - ry * q[p]
            # [rx, ry] @ Rot^T, Rot^T = [[c, s], [-s, c]]
            jl[i, p] = rx * c - ry * s
            jl[i, p + 1] = rx * s + ry * c
        jt[i, 2] = acc
    return e, jt, jl


def warm_up() -> None:
    """Compile (or load from the cache) :func:`transform_residual` for both of its uses."""
    z = np.zeros(2)
    for jac in (True, False):
        transform_residual(z, 0.0, 0.0, 0.0, np.eye(2), z, z, np.zeros((2, 2)), jac)
