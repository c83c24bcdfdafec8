"""``ddfsim plot DIR [DIR ...] [--out FIGDIR] [--where KEY=VALUE ...]``: redraw the figures.

Reads ``DIR/metrics.csv`` (a sweep's tidy table, or a single run's metrics) and writes the
PNGs of :mod:`ddfsim.figures` to ``FIGDIR`` (default: the first ``DIR``). Several DIRs are
drawn together, e.g. the exploration-bound sweep and its unbiased control run. ``--where``
keeps only rows whose key column has that value, e.g. ``--where exploration.radius=none``
for the paper's unbounded Fig. 3.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, nargs="+",
                   help="sweep or run folders (or metrics.csv files), drawn together")
    p.add_argument("--out", type=Path, default=None, metavar="FIGDIR",
                   help="where the PNGs go (default: the first DIR)")
    p.add_argument("--where", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="keep rows with this key value (repeatable)")


def run(args: argparse.Namespace) -> int:
    from ddfsim.figures import write_figures

    where = {}
    for item in args.where:
        key, eq, value = item.partition("=")
        if not eq:
            print(f"ddfsim plot: --where {item}: expected section.key=value", file=sys.stderr)
            return 2
        where[key.strip()] = value.strip()
    try:
        paths = write_figures(args.dir, args.out, where)
    except (FileNotFoundError, KeyError, ValueError) as exc:
        msg = exc.args[0] if exc.args else str(exc)
        print(f"ddfsim plot: {msg}", file=sys.stderr)
        return 1
    for path in paths:
        print(path)
    return 0
