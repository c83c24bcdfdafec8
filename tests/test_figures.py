"""The figures of ddfsim/figures.py, built from small synthetic tables on the Agg canvas.

Each test asserts a property of the matplotlib Figure that a reader relies on: titles and
legends inside the figure, one line per varied value whatever the key, the like-for-like
centralized reference drawn from the runs' summaries, a replay's figures naming its dataset
(not seeds or an exploration bound), tick labels on every panel at the bottom of its column.
Expected values are computed here from the synthetic rows with plain Python.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from figure_util import assert_series, lines_of, mean_by_step

from ddfsim import figures as F
from world_server.recorder import METRIC_COLUMNS

STEPS = 8
ROBOTS = 3


def metric_rows(seed: int, salt: int) -> list[dict[str, str]]:
    """One run's metrics.csv rows (every METRIC_COLUMNS cell a string), values depending on
    ``seed`` and ``salt`` (the run config) so lines of different configs differ."""
    g = np.random.default_rng([seed, salt])
    rows = []
    for step in range(STEPS):
        for r in range(ROBOTS):
            n = int(step * (1 + salt) + g.integers(0, 4))
            row = dict.fromkeys(METRIC_COLUMNS, "")
            row.update(
                step=str(step), robot=str(r), local_landmarks=str(n // 2),
                neighborhood_robots="2", neighborhood_landmarks=str(n),
                correspondences=str(n // 3), neighborhood_iterations="2",
                neighborhood_time_s=f"{1e-4 * n:.6f}", local_time_s="0.001",
                condense_time_s="0.0005", bytes_in=str(int(g.integers(0, 3)) * 100 * n),
                messages_in="1", cache_size="1",
                rmse_local_m=f"{0.1 + 0.01 * g.random():.6f}",
                rmse_neighborhood_m=f"{0.08 + 0.01 * g.random():.6f}" if step >= 1 else "",
                nees_neighborhood="2.0",
                rmse_centralized_m=f"{0.05 + 0.01 * salt:.6f}" if step % 4 == 0 else "",
            )
            rows.append(row)
    return rows


def write_sweep(out: Path, configs: list[dict[str, str]], seeds=(0,), summaries=True,
                central=None) -> list[dict[str, str]]:
    """A sweep folder: tidy metrics.csv (run, key columns, seed, metrics) and sweep.json
    with each run's summary (``central(run_index)``: its centralized_on_neighborhood, m).
    Returns the tidy rows."""
    out.mkdir(parents=True, exist_ok=True)
    keys = list(dict.fromkeys(k for c in configs for k in c))
    header = ["run", *keys, "seed", *METRIC_COLUMNS]
    rows, runs = [], []
    for ci, cells in enumerate(configs):
        for seed in seeds:
            name = "__".join(f"{k}={v}" for k, v in cells.items()) + f"__seed={seed}"
            for row in metric_rows(seed, ci):
                rows.append({"run": name, **cells, "seed": str(seed), **row})
            entry = {"name": name, "cells": cells, "seed": seed, "status": "ok"}
            if summaries:
                value = central(len(runs)) if central else 0.01 * (len(runs) + 1)
                entry["summary"] = {"robots": ROBOTS, "steps": STEPS, "association": "unlabeled",
                                    "landmark_rmse_m": {"centralized_on_neighborhood": value}}
            runs.append(entry)
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, header)
        w.writeheader()
        w.writerows(rows)
    (out / "sweep.json").write_text(json.dumps({"runs": runs}))
    return rows


def write_run(out: Path, config: str, summary: dict, salt: int = 0) -> list[dict[str, str]]:
    """A run folder as ``ddfsim run`` / ``ddfsim replay`` writes it (metrics.csv without key
    columns, config.yaml, summary.json)."""
    out.mkdir(parents=True, exist_ok=True)
    rows = metric_rows(0, salt)
    with open(out / "metrics.csv", "w", newline="") as f:
        w = csv.DictWriter(f, METRIC_COLUMNS)
        w.writeheader()
        w.writerows(rows)
    (out / "config.yaml").write_text(config)
    (out / "summary.json").write_text(json.dumps(summary))
    return rows


RUN_CONFIG = "neighborhood:\n  k: 5\nexploration:\n  radius: null\nrun:\n  seed: 0\n"
REPLAY_SUMMARY = {
    "robots": ROBOTS, "steps": STEPS, "seed": 0, "association": "unlabeled",
    "landmark_rmse_m": {"centralized_on_neighborhood": 0.042},
    "dataset": {"kind": "mrclam", "path": "/data/mrclam6", "dt_s": 0.4},
}


def figure_texts(fig) -> list[str]:
    """Every text a reader sees: suptitle, axes titles and labels, legend titles and
    entries, free texts."""
    texts = [fig._suptitle.get_text()] if fig._suptitle else []
    legends = list(fig.legends)
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        texts += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()]
        texts += [t.get_text() for t in ax.texts]
        if ax.get_legend():
            legends.append(ax.get_legend())
    for leg in legends:
        texts.append(leg.get_title().get_text())
        texts += [t.get_text() for t in leg.get_texts()]
    return texts


def legend_texts(fig) -> list[str]:
    legends = list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
    return [t.get_text() for leg in legends for t in leg.get_texts()]


LINE_FIGURES = (
    ("fig3_neighborhood_time.png", "neighborhood_time_s", 1e3),
    ("fig4_neighborhood_size.png", "neighborhood_landmarks", 1.0),
    ("fig5_message_size.png", "bytes_in", 1e-3),
    ("fig6_correspondences.png", "correspondences", 1.0),
    ("nees.png", "nees_neighborhood", 1.0),
)


# --- titles and legends inside the figure ------------------------------------------------


def _cases(tmp_path) -> dict[str, list[Path]]:
    run = tmp_path / "run"
    write_run(run, RUN_CONFIG, {"robots": ROBOTS, "steps": STEPS,
                                "landmark_rmse_m": {"centralized_on_neighborhood": 0.03}})
    replay = tmp_path / "replay"
    write_run(replay, RUN_CONFIG, REPLAY_SUMMARY)
    sweep = tmp_path / "sweep"
    write_sweep(sweep, [{"neighborhood.k": v, "exploration.radius": r}
                        for v in ("2", "4") for r in ("5", "10", "none")])
    return {"single run": [run], "replay": [replay], "2 x 3 sweep": [sweep]}


@pytest.mark.parametrize("case", ["single run", "replay", "2 x 3 sweep"])
def test_titles_and_legends_lie_inside_the_figure(tmp_path, case):
    figs = F.make_figures(F.concat_tables(_cases(tmp_path)[case]))
    for name, fig in figs.items():
        fig.canvas.draw()
        renderer = fig.canvas.get_renderer()
        box = fig.bbox
        artists = [fig._suptitle] if fig._suptitle else []
        artists += [ax.title for ax in fig.axes if ax.get_visible() and ax.get_title()]
        artists += list(fig.legends) + [ax.get_legend() for ax in fig.axes if ax.get_legend()]
        assert artists, name
        for art in artists:
            b = art.get_window_extent(renderer)
            assert b.x0 >= -0.5 and b.y0 >= -0.5, (name, art, b, box)
            assert b.x1 <= box.x1 + 0.5 and b.y1 <= box.y1 + 0.5, (name, art, b, box)


def test_wrap_title_breaks_long_lines_only():
    text = F.wrap_title(["short", "word " * 60], width_in=4.0, fontsize=9)
    lines = text.split("\n")
    assert lines[0] == "short" and len(lines) > 2
    assert max(len(line) for line in lines) <= int(4.0 * 72 / (0.56 * 9))


# --- every varied key is drawn per value -------------------------------------------------


def test_k_sweep_draws_one_line_per_k_in_every_by_key_figure(tmp_path):
    rows = write_sweep(tmp_path / "k", [{"neighborhood.k": "2", "exploration.radius": "none"},
                                        {"neighborhood.k": "4", "exploration.radius": "none"}])
    figs = F.make_figures(F.read_table(tmp_path / "k"))
    for name, column, scale in LINE_FIGURES:
        ax = figs[name].axes[0]
        lines = lines_of(ax)
        assert set(lines) == {"K = 2", "K = 4"}, name
        for k in ("2", "4"):
            sub = [r for r in rows if r["neighborhood.k"] == k]
            assert_series(lines[f"K = {k}"], mean_by_step(sub, column, scale))
        assert "neighborhood.k" in ax.get_legend().get_title().get_text(), name
        assert "pooled" not in ax.get_title(), name
    assert "exploration.radius not varied (unbounded)" in (
        figs["fig4_neighborhood_size.png"].axes[0].get_title())


def test_a_sweep_of_any_key_draws_one_line_per_value(tmp_path):
    rows = write_sweep(tmp_path / "lm", [{"world.landmarks": v} for v in ("15", "30", "60")])
    figs = F.make_figures(F.read_table(tmp_path / "lm"))
    for name, column, scale in LINE_FIGURES:
        ax = figs[name].axes[0]
        lines = lines_of(ax)
        assert set(lines) == {f"landmarks = {v}" for v in ("15", "30", "60")}, name
        for v in ("15", "30", "60"):
            sub = [r for r in rows if r["world.landmarks"] == v]
            assert_series(lines[f"landmarks = {v}"], mean_by_step(sub, column, scale))
        assert ax.get_legend().get_title().get_text() == "world.landmarks"
    assert set(lines_of(figs["bytes_vs_accuracy.png"].axes[0])) == {
        f"landmarks={v}" for v in ("15", "30", "60")}


def test_a_grid_is_drawn_per_config_colour_by_the_figures_key(tmp_path):
    configs = [{"neighborhood.k": k, "exploration.radius": r}
               for k in ("2", "4") for r in ("5", "none")]
    rows = write_sweep(tmp_path / "g", configs, seeds=(0, 1))
    figs = F.make_figures(F.read_table(tmp_path / "g"))
    ax = figs["fig4_neighborhood_size.png"].axes[0]
    lines = {ln.get_label(): ln for ln in ax.lines if not ln.get_label().startswith("_")}
    names = {(k, r): ("radius 5 m" if r == "5" else "unbiased (unbounded)") + f", K = {k}"
             for k in ("2", "4") for r in ("5", "none")}
    assert set(lines) == set(names.values())
    for (k, r), label in names.items():
        sub = [row for row in rows
               if row["neighborhood.k"] == k and row["exploration.radius"] == r]
        ln = lines[label]
        assert_series((ln.get_xdata(), ln.get_ydata()), mean_by_step(sub, "neighborhood_landmarks"))
    # Colour = the bound (fig4's key), line style = K.
    for k in ("2", "4"):
        assert lines[names[(k, "5")]].get_color() != lines[names[(k, "none")]].get_color()
    for r in ("5", "none"):
        assert lines[names[("2", r)]].get_color() == lines[names[("4", r)]].get_color()
        assert lines[names[("2", r)]].get_linestyle() != lines[names[("4", r)]].get_linestyle()
    # fig3's own key is K: K colours its lines.
    l3 = {ln.get_label(): ln for ln in figs["fig3_neighborhood_time.png"].axes[0].lines
          if not ln.get_label().startswith("_")}
    assert set(l3) == {f"K = {k}, radius 5 m" for k in ("2", "4")} | {
        f"K = {k}, unbiased (unbounded)" for k in ("2", "4")}
    assert l3["K = 2, radius 5 m"].get_color() == l3["K = 2, unbiased (unbounded)"].get_color()


def test_beyond_max_lines_the_other_keys_are_pooled_and_the_title_says_so(tmp_path):
    configs = [{"exploration.radius": r, "world.landmarks": v}
               for r in ("5", "none") for v in map(str, range(10, 10 + F.MAX_LINES))]
    rows = write_sweep(tmp_path / "big", configs)
    ax = F.make_figures(F.read_table(tmp_path / "big"))["fig4_neighborhood_size.png"].axes[0]
    lines = lines_of(ax)
    assert set(lines) == {"radius 5 m", "unbiased (unbounded)"}
    assert "pooled over world.landmarks" in ax.get_title()
    sub = [r for r in rows if r["exploration.radius"] == "5"]
    assert_series(lines["radius 5 m"], mean_by_step(sub, "neighborhood_landmarks"))


def test_a_key_that_follows_the_line_does_not_split_it(tmp_path):
    """The bound sweep (K = 4) plus its control run (K = 5): K differs, but each bound has
    one K, so the lines are the bounds and the title names K per line."""
    sweep = tmp_path / "bound"
    rows = write_sweep(sweep, [{"neighborhood.k": "4", "exploration.radius": r}
                               for r in ("5", "10")])
    control = tmp_path / "unbiased"
    crows = write_run(control, RUN_CONFIG, {"robots": ROBOTS, "steps": STEPS}, salt=7)
    ax = F.make_figures(F.concat_tables([sweep, control]))["fig4_neighborhood_size.png"].axes[0]
    lines = lines_of(ax)
    assert set(lines) == {"radius 5 m", "radius 10 m", "unbiased (unbounded)"}
    assert "one neighborhood.k per line (K=4, K=5)" in ax.get_title()
    assert "1 seed" in ax.get_title()
    assert_series(lines["unbiased (unbounded)"], mean_by_step(crows, "neighborhood_landmarks"))
    assert_series(lines["radius 10 m"], mean_by_step(
        [r for r in rows if r["exploration.radius"] == "10"], "neighborhood_landmarks"))


# --- the centralized reference ------------------------------------------------------------


def test_centralized_like_for_like_is_the_summaries_value_at_the_last_step(tmp_path):
    values = [0.011, 0.013, 0.027, 0.031]  # run order: K=2 seed 0, 1; K=4 seed 0, 1
    rows = write_sweep(tmp_path / "c", [{"neighborhood.k": "2"}, {"neighborhood.k": "4"}],
                       seeds=(0, 1), central=lambda i: values[i])
    fig = F.make_figures(F.read_table(tmp_path / "c"))["accuracy.png"]
    panels = {ax.get_title(): ax for ax in fig.axes if ax.get_visible()}
    assert set(panels) == {"K=2", "K=4"}
    for k, expect in (("2", np.mean(values[:2])), ("4", np.mean(values[2:]))):
        lines = lines_of(panels[f"K={k}"])
        x, y = lines[F.CENTRAL_SAME]
        np.testing.assert_array_equal(x, [STEPS - 1])
        np.testing.assert_allclose(y, [expect], rtol=1e-12)
        sub = [r for r in rows if r["neighborhood.k"] == k]
        assert_series(lines[F.CENTRAL_ALL], mean_by_step(sub, "rmse_centralized_m"))
        assert_series(lines["neighborhood map"], mean_by_step(sub, "rmse_neighborhood_m"))
    legend = legend_texts(fig)
    assert F.CENTRAL_SAME in legend and F.CENTRAL_ALL in legend
    assert "like-for-like" in F.CENTRAL_SAME and "every landmark" in F.CENTRAL_ALL


def test_centralized_like_for_like_of_a_run_folder_and_its_absence(tmp_path):
    run = tmp_path / "run"
    write_run(run, RUN_CONFIG, {"robots": ROBOTS, "steps": STEPS,
                                "landmark_rmse_m": {"centralized_on_neighborhood": 0.0237}})
    fig = F.make_figures(F.read_table(run))["accuracy.png"]
    x, y = lines_of(fig.axes[0])[F.CENTRAL_SAME]
    assert list(x) == [STEPS - 1] and list(y) == [0.0237]
    bare = tmp_path / "bare"
    write_sweep(bare, [{"neighborhood.k": "2"}, {"neighborhood.k": "4"}], summaries=False)
    fig = F.make_figures(F.read_table(bare))["accuracy.png"]
    for ax in fig.axes:
        assert F.CENTRAL_SAME not in lines_of(ax)
    assert "no like-for-like centralized RMSE" in fig._suptitle.get_text()


# --- replays -----------------------------------------------------------------------------


def test_replay_figures_name_the_dataset_not_seeds_or_a_bound(tmp_path):
    replay = tmp_path / "replay_mrclam"
    rows = write_run(replay, RUN_CONFIG, REPLAY_SUMMARY)
    table = F.read_table(replay)
    assert F.replay_text(table) == "mrclam dataset mrclam6, association unlabeled"
    figs = F.make_figures(table)
    for name, fig in figs.items():
        text = "\n".join(figure_texts(fig)).lower()
        assert "seed" not in text, (name, text)
        assert "exploration" not in text and "unbounded" not in text, (name, text)
        assert "mrclam6" in text and "association unlabeled" in text, (name, text)
    lines = lines_of(figs["fig4_neighborhood_size.png"].axes[0])
    assert list(lines) == ["replay: mrclam dataset mrclam6, association unlabeled"]
    assert_series(next(iter(lines.values())), mean_by_step(rows, "neighborhood_landmarks"))
    # A simulated run, for contrast, says its seeds and exploration bound.
    run = tmp_path / "run"
    write_run(run, RUN_CONFIG, {"robots": ROBOTS, "steps": STEPS})
    text = "\n".join(figure_texts(F.make_figures(F.read_table(run))["fig4_neighborhood_size.png"]))
    assert "1 seed" in text and "exploration.radius not varied (unbounded)" in text


def test_two_replays_with_other_association_modes_are_drawn_apart(tmp_path):
    a, b = tmp_path / "a" / "replay", tmp_path / "b" / "replay"  # one folder name
    write_run(a, RUN_CONFIG + "association:\n  mode: unlabeled\n", REPLAY_SUMMARY)
    write_run(b, RUN_CONFIG + "association:\n  mode: known\n",
              {**REPLAY_SUMMARY, "association": "known"}, salt=3)
    table = F.concat_tables([a, b])
    assert len(table.runs()) == 2
    lines = lines_of(F.make_figures(table)["fig4_neighborhood_size.png"].axes[0])
    assert set(lines) == {"mode = known", "mode = unlabeled"}


# --- tick labels of the combined panels ---------------------------------------------------


@pytest.mark.parametrize("configs", [1, 2, 3, 5, 7])
def test_every_panel_without_one_below_has_x_tick_labels(tmp_path, configs):
    write_sweep(tmp_path / "p", [{"world.landmarks": str(10 + i)} for i in range(configs)])
    fig = F.make_figures(F.read_table(tmp_path / "p"))["accuracy.png"]
    fig.canvas.draw()
    panels = [ax for ax in fig.axes if ax.get_visible()]
    assert len(panels) == configs
    cols = {round(ax.get_position().x0, 3) for ax in panels}
    for ax in panels:
        x0, y0 = round(ax.get_position().x0, 3), ax.get_position().y0
        below = [o for o in panels if round(o.get_position().x0, 3) == x0
                 and o.get_position().y0 < y0 - 1e-6]
        ticks = [t.get_text() for t in ax.get_xticklabels() if t.get_visible()]
        if below:
            assert not any(ticks), ax.get_title()  # shared x: the panel below has them
        else:
            assert any(ticks), ax.get_title()
            assert ax.get_xlabel() == "step"
    assert len(cols) == int(np.ceil(np.sqrt(configs)))


def test_nees_figure_draws_the_consistent_value_across(tmp_path):
    """The NEES figure: one line per K (the generic line tests hold their values) and the
    value a consistent map reads, 2.0, across every step, named in the legend."""
    write_sweep(tmp_path / "k", [{"neighborhood.k": "2"}, {"neighborhood.k": "4"}])
    ax = F.make_figures(F.read_table(tmp_path / "k"))["nees.png"].axes[0]
    ref = [ln for ln in ax.lines if ln.get_gid() == "reference"]
    assert len(ref) == 1 and set(ref[0].get_ydata()) == {2.0}
    texts = [t.get_text() for t in ax.get_legend().get_texts()]
    assert {"K = 2", "K = 4", F.NEES_CONSISTENT, "10-90th percentile"} <= set(texts)
    assert "own frame" in ax.get_title()
