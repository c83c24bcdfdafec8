"""Results table of the MRCLAM replay: both association modes through ``ddfsim replay``.

    python bench/mrclam_replay.py [DATASET_DIR] [--out runs/mrclam_replay] [--jobs 2]
        [--config mrclam.yaml] [--set section.key=value ...] [--steps N|all]

Runs ``ddfsim replay mrclam DATASET_DIR --set association.mode=M --out OUT/M`` for M in
``known`` and ``unlabeled`` (``--jobs 2``: both at once, one process each; wall times then
include the other run's load, CPU times do not much), then prints one markdown table row
per mode: landmark RMSE (local / neighborhood / centralized, after the scorer's rigid fit),
the online trajectory error against Vicon, local association and correspondence precision,
bytes delivered, wall and CPU time. The run folders stay in OUT for ``ddfsim view``.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import json
import subprocess
import sys
from pathlib import Path

DEFAULT_DATA = Path(__file__).resolve().parents[2] / "shared/data/mrclam6"
MODES = ("known", "unlabeled")


def command(data: Path, mode: str, out: Path, args: argparse.Namespace) -> list[str]:
    """The ``ddfsim replay`` command line of one mode."""
    cmd = [sys.executable, "-m", "ddfsim", "replay", "mrclam", str(data), "--quiet",
           "--set", f"association.mode={mode}", "--out", str(out / mode)]
    if args.config:
        cmd += ["--config", args.config]
    if args.steps:
        cmd += ["--steps", args.steps]
    for item in args.set:
        cmd += ["--set", item]
    return cmd


def row(mode: str, s: dict) -> str:
    rm = s["landmark_rmse_m"]
    return (
        f"| {mode} | {rm['local']:.3f} | {rm['neighborhood']:.3f} | {rm['centralized']:.3f} "
        f"| {_f(s.get('trajectory_rmse_m'))} / {_f(s.get('trajectory_rmse_fit_m'))} "
        f"| {s['local_association']['precision']:.3f} / {s['local_association']['recall']:.3f} "
        f"| {s['correspondences']['precision']:.3f} / {s['correspondences']['recall']:.3f} "
        f"| {s['bytes_delivered'] / 1e6:.1f} | {s['wall_s']:.0f} | {s.get('cpu_s', 0):.0f} |"
    )


def _f(x) -> str:
    return "n/a" if x is None else f"{x:.3f}"


HEADER = (
    "| association | landmark RMSE local (m) | neighborhood (m) | centralized (m) "
    "| trajectory RMSE vs Vicon, scoring frame / own fit (m) | local assoc. P / R "
    "| correspondences P / R | MB delivered | wall (s) | CPU (s) |\n"
    "|---|---|---|---|---|---|---|---|---|---|"
)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("data", nargs="?", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=Path("runs/mrclam_replay"))
    ap.add_argument("--jobs", type=int, default=1, choices=(1, 2))
    ap.add_argument("--config", default=None)
    ap.add_argument("--steps", default=None)
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
    args = ap.parse_args()
    cmds = {m: command(args.data, m, args.out, args) for m in MODES}
    for m, c in cmds.items():
        print(f"{m}: {' '.join(c[2:])}", flush=True)
    if args.jobs == 2:
        procs = {m: subprocess.Popen(c) for m, c in cmds.items()}
        codes = {m: p.wait() for m, p in procs.items()}
    else:
        codes = {m: subprocess.run(c).returncode for m, c in cmds.items()}
    if any(codes.values()):
        print(f"failed: {codes}", file=sys.stderr)
        return 1
    print(HEADER)
    for m in MODES:
        print(row(m, json.loads((args.out / m / "summary.json").read_text())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
