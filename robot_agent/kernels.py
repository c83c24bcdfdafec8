"""The agent's compiled (numba) kernels: :func:`warm_up` compiles or loads them all.

numba compiles a kernel at its first call and keeps the machine code in a cache next to
the source (about 20 s for all of them on a cold cache, under a second to load warm). An
agent pool warms up before it declares its liveliness, so no step of a run waits for the
compiler (a step silent for ``report_timeout_s`` marks its robot dead); the launcher warms
up once before it starts the agent processes, so they load the cache instead of each
compiling (50 processes compiling at once on 2 cores would overrun the join timeout).
"""

from __future__ import annotations

from . import fusion_kernels, match_kernels


def warm_up() -> None:
    """Compile (or load from the cache) every kernel of map matching and fusion."""
    match_kernels.warm_up()
    fusion_kernels.warm_up()
