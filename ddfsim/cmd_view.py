"""``ddfsim view DIR``: open a run's Rerun recording (``DIR/recording.rrd``) in the viewer.

Starts the ``rerun`` viewer that ships with rerun-sdk (``python -m rerun FILE``). DIR may
also be the .rrd file itself. ``--web`` serves the web viewer instead (for a machine
without a display: open the printed address in a browser); ``--print`` only prints the
command. A missing recording is a one-line error, exit code 1.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
from pathlib import Path

RECORDING_FILE = "recording.rrd"  # common.viz.RECORDING_FILE, without importing rerun


def recording_path(target: Path) -> Path:
    """The .rrd of a run folder (or the file itself); FileNotFoundError with a hint if none."""
    path = target if target.suffix in (".rrd", ".rbl") else target / RECORDING_FILE
    if not path.is_file():
        if not target.exists():
            raise FileNotFoundError(f"{target}: no such run folder or file")
        raise FileNotFoundError(
            f"no recording at {path} (a run writes it: ddfsim run CONFIG --out {target})"
        )
    return path


def viewer_command(path: Path, web: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "rerun", str(path)]
    if web:
        cmd.append("--web-viewer")
    return cmd


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, help="run folder (holding recording.rrd) or an .rrd file")
    p.add_argument("--web", action="store_true",
                   help="serve the web viewer over HTTP instead of opening a window")
    p.add_argument("--print", dest="dry_run", action="store_true",
                   help="print the viewer command, do not start it")


def run(args: argparse.Namespace) -> int:
    try:
        path = recording_path(args.dir)
    except FileNotFoundError as exc:
        print(f"ddfsim view: {exc}", file=sys.stderr)
        return 1
    cmd = viewer_command(path, web=args.web)
    if args.dry_run:
        print(shlex.join(cmd))
        return 0
    return subprocess.call(cmd)
