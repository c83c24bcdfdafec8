"""Checks of an output folder (``--out``), made before a command starts anything.

:func:`check_writable`: the folder exists as a folder or can be created, and a file can be
written in it (a real probe: permission bits do not tell, e.g. for root or on a read-only
mount). :func:`check_previous`: the folder does not hold a previous run (or sweep) unless
``--force`` was given; :func:`check` does both. :func:`prepare` checks again right before
a run writes the folder and, with ``--force``, removes the previous run's files (so a run
that stops early leaves no stale summary beside its new config) and says so in one line.
A command calls :func:`check` first, before it builds anything, and :func:`prepare` last,
once everything else it checks has passed. Every problem is a :class:`~ddfsim.cli.UsageError`
(one line, exit code 2).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Sequence
from pathlib import Path

from ddfsim.cli import UsageError

# What a run writes into its folder (ddfsim run / world / replay): any one of them there
# means the folder holds a previous run.
RUN_FILES = ("config.yaml", "metrics.csv", "summary.json", "final_estimates.json",
             "recording.rrd")
# What a sweep writes into its folder (ddfsim sweep); ``runs`` is the folder of its runs.
SWEEP_FILES = ("sweep.json", "metrics.csv", "runs")


def _nearest_existing(path: Path) -> Path:
    """``path`` or its nearest ancestor that exists (``.`` at worst for a relative path)."""
    for p in (path, *path.parents):
        if p.exists():
            return p
    return Path(".")


def check_writable(path: str | os.PathLike, name: str = "--out") -> None:
    """UsageError unless ``path`` is a folder (or can be created as one) that a file can be
    written in. ``name``: how the message names the path's origin (a flag)."""
    path = Path(path)
    where = f"{name} {path}" if name else str(path)
    if path.exists() and not path.is_dir():
        raise UsageError(f"{where}: is an existing file, not a folder")
    base = _nearest_existing(path)
    if not base.is_dir():
        raise UsageError(f"{where}: {base} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".ddfsim-write-probe-", dir=base)
    except OSError as exc:
        raise UsageError(f"{where}: cannot write in {base} ({exc.strerror})") from None
    os.close(fd)
    os.unlink(probe)


def previous_files(path: str | os.PathLike, names: Sequence[str] = RUN_FILES) -> list[str]:
    """The entries of ``names`` that exist in folder ``path`` (in ``names`` order)."""
    path = Path(path)
    if not path.is_dir():
        return []
    return [n for n in names if (path / n).exists()]


def check_previous(path: str | os.PathLike, force: bool, names: Sequence[str] = RUN_FILES,
                   what: str = "run") -> list[str]:
    """The previous ``what``'s files in ``path`` (see :func:`previous_files`); UsageError
    when there are some and not ``force``."""
    found = previous_files(path, names)
    if found and not force:
        raise UsageError(f"--out {path}: holds a previous {what} ({', '.join(found)}); "
                         "pass --force to overwrite it, or choose another --out")
    return found


def check(path: str | os.PathLike, force: bool, names: Sequence[str] = RUN_FILES,
          what: str = "run") -> list[str]:
    """:func:`check_writable` and :func:`check_previous`: what a command does first, before
    it builds anything; returns the previous ``what``'s files (with ``force``)."""
    check_writable(path)
    return check_previous(path, force, names, what)


def prepare(path: str | os.PathLike, command: str, force: bool = False,
            names: Sequence[str] = RUN_FILES, what: str = "run", clear: bool = True) -> bool:
    """:func:`check` output folder ``path`` of ``command`` (e.g. ``"ddfsim run"``) once
    more, right before the run writes it. With ``force`` and a previous ``what`` there:
    print one line saying it is overwritten and, when ``clear``, remove its files of
    ``names`` (files only; folders among them are kept, their contents overwritten), so a
    run that stops early leaves none of the previous run's files. True if one was there.
    """
    found = check(path, force, names, what)
    if not found:
        return False
    print(f"{command}: --force: overwriting the previous {what} in {path}", flush=True)
    if clear:
        for n in found:
            p = Path(path) / n
            if p.is_file() or p.is_symlink():
                p.unlink()
    return True
