"""Parameter sweeps: a grid of config overrides x seeds, run in parallel processes.

``plan`` expands ``--vary section.key=v1,v2 ...`` (the cartesian product, in the order the
keys were given) times ``seeds`` consecutive seeds from the base ``run.seed``, and checks
every override against the config before anything runs (a bad key or value is a one-line
ConfigError). ``run_sweep`` runs each point with ``ddfsim.runner.run_memory`` in a
``ProcessPoolExecutor`` (spawned workers: no forked gtsam or thread state) into
``OUT/runs/<name>``, then writes

- ``OUT/metrics.csv``: the tidy table, every run's metrics.csv rows with columns ``run``,
  one per varied key (plus ``neighborhood.k`` and ``exploration.radius`` always, which the
  figures group by), ``seed``, then the metric columns; a null value is written ``none``;
- ``OUT/sweep.json``: the plan, each run's status, wall time and summary, and ``points``:
  per grid point the means over its seeds (:func:`point_rows`; ``ddfsim sweep`` prints
  them as its results table, :func:`format_points`);
- the figures (``ddfsim.figures``), redrawn later with ``ddfsim plot OUT``.

A run that raises is reported (sweep.json, stderr) and left out of the table; the others
go on.
"""

from __future__ import annotations

import csv
import itertools
import json
import multiprocessing
import os
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import yaml

from common import gc_policy
from common.atomic import write_atomic
from common.config import Config, ConfigError
from ddfsim.figures import GROUP_KEYS, format_value
from world_server.scenario import PlacementError, make_scenario


@dataclass
class RunSpec:
    """One point of the sweep: its folder name, overrides (dotted keys) and seed."""

    name: str
    overrides: dict[str, Any]
    seed: int
    cells: dict[str, str] = field(default_factory=dict)  # the table's key columns


def parse_value(text: str) -> Any:
    """A --vary value: a YAML scalar, with ``none`` / ``null`` (any case) meaning null."""
    text = text.strip()
    if text.lower() in ("none", "null", "~"):
        return None
    try:
        value = yaml.safe_load(text)
    except yaml.YAMLError:
        raise ConfigError(f"--vary value {text!r} is not a YAML scalar") from None
    if isinstance(value, (list, dict)):
        raise ConfigError(f"--vary value {text!r}: expected a scalar")
    return value


def parse_vary(items: Sequence[str]) -> dict[str, list[Any]]:
    """``["neighborhood.k=2,4,8", ...]`` -> ``{"neighborhood.k": [2, 4, 8], ...}``."""
    out: dict[str, list[Any]] = {}
    for item in items or []:
        key, eq, values = item.partition("=")
        key = key.strip()
        if not eq or "." not in key or not values.strip():
            raise ConfigError(f"--vary {item}: expected section.key=v1,v2,...")
        if key in out:
            raise ConfigError(f"--vary {key}: given twice")
        parsed = [parse_value(v) for v in values.split(",") if v.strip()]
        if len({format_value(v) for v in parsed}) != len(parsed):
            raise ConfigError(f"--vary {item}: repeated value")
        out[key] = parsed
    return out


def _name(cells: dict[str, str]) -> str:
    # "neighborhood.k=2__exploration.radius=none__seed=0": readable, shell-safe, unique.
    return "__".join(f"{k}={v}" for k, v in cells.items()).replace("/", "_")


def plan(base: Config, vary: dict[str, list[Any]], seeds: int = 1,
         source: str | None = None) -> list[RunSpec]:
    """Every (grid point, seed), each validated against ``base``; ConfigError if not.

    ``source`` (the base config's file) starts every message."""
    pre = f"{source} " if source else ""
    if seeds < 1:
        raise ConfigError(f"--seeds: must be >= 1, got {seeds}")
    if "run.seed" in vary and seeds != 1:
        raise ConfigError("--vary run.seed and --seeds > 1 both set the seed: use one")
    for key, values in vary.items():
        for v in values:
            base.with_overrides({key: v}, source=f"{pre}--vary {key}={format_value(v)}")
    keys = list(vary)
    specs = []
    for combo in itertools.product(*(vary[k] for k in keys)) if keys else [()]:
        point = dict(zip(keys, combo, strict=True))
        seed_list = [point["run.seed"]] if "run.seed" in point else [
            base.run.seed + i for i in range(seeds)
        ]
        for seed in seed_list:
            overrides = {**point, "run.seed": seed}
            # Whole combination (keys may interact, e.g. bounds checked against each other).
            cfg = base.with_overrides(overrides, source=f"{pre}--vary " + ", ".join(
                f"{k}={format_value(v)}" for k, v in point.items()))
            cells = {k: format_value(v) for k, v in point.items() if k != "run.seed"}
            name_cells = dict(cells)
            for key in GROUP_KEYS:
                if key not in cells:
                    section, _, attr = key.partition(".")
                    cells[key] = format_value(getattr(getattr(cfg, section), attr))
            specs.append(RunSpec(_name({**name_cells, "seed": str(seed)}), overrides, seed,
                                 cells))
    return specs


def check_worlds(base: Config, specs: Sequence[RunSpec], source: str | None = None) -> None:
    """Draw every run's world as the run will (deterministic from its seed): a
    PlacementError (a ConfigError) naming every run whose world cannot be placed, and why
    for the first, before any run starts. ``source``: the base config's file."""
    bad: list[tuple[RunSpec, PlacementError]] = []
    for spec in specs:
        try:
            make_scenario(base.with_overrides(spec.overrides))
        except PlacementError as exc:
            bad.append((spec, exc))
    if bad:
        names = ", ".join(sp.name for sp, _ in bad[:3]) + (", ..." if len(bad) > 3 else "")
        raise PlacementError(
            f"{source + ' ' if source else ''}--vary: the world of {len(bad)} of {len(specs)} "
            f"runs cannot be placed ({names}); {bad[0][0].name}: {bad[0][1]}")


def _run_one(base: Config, spec: RunSpec, out_dir: str, run_fn: Callable | None) -> dict:
    """Worker: one run; never raises (a failure comes back as text)."""
    t0 = time.perf_counter()
    gc_policy.tune()  # a worker process does not run the command line's main
    try:
        cfg = base.with_overrides(spec.overrides)
        if run_fn is None:
            from ddfsim.runner import run_memory as run_fn
        summary = run_fn(cfg, Path(out_dir))
        return {"name": spec.name, "status": "ok", "wall_s": time.perf_counter() - t0,
                "summary": summary}
    except BaseException as exc:  # noqa: BLE001 - reported per run, the sweep goes on
        return {"name": spec.name, "status": "failed", "wall_s": time.perf_counter() - t0,
                "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


def write_table(out: Path, specs: Sequence[RunSpec], ok: set[str]) -> Path:
    """OUT/metrics.csv: every successful run's rows with run, key and seed columns."""
    key_cols: list[str] = []
    for s in specs:
        key_cols += [k for k in s.cells if k not in key_cols]
    path = out / "metrics.csv"
    header_written = False
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        metric_cols: list[str] | None = None
        for s in specs:
            if s.name not in ok:
                continue
            with open(out / "runs" / s.name / "metrics.csv", newline="") as rf:
                reader = csv.reader(rf)
                header = next(reader)
                if metric_cols is None:
                    metric_cols = header
                if header != metric_cols:
                    raise ValueError(f"{s.name}: metrics.csv columns differ from the others")
                if not header_written:
                    w.writerow(["run", *key_cols, "seed", *metric_cols])
                    header_written = True
                prefix = [s.name, *[s.cells.get(k, "") for k in key_cols], s.seed]
                for row in reader:
                    w.writerow(prefix + row)
        if not header_written:
            w.writerow(["run", *key_cols, "seed"])
    return path


def _run_pool(base, specs, out: Path, jobs: int, run_fn, results: dict, bar) -> list[RunSpec]:
    """Run ``specs`` in one spawned pool; return those left unfinished by a broken pool."""
    ctx = multiprocessing.get_context("spawn")
    unfinished = []
    with ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
        futures = {pool.submit(_run_one, base, s, str(out / "runs" / s.name), run_fn): s
                   for s in specs}
        for fut in as_completed(futures):
            try:
                res = fut.result()
            except BrokenProcessPool:
                unfinished.append(futures[fut])
                continue
            results[res["name"]] = res
            if res["status"] != "ok":
                print(f"ddfsim sweep: {res['name']} failed: {res['error']}", file=sys.stderr)
            bar.update(1)
    return unfinished


def run_sweep(
    base: Config,
    vary: dict[str, list[Any]],
    out: str | Path,
    seeds: int = 1,
    jobs: int | None = None,
    progress: bool = True,
    figures: bool = True,
    run_fn: Callable | None = None,
) -> dict:
    """Run the sweep; write the table, sweep.json and figures; return sweep.json's dict.

    ``run_fn(cfg, out_dir) -> summary`` replaces ``run_memory`` (tests); it must be a
    module-level function (workers are spawned and import it).
    """
    from tqdm import tqdm

    specs = plan(base, vary, seeds)
    out = Path(out)
    (out / "runs").mkdir(parents=True, exist_ok=True)
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(specs)))
    results: dict[str, dict] = {}
    t0 = time.perf_counter()
    bar = tqdm(total=len(specs), unit="run", desc="sweep", disable=not progress)
    pending = list(specs)
    # A worker killed by a signal (a native crash) breaks the whole pool: the unfinished
    # runs get one more pool; still unfinished after that, they are reported failed.
    for _attempt in range(2):
        pending = _run_pool(base, pending, out, jobs, run_fn, results, bar)
        if not pending:
            break
    for s in pending:
        results[s.name] = {"name": s.name, "status": "failed", "wall_s": 0.0,
                           "error": "worker process died (twice)"}
        print(f"ddfsim sweep: {s.name} failed: worker process died", file=sys.stderr)
    bar.close()
    ok = {n for n, r in results.items() if r["status"] == "ok"}
    table = write_table(out, specs, ok)
    report = {
        "vary": {k: [format_value(v) for v in vs] for k, vs in vary.items()},
        "seeds": seeds,
        "jobs": jobs,
        "wall_s": time.perf_counter() - t0,
        "table": str(table),
        "runs": [{**asdict(s), **{k: v for k, v in results[s.name].items() if k != "name"}}
                 for s in specs],
        "failed": sorted(set(results) - ok),
    }
    report["points"] = point_rows(report)
    write_atomic(out / "sweep.json", json.dumps(report, indent=2, default=str))
    if figures and ok:
        from ddfsim.figures import write_figures

        report["figures"] = [str(p) for p in write_figures(out)]
    return report


# The mean columns of the results table: (header, field of point_rows, number format).
POINT_COLUMNS = (
    ("RMSE local m", "rmse_local_m", "{:.3f}"),
    ("RMSE neighborhood m", "rmse_neighborhood_m", "{:.3f}"),
    ("RMSE centralized m", "rmse_centralized_m", "{:.3f}"),
    ("bytes delivered", "bytes_delivered", "{:,.0f}"),
    ("wall s/run", "wall_s", "{:.1f}"),
)


def _mean(values: list) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return sum(vals) / len(vals) if vals else None


def point_rows(report: dict) -> list[dict]:
    """One row per grid point of a sweep report (:func:`run_sweep`'s dict), in plan order:
    ``cells`` (the varied keys' values, as in the table; ``run.seed`` is not a point key),
    ``seeds`` (runs that finished), ``failed`` (runs that did not), the means over the
    finished runs of the landmark RMSEs ``rmse_local_m`` / ``rmse_neighborhood_m`` /
    ``rmse_centralized_m`` (m; None when no run had one), ``bytes_delivered`` (bytes) and
    ``wall_s`` (s per run, the run's whole time in its worker process)."""
    keys = [k for k in report["vary"] if k != "run.seed"]
    groups: dict[tuple, list[dict]] = {}
    for r in report["runs"]:
        groups.setdefault(tuple(r["cells"].get(k, "") for k in keys), []).append(r)
    rows = []
    for point, runs in groups.items():
        ok = [r for r in runs if r["status"] == "ok"]
        sums = [r["summary"] for r in ok]
        rmse = {k: _mean([(s.get("landmark_rmse_m") or {}).get(k) for s in sums])
                for k in ("local", "neighborhood", "centralized")}
        rows.append({
            "cells": dict(zip(keys, point, strict=True)),
            "seeds": len(ok),
            "failed": len(runs) - len(ok),
            "rmse_local_m": rmse["local"],
            "rmse_neighborhood_m": rmse["neighborhood"],
            "rmse_centralized_m": rmse["centralized"],
            "bytes_delivered": _mean([s.get("bytes_delivered") for s in sums]),
            "wall_s": _mean([r["wall_s"] for r in ok]),
        })
    return rows


def format_points(rows: Sequence[dict]) -> str:
    """The results table of :func:`point_rows`: a header line, then one line per point
    (the varied keys, seeds, mean RMSEs in m, mean bytes delivered, wall s per run);
    columns separated by two spaces, numbers right-aligned, ``n/a`` where a mean has no
    value."""
    keys = list(rows[0]["cells"]) if rows else []
    header = [*(keys or ["point"]), "seeds", *(c for c, _, _ in POINT_COLUMNS)]
    lines = []
    for r in rows:
        seeds = str(r["seeds"]) + (f" ({r['failed']} failed)" if r["failed"] else "")
        nums = ["n/a" if r[f] is None else fmt.format(r[f]) for _, f, fmt in POINT_COLUMNS]
        lines.append([*(r["cells"].values() if keys else ["all runs"]), seeds, *nums])
    widths = [max(len(str(x)) for x in col) for col in zip(header, *lines, strict=True)]
    nkeys = len(keys or ["point"])

    def fmt_line(cells: Sequence[str]) -> str:
        return "  ".join(str(c).ljust(w) if i < nkeys else str(c).rjust(w)
                         for i, (c, w) in enumerate(zip(cells, widths, strict=True))).rstrip()

    return "\n".join([fmt_line(header), *(fmt_line(c) for c in lines)])
