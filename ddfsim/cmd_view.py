"""``ddfsim view DIR``: open a run's Rerun recording (``DIR/recording.rrd``) in the viewer.

Starts the ``rerun`` viewer that ships with rerun-sdk (``python -m rerun FILE``). DIR may
also be the .rrd file itself. ``--web`` serves the web viewer instead (for a machine
without a display, e.g. over SSH: open the printed address in a browser); ``--print`` only
prints the command. A missing recording, and on Linux a viewer window asked for without a
display (neither DISPLAY nor WAYLAND_DISPLAY set, no ``--web``), are one-line errors,
exit code 2.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path

from ddfsim.cli import UsageError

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


def has_display(environ=None, platform: str | None = None) -> bool:
    """Whether a viewer window can open: on Linux (and other X11 / Wayland systems) only
    with DISPLAY or WAYLAND_DISPLAY set; macOS and Windows always have one."""
    environ = os.environ if environ is None else environ
    platform = sys.platform if platform is None else platform
    if platform.startswith(("darwin", "win", "cygwin")):
        return True
    return bool(environ.get("DISPLAY") or environ.get("WAYLAND_DISPLAY"))


def viewer_command(path: Path, web: bool = False) -> list[str]:
    cmd = [sys.executable, "-m", "rerun", str(path)]
    if web:
        cmd.append("--web-viewer")
    return cmd


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.epilog = ("Without a display (no DISPLAY / WAYLAND_DISPLAY, e.g. over SSH) use --web: "
                "it serves the viewer over HTTP; open the printed address in a browser.")
    p.add_argument("dir", type=Path, help="run folder (holding recording.rrd) or an .rrd file")
    p.add_argument("--web", action="store_true",
                   help="serve the web viewer over HTTP instead of opening a window (for a "
                   "machine without a display, e.g. over SSH: open the printed address in a "
                   "browser)")
    p.add_argument("--print", dest="dry_run", action="store_true",
                   help="print the viewer command, do not start it")


def run(args: argparse.Namespace) -> int:
    try:
        path = recording_path(args.dir)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    cmd = viewer_command(path, web=args.web)
    if args.dry_run:
        print(shlex.join(cmd))
        return 0
    if not args.web and not has_display():
        raise UsageError(f"no display to open the viewer in (DISPLAY and WAYLAND_DISPLAY are "
                         f"unset): serve the web viewer instead, ddfsim view {args.dir} --web")
    return subprocess.call(cmd)
