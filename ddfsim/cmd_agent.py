"""``ddfsim agent CONFIG --robot 3 | --robots 0-24 --connect ENDPOINT --run-id ID``: agents.

An :class:`robot_agent.pool.AgentPool` for the given robots over a Zenoh client session on
the router at ENDPOINT: it declares its subscriptions, then one liveliness token per robot
(the world starts step 0 once it has seen every robot's token), steps its agents as the
world's StepInputs arrive and serves until the world's stop Control, or until no input came
for ``--idle-timeout`` seconds.

CONFIG and ``--set`` must be those the world runs (the agents' estimates depend on them);
``--seed`` is ignored: an agent never holds the world's seed (common.config.agent_config).
``--debug``: a timestamped log line per step and robot with its inputs, outputs and
timings. The process runs in the foreground as plain Python, so
``breakpoint()`` in agent code or ``python -m pdb -m ddfsim agent ...`` work; while it sits
at a breakpoint, the world waits for its report up to the world's ``--report-timeout``.

``--robots`` takes ranges and lists: ``0-24``, ``0-2,4``, ``7``.

The world's start Control carries its config; an agent whose own config differs (a
forgotten ``--set``; the seed is not compared) refuses to step, names the differing keys and exits 2
(the world then sees its token go and runs on without it).

The world holds a liveliness token (``ddf/{run}/world``); once an agent has seen it, its
end without a stop Control (the world process died) makes the agent exit 3 within about a
second, naming the world and the last step, instead of idling out.

Exit codes: 0 stopped by the world; 1 idle timeout or cannot connect; 2 bad config or
robot ids, or a config that differs from the world's; 3 the world server went away
mid-run; 6 the router went away mid-run and did not come back within ``--router-wait``
(named); 130 / 143 interrupted.

When the router goes, so does the world's token: the agent waits up to ``--router-wait``
seconds for the router and then for the world; the world resumes the step it was at and
sends its input again, and an agent that had already stepped it sends the same answer
again (never a second step).

``--checkpoint-dir DIR``: each robot's inputs are journaled there (robot_agent/checkpoint.py).
An agent started again with the same DIR (same run id and config) replays its journal
before it declares its token; the world sees the token return, re-admits the robot from
the next step and sends it the motion it missed since its last completed step.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from common.config import ConfigError
from ddfsim.cli import (
    add_router_wait_argument,
    add_world_arguments,
    connect_security,
    load_config,
)

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
EXIT_IDLE = 1
EXIT_CONFIG = 2
EXIT_WORLD_LOST = 3
EXIT_ROUTER_LOST = 6
EXIT_SIGTERM = 143


def parse_robots(spec: str) -> list[int]:
    """Robot ids of ``0-24`` / ``0-2,4`` / ``7``: sorted, unique; ValueError if malformed."""
    ids: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise ValueError(f"--robots {spec!r}: {part!r} is not N or N-M")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f"--robots {spec!r}: range {part!r} is empty")
        ids.update(range(a, b + 1))
    return sorted(ids)


def format_robots(ids: list[int]) -> str:
    """The shortest ``--robots`` spelling of ``ids``: ``[0, 1, 2, 4]`` -> ``0-2,4``."""
    ids = sorted(set(ids))
    parts: list[str] = []
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        parts.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ",".join(parts)


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p)
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--robot", type=int, metavar="ID", help="run the agent of one robot")
    who.add_argument("--robots", metavar="SPEC",
                     help="run a pool of agents in this process, e.g. 0-24 or 0-2,4")
    p.add_argument("--connect", default=DEFAULT_CONNECT, metavar="ENDPOINT",
                   help=f"the router's endpoint (default {DEFAULT_CONNECT})")
    p.add_argument("--run-id", required=True, metavar="ID",
                   help="run id the world was started with (key prefix ddf/ID/...)")
    p.add_argument("--debug", action="store_true",
                   help="log every step's inputs, outputs and timings (timestamped)")
    p.add_argument("--rerun", choices=("none", "connect"), default="none",
                   help="with --debug: stream the agent's internals (own frame, neighborhood "
                   "graph, correspondences, cache versions) to a Rerun viewer")
    p.add_argument("--rerun-url", default=None, metavar="URL",
                   help="viewer of --rerun connect (default rerun+http://127.0.0.1:9876/proxy)")
    p.add_argument("--rerun-save", default=None, metavar="FILE",
                   help="also write the debug stream to this .rrd file")
    p.add_argument("--credentials", type=Path, default=None, metavar="FILE",
                   help="this process's credentials (agent-N.json or pool-A-B.json of "
                   "`ddfsim credentials`) for a router with access control")
    add_router_wait_argument(p)
    p.add_argument("--checkpoint-dir", type=Path, default=None, metavar="DIR",
                   help="journal each robot's inputs in DIR (robot_<id>.journal); started again "
                   "after a crash, the agent replays it and the world re-admits the robot")
    p.add_argument("--checkpoint-every", type=int, default=10, metavar="N",
                   help="fsync the journals every N steps (default 10; each step reaches the "
                   "OS at once, so a killed process loses nothing)")
    p.add_argument("--idle-timeout", type=float, default=600.0, metavar="S",
                   help="exit (code 1) when no input came for S seconds; 0 = wait forever "
                   "(default 600)")


def _on_sigterm(signum: int, frame: object) -> None:
    # Unwind like Ctrl-C, so the session closes and the tokens go at once.
    raise SystemExit(EXIT_SIGTERM)


def run(args: argparse.Namespace) -> int:
    import zenoh

    from common import keys
    from common.transport import ZenohBus
    from robot_agent.pool import AgentPool

    cfg = load_config(args)
    keys.check_run(args.run_id)
    try:
        robots = [args.robot] if args.robot is not None else parse_robots(args.robots)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    bad = [r for r in robots if not 0 <= r < cfg.robots.count]
    if bad:
        raise ConfigError(f"robots {bad}: the config has robots 0-{cfg.robots.count - 1}")
    name = f"agent {robots[0]}" if len(robots) == 1 else f"pool {format_robots(robots)}"
    if args.debug:
        logging.basicConfig(level=logging.INFO,
                            format="%(asctime)s.%(msecs)03d %(levelname)s %(message)s",
                            datefmt="%H:%M:%S")
    else:
        logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(message)s")
    security = connect_security(args.connect, args.credentials, robots)
    signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        bus = ZenohBus.connect(args.connect, **security)
    except (zenoh.ZError, ValueError) as exc:
        print(f"ddfsim agent: cannot connect to {args.connect}: {exc}", file=sys.stderr)
        return 1
    pool = None
    streams = {}
    on_step = None
    if args.debug and (args.rerun == "connect" or args.rerun_save):
        from common.viz import DEFAULT_URL, AgentDebugStream

        url = (args.rerun_url or DEFAULT_URL) if args.rerun == "connect" else None
        for r in robots:
            save = args.rerun_save
            if save and len(robots) > 1:
                save = str(save).replace(".rrd", f"_{r}.rrd")
            streams[r] = AgentDebugStream(url, r, save=save)

        def on_step(agent, si, report):
            streams[agent.robot].log_agent(
                si.step, report, {r: agent.cache.get(r) for r in agent.cache.robots()}
            )
    try:
        pool = AgentPool(cfg, robots, bus, args.run_id, declare_tokens=True, debug=args.debug,
                         on_step=on_step, router_wait_s=args.router_wait,
                         checkpoint_dir=args.checkpoint_dir,
                         checkpoint_every=args.checkpoint_every)
        print(f"{name}: ready on run {args.run_id} via {args.connect}", flush=True)
        stopped = pool.serve(idle_timeout_s=args.idle_timeout or None)
        if pool.refused is not None:
            print(f"ddfsim agent: {name}: {pool.refused}; pass the world's CONFIG and "
                  "--set", file=sys.stderr)
            return EXIT_CONFIG
        steps = max(pool.last_step.values()) + 1
        if pool.router_lost:
            print(f"ddfsim agent: {name}: lost the router at {args.connect} after {steps} "
                  f"steps; it did not come back within {args.router_wait:g} s",
                  file=sys.stderr, flush=True)
            return EXIT_ROUTER_LOST
        if pool.world_lost:
            print(f"ddfsim agent: {name}: the world server of run {args.run_id} went away "
                  f"(its liveliness token ended without a stop) after {steps} steps",
                  file=sys.stderr, flush=True)
            return EXIT_WORLD_LOST
        print(f"{name}: {'stopped by the world' if stopped else 'idle timeout'} after "
              f"{steps} steps; {pool.rejected} messages rejected", flush=True)
        return 0 if stopped else EXIT_IDLE
    finally:
        for stream in streams.values():
            stream.close()
        if pool is not None:
            pool.close()
        bus.close()
