"""Output files written whole or not at all.

A run's result files (summary.json, final_estimates.json, config.yaml, ...) are written to a
temporary file beside the target, flushed to disk and renamed over it: a reader never sees
half a file, and a full or read-only disk leaves the previous state, not a truncated one.
Any failure is an :class:`OutputError` naming the file, which the CLI turns into one line
and exit code 5 (``ddfsim.cli``).

Pure module (the standard library only).
"""

from __future__ import annotations

import os
from pathlib import Path


class OutputError(Exception):
    """An output file could not be written completely; the message names it and why."""


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``data`` (text as UTF-8) to ``path`` through a temporary file and a rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        with open(tmp, "wb") as f:
            f.write(raw)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise OutputError(f"{path}: cannot write: {exc.strerror or exc}") from None
