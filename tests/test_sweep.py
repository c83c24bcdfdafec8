"""Sweeps (ddfsim/sweep.py) and their figures (ddfsim/figures.py).

A reduced sweep (2 values x 2 values, 1 seed) writes the tidy table and every figure PNG, and
every plotted series (read back from the figures' Line2D data) equals the aggregate this
file computes independently from the table with the csv module. The grid runs once with a
stand-in runner (a deterministic metrics.csv per config: fast, no gtsam) and once for real
(3 robots, a few steps, ``run_memory``) when the agents exist.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from figure_util import assert_series, lines_of, mean_by_step

from common import config as cfgmod
from common.config import ConfigError
from ddfsim import figures as F
from ddfsim.sweep import parse_value, parse_vary, plan, run_sweep
from world_server.recorder import METRIC_COLUMNS

VARY = ["neighborhood.k=2,4", "exploration.radius=5,none"]


def fake_run(cfg, out_dir: Path) -> dict:
    """Stand-in for run_memory: a metrics.csv whose values depend on K, bound and seed.

    Module level, so the sweep's spawned workers can import it."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    k = cfg.neighborhood.k
    bound = cfg.exploration.radius or 12.0
    g = np.random.default_rng([cfg.run.seed, k, int(bound)])
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(METRIC_COLUMNS)
        for step in range(cfg.run.steps):
            for r in range(cfg.robots.count):
                n = int(min(step, bound) * k + g.integers(0, 4))
                row = dict.fromkeys(METRIC_COLUMNS, "")
                row.update(
                    step=step, robot=r, local_landmarks=n // 2, neighborhood_robots=k,
                    neighborhood_landmarks=n, correspondences=n // 3,
                    neighborhood_iterations=2, neighborhood_time_s=f"{1e-4 * n * k:.6f}",
                    local_time_s="0.001", condense_time_s="0.0005",
                    bytes_in=int(g.integers(0, 3)) * 100 * n, messages_in=1, cache_size=1,
                    rmse_local_m=f"{0.1 + 0.01 * g.random():.6f}" if step >= 1 else "",
                    rmse_neighborhood_m=f"{0.08 + 0.01 * g.random():.6f}" if step >= 2 else "",
                    nees_neighborhood="2.0",
                    rmse_centralized_m="0.05" if step % 4 == 0 else "",
                )
                w.writerow([row[c] for c in METRIC_COLUMNS])
    summary = {"robots": cfg.robots.count, "steps": cfg.run.steps}
    (out / "summary.json").write_text(json.dumps(summary))
    return summary


# --- independent aggregates (csv module, plain Python) -----------------------------------


def read_rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def cumulative_kb(rows):
    """Per row index, cumulative bytes_in (kB) of its (run, robot) up to its step."""
    by = defaultdict(list)
    for i, r in enumerate(rows):
        by[(r.get("run", ""), r["robot"])].append(i)
    out = {}
    for idx in by.values():
        total = 0.0
        for i in sorted(idx, key=lambda i: int(rows[i]["step"])):
            total += float(rows[i]["bytes_in"] or 0) / 1000.0
            out[i] = total
    return out


def k_label(v):
    return f"K = {v}"


def bound_label(v):
    return "unbiased (unbounded)" if v == "none" else f"radius {v} m"


def config_label(k, radius):
    return f"K={k}, " + ("unbounded" if radius == "none" else f"r={radius} m")


def check_figures(out: Path):
    """Every PNG exists and every drawn series equals the table's aggregate."""
    for name in F.FIGURE_FILES:
        assert (out / name).stat().st_size > 10_000, name
    rows = read_rows(out / "metrics.csv")
    figs = F.make_figures(F.read_table(out))
    ks = sorted({r["neighborhood.k"] for r in rows}, key=int)
    bounds = sorted({r["exploration.radius"] for r in rows},
                    key=lambda v: (v == "none", float(v) if v != "none" else 0))
    assert len(ks) == 2 and len(bounds) == 2

    # Every run config is its own line (nothing pooled): fig3 coloured by K, fig4-6 by bound.
    lines = lines_of(figs["fig3_neighborhood_time.png"].axes[0])
    assert set(lines) == {f"{k_label(k)}, {bound_label(b)}" for k in ks for b in bounds}
    for k in ks:
        for b in bounds:
            sub = [r for r in rows if r["neighborhood.k"] == k and r["exploration.radius"] == b]
            assert_series(lines[f"{k_label(k)}, {bound_label(b)}"],
                          mean_by_step(sub, "neighborhood_time_s", 1e3))

    for name, column, scale in (("fig4_neighborhood_size.png", "neighborhood_landmarks", 1.0),
                                ("fig5_message_size.png", "bytes_in", 1e-3),
                                ("fig6_correspondences.png", "correspondences", 1.0)):
        lines = lines_of(figs[name].axes[0])
        assert set(lines) == {f"{bound_label(b)}, {k_label(k)}" for b in bounds for k in ks}, name
        for b in bounds:
            for k in ks:
                sub = [r for r in rows
                       if r["exploration.radius"] == b and r["neighborhood.k"] == k]
                assert_series(lines[f"{bound_label(b)}, {k_label(k)}"],
                              mean_by_step(sub, column, scale))
        # The band is the 10-90th percentile: its extent matches the table's (the first
        # line drawn: the first bound, the first K).
        band = figs[name].axes[0].collections[0].get_paths()[0].vertices[:, 1]
        sub = [r for r in rows
               if r["exploration.radius"] == bounds[0] and r["neighborhood.k"] == ks[0]]
        by_step = defaultdict(list)
        for r in sub:
            by_step[int(r["step"])].append(float(r[column]) * scale)
        hi = max(np.percentile(v, 90) for v in by_step.values())
        np.testing.assert_allclose(band.max(), hi, rtol=1e-9)

    acc = figs["accuracy.png"]
    panels = {ax.get_title(): ax for ax in acc.axes if ax.get_visible()}
    cfg_cnt = 0
    for k in ks:
        for b in bounds:
            sub = [r for r in rows if r["neighborhood.k"] == k and r["exploration.radius"] == b]
            lines = lines_of(panels[config_label(k, b)])
            assert_series(lines["local map"], mean_by_step(sub, "rmse_local_m"))
            assert_series(lines["neighborhood map"], mean_by_step(sub, "rmse_neighborhood_m"))
            central = mean_by_step(sub, "rmse_centralized_m")
            assert central, "centralized RMSE never filled"
            assert_series(lines[F.CENTRAL_ALL], central)
            cfg_cnt += 1
    assert cfg_cnt == 4

    lines = lines_of(figs["bytes_vs_accuracy.png"].axes[0])
    cum = cumulative_kb(rows)
    for k in ks:
        for b in bounds:
            idx = [i for i, r in enumerate(rows) if r["neighborhood.k"] == k
                   and r["exploration.radius"] == b and r["rmse_neighborhood_m"] != ""]
            xs, ys = defaultdict(list), defaultdict(list)
            for i in idx:
                s = int(rows[i]["step"])
                xs[s].append(cum[i])
                ys[s].append(float(rows[i]["rmse_neighborhood_m"]))
            x, y = lines[config_label(k, b)]
            np.testing.assert_allclose(x, [np.mean(xs[s]) for s in sorted(xs)], rtol=1e-9)
            np.testing.assert_allclose(y, [np.mean(ys[s]) for s in sorted(ys)], rtol=1e-9)


# --- tests -------------------------------------------------------------------------------


def test_parse_vary_values():
    assert parse_vary(["neighborhood.k=2,4,8", "exploration.radius=5,10.5,none"]) == {
        "neighborhood.k": [2, 4, 8], "exploration.radius": [5, 10.5, None]
    }
    assert parse_value("none") is None and parse_value("Null") is None
    assert parse_value("8") == 8 and parse_value("0.5") == 0.5 and parse_value("true") is True
    with pytest.raises(ConfigError, match="repeated value"):
        parse_vary(["exploration.radius=none,null"])
    with pytest.raises(ConfigError, match="given twice"):
        parse_vary(["neighborhood.k=2", "neighborhood.k=4"])
    with pytest.raises(ConfigError, match="expected section.key"):
        parse_vary(["k=2,4"])


def test_plan_grid_names_and_validation():
    base = cfgmod.load(None, {"run.seed": 7})
    specs = plan(base, parse_vary(["neighborhood.k=2,4,8", "exploration.radius=5,10,none"]), 3)
    assert len(specs) == 27
    assert len({s.name for s in specs}) == 27
    assert {s.seed for s in specs} == {7, 8, 9}
    s = specs[0]
    assert s.name == "neighborhood.k=2__exploration.radius=5__seed=7"
    assert s.cells == {"neighborhood.k": "2", "exploration.radius": "5"}
    assert specs[2].overrides["run.seed"] == 9
    with pytest.raises(ConfigError, match="unknown key 'neighborhood.kk'.*did you mean 'k'"):
        plan(base, parse_vary(["neighborhood.kk=2"]))
    with pytest.raises(ConfigError, match="unknown section"):
        plan(base, parse_vary(["neighbourhood.k=2"]))
    with pytest.raises(ConfigError, match="neighborhood.k"):
        plan(base, parse_vary(["neighborhood.k=two"]))


def test_bad_vary_is_exit_2_before_anything_runs(tmp_path, capsys):
    from ddfsim.cli import main

    out = tmp_path / "sw"
    rc = main(["sweep", "default.yaml", "--vary", "neighborhood.kk=2,4", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config error" in err[0] and "neighborhood.kk" in err[0]
    assert "default.yaml --vary neighborhood.kk" in err[0]  # the base file, then the flag
    assert not out.exists()


def test_unplaceable_world_stops_the_sweep_before_anything_runs(tmp_path, capsys):
    # Each point passes the config's packing bound; at 10 m random placement cannot reach
    # 100 landmarks 1 m apart (tests/test_scenario.py), so that point's world cannot be drawn.
    from ddfsim.cli import main

    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("world: {size: 10.0, obstacles: 0, min_landmark_separation: 1.0, "
                   "placement_tries: 300}\nrobots: {count: 2}\n")
    out = tmp_path / "sw"
    rc = main(["sweep", str(cfg), "--vary", "world.landmarks=5,100", "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert err[0].startswith(f"ddfsim sweep: config error: {cfg} --vary: the world of 1 of 2 "
                             "runs cannot be placed (world.landmarks=100__seed=0)"), err[0]
    assert "world.landmarks: placed" in err[0]
    assert not out.exists()


def test_reduced_sweep_with_stand_in_runner(tmp_path):
    base = cfgmod.load(None, {"robots.count": 3, "run.steps": 12})
    out = tmp_path / "sw"
    report = run_sweep(base, parse_vary(VARY), out, seeds=2, jobs=2, progress=False,
                       run_fn=fake_run)
    assert report["failed"] == []
    assert len(report["runs"]) == 8
    rows = read_rows(out / "metrics.csv")
    assert list(rows[0])[:5] == ["run", "neighborhood.k", "exploration.radius", "seed", "step"]
    assert len(rows) == 8 * 12 * 3
    assert {r["seed"] for r in rows} == {"0", "1"}
    check_figures(out)
    # ``ddfsim plot`` redraws the same files from the table.
    from ddfsim.cli import main

    for name in F.FIGURE_FILES:
        (out / name).unlink()
    assert main(["plot", str(out)]) == 0
    assert all((out / name).exists() for name in F.FIGURE_FILES)


def test_figures_say_when_the_grouping_key_was_not_varied(tmp_path):
    base = cfgmod.load(None, {"robots.count": 2, "run.steps": 6})
    out = tmp_path / "sw"
    run_sweep(base, parse_vary(["exploration.radius=5,none"]), out, jobs=1, progress=False,
              figures=False, run_fn=fake_run)
    figs = F.make_figures(F.read_table(out))
    ax = figs["fig3_neighborhood_time.png"].axes[0]
    assert "neighborhood.k not varied" in ax.get_title()
    # K was not varied, so the varied key (the bound) gives the lines.
    assert list(lines_of(ax)) == [bound_label("5"), bound_label("none")]
    assert f"K={base.neighborhood.k}" in ax.get_title()
    # A single run folder plots too (its config.yaml gives the keys).
    run_dir = next((out / "runs").iterdir())
    (run_dir / "config.yaml").write_text("neighborhood:\n  k: 4\nexploration:\n  radius: 5\n")
    paths = F.write_figures(run_dir, tmp_path / "one")
    assert len(paths) == len(F.FIGURE_FILES)


def test_plot_draws_a_sweep_and_a_separate_run_together(tmp_path):
    """The exploration-bound study: a sweep over radii plus the unbiased control, a run of
    its own (other keys), drawn by one ``ddfsim plot A B``: one line per bound, each the
    mean of exactly its rows."""
    from ddfsim.cli import main

    base = cfgmod.load(None, {"robots.count": 3, "run.steps": 8})
    sweep = tmp_path / "bound"
    run_sweep(base, parse_vary(["exploration.radius=5,10"]), sweep, jobs=1, progress=False,
              figures=False, run_fn=fake_run)
    control = tmp_path / "unbiased"
    fake_run(base, control)
    (control / "config.yaml").write_text(
        "neighborhood:\n  k: 5\nexploration:\n  radius: null\nrun:\n  seed: 0\n")
    figdir = tmp_path / "figs"
    assert main(["plot", str(sweep), str(control), "--out", str(figdir)]) == 0
    assert all((figdir / name).exists() for name in F.FIGURE_FILES)

    rows = {b: [r for r in read_rows(sweep / "metrics.csv") if r["exploration.radius"] == b]
            for b in ("5", "10")}
    rows["none"] = read_rows(control / "metrics.csv")
    figs = F.make_figures(F.concat_tables([sweep, control]))
    ax = figs["fig4_neighborhood_size.png"].axes[0]
    assert "1 seed" in ax.get_title()  # the control run's seed is the sweep's, not a new one
    lines = lines_of(ax)
    assert set(lines) == {bound_label(b) for b in rows}
    for b, sub in rows.items():
        assert_series(lines[bound_label(b)], mean_by_step(sub, "neighborhood_landmarks"))


def test_reduced_real_sweep(tmp_path):
    """2 x 2 grid, 1 seed, 3 robots, a few steps, through run_memory in worker processes."""
    pytest.importorskip("robot_agent.agent", reason="robot agents not implemented yet")
    base = cfgmod.load(None, {"robots.count": 3, "run.steps": 12})
    out = tmp_path / "sw"
    report = run_sweep(base, parse_vary(VARY), out, seeds=1, jobs=2, progress=False)
    assert report["failed"] == [], report["runs"]
    for s in report["runs"]:
        assert (out / "runs" / s["name"] / "summary.json").exists()
    check_figures(out)
