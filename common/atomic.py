"""Output files written whole or not at all, and input files read within a size cap.

A run's result files (summary.json, final_estimates.json, config.yaml, ...) are written to a
temporary file beside the target, flushed to disk and renamed over it: a reader never sees
half a file, and a full or read-only disk leaves the previous state, not a truncated one.
Any failure is an :class:`OutputError` naming the file, which the CLI turns into one line
and exit code 5 (``ddfsim.cli``).

:func:`read_capped` reads a hostile input file (a config, a credentials file) without
reading more than its cap: a file larger than that is :class:`FileTooLarge`.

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


class FileTooLarge(ValueError):
    """An input file larger than its reader's cap (not read past the cap)."""


def read_capped(path: str | Path, limit: int) -> bytes:
    """The bytes of ``path``, at most ``limit`` of them: OSError when it cannot be read,
    :class:`FileTooLarge` when it holds more."""
    with open(path, "rb") as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise FileTooLarge(f"{path}: larger than {limit} bytes")
    return data
