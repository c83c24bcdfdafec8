"""``ddfsim world CONFIG --connect ENDPOINT --run-id ID --out DIR``: the world server process.

Opens a Zenoh client session on the router at ENDPOINT, waits for every robot's liveliness
token (``--join-timeout``), runs the tick loop (:class:`world_server.server.WorldServer`),
writes the run folder (config.yaml, metrics.csv, summary.json, final_estimates.json,
recording.rrd: the same files as ``ddfsim run --mode memory``), publishes the stop Control
and waits briefly for the agents to leave, then prints the summary table.

Joins and leaves come from liveliness tokens; the session lease is lowered to 2 s
(:func:`common.transport.zenoh_client_config`), so a hung agent process is seen gone in
about 2 s and a killed one at once. An agent that holds its token but stays silent is
marked dead by ``--report-timeout``. Either way the robot is dead from that step on
(summary.json ``dead_robots`` / ``dead_since``) and the run goes on without it.

The run folder is checked before connecting: it must be writable and hold no previous run
(config.yaml, metrics.csv, summary.json, final_estimates.json, recording.rrd) unless
``--force`` is given (then those files are removed first; one line says so).

Exit codes: 0 done; 1 cannot connect; 2 bad config, arguments or ``--out``; 3 agents did
not join in time; 4 every robot died (the run stops there; metrics.csv keeps the steps run,
no summary); 6 the router went away mid-run and did not come back within ``--router-wait``
(named);
130 / 143 interrupted (SIGINT / SIGTERM).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from pathlib import Path

from ddfsim import outdir
from ddfsim.cli import (
    UsageError,
    add_rerun_arguments,
    add_router_wait_argument,
    add_world_arguments,
    connect_security,
    load_run_config,
)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
EXIT_CONNECT = 1
EXIT_JOIN = 3
EXIT_ALL_DEAD = 4
EXIT_ROUTER_LOST = 6
EXIT_SIGTERM = 143
MODES = ("processes", "pool")
# The line `ddfsim world --fault-actions` prints for each fault its launcher applies.
FAULT_PREFIX = "FAULT "


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p)
    p.add_argument("--connect", default=DEFAULT_CONNECT, metavar="ENDPOINT",
                   help=f"the router's endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--run-id", required=True, metavar="ID",
                   help="run id (key prefix ddf/ID/...); every agent of the run uses the same")
    p.add_argument("--out", type=Path, default=None, metavar="DIR",
                   help="run folder (default: runs/<config>_s<seed>)")
    p.add_argument("--force", action="store_true",
                   help="overwrite a previous run in the run folder (refused without it)")
    p.add_argument("--credentials", type=Path, default=None, metavar="FILE",
                   help="the world's credentials (world.json of `ddfsim credentials`) for a "
                   "router with access control")
    p.add_argument("--report-timeout", type=float, default=30.0, metavar="S",
                   help="a live agent that sends no report for S seconds is marked dead from "
                   "that step on; the run goes on (default 30)")
    add_router_wait_argument(p)
    p.add_argument("--fault-actions", choices=("none", "router", "all"), default="none",
                   help="who applies the config's faults: none = the world emulates the robot "
                   "faults and skips router restarts; router / all = it prints one line "
                   f"'{FAULT_PREFIX}<json>' per router (and robot) fault for `ddfsim run` to "
                   "apply to the processes (default none)")
    p.add_argument("--join-timeout", type=float, default=60.0, metavar="S",
                   help="how long to wait for every robot's liveliness token before step 0 "
                   "(default 60)")
    p.add_argument("--mode", choices=MODES, default="processes",
                   help="the layout recorded as summary.json 'mode' (the launcher sets it)")
    p.add_argument("--replay", nargs=2, default=None, metavar=("KIND", "PATH"),
                   help="serve a dataset instead of a simulated world (e.g. mrclam "
                   "../shared/data/mrclam6); what `ddfsim replay --mode pool` starts")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.add_argument("--no-table", action="store_true",
                   help="do not print the summary table (the launcher prints its own)")
    add_rerun_arguments(p)


def _on_sigterm(signum: int, frame: object) -> None:
    # Unwind like Ctrl-C does, so the finally blocks publish stop and close the session.
    raise SystemExit(EXIT_SIGTERM)


def _progress(total: int, quiet: bool):
    """A step callback printing a line every tenth of the run (plain lines: the launcher
    prefixes them, and a carriage-return progress bar would garble that)."""
    every = max(1, total // 10)
    t0 = time.perf_counter()

    def on_step(k: int) -> None:
        if not quiet and ((k + 1) % every == 0 or k + 1 == total):
            print(f"step {k + 1}/{total} ({time.perf_counter() - t0:.1f} s since start)",
                  flush=True)

    return on_step


def _announce_fault(fault) -> None:
    print(FAULT_PREFIX + json.dumps(fault.describe()), flush=True)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common import keys
    from common.atomic import OutputError
    from common.transport import ZenohBus
    from common.viz import RerunSink
    from ddfsim.cmd_run import default_out
    from world_server.recorder import METRIC_COLUMNS, Recorder
    from world_server.server import (
        AllRobotsDeadError,
        RouterLostError,
        ServerOptions,
        WorldServer,
        summary_table,
    )
    from world_server.world import World

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    logging.getLogger("ddfsim").setLevel(logging.INFO)
    cfg = load_run_config(args)
    try:
        keys.check_run(args.run_id)
    except ValueError as exc:
        raise UsageError(f"--run-id: {exc}") from None
    security = connect_security(args.connect, args.credentials, None)
    out = args.out or default_out(args, cfg)
    outdir.check(out, args.force)
    signal.signal(signal.SIGTERM, _on_sigterm)
    replay = None
    if args.replay:
        from ddfsim.cmd_replay import build_world
        from world_server.mrclam import DatasetError

        kind, path = args.replay[0], Path(args.replay[1])
        try:
            cfg, world = build_world(kind, cfg, path)
        except (DatasetError, ValueError) as exc:
            print(f"ddfsim world: dataset error: {exc}", file=sys.stderr)
            return 2
        replay = (kind, path)
    else:
        world = World(cfg, source=args.config)
    outdir.prepare(out, "ddfsim world", force=args.force)
    try:
        bus = ZenohBus.connect(args.connect, **security)
    except (zenoh.ZError, ValueError) as exc:
        print(f"ddfsim world: cannot connect to {args.connect}: {exc}", file=sys.stderr)
        return EXIT_CONNECT
    server = None
    sink = None
    recorder = None
    completed = False
    try:
        sink = RerunSink(out, cfg, columns=METRIC_COLUMNS, scenario=world.scenario,
                         viewer=args.rerun, url=args.rerun_url, recording_id=args.run_id)
        sinks: list = [sink]
        if replay is not None:
            from ddfsim.cmd_replay import replay_sinks

            sinks = replay_sinks(cfg, sink)  # as `ddfsim replay --mode memory`
        cpu0 = time.process_time()
        # The centralized reference in a child process: its updates overlap the agents'
        # steps instead of stalling them (world_server/central_process.py).
        recorder = Recorder(cfg, out, world, mode=args.mode, sinks=sinks,
                            central_process=True)
        recorder.extra["run_id"] = args.run_id
        server = WorldServer(
            cfg, bus, args.run_id, world, recorder,
            ServerOptions(
                report_timeout_s=args.report_timeout,
                join_timeout_s=args.join_timeout,
                router_wait_s=args.router_wait,
                fault_actions=args.fault_actions,
                on_fault=_announce_fault,
                wait_for_tokens=True,
                on_step=_progress(cfg.run.steps, args.quiet),
            ),
        )
        print(f"world: run {args.run_id}, {cfg.robots.count} robots x {cfg.run.steps} steps, "
              f"waiting for the agents on {args.connect}", flush=True)
        try:
            summary = server.run()
            completed = True
        except TimeoutError as exc:
            print(f"ddfsim world: {exc}", file=sys.stderr)
            return EXIT_JOIN
        except RouterLostError as exc:
            print(f"ddfsim world: {exc} ({args.connect}); metrics.csv keeps the steps run, "
                  "no summary", file=sys.stderr)
            return EXIT_ROUTER_LOST
        except AllRobotsDeadError as exc:
            print(f"ddfsim world: {exc}; metrics.csv keeps the steps run, no summary",
                  file=sys.stderr)
            return EXIT_ALL_DEAD
    finally:
        # After a failure the run's own error is the one to report: an output that cannot
        # be written then is said, not raised over it (nor over telling the agents).
        late_error = None
        for close in ([recorder.abort] if recorder is not None and not completed else []) \
                + ([lambda: sink.close(verify=completed)] if sink is not None else []):
            try:
                close()  # abort: keep the steps scored so far
            except OutputError as exc:
                late_error = late_error or exc
                if not completed:
                    print(f"ddfsim world: also: {exc}", file=sys.stderr)
        if server is not None:
            # Always tell the agents, also after a failure: they exit instead of idling.
            # Waiting for them to leave only after a full run; an interrupt should be quick.
            try:
                left = server.stop_agents(wait_s=5.0 if completed else 0.0)
                if left:
                    print(f"world: agents {left} still up 5 s after stop", flush=True)
            except Exception as exc:  # the stop is best effort; the outcome is decided
                print(f"world: could not publish stop: {exc}", file=sys.stderr)
        bus.close()
        if completed and late_error is not None:
            raise late_error  # a run that finished but whose recording is cut: exit 5
    if replay is not None:
        from ddfsim.cmd_replay import finish_summary

        # cpu_s: the world process's only.
        finish_summary(summary, *replay, world, out, time.process_time() - cpu0)
    print(f"ddfsim world: {out}", flush=True)
    if not args.no_table:
        print(summary_table(summary), flush=True)
    return 0
