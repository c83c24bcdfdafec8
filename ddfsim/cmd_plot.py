"""``ddfsim plot DIR [DIR ...] [--out FIGDIR] [--where KEY=VALUE ...]``: redraw the figures.

Reads ``DIR/metrics.csv`` (a sweep's tidy table, or a single run's metrics) and writes the
PNGs of :mod:`ddfsim.figures` to ``FIGDIR`` (default: the first ``DIR``). Several DIRs are
drawn together, e.g. the exploration-bound sweep and its unbiased control run. ``--where``
keeps only rows whose key column has that value, e.g. ``--where exploration.radius=none``
for the paper's unbounded Fig. 3.

A DIR that does not exist, holds no metrics.csv, or whose table cannot be read, and a
FIGDIR that cannot be written, are one-line errors, exit code 2.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from ddfsim import outdir
from ddfsim.cli import UsageError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, nargs="+",
                   help="sweep or run folders (or metrics.csv files), drawn together")
    p.add_argument("--out", type=Path, default=None, metavar="FIGDIR",
                   help="where the PNGs go (default: the first DIR)")
    p.add_argument("--where", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="keep rows with this key value (repeatable)")


def table_path(source: Path) -> Path:
    """The metrics.csv of a sweep or run folder (or the file itself); UsageError naming
    what is missing or unreadable."""
    if not source.exists():
        raise UsageError(f"{source}: no such folder or file")
    path = source / "metrics.csv" if source.is_dir() else source
    if not path.is_file():
        raise UsageError(f"{source}: no metrics.csv (a sweep or run folder has one: ddfsim "
                         "sweep / ddfsim run --out DIR)")
    try:
        path.read_text()  # whole: a bad byte anywhere is found here, naming the file
    except OSError as exc:
        raise UsageError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise UsageError(f"{path}: not a text file (not a ddfsim metrics table)") from None
    return path


def run(args: argparse.Namespace) -> int:
    from ddfsim.figures import write_figures

    where = {}
    for item in args.where:
        key, eq, value = item.partition("=")
        if not eq:
            raise UsageError(f"--where {item}: expected section.key=value")
        where[key.strip()] = value.strip()
    for source in args.dir:
        table_path(source)
    first = args.dir[0]
    if args.out is not None:
        outdir.check_writable(args.out)
    else:
        outdir.check_writable(first if first.is_dir() else first.parent, name="")
    try:
        paths = write_figures(args.dir, args.out, where)
    except (OSError, KeyError, ValueError, csv.Error) as exc:
        # The table's content: a missing column, no rows, a cell that is not a number.
        names = ", ".join(map(str, args.dir))
        if isinstance(exc, KeyError):
            key = str(exc.args[0]) if exc.args else ""
            msg = key if key.startswith("--where") else (
                f"{names}: no {key!r} column (not a ddfsim metrics table)")
        else:
            msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            if not any(msg.startswith(str(d)) for d in args.dir):
                msg = f"{names}: {msg}"
        raise UsageError(msg) from None
    for path in paths:
        print(path)
    return 0
