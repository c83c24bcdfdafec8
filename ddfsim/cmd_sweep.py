"""``ddfsim sweep CONFIG --vary section.key=v1,v2 ... --seeds N --out DIR``: a parameter grid.

Runs the cartesian product of every ``--vary`` (values are YAML scalars; ``none`` / ``null``
mean null) times ``--seeds`` consecutive seeds, in ``--jobs`` parallel processes, each
in memory mode into ``DIR/runs/<name>``; then writes the tidy table ``DIR/metrics.csv``,
``DIR/sweep.json`` and the figures (``ddfsim plot DIR`` redraws them), and ends with the
results table: one row per grid point (the varied keys' values), the seeds that finished,
the means over them of the landmark RMSEs local / neighborhood / centralized (m), of the
bytes delivered and of the wall time of a run (s).

A bad key or value, a ``--steps`` or ``run.steps`` below 1, or an ``--out`` that cannot be
written is exit code 2 before anything runs; so is an ``--out`` holding a previous sweep
(sweep.json, metrics.csv or runs/) unless ``--force`` is given. Exit code 1 if any run
failed.

Example (the paper's Fig. 3-6 grid, shortened)::

    ddfsim sweep paper_50.yaml --vary neighborhood.k=2,4,8 --vary exploration.radius=5,10,none \\
        --seeds 3 --steps 100 --out sweeps/paper --jobs 4
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from ddfsim import outdir
from ddfsim.cli import add_world_arguments, config_file, load_run_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p)
    p.add_argument("--vary", action="append", default=[], metavar="SECTION.KEY=V1,V2,...",
                   help="a swept key and its values (repeatable; the grid is the product)")
    p.add_argument("--seeds", type=int, default=1,
                   help="seeds per grid point: run.seed, run.seed + 1, ... (default 1)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="sweep folder: runs/, metrics.csv, sweep.json, figures")
    p.add_argument("--force", action="store_true",
                   help="overwrite a previous sweep in the sweep folder (refused without it)")
    p.add_argument("--jobs", type=int, default=None,
                   help=f"parallel runs (default: CPU count, here {os.cpu_count()})")
    p.add_argument("--no-figures", action="store_true", help="skip the PNGs")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from common.config import ConfigError
    from ddfsim.sweep import check_worlds, format_points, parse_vary, plan, run_sweep

    base = load_run_config(args)
    vary = parse_vary(args.vary)
    source = config_file(args)
    specs = plan(base, vary, args.seeds, source)  # every override checked before anything runs
    short = [v for v in vary.get("run.steps", []) if not isinstance(v, int) or v < 1]
    if short:
        raise ConfigError(f"{source} --vary run.steps={short[0]}: must be >= 1 to run")
    check_worlds(base, specs, source)  # and every world placed
    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs: must be >= 1, got {args.jobs}")
    outdir.prepare(args.out, "ddfsim sweep", force=args.force, names=outdir.SWEEP_FILES,
                   what="sweep")
    print(f"ddfsim sweep: {len(specs)} runs -> {args.out}")
    report = run_sweep(base, vary, args.out, seeds=args.seeds, jobs=args.jobs,
                       progress=not args.quiet, figures=not args.no_figures)
    print(f"ddfsim sweep: table {report['table']} ({len(specs) - len(report['failed'])} runs, "
          f"{report['wall_s']:.1f} s)")
    for path in report.get("figures", []):
        print(f"  {path}")
    print("ddfsim sweep: results, per grid point the means over its seeds:")
    print(format_points(report["points"]))
    if report["failed"]:
        print(f"ddfsim sweep: {len(report['failed'])} runs failed (see {args.out}/sweep.json)")
        return 1
    return 0
