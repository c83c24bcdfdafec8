"""A benchmark's child command, run while a sampler thread watches its process tree."""

from __future__ import annotations

import subprocess
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import psutil


def run_watched(cmd: Sequence[str], sampler: Callable[..., None], out: Any,
                **popen: Any) -> tuple[int, float]:
    """Run ``cmd`` (stdout discarded; ``popen``: more ``psutil.Popen`` arguments) while
    ``sampler(proc, stop, out)`` runs in a thread until the command ends (``stop`` is set
    then); returns (exit code, wall seconds)."""
    t0 = time.perf_counter()
    proc = psutil.Popen(list(cmd), stdout=subprocess.DEVNULL, **popen)
    stop = threading.Event()
    th = threading.Thread(target=sampler, args=(proc, stop, out))
    th.start()
    rc = proc.wait()
    stop.set()
    th.join()
    return rc, time.perf_counter() - t0
