"""``ddfsim replay mrclam PATH [--config C] [--mode memory] [--set K=V] [--steps N|all] --out DIR``.

Replays a real multi-robot dataset through the same agents, link model, scoring and
outputs as ``ddfsim run``: DIR gets config.yaml, metrics.csv, summary.json,
final_estimates.json and recording.rrd (Rerun; ``ddfsim view DIR``), and the command ends
with the same summary table. The world is the dataset (:class:`world_server.replay.ReplayWorld`
for ``mrclam``: odometry, detections and the Vicon truth of one UTIAS MRCLAM run folder);
everything else is unchanged, so a replayed run and a simulated one are read, compared and
plotted the same way.

Dataset kinds (the positional choice, room for others): ``mrclam``, one run folder of the
UTIAS Multi-Robot Cooperative Localization and Mapping dataset (``Barcodes.dat``,
``Landmark_Groundtruth.dat``, ``RobotN_{Groundtruth,Odometry,Measurement}.dat``).

Config: ``launch_configs/mrclam.yaml`` unless ``--config`` names another; ``--set``,
``--seed`` (the seed only orders each step's detections and seeds the agents' map matching)
and ``--steps`` (``all``: every step the dataset has at ``replay.dt``) as for ``run``.
``--set association.mode=known`` hands the agents the barcodes as truth ids (the oracle);
the default ``unlabeled`` hides them.

summary.json also has, beyond ``ddfsim run``'s keys:

- ``trajectory_rmse_m``: the mean over robots of the absolute trajectory error of each
  robot's online pose estimates (the ``pose`` of every StepReport) against the dataset's
  truth (Vicon), after mapping them to the world through the robot's scoring transform
  (``frame_to_world`` in final_estimates.json); ``trajectory_rmse_m_per_robot``;
  ``trajectory_rmse_fit_m``, the same after fitting each trajectory itself (the shape
  error alone). See :mod:`world_server.trajectory`.
- ``dataset``: kind, folder, replay step and span, the Vicon coordinates of the world
  origin, and how many detections the replay dropped and why.
- ``cpu_s``: CPU seconds of this process for the run (wall time depends on the machine's
  load; CPU time much less so).

``--mode memory`` (default) runs world and agents in this process over the in-memory bus
(the same encode / decode and barrier as the process modes); ``--mode pool`` /
``processes`` start router, world and agents as ``ddfsim run`` does, the world as ``ddfsim
world CONFIG --replay KIND PATH``; the estimates are the same in every mode. There
``cpu_s`` is the world process's CPU time only.

``--rerun-every N`` draws every N-th step (and the last) in the recording; the default
draws about one step per second of data (``round(1 / replay.dt)``: every 2nd step at
mrclam.yaml's 0.4 s). The Rerun sink costs about 5 ms per robot and step here, which drawn
at every step is a quarter of a full replay's time (1890 steps x 5 robots: 44 s); the
scores, metrics.csv and the recording's metric plots are unaffected (the plots get the
drawn steps' values).

The run folder must be writable and hold no previous run unless ``--force`` is given (as
for ``ddfsim run``); ``--steps`` must be at least 1.

Exit codes: 0 done; 2 bad config, arguments, ``--out``, or a missing / malformed dataset
file (one line naming the file); 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from common.atomic import write_atomic
from ddfsim import outdir
from ddfsim.cli import UsageError, add_rerun_arguments

KINDS = ("mrclam",)
MODES = ("memory", "pool", "processes")
DEFAULT_CONFIG = "mrclam.yaml"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("kind", choices=KINDS, help="dataset kind: mrclam (UTIAS MRCLAM, one run "
                   "folder)")
    p.add_argument("path", type=Path, help="the dataset folder (e.g. an MRCLAM run folder)")
    p.add_argument("--config", default=None, metavar="CONFIG",
                   help=f"launch config YAML (a path, or a name in launch_configs/; default "
                   f"{DEFAULT_CONFIG})")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key (repeatable), e.g. --set association.mode=known")
    p.add_argument("--seed", type=int, default=None, help="seed (overrides run.seed)")
    p.add_argument("--steps", default=None, metavar="N|all",
                   help="replay steps (overrides run.steps); all = every step of the dataset")
    p.add_argument("--mode", choices=MODES, default="memory",
                   help="memory (default): world and agents in this process over an "
                   "in-memory bus; pool / processes: router, world and agent processes over "
                   "Zenoh, as `ddfsim run`")
    p.add_argument("--pools", type=int, default=2, metavar="P",
                   help="pool mode: agent processes (default 2)")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder (default: runs/replay_<kind>_<folder>_<association>)")
    p.add_argument("--force", action="store_true",
                   help="overwrite a previous run in the run folder (refused without it)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    add_rerun_arguments(p)
    p.add_argument("--rerun-every", type=int, default=None, metavar="N",
                   help="draw every N-th step in the recording (default: one step per "
                   "second of data, round(1 / replay.dt); scores and metrics.csv keep "
                   "every step)")


def load_replay_config(args: argparse.Namespace):
    """The resolved config: file (default mrclam.yaml), then --set, --seed, --steps N.

    ``--steps all`` is resolved later, against the dataset (:func:`build_world`).
    """
    from common import config as cfgmod
    from common.config import ConfigError

    overrides = cfgmod.parse_set(args.set)
    if args.seed is not None:
        overrides["run.seed"] = args.seed
    if args.steps is not None and args.steps != "all":
        try:
            overrides["run.steps"] = int(args.steps)
        except ValueError:
            raise ConfigError(f"--steps {args.steps}: expected an integer or 'all'") from None
        if overrides["run.steps"] < 1:
            raise ConfigError(f"--steps: must be >= 1 to run, got {args.steps}")
    return cfgmod.load(args.config or DEFAULT_CONFIG, overrides)


def build_world(kind: str, cfg, path: Path, all_steps: bool = False):
    """``(cfg, world)``: the replay world of dataset ``kind`` at ``path`` under ``cfg``.

    ``all_steps`` or ``run.steps: null``: ``run.steps`` becomes every step the dataset has
    (the returned cfg says so). Raises DatasetError (a ConfigError: exit code 2) for a bad folder.
    """
    if kind != "mrclam":  # pragma: no cover - argparse restricts the choice
        raise ValueError(f"unknown dataset kind {kind!r}")
    from world_server.mrclam import load_run
    from world_server.replay import ReplayWorld

    run = load_run(path)  # parsed once, even when the world is built twice below
    if all_steps or cfg.run.steps is None:
        probe = ReplayWorld(cfg.with_overrides({"run.steps": 0}), run)
        cfg = cfg.with_overrides({"run.steps": probe.steps_available})
    return cfg, ReplayWorld(cfg, run)


def default_rerun_every(cfg) -> int:
    """Steps between two drawn steps of the recording: about one per second of data."""
    return max(1, round(1.0 / float(cfg.replay.dt)))


def default_out(kind: str, path: Path, cfg) -> Path:
    return Path("runs") / f"replay_{kind}_{Path(path).resolve().name}_{cfg.association.mode}"


class EveryNth:
    """A recorder sink that forwards only every ``n``-th step (and the last) to ``sink``."""

    def __init__(self, sink, n: int, last_step: int) -> None:
        self.sink, self.n, self.last_step = sink, int(n), int(last_step)

    def record_step(self, ws, reports, scores, rows) -> None:
        if ws.step % self.n == 0 or ws.step == self.last_step:
            self.sink.record_step(ws, reports, scores, rows)

    def finish(self, summary) -> None:
        self.sink.finish(summary)

    def close(self) -> None:
        self.sink.close()


def dataset_summary(kind: str, path: Path, world) -> dict:
    """The ``dataset`` entry of summary.json."""
    return {
        "kind": kind,
        "path": str(Path(path).resolve()),
        "dt_s": float(world.dt),
        "steps_available": int(world.steps_available),
        "span_s": float(world.times[-1] - world.times[0]),
        "start_unix_s": float(world.times[0]),
        "origin_vicon_m": [float(v) for v in world.origin],
        "dropped_detections": {k: int(v) for k, v in world.dropped.items()},
        "kept_detections": int(sum(len(d.step) for d in world.detections)),
    }


def replay(
    kind: str,
    path: Path,
    cfg,
    out: Path,
    *,
    all_steps: bool = False,
    rerun: str = "none",
    rerun_url: str | None = None,
    rerun_every: int | None = None,
    on_step=None,
    sinks: list | None = None,
) -> dict:
    """Replay dataset ``kind`` at ``path`` in memory mode; write the run folder ``out``;
    return the summary (with the trajectory error and the ``dataset`` entry). Library entry
    point of the command (tests and benches call it)."""
    cfg, world = build_world(kind, cfg, path, all_steps)
    return replay_world(kind, path, cfg, world, out, rerun=rerun, rerun_url=rerun_url,
                        rerun_every=rerun_every, on_step=on_step, sinks=sinks)


def replay_world(
    kind: str,
    path: Path,
    cfg,
    world,
    out: Path,
    *,
    rerun: str = "none",
    rerun_url: str | None = None,
    rerun_every: int | None = None,
    on_step=None,
    sinks: list | None = None,
) -> dict:
    """:func:`replay` with the world already built (:func:`build_world`). ``rerun_every``:
    steps between drawn steps (default :func:`default_rerun_every`). ``sinks``: more
    recorder sinks (``record_step`` / ``finish``), after the run's own."""
    from common.viz import RerunSink
    from ddfsim.runner import new_run_id, run_memory
    from world_server.recorder import METRIC_COLUMNS

    run_id = new_run_id()
    sink = RerunSink(out, cfg, columns=METRIC_COLUMNS, scenario=world.scenario,
                     viewer=rerun, url=rerun_url, recording_id=run_id)
    cpu0 = time.process_time()
    try:
        summary = run_memory(cfg, out, sinks=[*replay_sinks(cfg, sink, rerun_every),
                                              *(sinks or [])],
                             on_step=on_step, mode="memory", world=world, run_id=run_id)
    finally:
        sink.close()
    return finish_summary(summary, kind, path, world, out, time.process_time() - cpu0)


def replay_sinks(cfg, sink, rerun_every: int | None = None) -> list:
    """The recorder sinks of a replay, in order: the trajectory error first (it adds its
    entries to the summary before the Rerun sink logs that summary into the recording),
    then ``sink`` drawing every ``rerun_every``-th step (default
    :func:`default_rerun_every`)."""
    from world_server.trajectory import TrajectoryLog

    every = rerun_every or default_rerun_every(cfg)
    return [TrajectoryLog(), sink if every <= 1 else EveryNth(sink, every, cfg.run.steps - 1)]


def finish_summary(summary: dict, kind: str, path: Path, world, out: Path,
                   cpu_s: float) -> dict:
    """Add ``cpu_s`` and the ``dataset`` entry to a replay's summary and write summary.json
    again (the recorder wrote it before its sinks added their entries)."""
    summary["cpu_s"] = cpu_s
    summary["dataset"] = dataset_summary(kind, path, world)
    write_atomic(Path(out) / "summary.json", json.dumps(summary, indent=2))
    return summary


def summary_rows(summary: dict) -> str:
    """The replay's rows beyond ``ddfsim run``'s summary table (same layout)."""
    t = summary.get("trajectory_rmse_m")
    tf = summary.get("trajectory_rmse_fit_m")
    d = summary.get("dataset", {})
    rows = [
        ("trajectory RMSE (online)", "n/a" if t is None else f"{t:.3f} m"),
        ("  own rigid fit", "n/a" if tf is None else f"{tf:.3f} m"),
        ("CPU time", f"{summary.get('cpu_s', float('nan')):.1f} s"),
        ("dataset", f"{d.get('kind', '')} {d.get('path', '')}"),
        ("replay", f"{d.get('steps_available', 0)} steps of {d.get('dt_s', 0)} s available"),
    ]
    w = 27  # the label width of server.summary_table, so the rows line up
    return "\n".join(f"  {a.ljust(w)}  {b}" for a, b in rows)


def run(args: argparse.Namespace) -> int:
    from common.config import ConfigError
    from world_server.mrclam import DatasetError

    if args.rerun_every is not None and args.rerun_every < 1:
        raise UsageError(f"--rerun-every: must be >= 1, got {args.rerun_every}")
    if args.rerun_every is not None and args.mode != "memory":
        raise UsageError("--rerun-every is for --mode memory (the world process draws its "
                         "default)")
    cfg = load_replay_config(args)
    every = args.rerun_every or default_rerun_every(cfg)
    out = args.out or default_out(args.kind, args.path, cfg)
    outdir.check(out, args.force)
    try:
        cfg, world = build_world(args.kind, cfg, args.path, all_steps=args.steps == "all")
    except DatasetError as exc:
        print(f"ddfsim replay: dataset error: {exc}", file=sys.stderr)
        return 2
    if cfg.run.steps < 1:
        raise ConfigError(f"{args.config or DEFAULT_CONFIG}: run.steps: must be >= 1 to "
                          f"run, got {cfg.run.steps}")
    outdir.prepare(out, "ddfsim replay", force=args.force)
    from world_server.server import summary_table

    if args.mode != "memory":
        summary = _replay_processes(args, cfg, out)
        if summary is None:
            return 1
    else:
        from tqdm import tqdm

        bar = tqdm(total=cfg.run.steps, unit="step", disable=args.quiet, leave=False)
        try:
            summary = replay_world(args.kind, args.path, cfg, world, out, rerun=args.rerun,
                                   rerun_url=args.rerun_url, rerun_every=every,
                                   on_step=lambda k: bar.update(1))
        finally:
            bar.close()
    print(f"ddfsim replay: {out}")
    print(summary_table(summary))
    print(summary_rows(summary))
    return 0


def _replay_processes(args: argparse.Namespace, cfg, out: Path) -> dict | None:
    """The replay in pool / processes mode: the launcher's processes, the world started
    with ``--replay KIND PATH`` (it builds the same replay world); every process loads the
    same config (file, --set, --seed, and the resolved step count)."""
    from ddfsim.cmd_run import launch

    return launch(
        "ddfsim replay", cfg=cfg, mode=args.mode, out=out,
        config=args.config or DEFAULT_CONFIG, overrides=args.set, seed=args.seed,
        steps=cfg.run.steps, pools=args.pools, rerun=args.rerun, rerun_url=args.rerun_url,
        quiet=args.quiet, force=args.force,
        world_extra=["--replay", args.kind, str(Path(args.path).resolve())],
    )
