"""The agent's compiled (numba) kernels: :func:`warm_up` compiles or loads them all,
:func:`arg` prepares their array arguments.

numba compiles a kernel at its first call and keeps the machine code in a cache next to
the source (about 20 s for all of them on a cold cache, under a second to load warm). An
agent pool warms up before it declares its liveliness, so no step of a run waits for the
compiler (a step silent for ``report_timeout_s`` marks its robot dead). When a run has more
agent processes than cores, the launcher warms up once before it starts them, so they load
the cache instead of each compiling (50 processes compiling at once on 2 cores would
overrun the join timeout); up to one per core, their compiles run side by side.
"""

from __future__ import annotations

import numpy as np

from . import fusion_kernels, match_kernels


def arg(x, dtype=np.float64) -> np.ndarray:
    """``x`` as a C-contiguous, writable array of ``dtype`` (copied only when it is not),
    for a kernel's array argument: numba compiles one version per array layout and
    writability, and a read-only array (a cached map's, a decoded message's) would compile
    another one than :func:`warm_up` did."""
    return np.require(x, dtype=dtype, requirements=("C", "W"))


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of map matching and fusion."""
    match_kernels.warm_up()
    fusion_kernels.warm_up()
