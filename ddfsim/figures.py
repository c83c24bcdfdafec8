"""The paper's figures (3-6) and two accuracy figures, redrawn from a tidy metrics table.

Input: a ``metrics.csv`` with the columns of a run's metrics.csv (one row per run, step and
robot; ``world_server.recorder.METRIC_COLUMNS``) plus, for a sweep, ``run``, ``seed`` and
one column per config key (dotted ``section.key``, e.g. ``neighborhood.k``; ``none`` for a
null value). A run folder works too: its ``config.yaml`` fills the key columns. The runs'
``summary.json`` (a run folder's, or each run's in a sweep's ``sweep.json``) gives the
like-for-like centralized RMSE and, for a replay (``ddfsim replay``), its dataset.

Every line is the mean over robots and seeds at each step; the band is the 10-90th
percentile of the same values. The lines of a figure are the run configs (distinct
combinations of the varied keys), so no varied key is pooled: colour = the figure's own key
(K for fig3, the exploration bound for fig4-6) or, when that key was not varied, the first
varied key; line style = the other varied keys. Beyond :data:`MAX_LINES` configs the other
keys are pooled and the title says so. Cells left empty in the table (metrics not defined
at that step, e.g. the centralized RMSE between its solves) are skipped, never read as zero.

Figures (PNG, matplotlib Agg, no display):

- ``fig3_neighborhood_time.png``: neighborhood optimization time [ms] vs step, by K
  (``neighborhood.k``);
- ``fig4_neighborhood_size.png``: neighborhood system size [landmarks] vs step, by
  exploration bound (``exploration.radius``; ``none`` = unbiased, unbounded);
- ``fig5_message_size.png``: incoming message kB per robot and step, by bound;
- ``fig6_correspondences.png``: correspondences in the neighborhood graph, by bound;
- ``accuracy.png``: landmark RMSE [m] of the local map, the neighborhood map and the
  centralized reference vs step, one panel per run config. The centralized reference is
  drawn twice: per checkpoint over every landmark anyone observed (``rmse_centralized_m``,
  a larger set than a robot's maps), and at the last step over each robot's final
  neighborhood landmarks (``summary.json`` ``landmark_rmse_m.centralized_on_neighborhood``,
  the like-for-like value; metrics.csv has no per-step column for it);
- ``bytes_vs_accuracy.png``: cumulative bytes delivered to a robot vs its neighborhood RMSE,
  one line per run config (each point a step), the last step marked.
- ``nees.png``: neighborhood NEES in the robot's own frame (the truth placed by its true
  start, world_server/scoring.py) vs step, by K, the consistent value 2.0 drawn across.

A replay's figures name its dataset and association mode where a simulated run's name its
seeds and exploration bound (neither applies to a recorded dataset).

The aggregated series are the figures' data: each mean line is a ``Line2D`` whose label
is its group, so ``get_xdata()`` / ``get_ydata()`` give exactly what is drawn (tests compare
them with aggregates computed from the table).
"""

from __future__ import annotations

import csv
import json
import math
import textwrap
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch

K_KEY = "neighborhood.k"
BOUND_KEY = "exploration.radius"
ASSOCIATION_KEY = "association.mode"
GROUP_KEYS = (K_KEY, BOUND_KEY)
SPREAD = (10.0, 90.0)
NONE_VALUES = ("", "none", "null", "None", "~")
MAX_LINES = 12
MAX_PANELS = 9
TITLE_FONTSIZE = 9

FIGURE_FILES = (
    "fig3_neighborhood_time.png",
    "fig4_neighborhood_size.png",
    "fig5_message_size.png",
    "fig6_correspondences.png",
    "accuracy.png",
    "bytes_vs_accuracy.png",
    "nees.png",
)


# --- the table ---------------------------------------------------------------------------


@dataclass
class Table:
    """A tidy table: column name -> (rows,) array of the csv cells (strings).

    ``summaries``: run name (the ``run`` column's cell) -> that run's summary.json, for the
    runs whose summary was found (a sweep's sweep.json or a run folder's summary.json)."""

    columns: list[str]
    cells: dict[str, np.ndarray]
    summaries: dict[str, dict] = field(default_factory=dict)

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
        return Table(list(self.columns), {c: v[mask] for c, v in self.cells.items()},
                     dict(self.summaries))

    @property
    def keys(self) -> list[str]:
        """Config-key columns (dotted ``section.key``), in table order."""
        return [c for c in self.columns if "." in c]

    def varied(self) -> list[str]:
        """Config keys with more than one distinct value."""
        return [c for c in self.keys if len(set(self.cells[c].tolist())) > 1]

    def runs(self) -> list[str]:
        """Distinct run names, in first-seen order (one "" for a table without ``run``)."""
        return list(dict.fromkeys(self.str("run").tolist()))


def _read_yaml(path: Path) -> dict:
    import yaml

    return yaml.safe_load(path.read_text()) or {}


def _read_json(path: Path) -> dict | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) else None


def _summaries(folder: Path, run_name: str | None) -> dict[str, dict]:
    """Run name -> summary.json: a sweep's (sweep.json, else runs/<name>/summary.json) or a
    run folder's own (keyed ``run_name``)."""
    out: dict[str, dict] = {}
    sweep = _read_json(folder / "sweep.json")
    if sweep is not None:
        for run in sweep.get("runs") or []:
            name = run.get("name")
            summary = run.get("summary")
            if summary is None and name:
                summary = _read_json(folder / "runs" / name / "summary.json")
            if name and isinstance(summary, dict):
                out[name] = summary
    elif run_name is not None:
        summary = _read_json(folder / "summary.json")
        if summary is not None:
            out[run_name] = summary
    return out


def read_table(path: str | Path) -> Table:
    """Read a tidy metrics.csv (a file, a sweep folder or a run folder) with the csv module.

    For a run folder whose metrics.csv has no key columns, the run's ``config.yaml`` gives
    ``neighborhood.k`` and ``exploration.radius`` (so one run plots like a one-run sweep);
    for a replay (its summary names a dataset) ``neighborhood.k`` and ``association.mode``
    instead, the exploration bound not applying to a recorded dataset. A table without a
    ``run`` column gets its folder's name there.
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
    own_run = "run" not in cells
    if own_run:
        table.columns.insert(0, "run")
        table.cells["run"] = np.full(len(table), folder.name, dtype=object)
    table.summaries = _summaries(folder, folder.name if own_run else None)
    replay = own_run and "dataset" in table.summaries.get(folder.name, {})
    wanted = (K_KEY, ASSOCIATION_KEY) if replay else GROUP_KEYS
    missing = [k for k in wanted if k not in cells]
    cfg_path = folder / "config.yaml"
    if missing and cfg_path.exists():
        cfg = _read_yaml(cfg_path)
        for key in missing:
            section, _, name = key.partition(".")
            value = (cfg.get(section) or {}).get(name)
            table.columns.append(key)
            table.cells[key] = np.full(len(table), format_value(value), dtype=object)
    return table


def concat_tables(sources: Sequence[str | Path]) -> Table:
    """Read several tables (sweep folders, run folders or metrics.csv files) as one.

    Columns are the union in first-seen order (a cell a source lacks is empty); a run
    folder's rows carry its folder's name as ``run`` (made unique by its parent folder's
    name when two folders share one), so runs stay apart (e.g. the exploration-bound sweep
    plus its unbiased control, a separate ``ddfsim run``).
    """
    tables = []
    seen_runs: set[str] = set()
    for src in sources:
        t = read_table(src)
        folder = Path(src) if Path(src).is_dir() else Path(src).parent
        clash = seen_runs.intersection(t.runs())
        if clash:
            rename = {r: f"{folder.parent.name}/{r}" if r else folder.name for r in clash}
            t.cells["run"] = np.array([rename.get(r, r) for r in t.cells["run"].tolist()],
                                      dtype=object)
            t.summaries = {rename.get(r, r): s for r, s in t.summaries.items()}
        seen_runs.update(t.runs())
        if "seed" not in t.cells and len(sources) > 1:
            # A run folder's seed from its config, so it is not counted as another seed.
            seed = ""
            if (folder / "config.yaml").exists():
                cfg = _read_yaml(folder / "config.yaml")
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
    summaries: dict[str, dict] = {}
    for t in tables:
        summaries.update(t.summaries)
    return Table(columns, cells, summaries)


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


# --- what the runs are -------------------------------------------------------------------


def replay_text(table: Table) -> str | None:
    """When every run of ``table`` is a replay of a recorded dataset: its datasets and
    association modes (e.g. ``"mrclam dataset mrclam6, association unlabeled"``); else None.
    """
    runs = table.runs()
    described = []
    for run in runs:
        summary = table.summaries.get(run) or {}
        ds = summary.get("dataset")
        if not isinstance(ds, dict):
            return None
        name = Path(str(ds.get("path", ""))).name or "?"
        text = f"{ds.get('kind', 'recorded')} dataset {name}"
        if summary.get("association"):
            text += f", association {summary['association']}"
        described.append(text)
    if not described:
        return None
    return "; ".join(dict.fromkeys(described))


def _population(table: Table, replay: str | None) -> str:
    """"N robots x S seeds" for simulated runs; the dataset and robots for a replay."""
    robots = len(set(table.cells["robot"].tolist())) if len(table) else 0
    if replay is not None:
        return f"replay of {replay}; {robots} robots"
    seeds = len(set(table.str("seed").tolist())) if "seed" in table.cells else 1
    return f"{robots} robots x {seeds} seed{'s' if seeds != 1 else ''}"


def spread_text(replay: str | None) -> str:
    over = "robots" if replay is not None else "robots x seeds"
    return f"line: mean over {over}; band: 10-90th percentile"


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


def value_label(key: str, value: str) -> str:
    """A line's label for one key's value: ``K = 4``, ``radius 5 m``, ``landmarks = 15``."""
    if key == K_KEY:
        return _k_label(value)
    if key == BOUND_KEY:
        return _bound_label(value)
    return f"{key.split('.')[-1]} = {value}"


def key_title(key: str) -> str:
    """A key as a legend title: what it is and its config key."""
    if key == K_KEY:
        return f"neighborhood size ({K_KEY})"
    if key == BOUND_KEY:
        return f"exploration bound ({BOUND_KEY})"
    return key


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


@dataclass
class LineGroups:
    """The lines of a by-key figure: each row's line, and how the lines were formed.

    ``keys``: the keys the lines split on, the colour key first; ``label_keys``: those the
    labels name (a key whose value follows from the others is left out of the labels and
    named in ``notes``); ``pooled``: varied keys averaged over (more than MAX_LINES
    configs)."""

    labels: list[str]
    index: np.ndarray  # (rows,) line of each row
    colour: list[int]  # per line, its colour-key value's index
    style: list[int]  # per line, its combination of the other label keys' index
    keys: list[str]
    label_keys: list[str]
    pooled: list[str]
    notes: list[str]


def line_groups(table: Table, primary: str) -> LineGroups:
    """Lines of a figure whose own key is ``primary``: one per distinct combination of the
    varied keys, ``primary`` first when it was varied (else the first varied key colours
    the lines); beyond MAX_LINES combinations, one per value of the colour key only."""
    varied = table.varied()
    keys = ([primary] if primary in varied else []) + [k for k in varied if k != primary]
    pooled: list[str] = []

    def combos_of(ks):
        return list(zip(*[table.cells[k].tolist() for k in ks], strict=True)) if ks else [()]

    if len(set(combos_of(keys))) > MAX_LINES:
        keys, pooled = keys[:1], keys[1:]
    rows = combos_of(keys) if keys else [()] * len(table)
    uniq = sorted(set(rows), key=lambda c: tuple(_sort_key(v) for v in c))
    # Keys whose value follows from the other keys' (e.g. the control run's K beside a
    # bound sweep) do not split lines: left out of the labels, said in the notes.
    label_keys = list(keys)
    for k in reversed(keys[1:]):
        rest = [j for j, kk in enumerate(keys) if kk in label_keys and kk != k]
        if len({tuple(c[j] for j in rest) for c in uniq}) == len(uniq):
            label_keys.remove(k)
    notes = []
    for k in keys:
        if k not in label_keys:
            values = ", ".join(_short(k, v) for v in group_values(table, k))
            notes.append(f"one {k} per line ({values})")
    lpos = [keys.index(k) for k in label_keys]
    if keys:
        labels = [", ".join(value_label(keys[j], c[j]) for j in lpos) for c in uniq]
        colour_values = group_values(table, keys[0])
        colour = [colour_values.index(c[0]) for c in uniq]
        rest_combos = sorted({tuple(c[j] for j in lpos[1:]) for c in uniq},
                             key=lambda c: tuple(_sort_key(v) for v in c))
        style = [rest_combos.index(tuple(c[j] for j in lpos[1:])) for c in uniq]
    else:
        labels, colour, style = [""], [0], [0]
    index_of = {c: i for i, c in enumerate(uniq)}
    index = np.array([index_of[c] for c in rows], dtype=int)
    return LineGroups(labels, index, colour, style, keys, label_keys, pooled, notes)


def cumulative_by_run_robot(table: Table, column: str) -> np.ndarray:
    """Per row, the cumulative sum of ``column`` over steps <= this one, per (run, robot)."""
    run = table.str("run")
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


def like_for_like_central(table: Table, runs: Sequence[str], label: str) -> Series:
    """The centralized RMSE over each robot's final neighborhood landmarks
    (summary.json ``landmark_rmse_m.centralized_on_neighborhood``, m) of ``runs``, at each
    run's last step (``steps - 1``): mean over the runs found (no band)."""
    xs, ys = [], []
    for run in runs:
        summary = table.summaries.get(run) or {}
        value = (summary.get("landmark_rmse_m") or {}).get("centralized_on_neighborhood")
        steps = summary.get("steps")
        if value is None or steps is None or not math.isfinite(float(value)):
            continue
        xs.append(float(steps) - 1.0)
        ys.append(float(value))
    return stats_by_step(np.asarray(xs, float), np.asarray(ys, float), label)


# --- drawing -----------------------------------------------------------------------------


def _new_figure(nrows: int = 1, ncols: int = 1, size=(8.0, 5.0), share: bool = False):
    fig = Figure(figsize=size, dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False, sharex=share, sharey=share)
    return fig, axes


def wrap_title(lines: Sequence[str], width_in: float, fontsize: float = TITLE_FONTSIZE) -> str:
    """Title lines wrapped to ``width_in`` inches of text at ``fontsize`` points (a
    character of DejaVu Sans is about 0.56 of the font size wide on average)."""
    chars = max(20, int(width_in * 72.0 / (0.56 * fontsize)))
    return "\n".join(textwrap.fill(line, width=chars) for line in lines if line)


def _colors(n: int):
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return [cmap(i % 10) for i in range(n)]


LINE_STYLES = ("-", "--", ":", "-.", (0, (5, 1, 1, 1, 1, 1)), (0, (1, 3)))


def _draw_series(ax, series: Sequence[Series], colors=None, marker=None, styles=None,
                 band_alpha: float = 0.18) -> None:
    colors = colors or _colors(len(series))
    styles = styles or ["-"] * len(series)
    for s, c, ls in zip(series, colors, styles, strict=True):
        if not len(s.x):
            continue
        ax.fill_between(s.x, s.lo, s.hi, color=c, alpha=band_alpha, linewidth=0,
                        label="_band")
        ax.plot(s.x, s.mean, color=c, label=s.label, linewidth=1.6, linestyle=ls,
                marker=marker, markersize=3 if marker else None)


def _legend(ax, title: str | None = None, extra: Sequence[tuple] = ()) -> None:
    """The axes' labelled lines, ``extra`` (handle, label) pairs, then the band's entry."""
    handles, labels = ax.get_legend_handles_labels()
    for handle, label in extra:
        handles.append(handle)
        labels.append(label)
    handles.append(Patch(color="0.6", alpha=0.35))
    labels.append("10-90th percentile")
    ax.legend(handles, labels, title=title, fontsize=8, title_fontsize=8, loc="best")


def _notes(table: Table, replay: str | None, primary: str | None = None,
           groups: LineGroups | None = None, separate: Sequence[str] = ()) -> str:
    """Second title line: how lines were formed (what was pooled, what was not varied)
    and over what (robots x seeds, or a replay's dataset).

    ``primary``: the figure's own key; ``groups``: its lines; ``separate``: keys drawn
    apart otherwise (panels or per-config lines), so not pooled."""
    varied = table.varied()
    parts = []
    if primary is not None and not (replay is not None and primary == BOUND_KEY):
        if primary not in table.cells:
            parts.append(f"{primary} not in the table")
        elif primary not in varied:
            value = group_values(table, primary)[0]
            parts.append(f"{primary} not varied ({_short(primary, value)})")
    split = set(separate) | set(groups.keys if groups else ())
    pooled = [k for k in varied if k not in split]
    if pooled:
        parts.append("pooled over " + ", ".join(pooled))
    if groups is not None:
        parts += groups.notes
    parts.append(_population(table, replay))
    return "; ".join(parts)


def _only_line_label(table: Table, primary: str, replay: str | None) -> str:
    """The label of a figure's single line (no key varied)."""
    if replay is not None:
        return f"replay: {replay}"
    if primary in table.cells:
        return f"all runs ({_short(primary, group_values(table, primary)[0])})"
    return "all runs"


def _by_phrase(keys: Sequence[str]) -> str:
    names = {K_KEY: "neighborhood size K", BOUND_KEY: "exploration bound"}
    return ", by " + " and ".join(names.get(k, k) for k in keys) if keys else ""


def _group_figure(table: Table, column: str, primary: str, scale: float, title: str,
                  ylabel: str, reference: tuple[float, str] | None = None) -> Figure:
    """One line per run config (:func:`line_groups`) of ``column * scale`` vs step;
    ``reference``: (y, label) of a horizontal line drawn across, not a data series (its
    artist's label starts with "_"; the legend names it through a proxy)."""
    replay = replay_text(table)
    groups = line_groups(table, primary)
    steps = table.num("step")
    values = table.num(column) * scale
    series = [stats_by_step(steps[groups.index == i], values[groups.index == i], label)
              for i, label in enumerate(groups.labels)]
    if not groups.keys:
        series[0].label = _only_line_label(table, primary, replay)
    palette = _colors(max(groups.colour) + 1)
    colors = [palette[c] for c in groups.colour]
    styles = [LINE_STYLES[s % len(LINE_STYLES)] for s in groups.style]
    size = (8.0, 5.0)
    fig, axes = _new_figure(size=size)
    ax = axes[0, 0]
    _draw_series(ax, series, colors, styles=styles,
                 band_alpha=0.18 if len(series) <= 4 else 0.08)
    ax.set_title(wrap_title([title + _by_phrase(groups.label_keys),
                             _notes(table, replay, primary, groups), spread_text(replay)],
                            size[0] - 0.6), fontsize=TITLE_FONTSIZE)
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    extra = []
    if reference is not None:
        style = dict(color="black", linestyle=":", linewidth=1.2)
        ax.axhline(reference[0], label="_reference", gid="reference", **style)
        extra.append((Line2D([], [], **style), reference[1]))
    legend_title = ", ".join(key_title(k) for k in groups.label_keys) or None
    _legend(ax, legend_title, extra)
    return fig


def fig_neighborhood_time(table: Table) -> Figure:
    """Paper Fig. 3: neighborhood optimization time vs step, by K."""
    return _group_figure(
        table, "neighborhood_time_s", K_KEY, 1e3,
        "Neighborhood optimization time per robot vs time",
        "neighborhood optimization time [ms]",
    )


def fig_neighborhood_size(table: Table) -> Figure:
    """Paper Fig. 4: neighborhood system size (landmarks) vs step, by exploration bound."""
    return _group_figure(
        table, "neighborhood_landmarks", BOUND_KEY, 1.0,
        "Neighborhood system size vs time", "neighborhood system size [landmarks]",
    )


def fig_message_size(table: Table) -> Figure:
    """Paper Fig. 5: incoming message bytes per robot and step, by exploration bound."""
    return _group_figure(
        table, "bytes_in", BOUND_KEY, 1e-3,
        "Incoming message size per robot vs time", "incoming condensed-map bytes per step [kB]",
    )


def fig_correspondences(table: Table) -> Figure:
    """Paper Fig. 6: correspondences in the neighborhood graph vs step, by bound."""
    return _group_figure(
        table, "correspondences", BOUND_KEY, 1.0,
        "Correspondences in the neighborhood graph vs time", "correspondences [count]",
    )


NEES_CONSISTENT = "consistent: 2.0"


def fig_nees(table: Table) -> Figure:
    """Neighborhood NEES (own frame, truth placed by the true start) vs step, by K, with
    the value of a consistent map (2.0, 2 dof) drawn across."""
    return _group_figure(
        table, "nees_neighborhood", K_KEY, 1.0,
        "Neighborhood NEES in the robot's own frame vs time",
        "NEES [mean of e' P^-1 e over the map's landmarks]", reference=(2.0, NEES_CONSISTENT),
    )


CENTRAL_ALL = "centralized, every landmark anyone saw (a larger set)"
CENTRAL_SAME = "centralized, each robot's neighborhood landmarks (like-for-like, last step)"
ACCURACY_KINDS = (
    ("rmse_local_m", "local map", "tab:blue"),
    ("rmse_neighborhood_m", "neighborhood map", "tab:orange"),
    ("rmse_centralized_m", CENTRAL_ALL, "0.45"),
)
CENTRAL_SAME_COLOR = "black"


def accuracy_series(table: Table) -> tuple[list[str], list[list[Series]], str]:
    """Per panel (a run config, or a value of the first varied key when there are more
    than MAX_PANELS configs), four series: local, neighborhood, centralized over every
    landmark (per checkpoint), centralized like-for-like (last step, from the summaries);
    and the note on what was pooled."""
    labels, index = config_labels(table)
    note = ""
    if len(labels) > MAX_PANELS:
        key = table.varied()[0]
        values = group_values(table, key)
        labels = [_short(key, v) for v in values]
        index = np.array([values.index(v) for v in table.cells[key].tolist()])
        note = f"one panel per {key}, pooled over " + ", ".join(table.varied()[1:])
    steps = table.num("step")
    run = table.str("run")
    panels = []
    for i in range(len(labels)):
        mask = index == i
        series = [stats_by_step(steps[mask], table.num(col)[mask], name)
                  for col, name, _ in ACCURACY_KINDS]
        runs = list(dict.fromkeys(run[mask].tolist()))
        series.append(like_for_like_central(table, runs, CENTRAL_SAME))
        panels.append(series)
    return labels, panels, note


def _panel_below(i: int, ncols: int, n: int) -> bool:
    """Whether panel ``i`` of ``n`` (row-major, ``ncols`` per row) has a panel below it."""
    return i + ncols < n


def fig_accuracy(table: Table) -> Figure:
    """Landmark RMSE vs step: local, neighborhood and centralized, a panel per config."""
    replay = replay_text(table)
    labels, panels, note = accuracy_series(table)
    if labels == ["all runs"]:
        labels = [""]  # one run config: the suptitle says what it is
    n = len(panels)
    ncols = math.ceil(math.sqrt(n))
    nrows = math.ceil(n / ncols)
    # The legend goes below the panels: one column under one panel, two under several.
    legend_cols = 1 if ncols == 1 else 2
    size = (max(4.2 * ncols + 1.0, 6.5), 3.4 * nrows + (2.6 if legend_cols == 1 else 2.0))
    # Shared axes: panels compare at a glance.
    fig, axes = _new_figure(nrows, ncols, size=size, share=True)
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
                    linewidth=1.0, linestyle="--")
        same = series[3]
        if len(same.x):
            ax.plot(same.x, same.mean, color=CENTRAL_SAME_COLOR, label=same.label,
                    marker="*", markersize=11, linestyle="none", zorder=5)
        ax.set_title(wrap_title([labels[i]], size[0] / ncols), fontsize=TITLE_FONTSIZE)
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3)
        # Shared x: tick labels and the x label on every panel with none below it (the
        # last row may be short, leaving panels of the row above at the bottom).
        below = _panel_below(i, ncols, n)
        ax.tick_params(labelbottom=not below)
        ax.set_xlabel("" if below else "step")
        if i % ncols:
            ax.tick_params(labelleft=False)
        else:
            ax.set_ylabel("landmark RMSE [m]")
    handles, names = [], []
    for ax in axes.flat[:n]:
        for h, name in zip(*ax.get_legend_handles_labels(), strict=True):
            if name not in names:
                handles.append(h)
                names.append(name)
    handles.append(Patch(color="0.6", alpha=0.35))
    names.append("10-90th percentile")
    fig.legend(handles, names, loc="outside lower center", ncols=legend_cols, fontsize=8)
    missing = [] if any(len(p[3].x) for p in panels) else [
        "no like-for-like centralized RMSE (no summary.json with "
        "landmark_rmse_m.centralized_on_neighborhood)"]
    head = ("Landmark RMSE vs time, each map aligned to truth: a robot's local and "
            "neighborhood maps, and the centralized reference (a batch solve of all robots' "
            "data with true associations)")
    fig.suptitle(wrap_title([head, note or _notes(table, replay, separate=table.varied()),
                             spread_text(replay), *missing], size[0]),
                 fontsize=TITLE_FONTSIZE)
    return fig


def bytes_accuracy_series(table: Table) -> list[Series]:
    """Per run config: x = mean cumulative kB delivered to a robot, y = mean neighborhood
    RMSE, at each step where the RMSE is defined (means over robots x seeds)."""
    labels, index = config_labels(table)
    replay = replay_text(table)
    if labels == ["all runs"] and replay is not None:
        labels = [_only_line_label(table, "", replay)]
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
    replay = replay_text(table)
    size = (8.0, 5.0)
    fig, axes = _new_figure(size=size)
    ax = axes[0, 0]
    series = bytes_accuracy_series(table)
    for s, c in zip(series, _colors(len(series)), strict=True):
        if not len(s.x):
            continue
        ax.plot(s.x, s.mean, color=c, label=s.label, linewidth=1.4)
        ax.plot(s.x[-1:], s.mean[-1:], color=c, marker="o", linestyle="none",
                label="_last step")
    over = "robots" if replay is not None else "robots x seeds"
    ax.set_title(wrap_title([
        "Bytes received vs neighborhood accuracy (a line per run config, one point per step, "
        "dot = last step)", _notes(table, replay, separate=table.varied()),
        f"x and y: means over {over}"], size[0] - 0.6), fontsize=TITLE_FONTSIZE)
    ax.set_xlabel("cumulative condensed-map bytes delivered to a robot [kB]")
    ax.set_ylabel("neighborhood landmark RMSE [m]")
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    varied = table.varied()
    ax.legend(fontsize=8, title=", ".join(varied) if varied else "run", title_fontsize=8)
    return fig


FIGURES = {
    "fig3_neighborhood_time.png": fig_neighborhood_time,
    "fig4_neighborhood_size.png": fig_neighborhood_size,
    "fig5_message_size.png": fig_message_size,
    "fig6_correspondences.png": fig_correspondences,
    "accuracy.png": fig_accuracy,
    "bytes_vs_accuracy.png": fig_bytes_vs_accuracy,
    "nees.png": fig_nees,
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
