"""CPython's cyclic garbage collector set for ddfsim's long-running processes.

A step allocates tens of thousands of short-lived objects (decoded messages, numpy
arrays, gtsam wrappers), nearly none of them in reference cycles, so at CPython's default
thresholds (a young collection every 700 net allocations, a full one every 100 young ones)
the collector mostly walks live objects; the thresholds below collect about 20 x less
often (the measurement: docs/decisions.md, "GC thresholds"). Only when collections run
changes; whatever is garbage is still collected, and no estimate depends on it.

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
