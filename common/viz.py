"""Every Rerun call of ddfsim (rerun-sdk 0.41). Pure modules never import rerun.

Two writers live here:

- :class:`RerunSink`, a recorder sink (``record_step(ws, reports, scores, rows)`` and
  ``finish(summary)``, see ``world_server.recorder.Sink``) fed by the world process. It
  always writes ``DIR/recording.rrd`` and can also stream to a viewer it spawns or to one
  already running (``viewer="spawn" | "connect"``). The world process alone knows truth, so
  this is the run's main recording: truth and every robot's estimates in the WORLD frame.
- :class:`AgentDebugStream`, one agent's internals in ITS OWN frame (local map, the
  neighborhood graph's variables and correspondences, its cache with versions), for
  debugging one robot: ``AgentDebugStream(url, robot).log_agent(step, report, cache)``.

Timeline: ``step`` (sequence, the world step). Wall-clock ``log_time`` / ``log_tick`` are
turned off so a seed gives the same recording and the viewer opens on ``step``.

Entity tree of the main recording (world frame, metres; every ``{r}`` is a robot id):

=====================================  =================================================
``world/bounds``, ``world/obstacles``  static line strips (area square, obstacle outlines)
``world/landmarks``                    static points, true landmarks (label = truth id)
``world/robots/{r}``                   true pose: point + heading arrow, each step
``world/robots/{r}/trail``             true trajectory, the last ``trail_steps`` poses
``world/robots/{r}/measurements``      detections: true pose -> measured point (focus)
``world/robots/{r}/exploration_bound`` static circle (only with ``exploration.radius``)
``network/links``                      this step's links, segments between true poses
``robots/{r}/pose``                    the robot's estimated pose (when it reports one)
``robots/{r}/local_map``               its local landmarks
``robots/{r}/neighborhood``            its neighborhood landmarks (label = fused members)
``robots/{r}/neighborhood/covariance`` 2-sigma ellipses of those landmarks (focus)
``robots/{r}/correspondences``         one segment per fused member (focus; below)
``metrics/{column}/{r}``               per-robot scalars, one series per metrics.csv column
``metrics/rmse_centralized_m``         the centralized reference (one series, sparse)
``summary``                            static markdown table of summary.json (at finish)
=====================================  =================================================

*Focus robots* (``RerunSink(focus=...)``; default all up to 5 robots, else robot 0) get
the detail marked (focus) and labels, and are the ones the default map view shows; the
others' estimates are recorded as points and one click away in the blueprint panel.

*World frame through the scoring alignment*: an agent's estimates are in its own frame;
they are drawn through ``RobotScore.transform`` (its frame's pose in the world, the same
transform that scored it: ``known_start`` or a rigid fit). A robot the scorer could not
align yet (``alignment == "none"``) has its estimate entities cleared for that step rather
than drawn in a wrong frame.

*Covariance ellipses*: ``Ellipses2D`` has no rotation in 0.41, so ellipses are closed line
strips at Mahalanobis distance 2 (the 2-sigma contour; 86 % of the mass in 2 dof), with the
covariance rotated into the world (``R P R'``).

*Correspondences*: for each neighborhood landmark that fuses members of several robots,
one segment from the fused estimate to each member's own local estimate (robot j's local
map, placed in the world by j's own alignment), coloured by the member's robot. Right
correspondences give short segments (the fused estimate sits among its members); a wrong
one shows as a long segment across the map. Estimate-to-truth segments would need the
scorer's truth labels, which the sink protocol does not carry (the RMSE series say it).

*y up*: Rerun's 2D view draws y down (image convention, rerun-io/rerun#1387). A static
mirror transform on the roots ``world``, ``network`` and ``robots`` (and ``agents`` of the
debug stream) shows the map with north up, as the PNGs do, while every logged value stays in
true world coordinates (the selection panel shows them); only the view's "hover position",
in the mirrored view space, reads ``(x, -y)``, which the view's name says.
"""

from __future__ import annotations

import logging
import math
import shutil
import socket
import subprocess
import sys
import urllib.parse
import uuid
from collections import deque
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from common.atomic import OutputError
from common.messages import StepReport

log = logging.getLogger("ddfsim.viz")

APP_ID = "ddfsim"
TIMELINE = "step"
RECORDING_FILE = "recording.rrd"
VIEWERS = ("none", "spawn", "connect")
DEFAULT_URL = "rerun+http://127.0.0.1:9876/proxy"

# metrics.csv columns drawn as per-robot series (unit in the view names below).
METRIC_SERIES = (
    "rmse_local_m",
    "rmse_neighborhood_m",
    "nees_neighborhood",
    "neighborhood_time_s",
    "local_time_s",
    "condense_time_s",
    "neighborhood_landmarks",
    "neighborhood_robots",
    "local_landmarks",
    "correspondences",
    "neighborhood_iterations",
    "bytes_in",
    "messages_in",
    "cache_size",
)
CENTRALIZED = "rmse_centralized_m"

# Mirror y so the 2D view shows north up (see the module docstring).
_Y_UP = rr.Transform3D(mat3x3=[[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])

# Sizes in UI points (negative radii in Rerun): constant on screen whatever the world size.
_R_LANDMARK = rr.Radius.ui_points(3.0)
_R_ROBOT = rr.Radius.ui_points(6.0)
_R_LOCAL = rr.Radius.ui_points(2.5)
_R_NEIGH = rr.Radius.ui_points(3.5)
_W_THIN = rr.Radius.ui_points(0.6)
_W_LINE = rr.Radius.ui_points(1.0)
_W_LINK = rr.Radius.ui_points(1.5)

_GRAY = (170, 170, 170)
_OBSTACLE = (140, 140, 150)
_LINK = (218, 165, 32)  # goldenrod, as in the scenario PNG
_TRUTH = (235, 235, 235)
_CENTRAL = (255, 255, 255)
_D_POSE = (80, 220, 120)  # debug stream: own pose and trajectory
_D_LOCAL = (60, 170, 255)  # debug stream: local map (neighborhood: _TRUTH-like white)
_D_CORR = (255, 200, 0)  # debug stream: correspondence residuals


# --- small pure helpers (no rerun), tested directly --------------------------------------


def robot_colors(n: int) -> np.ndarray:
    """(n, 3) uint8 colours per robot, the palette of the scenario PNGs (tab10 / turbo)."""
    from matplotlib import colormaps

    if n <= 10:
        cmap = colormaps["tab10"]
        rgba = np.array([cmap(i) for i in range(max(n, 1))])[:n]
    else:
        cmap = colormaps["turbo"]
        rgba = np.array([cmap(x) for x in np.linspace(0.05, 0.95, n)])
    return (np.asarray(rgba)[:, :3] * 255).round().astype(np.uint8)


def se2_apply(transform: Sequence[float], xy: np.ndarray) -> np.ndarray:
    """Points ``xy`` (n, 2) of a frame whose pose is ``transform = [x, y, theta]``."""
    x, y, th = (float(v) for v in transform)
    c, s = math.cos(th), math.sin(th)
    xy = np.asarray(xy, float).reshape(-1, 2)
    return np.stack([c * xy[:, 0] - s * xy[:, 1] + x, s * xy[:, 0] + c * xy[:, 1] + y], axis=1)


def se2_compose(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float]:
    """Pose ``a * b`` (b expressed in a's frame)."""
    (px, py), th = se2_apply(a, np.asarray(b[:2], float))[0], float(a[2]) + float(b[2])
    return float(px), float(py), math.atan2(math.sin(th), math.cos(th))


def covariance_ellipses(
    centers: np.ndarray, covs: np.ndarray, rotation: float = 0.0, k: float = 2.0, n: int = 24
) -> np.ndarray:
    """(m, n + 1, 2) closed polylines: the Mahalanobis-``k`` contours of 2D Gaussians.

    ``covs``: (m, 2, 2) or (m, 4) row major, in a frame rotated by ``rotation`` rad from the
    frame of ``centers`` (the covariance becomes ``R P R'``).
    """
    centers = np.asarray(centers, float).reshape(-1, 2)
    covs = np.asarray(covs, float).reshape(-1, 2, 2)
    c, s = math.cos(rotation), math.sin(rotation)
    rot = np.array([[c, -s], [s, c]])
    covs = rot @ covs @ rot.T
    covs = 0.5 * (covs + np.swapaxes(covs, 1, 2))
    w, v = np.linalg.eigh(covs)
    # A = V sqrt(L): maps the unit circle to the 1-sigma ellipse; clip tiny negative eigs.
    a = v * np.sqrt(np.clip(w, 0.0, None))[:, None, :]
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(t), np.sin(t)], axis=0)  # (2, n+1)
    pts = k * np.einsum("mij,jt->mti", a, circle)
    return pts + centers[:, None, :]


def _heading(poses: np.ndarray, length: float) -> np.ndarray:
    return length * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], axis=1)


def _num(x: Any) -> float | None:
    """A metrics.csv cell as a finite float, or None (empty cells are NaN metrics)."""
    if x is None or x == "":
        return None
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _members_label(members: Sequence[Sequence[int]]) -> str:
    return " ".join(f"{int(r)}:{int(i)}" for r, i in members)


# --- blueprint ---------------------------------------------------------------------------

# (view name, entity contents) of the time-series tabs, grouped in rows.
_SERIES_ROWS: tuple[tuple[tuple[str, list[str]], ...], ...] = (
    (
        ("landmark RMSE, neighborhood [m]",
         ["metrics/rmse_neighborhood_m/**", f"metrics/{CENTRALIZED}"]),
        ("landmark RMSE, local [m]", ["metrics/rmse_local_m/**", f"metrics/{CENTRALIZED}"]),
        ("NEES neighborhood (2 = consistent)", ["metrics/nees_neighborhood/**"]),
    ),
    (
        ("neighborhood optimization time [s]", ["metrics/neighborhood_time_s/**"]),
        ("neighborhood size [landmarks]", ["metrics/neighborhood_landmarks/**"]),
        ("correspondences [count]", ["metrics/correspondences/**"]),
        ("neighborhood robots [count]", ["metrics/neighborhood_robots/**"]),
        ("local map [landmarks]", ["metrics/local_landmarks/**"]),
        ("local SAM time [s]", ["metrics/local_time_s/**"]),
        ("condense time [s]", ["metrics/condense_time_s/**"]),
    ),
    (
        ("incoming bytes per step [B]", ["metrics/bytes_in/**"]),
        ("incoming messages per step", ["metrics/messages_in/**"]),
        ("cache size [maps]", ["metrics/cache_size/**"]),
    ),
)


def map_contents(n_robots: int, focus: Sequence[int] | None) -> list[str]:
    """Entity query of the map view: truth and links always, estimates of ``focus`` only.

    Fifty robots' estimates on one map are unreadable; the others are recorded and one
    click away in the viewer's blueprint panel.
    """
    focus = list(range(n_robots)) if focus is None else list(focus)
    if len(focus) == n_robots:
        return ["+ world/**", "+ network/**", "+ robots/**"]
    return ["+ world/**", "+ network/**", *[f"+ robots/{r}/**" for r in focus]]


def default_blueprint(size: float, n_robots: int, focus: Sequence[int] | None = None):
    """The map (world frame, y up) beside tabs of metric time series, timeline ``step``."""
    pad = 0.03 * size
    map_view = rrb.Spatial2DView(
        origin="/",
        contents=map_contents(n_robots, focus),
        name="map: world frame, north up (hover shows y negated)",
        # In the view's space y is mirrored (see _Y_UP), so the area is [0, size] x [-size, 0].
        visual_bounds=rrb.VisualBounds2D(x_range=[-pad, size + pad], y_range=[-size - pad, pad]),
    )
    # Past a handful of robots the legend hides the plot; hovering a line names it anyway.
    legend = rrb.PlotLegend(corner="LeftTop", visible=n_robots <= 5)
    rows = []
    for i, row in enumerate(_SERIES_ROWS):
        views = [
            rrb.TimeSeriesView(origin="/", contents=c, name=name, plot_legend=legend)
            for name, c in row
        ]
        if i == len(_SERIES_ROWS) - 1:
            views.append(rrb.TextDocumentView(origin="summary", name="summary"))
        rows.append(rrb.Tabs(*views))
    return rrb.Blueprint(
        rrb.Horizontal(map_view, rrb.Vertical(*rows), column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
    )


def viewer_reachable(url: str, timeout_s: float = 0.5) -> bool:
    """Whether something listens at a viewer url's host and port (``rerun+http://h:p/..``)."""
    parts = urllib.parse.urlsplit(url.removeprefix("rerun+"))
    try:
        with socket.create_connection((parts.hostname or "127.0.0.1", parts.port or 9876),
                                      timeout=timeout_s):
            return True
    except OSError:
        return False


class VerifyUnavailable(RuntimeError):
    """``rerun rrd verify`` could not run (no CLI, a timeout): nothing is known either way."""


def _rerun_cli() -> list[str]:
    """The rerun CLI of this environment's rerun-sdk (the one that wrote the file): its
    entry point beside this Python, else ``python -m rerun``; never another ``rerun`` on
    the PATH, which may be another version."""
    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file() and shutil.which(str(exe)):
        return [str(exe)]
    return [sys.executable, "-m", "rerun"]


def verify_recording(path: Path, timeout_s: float = 120.0) -> str | None:
    """Why the .rrd at ``path`` cannot be read back whole (None: it can): empty, or
    ``rerun rrd verify`` fails on it (a truncated file, e.g. the disk filled up while the
    SDK wrote it in the background, whose write errors never reach the caller). Raises
    VerifyUnavailable when the check itself cannot run."""
    try:
        if path.stat().st_size == 0:
            return "empty"
    except OSError as exc:
        return exc.strerror or str(exc)
    try:
        res = subprocess.run([*_rerun_cli(), "rrd", "verify", str(path)],
                             capture_output=True, text=True, timeout=timeout_s)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise VerifyUnavailable(f"rerun rrd verify could not run: {exc}") from None
    if res.returncode == 0:
        return None
    lines = [ln.strip() for ln in (res.stderr + res.stdout).splitlines() if ln.strip()]
    return lines[0] if lines else f"rerun rrd verify exit code {res.returncode}"


def _flush_close(rec: rr.RecordingStream, live: bool) -> None:
    """Flush and drop the sinks (which finalizes a file now, not at interpreter exit)."""
    try:
        rec.flush(timeout_sec=5.0 if live else 120.0)
    except RuntimeError as exc:
        # A viewer that went away (closed, or could not open a window) must not fail the
        # run: the file sink is flushed independently.
        log.warning("rerun: %s (the viewer did not get everything; the file is complete)", exc)
    rec.disconnect()


def _open_stream(
    app_id: str,
    recording_id: str | None,
    path: Path | None,
    viewer: str,
    url: str | None,
    blueprint,
    spawn_port: int = 9876,
) -> rr.RecordingStream:
    """A recording stream writing ``path`` and/or streaming to a viewer."""
    if viewer not in VIEWERS:
        raise ValueError(f"viewer must be one of {VIEWERS}, got {viewer!r}")
    live = viewer != "none"
    rec = rr.RecordingStream(
        app_id,
        recording_id=recording_id or uuid.uuid4().hex,
        # A file alone gains nothing from low latency; the default 200 ms tick cuts every
        # entity into one chunk per step on a real run (kilobytes of Arrow schema each).
        batcher_config=None if live else rr.ChunkBatcherConfig(
            flush_tick=30.0, flush_num_bytes=32 * 1024 * 1024, flush_num_rows=1 << 40
        ),
    )
    # Deterministic content: only the step timeline, no wall-clock timelines.
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    sinks: list[Any] = []
    if path is not None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    if viewer == "spawn":
        # ``recording=rec``: without it spawn() looks for a global recording and, finding
        # none, silently does nothing.
        rr.spawn(port=spawn_port, connect=False, hide_welcome_screen=True, recording=rec)
        spawned = f"rerun+http://127.0.0.1:{spawn_port}/proxy"
        if viewer_reachable(spawned, timeout_s=2.0):
            sinks.append(rr.GrpcSink(spawned))
        elif path is not None:
            log.warning("rerun: the spawned viewer is not listening on port %d; recording to "
                        "%s only", spawn_port, path)
        else:
            raise ConnectionError(f"the spawned Rerun viewer is not listening on {spawned}")
    elif viewer == "connect":
        url = url or DEFAULT_URL
        if viewer_reachable(url):
            sinks.append(rr.GrpcSink(url))
        elif path is not None:
            log.warning("rerun: no viewer listening at %s; recording to %s only", url, path)
        else:
            raise ConnectionError(f"no Rerun viewer listening at {url}")
    if not sinks:
        raise ValueError("nothing to write: give a path, or viewer 'spawn' / 'connect'")
    if len(sinks) == 1 and path is not None:
        rec.save(str(path), default_blueprint=blueprint)
    else:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    return rec


# --- the run recording -------------------------------------------------------------------


# Steps of estimate and truth rows buffered before they go out as columns (file only).
ROWS_FLUSH_STEPS = 50


class _RowBuffer:
    """Per-step rows of the high-volume entities, sent as one ``send_columns`` call per
    entity and archetype instead of one ``log`` call per entity and step.

    Why: a 50-robot run has about 250 such entities, and the per-call cost of ``log``
    (archetype construction, Arrow conversion, one chunk each) would dominate the world's
    recording time at one call per entity and step. The recording holds the same
    components at the same steps.
    A ``Clear`` logged directly at a later step still wins over these rows (the store
    orders by step, not by arrival), so rows may go out after it.

    ``add(entity, archetype, **fields)``: one row at the current step (:meth:`at`); each
    field is a batch (a sequence of instances: points (n, 2), ``[color]``, ``[strip]``).
    """

    def __init__(self) -> None:
        self._step = 0
        self._rows: dict[tuple[str, type], tuple[list[int], dict[str, list]]] = {}
        self._steps: set[int] = set()

    @property
    def steps(self) -> int:
        """Distinct steps buffered."""
        return len(self._steps)

    def at(self, step: int) -> None:
        self._step = int(step)

    def add(self, entity: str, archetype: type, **fields: Any) -> None:
        steps, cols = self._rows.setdefault((entity, archetype), ([], {}))
        if steps and set(cols) != set(fields):
            raise ValueError(f"{entity}: rows of {archetype.__name__} with fields "
                             f"{sorted(fields)}, earlier {sorted(cols)}")
        steps.append(self._step)
        self._steps.add(self._step)
        for name, batch in fields.items():
            cols.setdefault(name, []).append(batch)

    def flush(self, rec: rr.RecordingStream | None) -> None:
        if rec is not None:
            for (entity, archetype), (steps, cols) in self._rows.items():
                columns = []
                for name, batches in cols.items():
                    lengths = [len(b) for b in batches]
                    if all(isinstance(b, np.ndarray) for b in batches):
                        data = np.concatenate(batches, axis=0)
                    else:
                        data = [x for b in batches for x in b]
                    if name == "colors":
                        # 0xRRGGBBAA values as uint32: four plain ints would read as one
                        # RGBA colour (four rows, one colour each).
                        data = np.asarray(data, dtype=np.uint32)
                    columns.extend(archetype.columns(**{name: data}).partition(lengths))
                rec.send_columns(entity, indexes=[rr.TimeColumn(TIMELINE, sequence=steps)],
                                 columns=columns)
        self._rows = {}
        self._steps = set()


class RerunSink:
    """Recorder sink writing the run's Rerun recording (``DIR/recording.rrd``).

    ``out_dir``: the run folder. ``columns``: the column names of the metrics rows the
    recorder passes (``world_server.recorder.METRIC_COLUMNS``; given by the caller since
    ``common`` imports nothing above it). ``cfg``: the run's Config (recording properties;
    optional). ``scenario``: the world's Scenario (obstacles, landmarks, exploration discs;
    ``make_scenario(cfg)`` gives the world's own, it is seeded); without it only the dynamic
    entities are drawn. ``viewer``: ``none`` (file only), ``spawn`` (start a viewer and
    stream to it too) or ``connect`` (stream to ``url`` too; with no viewer listening there
    it warns and writes the file only). ``recording_id``: use the run id so other writers
    (agent debug streams) of the same run merge with it; default a fresh id.
    ``trail_steps``: poses kept in each true trail (None = all; the whole trail is
    re-logged each step, so this bounds the file).
    ``focus``: robots drawn in full detail and shown by the default map view (default: all
    up to 5 robots, else robot 0). Every robot's pose, local map and neighborhood points
    are recorded; only focus robots also get labels, covariance ellipses, correspondences
    and measurement rays, which bounds the file of a 50-robot run to tens of MB (a
    synthetic 50 robots x 100 steps: 8.6 MB). Metric series are sent as columns: every
    step when live, else at the end (or every 500 steps); so are the truth and estimate
    points (:class:`_RowBuffer`: every step when live, else every ``ROWS_FLUSH_STEPS``).
    """

    def __init__(
        self,
        out_dir: str | Path,
        cfg=None,
        *,
        columns: Sequence[str],
        scenario=None,
        viewer: str = "none",
        url: str | None = None,
        app_id: str = APP_ID,
        recording_id: str | None = None,
        trail_steps: int | None = 100,
        focus: Sequence[int] | None = None,
        spawn_port: int = 9876,
    ) -> None:
        if viewer not in VIEWERS:
            raise ValueError(f"viewer must be one of {VIEWERS}, got {viewer!r}")
        self.path = Path(out_dir) / RECORDING_FILE
        self.cfg = cfg
        self.columns = {c: i for i, c in enumerate(columns)}
        missing = [c for c in ("robot", CENTRALIZED, *METRIC_SERIES) if c not in self.columns]
        if missing:
            raise ValueError(f"columns lack {missing}")
        self.scenario = scenario
        self.viewer = viewer
        self.url = url
        self.app_id = app_id
        self.recording_id = recording_id
        self.trail_steps = trail_steps
        self.focus = focus
        self.spawn_port = spawn_port
        self.rec: rr.RecordingStream | None = None
        self.colors: np.ndarray | None = None
        self._trails: dict[int, deque] = {}
        self._shown: set[int] = set()
        self._series: dict[str, tuple[list[int], list[float]]] = {}
        self._buffered_steps = 0
        self._rows = _RowBuffer()
        self.steps_logged = 0

    # The recording opens lazily at the first step: by then the robot count is known and
    # the sink costs nothing for a run that fails before stepping.
    def _start(self, n_robots: int) -> None:
        scen = self.scenario
        size = self._size()
        if self.focus is None:
            self.focus = list(range(n_robots)) if n_robots <= 5 else [0]
        self._focus = set(self.focus)
        bp = default_blueprint(size, n_robots, self.focus)
        self.rec = rec = _open_stream(
            self.app_id, self.recording_id, self.path, self.viewer, self.url, bp,
            self.spawn_port,
        )
        rec.send_recording_name(self.path.parent.name or "ddfsim run")
        self.colors = robot_colors(n_robots)
        for root in ("world", "network", "robots"):
            rec.log(root, _Y_UP, static=True)
        if self.cfg is not None:
            import yaml

            from common import config as cfgmod

            rec.send_property(
                "ddfsim",
                rr.AnyValues(
                    robots=int(self.cfg.robots.count),
                    steps=int(self.cfg.run.steps),
                    seed=int(self.cfg.run.seed),
                    config_yaml=yaml.safe_dump(cfgmod.to_dict(self.cfg), sort_keys=False),
                ),
            )
        if scen is not None:
            self._log_scenario(scen)
        self._log_styles(n_robots)

    def _log_scenario(self, scen) -> None:
        rec = self.rec
        s = float(scen.size)
        rec.log(
            "world/bounds",
            rr.LineStrips2D([[[0, 0], [s, 0], [s, s], [0, s], [0, 0]]], colors=[_GRAY],
                            radii=_W_LINE),
            static=True,
        )
        corners = getattr(scen, "obstacle_corners", None)
        if corners is None:
            corners = [np.asarray(p.exterior.coords)[:-1] for p in scen.obstacles]
        strips = [np.vstack([c, c[:1]]) for c in (np.asarray(c, float) for c in corners)]
        if strips:
            rec.log(
                "world/obstacles",
                rr.LineStrips2D(strips, colors=[_OBSTACLE], radii=rr.Radius.ui_points(2.0),
                                labels=[f"obstacle {i}" for i in range(len(strips))],
                                show_labels=False),
                static=True,
            )
        lm = np.asarray(scen.landmarks, float)
        rec.log(
            "world/landmarks",
            rr.Points2D(lm, colors=[_TRUTH], radii=_R_LANDMARK,
                        labels=[f"truth {i}" for i in range(len(lm))], show_labels=False),
            static=True,
        )
        radius = getattr(scen, "exploration_radius", None)
        if radius is not None:
            t = np.linspace(0, 2 * math.pi, 65)
            for r, start in enumerate(np.asarray(scen.starts, float)):
                ring = start[:2] + radius * np.stack([np.cos(t), np.sin(t)], axis=1)
                rec.log(
                    f"world/robots/{r}/exploration_bound",
                    rr.LineStrips2D([ring], colors=[self._color(r, 110)], radii=_W_THIN),
                    static=True,
                )

    def _size(self) -> float:
        if self.scenario is not None:
            return float(self.scenario.size)
        return float(self.cfg.world.size) if self.cfg is not None else 20.0

    def _color(self, r: int, alpha: int = 255) -> int:
        """Robot r's colour as packed 0xRRGGBBAA (cheaper for rerun than tuples)."""
        c = self.colors[r % len(self.colors)]
        return (int(c[0]) << 24) | (int(c[1]) << 16) | (int(c[2]) << 8) | alpha

    def _log_styles(self, n_robots: int) -> None:
        """Static styling, logged once: each robot's truth colour, size and label (so each
        step sends only positions; these entities are never cleared, since a clear may
        hide static data too), and the metric series' names and colours per robot."""
        rec = self.rec
        for r in range(n_robots):
            color = self._color(r)
            rec.log(
                f"world/robots/{r}",
                rr.Points2D.from_fields(colors=[color], radii=_R_ROBOT,
                                        labels=[f"robot {r}"], show_labels=True),
                rr.Arrows2D.from_fields(colors=[color], radii=_W_LINE),
                static=True,
            )
            rec.log(
                f"world/robots/{r}/trail",
                rr.LineStrips2D.from_fields(colors=[self._color(r, 200)], radii=_W_LINE),
                static=True,
            )
        for name in METRIC_SERIES:
            for r in range(n_robots):
                rec.log(
                    f"metrics/{name}/{r}",
                    rr.SeriesLines(names=f"robot {r}", colors=[self._color(r)], widths=1.5),
                    static=True,
                )
        rec.log(
            f"metrics/{CENTRALIZED}",
            rr.SeriesLines(names="centralized (all robots)", colors=[_CENTRAL], widths=2.5),
            static=True,
        )
        rec.log(
            f"metrics/{CENTRALIZED}",
            rr.SeriesPoints(names="centralized (all robots)", colors=[_CENTRAL],
                            marker_sizes=3.0),
            static=True,
        )

    # --- per step ------------------------------------------------------------------

    def record_step(self, ws, reports: Mapping[int, StepReport], scores: Mapping, rows: list):
        """Log one world step: truth, links, every reporting robot's estimates, metrics."""
        poses = np.asarray(ws.poses, float)
        n = poses.shape[0]
        if self.rec is None:
            self._start(n)
        rec = self.rec
        rec.set_time(TIMELINE, sequence=int(ws.step))
        self._rows.at(int(ws.step))
        self._log_truth(ws, poses)
        for r in range(n):
            rep, sc = reports.get(r), scores.get(r)
            if rep is None or sc is None or getattr(sc, "alignment", "none") == "none":
                if r in self._shown:
                    # Dead or not aligned: clear rather than leave a stale or wrong estimate.
                    rec.log(f"robots/{r}", rr.Clear(recursive=True))
                    self._shown.discard(r)
                continue
            self._log_estimates(r, rep, sc, reports, scores, detail=r in self._focus)
            self._shown.add(r)
        self._log_metrics(int(ws.step), rows)
        self.steps_logged += 1

    def _log_truth(self, ws, poses: np.ndarray) -> None:
        rec = self.rec
        n = poses.shape[0]
        size = self._size()
        arrow = _heading(poses, 0.04 * size)
        rows = self._rows
        for r in range(n):
            rows.add(f"world/robots/{r}", rr.Points2D, positions=poses[r : r + 1, :2])
            rows.add(f"world/robots/{r}", rr.Arrows2D, origins=poses[r : r + 1, :2],
                     vectors=arrow[r : r + 1])
            trail = self._trails.setdefault(r, deque(maxlen=self.trail_steps))
            trail.append(poses[r, :2].copy())
            if len(trail) >= 2:
                rows.add(f"world/robots/{r}/trail", rr.LineStrips2D, strips=[np.asarray(trail)])
            if r not in self._focus:
                continue
            meas = np.asarray(ws.measurements[r], float).reshape(-1, 2)
            if len(meas):
                ang = poses[r, 2] + meas[:, 0]
                tips = poses[r, :2] + meas[:, 1:2] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
                segs = np.stack([np.broadcast_to(poses[r, :2], tips.shape), tips], axis=1)
                rec.log(f"world/robots/{r}/measurements",
                        rr.LineStrips2D(segs, colors=[self._color(r, 90)], radii=_W_THIN))
            else:
                rec.log(f"world/robots/{r}/measurements", rr.Clear(recursive=False))
        links = np.asarray(ws.links, dtype=np.int64).reshape(-1, 2)
        if len(links):
            segs = np.stack([poses[links[:, 0], :2], poses[links[:, 1], :2]], axis=1)
            rec.log("network/links",
                    rr.LineStrips2D(segs, colors=[_LINK], radii=_W_LINK,
                                    labels=[f"{a}-{b}" for a, b in links.tolist()],
                                    show_labels=False))
        else:
            rec.log("network/links", rr.Clear(recursive=False))

    def _log_estimates(self, r: int, rep: StepReport, sc, reports, scores, detail: bool):
        """Robot r's estimates in the world frame; ``detail``: labels, ellipses, segments."""
        rec, rows = self.rec, self._rows
        tf = tuple(sc.transform)
        color = self._color(r)
        if rep.pose is not None:
            p = np.array([se2_compose(tf, rep.pose)])
            c = [self._color(r, 160)]
            rows.add(f"robots/{r}/pose", rr.Points2D, positions=p[:, :2], colors=c,
                     radii=[_R_ROBOT], labels=[f"robot {r} estimate"], show_labels=[False])
            rows.add(f"robots/{r}/pose", rr.Arrows2D, origins=p[:, :2],
                     vectors=_heading(p, 0.04 * self._size()), colors=c, radii=[_W_LINE])
        ids = rep.local_ids.numpy()
        xy = rep.local_xy.numpy().reshape(-1, 2)
        extra = ({"labels": [f"{r}:{int(i)}" for i in ids], "show_labels": [False]}
                 if detail else {})
        rows.add(f"robots/{r}/local_map", rr.Points2D, positions=se2_apply(tf, xy),
                 colors=[self._color(r, 170)], radii=[_R_LOCAL], **extra)
        nb = rep.neighborhood
        if nb:
            nxy = se2_apply(tf, nb.xy.numpy(check=False))
            extra = ({"labels": [_members_label(ms) for ms in nb.member_lists()],
                      "show_labels": [False]} if detail else {})
            rows.add(f"robots/{r}/neighborhood", rr.Points2D, positions=nxy, colors=[color],
                     radii=[_R_NEIGH], **extra)
            if detail:
                covs = nb.cov.numpy(check=False)
                rec.log(
                    f"robots/{r}/neighborhood/covariance",
                    rr.LineStrips2D(covariance_ellipses(nxy, covs, rotation=tf[2]),
                                    colors=[self._color(r, 150)], radii=_W_THIN),
                )
        else:
            rec.log(f"robots/{r}/neighborhood", rr.Clear(recursive=True))
        if not detail:
            return
        segs, seg_colors = self._correspondences(r, rep, tf, reports, scores)
        if segs:
            rec.log(f"robots/{r}/correspondences",
                    rr.LineStrips2D(np.asarray(segs), colors=seg_colors, radii=_W_LINE))
        else:
            rec.log(f"robots/{r}/correspondences", rr.Clear(recursive=False))

    def _correspondences(self, r, rep, tf, reports, scores):
        """Segments fused estimate -> each member's own local estimate (world frame)."""
        cache: dict[int, dict[int, np.ndarray]] = {}

        def local_world(j: int) -> dict[int, np.ndarray] | None:
            if j not in cache:
                rj, sj = reports.get(j), scores.get(j)
                if rj is None or sj is None or getattr(sj, "alignment", "none") == "none":
                    cache[j] = None
                else:
                    pts = se2_apply(tuple(sj.transform), rj.local_xy.numpy().reshape(-1, 2))
                    cache[j] = dict(zip(rj.local_ids.numpy().tolist(), pts, strict=True))
            return cache[j]

        segs, colors = [], []
        for nl in rep.neighborhood.landmarks():
            if len({int(m[0]) for m in nl.members}) < 2:
                continue
            fused = se2_apply(tf, np.asarray(nl.xy, float))[0]
            for j, lid in nl.members:
                pts = local_world(int(j))
                if pts is None or int(lid) not in pts:
                    continue
                segs.append(np.stack([fused, pts[int(lid)]]))
                colors.append(self._color(int(j), 220))
        return segs, colors

    def _log_metrics(self, step: int, rows: list) -> None:
        """Buffer this step's metric values; sent as columns (one call per series)."""
        col = self.columns
        central = None
        for row in rows:
            r = int(row[col["robot"]])
            for name in METRIC_SERIES:
                v = _num(row[col[name]])
                if v is not None:
                    self._series.setdefault(f"metrics/{name}/{r}", ([], []))
                    self._series[f"metrics/{name}/{r}"][0].append(step)
                    self._series[f"metrics/{name}/{r}"][1].append(v)
            central = central if central is not None else _num(row[col[CENTRALIZED]])
        if central is not None:
            buf = self._series.setdefault(f"metrics/{CENTRALIZED}", ([], []))
            buf[0].append(step)
            buf[1].append(central)
        # Live: every step, so the plots follow the run. File only: one column per series
        # at the end (or every few hundred steps): hundreds of log calls a step otherwise.
        self._buffered_steps += 1
        if self.viewer != "none" or self._buffered_steps >= 500:
            self._flush_series()
        if self.viewer != "none" or self._rows.steps >= ROWS_FLUSH_STEPS:
            self._rows.flush(self.rec)

    def _flush_series(self) -> None:
        for entity, (steps, values) in self._series.items():
            if steps:
                self.rec.send_columns(
                    entity,
                    indexes=[rr.TimeColumn(TIMELINE, sequence=steps)],
                    columns=rr.Scalars.columns(scalars=values),
                )
        self._series = {}
        self._buffered_steps = 0

    def _flush(self) -> None:
        """Send everything buffered: estimate and truth rows, metric series."""
        self._rows.flush(self.rec)
        self._flush_series()

    def finish(self, summary: Mapping[str, Any]) -> None:
        """Log the summary as a static text document; flush and close the file."""
        if self.rec is None:
            return
        self._flush()
        self.rec.log("summary", rr.TextDocument(summary_markdown(summary),
                                                media_type=rr.MediaType.MARKDOWN), static=True)
        self.close()

    def close(self, verify: bool = True) -> None:
        """Flush and close the recording (idempotent); OutputError naming recording.rrd
        when the file cannot be read back whole (:func:`verify_recording`). ``verify``
        False: not read back (a run that failed already exits non-zero; the check costs
        a subprocess)."""
        if self.rec is None:
            return
        self._flush()
        _flush_close(self.rec, self.viewer != "none")
        self.rec = None
        if verify and self.path.exists():
            try:
                why = verify_recording(self.path)
            except VerifyUnavailable as exc:
                log.warning("%s: not checked: %s", self.path, exc)
                return
            if why is not None:
                raise OutputError(f"{self.path}: incomplete recording (disk full?): {why}")


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """summary.json as a two-column markdown table (nested keys dotted)."""
    lines = ["| key | value |", "|---|---|"]

    def walk(prefix: str, obj: Any) -> None:
        if isinstance(obj, Mapping):
            for k, v in obj.items():
                walk(f"{prefix}.{k}" if prefix else str(k), v)
        else:
            if isinstance(obj, float):
                obj = f"{obj:.6g}"
            lines.append(f"| {prefix} | {obj} |")

    walk("", summary)
    return "\n".join(lines)


# --- one agent's debug stream ------------------------------------------------------------


def _cache_entry(value: Any) -> tuple[int, np.ndarray | None, np.ndarray | None, int | None]:
    """(version, landmark ids, lin point (n, 2), landmark count) of one cache entry.

    Accepts a CondensedMap, a mapping with ``version`` and optionally ``landmark_ids``,
    ``lin_point`` and ``landmarks`` (a count), or an object with those attributes.
    """
    get = value.get if isinstance(value, Mapping) else lambda k, d=None: getattr(value, k, d)
    version = int(get("version"))
    ids, lin = get("landmark_ids"), get("lin_point")
    if ids is not None and hasattr(ids, "numpy"):
        ids = ids.numpy()
    if lin is not None and hasattr(lin, "numpy"):
        lin = lin.numpy()
    ids = None if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
    lin = None if lin is None else np.asarray(lin, float).reshape(-1, 2)
    count = get("landmarks")
    if count is None and ids is not None:
        count = len(ids)
    return version, ids, lin, None if count is None else int(count)


class AgentDebugStream:
    """One agent's internals, in its own frame, to a viewer (``url``) and/or a file.

    ``url``: a running viewer's gRPC url (``rerun+http://HOST:9876/proxy``), or None.
    ``save``: also (or only) write this .rrd. ``recording_id``: pass the run id to land in
    the run's recording (the viewer merges streams of one application and recording id;
    files merge with ``rerun rrd merge``); then no blueprint is sent, so the run's own
    layout stays. Entities, all under ``agents/{robot}/`` (own frame, metres):

    - ``pose``, ``trajectory``: the estimated pose and its history (from ``report.pose``);
    - ``local_map``: local landmarks, label = local id;
    - ``neighborhood/landmarks`` (+ ``/covariance``, 2-sigma): the neighborhood map, label
      = fused members ``robot:local_id``;
    - ``neighborhood/frames/{j}``: the transform variable of robot j's frame (its axes);
    - ``neighborhood/correspondences``: for each fused landmark, a segment to each other
      member's condensed-map estimate mapped through the transform variable (needs the
      cache entry's ``landmark_ids`` and ``lin_point``): the residual of that constraint;
    - ``cache`` (markdown table: robot, version, age, landmarks, in neighborhood) and the
      series ``cache/version/{j}``; ``metrics/{name}``: the report's metrics.

    Call :meth:`log_agent` once per step and :meth:`close` at the end.
    """

    def __init__(
        self,
        url: str | None,
        robot: int,
        *,
        save: str | Path | None = None,
        recording_id: str | None = None,
        app_id: str = APP_ID,
        trail_steps: int | None = 500,
    ) -> None:
        self.robot = int(robot)
        self.root = f"agents/{self.robot}"
        own = recording_id is None
        bp = self.blueprint() if own else None
        self._live = url is not None
        self.rec = _open_stream(
            app_id, recording_id, Path(save) if save else None,
            "connect" if url else "none", url, bp,
        )
        if own:
            self.rec.send_recording_name(f"agent {self.robot} debug")
        self.rec.log("agents", _Y_UP, static=True)
        self._trail: deque = deque(maxlen=trail_steps)

    def blueprint(self):
        """Own-frame map beside the cache table, cache versions and metrics (by unit)."""
        root = self.root
        m = f"{root}/metrics"
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial2DView(
                    origin="/",
                    contents=[f"+ {root}/**", f"- {root}/cache/**", f"- {m}/**"],
                    name=f"robot {self.robot}: own frame, north up (hover shows y negated)",
                ),
                rrb.Vertical(
                    rrb.TextDocumentView(origin=f"{root}/cache", name="cache"),
                    rrb.TimeSeriesView(origin=f"{root}/cache/version",
                                       name="cache versions [step made]"),
                    rrb.Tabs(
                        rrb.TimeSeriesView(origin="/", contents=[
                            f"{m}/local_time_s", f"{m}/neighborhood_time_s",
                            f"{m}/condense_time_s"],
                                           name="times [s]"),
                        rrb.TimeSeriesView(origin="/", contents=[
                            f"{m}/local_landmarks", f"{m}/neighborhood_landmarks",
                            f"{m}/correspondences", f"{m}/neighborhood_robots",
                            f"{m}/cache_size", f"{m}/neighborhood_iterations"],
                            name="sizes [count]"),
                        rrb.TimeSeriesView(origin="/", contents=[f"{m}/bytes_in"],
                                           name="bytes in [B]"),
                    ),
                ),
                column_shares=[3, 2],
            ),
            rrb.BlueprintPanel(state="collapsed"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.TimePanel(timeline=TIMELINE, state="collapsed"),
        )

    def log_agent(self, step: int, report: StepReport, cache_summary: Mapping[int, Any]) -> None:
        """Log the agent's state after ``step``.

        ``report``: the StepReport it just sent. ``cache_summary``: robot id -> its cache
        entry (a CondensedMap, or a mapping with ``version`` and optionally
        ``landmark_ids``, ``lin_point``, ``landmarks``), own entry included or not.
        """
        rec, root = self.rec, self.root
        rec.set_time(TIMELINE, sequence=int(step))
        if report.pose is not None:
            pose = np.asarray(report.pose, float).reshape(1, 3)
            self._trail.append(pose[0, :2].copy())
            rec.log(f"{root}/pose", rr.Points2D(pose[:, :2], radii=_R_ROBOT, colors=[_D_POSE]),
                    rr.Arrows2D(origins=pose[:, :2], vectors=_heading(pose, 0.6), radii=_W_LINE,
                                colors=[_D_POSE]))
            if len(self._trail) >= 2:
                rec.log(f"{root}/trajectory",
                        rr.LineStrips2D([np.asarray(self._trail)], radii=_W_LINE,
                                        colors=[_D_POSE]))
        ids = report.local_ids.numpy()
        rec.log(f"{root}/local_map",
                rr.Points2D(report.local_xy.numpy().reshape(-1, 2), radii=_R_LOCAL,
                            colors=[_D_LOCAL], labels=[str(int(i)) for i in ids],
                            show_labels=False))
        nb = report.neighborhood
        if nb:
            nxy = nb.xy.numpy(check=False)
            rec.log(f"{root}/neighborhood/landmarks",
                    rr.Points2D(nxy, radii=_R_NEIGH, colors=[_TRUTH],
                                labels=[_members_label(ms) for ms in nb.member_lists()],
                                show_labels=False))
            rec.log(f"{root}/neighborhood/covariance",
                    rr.LineStrips2D(covariance_ellipses(nxy, nb.cov.numpy(check=False)),
                                    radii=_W_THIN, colors=[_GRAY]))
        transforms = {int(t[0]): tuple(float(v) for v in t[1:4]) for t in report.transforms}
        rec.log(f"{root}/neighborhood/frames", rr.Clear(recursive=True))
        for j, t in sorted(transforms.items()):
            o = np.array([t[:2]])
            axes = np.array([[math.cos(t[2]), math.sin(t[2])], [-math.sin(t[2]), math.cos(t[2])]])
            rec.log(f"{root}/neighborhood/frames/{j}",
                    rr.Arrows2D(origins=np.repeat(o, 2, axis=0), vectors=axes,
                                colors=[(230, 60, 60), (60, 200, 60)], radii=_W_LINE,
                                labels=[f"frame of robot {j}", ""], show_labels=True))
        entries = {int(j): _cache_entry(v) for j, v in cache_summary.items()}
        segs = []
        for nl in nb.landmarks():
            for j, lid in nl.members:
                j = int(j)
                if j == self.robot or j not in transforms or j not in entries:
                    continue
                _, cids, lin, _ = entries[j]
                if cids is None or lin is None:
                    continue
                hit = np.flatnonzero(cids == int(lid))
                if len(hit):
                    segs.append(np.stack([np.asarray(nl.xy, float),
                                          se2_apply(transforms[j], lin[hit[0]])[0]]))
        if segs:
            rec.log(f"{root}/neighborhood/correspondences",
                    rr.LineStrips2D(segs, radii=_W_LINE, colors=[_D_CORR]))
        else:
            rec.log(f"{root}/neighborhood/correspondences", rr.Clear(recursive=False))
        in_nb = {self.robot} | set(transforms)
        table = ["| robot | version | age [steps] | landmarks | in neighborhood |",
                 "|---|---|---|---|---|"]
        for j, (version, _, _, count) in sorted(entries.items()):
            table.append(f"| {j} | {version} | {int(step) - version} | "
                         f"{'' if count is None else count} | {'yes' if j in in_nb else ''} |")
            rec.log(f"{root}/cache/version/{j}", rr.Scalars(float(version)))
        rec.log(f"{root}/cache", rr.TextDocument(
            f"**robot {self.robot}, step {int(step)}: {len(entries)} cached maps**\n\n"
            + "\n".join(table), media_type=rr.MediaType.MARKDOWN))
        m = report.metrics
        for name in m.__struct_fields__:
            rec.log(f"{root}/metrics/{name}", rr.Scalars(float(getattr(m, name))))

    def close(self) -> None:
        """Flush and close the stream (finalizes a saved file)."""
        if self.rec is not None:
            _flush_close(self.rec, self._live)
            self.rec = None
