"""Resilience sweep: message drops with and without a kill-restart and a partition.

    python bench/faults_sweep.py --out sweeps/faults [--seeds 3] [--jobs 2] [--reuse]

Runs six ``ddfsim sweep`` grids of ``launch_configs/faults.yaml`` over
``comms.drop_probability`` = 0, 0.1, ..., 0.5: its faults (robot 2's agent killed at step
60 and back at 120 from its checkpoint, a partition for steps 140-159), the same faults
with robot 2 back from nothing (``faults.restart_from=neighbours``: it starts over and
takes its map back from its neighbours' caches), or none (``faults.*=null``), each with
unlabeled and with known (oracle) association, into
``OUT/<faults|start_over|none>_<association>``.
Then prints, per grid point, the final step's local and neighborhood landmark RMSE (mean
over robots x seeds; in brackets the worst) for all robots and for robot 2 alone, and
draws ``OUT/faults_sweep.png``: left, the mean final neighborhood RMSE of all robots
against the drop probability, a line per (faults, association); right, robot 2's final
local RMSE, one dot per seed and the mean. For the start-over grids it also prints in how
many runs robot 2 took its map back, and how many steps after coming back. ``--reuse``
skips the grids whose folder holds a finished sweep.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DROPS = "0,0.1,0.2,0.3,0.4,0.5"
CONDITIONS = {
    "faults": [],
    "start_over": ["--set", "faults.restart_from=neighbours"],
    "none": ["--set", "faults.kill=null", "--set", "faults.restart=null",
             "--set", "faults.partition=null"],
}
ASSOCIATIONS = ("unlabeled", "known")
REJOINED = 2  # the robot faults.yaml kills and restarts


def run_grid(out: Path, extra: list[str], seeds: int, jobs: int, reuse: bool) -> None:
    if reuse and (out / "sweep.json").is_file():
        return
    cmd = [sys.executable, "-m", "ddfsim", "sweep", str(ROOT / "launch_configs/faults.yaml"),
           *extra, "--vary", f"comms.drop_probability={DROPS}", "--seeds", str(seeds),
           "--out", str(out), "--force", "--quiet", "--no-figures", "--jobs", str(jobs)]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def final_rows(folder: Path) -> list[dict]:
    """The rows of each run's last step (every robot) of a sweep's tidy metrics.csv."""
    with open(folder / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    last = max(int(r["step"]) for r in rows)
    return [r for r in rows if int(r["step"]) == last]


def took_back(folder: Path) -> list[int | None]:
    """Per run of a sweep: the steps from robot ``REJOINED``'s return to the step it took
    its map back (summary.json ``rejoined``), None when it never did."""
    out = []
    for path in sorted((folder / "runs").glob("*/summary.json")):
        (ev,) = json.loads(path.read_text())["rejoined"][str(REJOINED)]
        at = ev.get("map_back_at")
        out.append(None if at is None else at - ev["back_from"])
    return out


def _values(rows: list[dict], col: str) -> np.ndarray:
    return np.array([float(r[col]) for r in rows if r[col] not in ("", "nan")])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--reuse", action="store_true")
    args = ap.parse_args(argv)
    results: dict[tuple[str, str], dict[str, list]] = {}
    for cond, extra in CONDITIONS.items():
        for assoc in ASSOCIATIONS:
            folder = args.out / f"{cond}_{assoc}"
            run_grid(folder, [*extra, "--set", f"association.mode={assoc}"], args.seeds,
                     args.jobs, args.reuse)
            rows = final_rows(folder)
            drops = sorted({float(r["comms.drop_probability"]) for r in rows})
            results[(cond, assoc)] = {"drops": drops, "rows": [
                [r for r in rows if float(r["comms.drop_probability"]) == d] for d in drops]}
    print("final step, mean over robots x seeds [worst]; robot 2 = the one killed and "
          "restarted, mean over seeds [worst]")
    print(f"{'faults':10} {'association':11} {'drop':>5} {'local m':>14} {'neighborhood m':>14} "
          f"{'robot 2 local':>14} {'robot 2 nb':>14}")
    for (cond, assoc), res in results.items():
        for d, rows in zip(res["drops"], res["rows"], strict=True):
            loc, nb = _values(rows, "rmse_local_m"), _values(rows, "rmse_neighborhood_m")
            mine = [r for r in rows if int(r["robot"]) == REJOINED]
            l2, n2 = _values(mine, "rmse_local_m"), _values(mine, "rmse_neighborhood_m")
            print(f"{cond:10} {assoc:11} {d:5.1f} " + " ".join(
                f"{v.mean():6.3f} [{v.max():5.2f}]" for v in (loc, nb, l2, n2)))
    for assoc in ASSOCIATIONS:
        back = took_back(args.out / f"start_over_{assoc}")
        got = [b for b in back if b is not None]
        print(f"start over, {assoc}: robot {REJOINED} took its map back in {len(got)} of "
              f"{len(back)} runs" + (f", {min(got)}-{max(got)} steps (median "
                                     f"{int(np.median(got))}) after coming back" if got else ""))
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4.8))
    colors = {"faults": "C3", "start_over": "C2", "none": "C0"}
    names = {"faults": "kill-restart (checkpoint) + partition",
             "start_over": "kill-restart (start over) + partition", "none": "no faults"}
    for i, (key, res) in enumerate(results.items()):
        color, ls = colors[key[0]], "-" if key[1] == "unlabeled" else "--"
        label = f"{names[key[0]]}, {key[1]} association"
        mean = [_values(rows, "rmse_neighborhood_m").mean() for rows in res["rows"]]
        ax.plot(res["drops"], mean, color=color, ls=ls, marker="o", label=label)
        mine = [_values([r for r in rows if int(r["robot"]) == REJOINED], "rmse_local_m")
                for rows in res["rows"]]
        ax2.plot(res["drops"], [v.mean() for v in mine], color=color, ls=ls, label=label)
        for d, v in zip(res["drops"], mine, strict=True):
            ax2.scatter(np.full(v.shape, d + 0.006 * (i - 2.5)), v, color=color, s=12)
    ax.set_xlabel("comms.drop_probability")
    ax.set_ylabel("final neighborhood landmark RMSE [m], mean of all robots")
    ax2.set_xlabel("comms.drop_probability")
    ax2.set_ylabel("robot 2's final local landmark RMSE [m] (dots: seeds)")
    ax2.set_yscale("log")
    fig.suptitle("launch_configs/faults.yaml: 8 robots x 200 steps; robot 2 killed at step 60, "
                 "back at 120 (from its journal, or starting over), partition 0-3 | 4-7 for "
                 f"steps 140-159; {args.seeds} seeds", fontsize=9)
    for a in (ax, ax2):
        a.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    path = args.out / "faults_sweep.png"
    fig.savefig(path, dpi=110)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
