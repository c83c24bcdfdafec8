"""The paper's figures (3-6) and two accuracy figures, redrawn from a tidy metrics table.

Input: a ``metrics.csv`` with the columns of a run's metrics.csv (one row per run, step and
robot; ``world_server.recorder.METRIC_COLUMNS``) plus, for a sweep, ``run``, ``seed`` and
one column per config key (dotted ``section.key``, e.g. ``neighborhood.k``; ``none`` for a
null value). A run folder works too: its ``config.yaml`` fills the key columns.

Every line is the mean over robots and seeds (and over every other varied key, which the
title names as *pooled*) at each step; the band is the 10-90th percentile of the same
values. Cells left empty in the table (metrics not defined at that step, e.g. the
centralized RMSE between its solves) are skipped, never read as zero.

Figures (PNG, matplotlib Agg, no display):

- ``fig3_neighborhood_time.png``: neighborhood optimization time vs step, one line per K
  (``neighborhood.k``);
- ``fig4_neighborhood_size.png``: neighborhood system size [landmarks] vs step, one line
  per exploration bound (``exploration.radius``; ``none`` = unbiased, unbounded);
- ``fig5_message_size.png``: incoming message bytes per robot and step, per bound;
- ``fig6_correspondences.png``: correspondences in the neighborhood graph, per bound;
- ``accuracy.png``: landmark RMSE of the local map, the neighborhood map and the
  centralized reference vs step, one panel per run config (a combination of varied keys);
- ``bytes_vs_accuracy.png``: cumulative bytes delivered to a robot vs its neighborhood RMSE,
  one line per run config (each point a step), the last step marked.

The aggregated series are the figures' data: each mean line is a ``Line2D`` whose label
is its group, so ``get_xdata()`` / ``get_ydata()`` give exactly what is drawn (tests compare
them with aggregates computed from the table).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

K_KEY = "neighborhood.k"
BOUND_KEY = "exploration.radius"
GROUP_KEYS = (K_KEY, BOUND_KEY)
SPREAD = (10.0, 90.0)
SPREAD_TEXT = "line: mean over robots x seeds; band: 10-90th percentile"
NONE_VALUES = ("", "none", "null", "None", "~")

FIGURE_FILES = (
    "fig3_neighborhood_time.png",
    "fig4_neighborhood_size.png",
    "fig5_message_size.png",
    "fig6_correspondences.png",
    "accuracy.png",
    "bytes_vs_accuracy.png",
)


# --- the table ---------------------------------------------------------------------------


@dataclass
class Table:
    """A tidy table: column name -> (rows,) array of the csv cells (strings)."""

    columns: list[str]
    cells: dict[str, np.ndarray]

    def __len__(self) -> int:
        return len(next(iter(self.cells.values()))) if self.cells else 0

    def num(self, col: str) -> np.ndarray:
        """Column as float64, NaN for empty or non-numeric cells."""
        out = np.full(len(self), np.nan)
        for i, v in enumerate(self.cells[col]):
            try:
                out[i] = float(v)
            except ValueError:
                pass
        return out

    def str(self, col: str) -> np.ndarray:
        return self.cells[col] if col in self.cells else np.full(len(self), "", dtype=object)

    def subset(self, mask: np.ndarray) -> Table:
        return Table(list(self.columns), {c: v[mask] for c, v in self.cells.items()})

    @property
    def keys(self) -> list[str]:
        """Config-key columns (dotted ``section.key``), in table order."""
        return [c for c in self.columns if "." in c]

    def varied(self) -> list[str]:
        """Config keys with more than one distinct value."""
        return [c for c in self.keys if len(set(self.cells[c].tolist())) > 1]


def read_table(path: str | Path) -> Table:
    """Read a tidy metrics.csv (a file, a sweep folder or a run folder) with the csv module.

    For a run folder whose metrics.csv has no key columns, the run's ``config.yaml`` gives
    ``neighborhood.k`` and ``exploration.radius`` (so one run plots like a one-run sweep).
    """
    path = Path(path)
    folder = path if path.is_dir() else path.parent
    csv_path = path / "metrics.csv" if path.is_dir() else path
    if not csv_path.exists():
        raise FileNotFoundError(f"no metrics table at {csv_path}")
    with open(csv_path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise ValueError(f"{csv_path}: empty file")
        rows = list(reader)
    cells = {c: np.array([r[i] if i < len(r) else "" for r in rows], dtype=object)
             for i, c in enumerate(header)}
    table = Table(list(header), cells)
    for need in ("step", "robot"):
        if need not in cells:
            raise ValueError(f"{csv_path}: no '{need}' column; not a ddfsim metrics table")
    cfg_path = folder / "config.yaml"
    missing = [k for k in GROUP_KEYS if k not in cells]
    if missing and cfg_path.exists():
        import yaml

        cfg = yaml.safe_load(cfg_path.read_text()) or {}
        for key in missing:
            section, _, name = key.partition(".")
            value = (cfg.get(section) or {}).get(name)
            table.columns.append(key)
            table.cells[key] = np.full(len(table), format_value(value), dtype=object)
    return table


def concat_tables(sources: Sequence[str | Path]) -> Table:
    """Read several tables (sweep folders, run folders or metrics.csv files) as one.

    Columns are the union in first-seen order (a cell a source lacks is empty); rows of a
    source without a ``run`` column get its folder's name there, so runs stay apart (e.g.
    the exploration-bound sweep plus its unbiased control, a separate ``ddfsim run``).
    """
    tables = []
    for src in sources:
        t = read_table(src)
        folder = Path(src) if Path(src).is_dir() else Path(src).parent
        if "run" not in t.cells:
            t.columns.insert(0, "run")
            t.cells["run"] = np.full(len(t), folder.name, dtype=object)
        if "seed" not in t.cells and len(sources) > 1:
            # A run folder's seed from its config, so it is not counted as another seed.
            seed = ""
            if (folder / "config.yaml").exists():
                import yaml

                cfg = yaml.safe_load((folder / "config.yaml").read_text()) or {}
                seed = format_value((cfg.get("run") or {}).get("seed", ""))
            t.columns.append("seed")
            t.cells["seed"] = np.full(len(t), seed, dtype=object)
        tables.append(t)
    if len(tables) == 1:
        return tables[0]
    columns: list[str] = []
    for t in tables:
        columns += [c for c in t.columns if c not in columns]
    cells = {
        c: np.concatenate([t.cells[c] if c in t.cells else np.full(len(t), "", dtype=object)
                           for t in tables])
        for c in columns
    }
    return Table(columns, cells)


def format_value(value) -> str:
    """A config value as a table cell: ``none`` for null, YAML-like otherwise."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float) and value.is_integer():
        return str(int(value))
    return str(value)


def filter_table(table: Table, where: Mapping[str, str]) -> Table:
    """Rows whose key columns equal the given cells (``{"exploration.radius": "none"}``)."""
    mask = np.ones(len(table), dtype=bool)
    for key, value in where.items():
        if key not in table.cells:
            raise KeyError(f"--where {key}: no such column (have {', '.join(table.keys)})")
        col = table.cells[key]
        mask &= np.array([_same(c, value) for c in col], dtype=bool)
    return table.subset(mask)


def _same(a: str, b: str) -> bool:
    if a in NONE_VALUES and b in NONE_VALUES:
        return True
    try:
        return float(a) == float(b)
    except ValueError:
        return a == b


# --- aggregation -------------------------------------------------------------------------


@dataclass
class Series:
    """One plotted line: ``mean`` (and the band ``lo``..``hi``) at each step ``x``."""

    label: str
    x: np.ndarray
    mean: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    n: np.ndarray  # values behind each point


def _sort_key(v: str):
    if v in NONE_VALUES:
        return (1, 0.0, v)
    try:
        return (0, float(v), v)
    except ValueError:
        return (0, math.inf, v)


def group_values(table: Table, key: str | None) -> list[str]:
    """Distinct cells of ``key``, numeric ascending, then ``none`` (unbounded) last."""
    if key is None or key not in table.cells:
        return [""]
    return sorted(set(table.cells[key].tolist()), key=_sort_key)


def stats_by_step(steps: np.ndarray, values: np.ndarray, label: str) -> Series:
    """Mean and 10-90th percentile of ``values`` at each step (NaN values skipped)."""
    ok = np.isfinite(values) & np.isfinite(steps)
    steps, values = steps[ok], values[ok]
    xs = np.unique(steps)
    mean, lo, hi, n = (np.empty(len(xs)) for _ in range(4))
    order = np.argsort(steps, kind="stable")
    steps, values = steps[order], values[order]
    bounds = np.searchsorted(steps, np.append(xs, np.inf))
    for i in range(len(xs)):
        v = values[bounds[i] : bounds[i + 1]]
        mean[i] = v.mean()
        lo[i], hi[i] = np.percentile(v, SPREAD)
        n[i] = len(v)
    return Series(label, xs, mean, lo, hi, n)


def aggregate(
    table: Table, column: str, key: str | None, scale: float = 1.0, label=None
) -> list[Series]:
    """One Series per value of ``key`` (all rows if None): ``column * scale`` vs step."""
    steps = table.num("step")
    values = table.num(column) * scale
    out = []
    for v in group_values(table, key):
        mask = np.ones(len(table), bool) if key is None or key not in table.cells else (
            table.cells[key] == v
        )
        name = label(v) if label else v
        out.append(stats_by_step(steps[mask], values[mask], name))
    return out


def _k_label(v: str) -> str:
    return f"K = {v}" if v else "all runs"


def _bound_label(v: str) -> str:
    if v in NONE_VALUES:
        return "unbiased (unbounded)"
    return f"radius {v} m"


def config_labels(table: Table) -> tuple[list[str], np.ndarray]:
    """Run configs (distinct combinations of the varied keys) and each row's config index."""
    varied = table.varied()
    if not varied:
        return ["all runs"], np.zeros(len(table), dtype=int)
    combos = list(zip(*[table.cells[k].tolist() for k in varied], strict=True))
    uniq = sorted(set(combos), key=lambda c: tuple(_sort_key(v) for v in c))
    index = {c: i for i, c in enumerate(uniq)}
    labels = [", ".join(_short(k, v) for k, v in zip(varied, c, strict=True)) for c in uniq]
    return labels, np.array([index[c] for c in combos], dtype=int)


def _short(key: str, value: str) -> str:
    if key == K_KEY:
        return f"K={value}"
    if key == BOUND_KEY:
        return "unbounded" if value in NONE_VALUES else f"r={value} m"
    return f"{key.split('.')[-1]}={value}"


def cumulative_by_run_robot(table: Table, column: str) -> np.ndarray:
    """Per row, the cumulative sum of ``column`` over steps <= this one, per (run, robot)."""
    run = table.str("run") if "run" in table.cells else np.full(len(table), "", dtype=object)
    robot = table.cells["robot"]
    steps = table.num("step")
    vals = np.nan_to_num(table.num(column), nan=0.0)
    out = np.empty(len(table))
    groups: dict[tuple, list[int]] = {}
    for i, key in enumerate(zip(run.tolist(), robot.tolist(), strict=True)):
        groups.setdefault(key, []).append(i)
    for idx in groups.values():
        idx = np.asarray(idx)
        order = idx[np.argsort(steps[idx], kind="stable")]
        out[order] = np.cumsum(vals[order])
    return out


# --- drawing -----------------------------------------------------------------------------


def _new_figure(nrows: int = 1, ncols: int = 1, size=(8.0, 5.0), share: bool = False):
    fig = Figure(figsize=size, dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=share, sharey=share)
    return fig, axes


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


def _draw_series(ax, series: Sequence[Series], colors=None, marker=None) -> None:
    colors = colors or _colors(len(series))
    for s, c in zip(series, colors, strict=True):
        if not len(s.x):
            continue
        ax.fill_between(s.x, s.lo, s.hi, color=c, alpha=0.18, linewidth=0, label="_band")
        ax.plot(s.x, s.mean, color=c, label=s.label, linewidth=1.6, marker=marker,
                markersize=3 if marker else None)


def _legend(ax, title: str | None = None) -> None:
    handles, labels = ax.get_legend_handles_labels()
    handles.append(Patch(color="0.6", alpha=0.35))
    labels.append("10-90th percentile")
    ax.legend(handles, labels, title=title, fontsize=8, title_fontsize=8, loc="best")


def _notes(table: Table, key: str | None, separate: Sequence[str] = ()) -> str:
    """Second title line: how lines were formed (what was pooled, what was not varied).

    ``key``: the grouping key of the lines; ``separate``: keys drawn apart otherwise
    (panels or per-config lines), so not pooled."""
    varied = table.varied()
    parts = []
    if key is not None:
        values = group_values(table, key)
        if key not in table.cells:
            parts.append(f"{key} not in the table: one line, all runs")
        elif key not in varied:
            parts.append(f"{key} not varied ({_short(key, values[0])}): one line, all runs")
    pooled = [k for k in varied if k != key and k not in separate]
    if pooled:
        parts.append("pooled over " + ", ".join(pooled))
    seeds = len(set(table.str("seed").tolist())) if "seed" in table.cells else 1
    robots = len(set(table.cells["robot"].tolist())) if len(table) else 0
    parts.append(f"{robots} robots x {seeds} seed{'s' if seeds != 1 else ''}")
    return "; ".join(parts)


def _group_figure(table: Table, column: str, key: str, scale: float, title: str, ylabel: str,
                  label, legend_title: str) -> Figure:
    """One line per value of ``key`` of ``column * scale`` vs step; one line (said in the
    title and the legend) when ``key`` is absent or was not varied."""
    fig, axes = _new_figure()
    ax = axes[0, 0]
    if key in table.varied():
        series = aggregate(table, column, key, scale, label=label)
    else:
        series = aggregate(table, column, None, scale)
        value = group_values(table, key)[0] if key in table.cells else ""
        series[0].label = f"all runs ({_short(key, value)})" if value else "all runs"
    _draw_series(ax, series)
    ax.set_title(f"{title}\n{_notes(table, key)}\n{SPREAD_TEXT}", fontsize=9)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    _legend(ax, legend_title)
    return fig


def fig_neighborhood_time(table: Table) -> Figure:
    """Paper Fig. 3: neighborhood optimization time vs step, one line per K."""
    return _group_figure(
        table, "neighborhood_time_s", K_KEY, 1e3,
        "Neighborhood optimization time per robot vs time, by neighborhood size K",
        "neighborhood optimization time [ms]", _k_label, "neighborhood size",
    )


def fig_neighborhood_size(table: Table) -> Figure:
    """Paper Fig. 4: neighborhood system size (landmarks) vs step, per exploration bound."""
    return _group_figure(
        table, "neighborhood_landmarks", BOUND_KEY, 1.0,
        "Neighborhood system size vs time, by exploration bound",
        "neighborhood system size [landmarks]", _bound_label, "exploration bound",
    )


def fig_message_size(table: Table) -> Figure:
    """Paper Fig. 5: incoming message bytes per robot and step, per exploration bound."""
    return _group_figure(
        table, "bytes_in", BOUND_KEY, 1e-3,
        "Incoming message size per robot vs time, by exploration bound",
        "incoming condensed-map bytes per step [kB]", _bound_label, "exploration bound",
    )


def fig_correspondences(table: Table) -> Figure:
    """Paper Fig. 6: correspondences in the neighborhood graph vs step, per bound."""
    return _group_figure(
        table, "correspondences", BOUND_KEY, 1.0,
        "Correspondences in the neighborhood graph vs time, by exploration bound",
        "correspondences [count]", _bound_label, "exploration bound",
    )


ACCURACY_KINDS = (
    ("rmse_local_m", "local map", "tab:blue"),
    ("rmse_neighborhood_m", "neighborhood map", "tab:orange"),
    ("rmse_centralized_m", "centralized reference", "black"),
)
MAX_PANELS = 9


def accuracy_series(table: Table) -> tuple[list[str], list[list[Series]], str]:
    """Per panel (a run config, or a value of the first varied key when there are more
    than MAX_PANELS configs), the three RMSE series; and the note on what was pooled."""
    labels, index = config_labels(table)
    note = ""
    if len(labels) > MAX_PANELS:
        key = table.varied()[0]
        values = group_values(table, key)
        labels = [_short(key, v) for v in values]
        index = np.array([values.index(v) for v in table.cells[key].tolist()])
        note = f"one panel per {key}, pooled over " + ", ".join(table.varied()[1:])
    steps = table.num("step")
    panels = []
    for i in range(len(labels)):
        mask = index == i
        panels.append([stats_by_step(steps[mask], table.num(col)[mask], name)
                       for col, name, _ in ACCURACY_KINDS])
    return labels, panels, note


def fig_accuracy(table: Table) -> Figure:
    """Landmark RMSE vs step: local, neighborhood and centralized, a panel per config."""
    labels, panels, note = accuracy_series(table)
    n = len(panels)
    ncols = math.ceil(math.sqrt(n))
    nrows = math.ceil(n / ncols)
    # Shared axes: panels compare at a glance.
    fig, axes = _new_figure(nrows, ncols, size=(4.2 * ncols + 1.0, 3.4 * nrows + 0.8),
                            share=True)
    colors = [c for _, _, c in ACCURACY_KINDS]
    for i, ax in enumerate(axes.flat):
        if i >= n:
            ax.set_visible(False)
            continue
        series = panels[i]
        _draw_series(ax, series[:2], colors[:2])
        # Centralized RMSE exists only every few steps: points joined, no band (one value
        # per step and seed).
        c = series[2]
        if len(c.x):
            ax.plot(c.x, c.mean, color=colors[2], label=c.label, marker="o", markersize=3,
                    linewidth=1.0)
        ax.set_title(labels[i], fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylabel("landmark RMSE [m]")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        # Shared axes: tick labels only on the outer panels (the last row may be short).
        if i + ncols < n:
            ax.tick_params(labelbottom=False)
            ax.set_xlabel("")
        if i % ncols:
            ax.tick_params(labelleft=False)
            ax.set_ylabel("")
        if i == 0:
            _legend(ax)
    head = ("Landmark RMSE vs time, aligned to truth. Local / neighborhood: over that robot's "
            "map; centralized:\nbatch solve of all robots' data with true associations, over "
            "every landmark anyone observed (not the same landmark set)")
    fig.suptitle(f"{head}\n{note or _notes(table, None, table.varied())}\n{SPREAD_TEXT}",
                 fontsize=9)
    return fig


def bytes_accuracy_series(table: Table) -> list[Series]:
    """Per run config: x = mean cumulative kB delivered to a robot, y = mean neighborhood
    RMSE, at each step where the RMSE is defined (means over robots x seeds)."""
    labels, index = config_labels(table)
    steps = table.num("step")
    cum = cumulative_by_run_robot(table, "bytes_in") * 1e-3
    rmse = table.num("rmse_neighborhood_m")
    out = []
    for i, label in enumerate(labels):
        mask = (index == i) & np.isfinite(rmse)
        sx = stats_by_step(steps[mask], cum[mask], label)
        sy = stats_by_step(steps[mask], rmse[mask], label)
        out.append(Series(label, sx.mean, sy.mean, sy.lo, sy.hi, sy.n))
    return out


def fig_bytes_vs_accuracy(table: Table) -> Figure:
    """Communication spent vs accuracy: a line per run config, each point one step."""
    fig, axes = _new_figure()
    ax = axes[0, 0]
    series = bytes_accuracy_series(table)
    for s, c in zip(series, _colors(len(series)), strict=True):
        if not len(s.x):
            continue
        ax.plot(s.x, s.mean, color=c, label=s.label, linewidth=1.4)
        ax.plot(s.x[-1:], s.mean[-1:], color=c, marker="o", linestyle="none",
                label="_last step")
    ax.set_title(
        "Bytes received vs neighborhood accuracy (a line per run config, one point per step, "
        "dot = last step)\n" + _notes(table, None, table.varied())
        + "\nx and y: means over robots x seeds",
        fontsize=9,
    )
    ax.set_xlabel("cumulative condensed-map bytes delivered to a robot [kB]")
    ax.set_ylabel("neighborhood landmark RMSE [m]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, title="run config", title_fontsize=8)
    return fig


FIGURES = {
    "fig3_neighborhood_time.png": fig_neighborhood_time,
    "fig4_neighborhood_size.png": fig_neighborhood_size,
    "fig5_message_size.png": fig_message_size,
    "fig6_correspondences.png": fig_correspondences,
    "accuracy.png": fig_accuracy,
    "bytes_vs_accuracy.png": fig_bytes_vs_accuracy,
}


def make_figures(table: Table) -> dict[str, Figure]:
    """Every figure of :data:`FIGURES` from ``table`` (file name -> Figure)."""
    if not len(table):
        raise ValueError("the metrics table has no rows")
    return {name: fn(table) for name, fn in FIGURES.items()}


def write_figures(
    source: str | Path | Sequence[str | Path],
    out_dir: str | Path | None = None,
    where: Mapping[str, str] | None = None,
) -> list[Path]:
    """Read ``source`` (a metrics.csv or a folder holding one; or several, drawn together
    by :func:`concat_tables`), write the PNGs to ``out_dir`` (default: the folder of the
    first table) and return their paths."""
    sources = [source] if isinstance(source, (str, Path)) else list(source)
    table = concat_tables(sources)
    source = Path(sources[0])
    if where:
        table = filter_table(table, where)
    out = Path(out_dir) if out_dir else (source if source.is_dir() else source.parent)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, fig in make_figures(table).items():
        path = out / name
        fig.savefig(path)
        paths.append(path)
    return paths
