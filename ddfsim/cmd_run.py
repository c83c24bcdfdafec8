"""``ddfsim run [CONFIG] [--mode pool|processes|memory] [--out DIR]``: one whole experiment.

World, agents, link model, scoring; writes config.yaml, metrics.csv, summary.json,
final_estimates.json and recording.rrd (Rerun; ``ddfsim view DIR``) to DIR and ends with a
short summary table. With no arguments: ``launch_configs/default.yaml`` in pool mode.

Modes (one seed gives the same estimates in all three):

- ``pool`` (default): a router, the world and ``--pools`` agent processes (robots split
  in contiguous ranges), all local OS processes; every message crosses Zenoh.
- ``processes``: the same with one agent process per robot.
- ``memory``: world and every agent in this process over an in-memory bus (the fastest to
  start; what sweeps use).

In the process modes, ``--detach-robot N`` starts everything but robot N's agent and
prints the command that runs it (with ``--debug``) in another terminal; see
:mod:`ddfsim.launcher`. summary.json then also has ``processes``: role, pid and exit code
of every OS process of the run.

A folder that holds a previous run (any of config.yaml, metrics.csv, summary.json,
final_estimates.json, recording.rrd) is refused unless ``--force`` is given; then its run
files are removed first and one output line says so. An ``--out`` that cannot be written
(a file, a path under a file, a folder without write permission) is refused too, before
any process starts.

Exit codes: 0 done; 1 a process of the run failed (named on stderr; in the process modes
also when every robot died: the world exits 4, and when the router exited more often than
it is started again: the world and agents exit 6); 2 bad config, arguments or ``--out``; 4
(memory mode) every robot died, the run stopped there; 5 an output could not be written
whole (named); 130 interrupted.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
from pathlib import Path

from common.atomic import write_atomic
from common.config import ConfigError
from ddfsim import outdir
from ddfsim.cli import (
    ROUTER_WAIT_S,
    UsageError,
    add_rerun_arguments,
    add_world_arguments,
    config_source,
    load_run_config,
)

MODES = ("pool", "processes", "memory")
DEFAULT_MODE = "pool"
DEFAULT_POOLS = 2
EXIT_ALL_DEAD = 4


def default_out(args: argparse.Namespace, cfg) -> Path:
    stem = Path(args.config).stem if args.config else "default"
    return Path("runs") / f"{stem}_s{cfg.run.seed}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p, config_optional=True)
    p.add_argument("--mode", choices=MODES, default=DEFAULT_MODE,
                   help="pool (default): router, world and --pools agent processes over "
                   "Zenoh; processes: one agent process per robot; memory: everything in "
                   "this process over an in-memory bus")
    p.add_argument("--pools", type=int, default=DEFAULT_POOLS, metavar="P",
                   help=f"pool mode: agent processes, robots split in contiguous ranges "
                   f"(default {DEFAULT_POOLS})")
    p.add_argument("--no-acl", dest="acl", action="store_false",
                   help="pool / processes: no credentials and no access control on the router "
                   "(by default the run's credentials go to DIR/credentials, mode 0600, and "
                   "only the run's processes may join, each on its own keys: "
                   "docs/reliability.md)")
    p.add_argument("--tls", action="store_true",
                   help="pool / processes: mutual TLS on every link to the router (the run's "
                   "own CA and certificates in DIR/credentials/tls), as across machines")
    p.add_argument("--detach-robot", type=int, default=None, metavar="ID",
                   help="pool / processes: do not start robot ID's agent; print the command "
                   "to run it yourself (e.g. under a debugger) in another terminal")
    p.add_argument("--report-timeout", type=float, default=None, metavar="S",
                   help="pool / processes: the world marks an agent silent for S seconds "
                   "dead (default 30; 600 with --detach-robot)")
    p.add_argument("--router-wait", type=float, default=None, metavar="S",
                   help="pool / processes: a router that exits mid-run is started again on "
                   "its endpoint; world and agents wait up to S seconds for it and resume "
                   f"the step (default {ROUTER_WAIT_S:g})")
    p.add_argument("--no-router-restart", dest="restart_router", action="store_false",
                   help="pool / processes: a router that exits mid-run ends the run (world "
                   "and agents exit 6 after --router-wait)")
    p.add_argument("--checkpoint-every", type=int, default=0, metavar="N",
                   help="pool / processes: agents journal their inputs in DIR/checkpoints "
                   "(fsynced every N steps), so an agent started again with the printed "
                   "command resumes and rejoins (default 0: off)")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder (default: runs/<config>_s<seed>)")
    p.add_argument("--force", action="store_true",
                   help="overwrite a previous run in the run folder (refused without it)")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    add_rerun_arguments(p)


def run(args: argparse.Namespace) -> int:
    cfg = load_run_config(args)
    out = args.out or default_out(args, cfg)
    if args.mode == "memory" and args.detach_robot is not None:
        raise UsageError("--detach-robot needs --mode pool or processes")
    outdir.check(out, args.force)
    if args.mode == "memory":
        from world_server.server import AllRobotsDeadError

        try:
            summary = _run_memory(args, cfg, out)
        except AllRobotsDeadError as exc:
            print(f"ddfsim run: {exc}; metrics.csv keeps the steps run, no summary",
                  file=sys.stderr)
            return EXIT_ALL_DEAD
    else:
        summary = _run_processes(args, cfg, out)
        if summary is None:
            return 1
    from world_server.server import summary_table

    print(f"ddfsim run: {out}")
    print(summary_table(summary))
    if args.mode == "memory":
        write_atomic(out / "summary.json", json.dumps(summary, indent=2))
    return 0


def _run_memory(args: argparse.Namespace, cfg, out: Path) -> dict:
    from tqdm import tqdm

    from common.viz import RerunSink
    from ddfsim.runner import new_run_id, run_memory
    from world_server.recorder import METRIC_COLUMNS
    from world_server.world import World

    world = World(cfg, source=config_source(args, cfg))
    outdir.prepare(out, "ddfsim run", force=args.force)
    bar = tqdm(total=cfg.run.steps, unit="step", disable=args.quiet, leave=False)
    run_id = new_run_id()
    sink = RerunSink(out, cfg, columns=METRIC_COLUMNS, scenario=world.scenario,
                     viewer=args.rerun, url=args.rerun_url, recording_id=run_id)
    try:
        summary = run_memory(cfg, out, sinks=[sink], on_step=lambda k: bar.update(1),
                             mode=args.mode, world=world, run_id=run_id)
    finally:
        sink.close()
    bar.close()
    return summary


def _on_sigterm(signum: int, frame: object) -> None:
    # Same path as Ctrl-C: the launcher stops every child before exiting.
    raise KeyboardInterrupt


def _run_processes(args: argparse.Namespace, cfg, out: Path) -> dict | None:
    from world_server.scenario import make_scenario

    # The world process draws the scenario once it has started, after the router: a world
    # that cannot be placed (PlacementError, a ConfigError: exit code 2) is found here
    # first, before anything starts. Deterministic from the seed, so it is the world's.
    make_scenario(cfg, source=config_source(args, cfg))
    outdir.prepare(out, "ddfsim run", force=args.force)
    return launch(
        "ddfsim run", cfg=cfg, mode=args.mode, out=out, config=args.config,
        overrides=args.set, seed=args.seed, steps=args.steps, pools=args.pools,
        detach_robot=args.detach_robot, report_timeout_s=args.report_timeout,
        rerun=args.rerun, rerun_url=args.rerun_url, quiet=args.quiet, force=args.force,
        acl=args.acl, router_wait_s=args.router_wait, restart_router=args.restart_router,
        checkpoint_every=args.checkpoint_every, tls=args.tls,
    )


def launch(command: str, **launcher_args) -> dict | None:
    """Run a :class:`~ddfsim.launcher.Launcher` (a fresh run id, ``launcher_args`` as
    given) and return the world's summary; None when the launch failed (said on stderr).
    A launcher argument that does not fit the config, or an ``--out`` that cannot be
    used, is a UsageError (exit code 2) before any process starts; SIGTERM stops every child
    like Ctrl-C. ``command``: the name the messages start with."""
    from ddfsim.launcher import Launcher, LaunchError
    from ddfsim.run_id import new_run_id

    try:
        launcher = Launcher(run_id=new_run_id(), **launcher_args)
    except ConfigError:
        raise
    except ValueError as exc:  # an argument that does not fit, or --out (before any start)
        raise UsageError(str(exc)) from None
    previous = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return launcher.run()
    except LaunchError as exc:
        print(f"{command}: {exc}; the run is stopped", file=sys.stderr)
        return None
    finally:
        signal.signal(signal.SIGTERM, previous)
