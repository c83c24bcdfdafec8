"""Random generators derived from the one scenario seed.

Every stochastic part of ddfsim draws from its own ``numpy.random.Generator``, spawned from
``SeedSequence(seed)`` by a fixed purpose name and, where it applies, a robot index. Adding a
robot or a new purpose never shifts another stream, and there is no global RNG anywhere.

Pure module.
"""

from __future__ import annotations

import zlib

import numpy as np

# Purposes are hashed to a stable 32-bit word (crc32: stable across processes and Python
# versions, unlike hash()).


def _word(purpose: str) -> int:
    return zlib.crc32(purpose.encode("utf-8"))


def generator(seed: int, purpose: str, robot: int | None = None) -> np.random.Generator:
    """An independent generator for ``purpose`` (and ``robot``) under scenario ``seed``.

    >>> a = generator(7, "motion", 3).normal(); b = generator(7, "motion", 3).normal()
    >>> a == b
    True
    """
    key = [int(seed), _word(purpose)]
    if robot is not None:
        key.append(int(robot) + 1)
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(key)))

