"""CPython's cyclic garbage collector set for ddfsim's long-running processes.

A step allocates tens of thousands of short-lived objects (decoded messages, numpy
arrays, gtsam wrappers), nearly none of them in reference cycles, so CPython's default
thresholds (a young collection every 700 net allocations, a full one every 100 young ones)
spent their time walking live objects: paper_50 in pool mode, 200 steps, 1.05 s of the
world's 19.2 s of CPU (5.5 %) and 0.6 s of each pool's 37 s in 1,191 and 549 collections.
Only when collections run changes; whatever is garbage is still collected, and no estimate
depends on it.

Pure module (the standard library's ``gc`` only).
"""

from __future__ import annotations

import gc

# Net allocations between young collections; then every 20th young collection also
# collects the middle generation, every 20th of those the whole heap.
YOUNG_THRESHOLD = 10_000
OLDER_THRESHOLDS = (20, 20)


def tune() -> None:
    """Set this process's collector thresholds (idempotent)."""
    gc.set_threshold(YOUNG_THRESHOLD, *OLDER_THRESHOLDS)
