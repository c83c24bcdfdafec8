"""``ddfsim credentials CONFIG --run-id ID --out DIR [--pools P]``: a run's credentials.

Writes the per-run Zenoh users and the router's access control list of
:mod:`common.credentials` to DIR (mode 0700, every file 0600): ``router.json`` for
``ddfsim router --credentials``, ``world.json`` for ``ddfsim world --credentials`` and one
file per agent process for ``ddfsim agent --credentials``: ``agent-N.json`` per robot (the
``processes`` layout, the default) or, with ``--pools P``, ``pool-A-B.json`` for P pools
split as ``ddfsim run --mode pool --pools P`` splits them. A router started with them
accepts only these users, and each only on its own keys (docs/reliability.md). With
``--tls HOST[,HOST...]`` also the run's mutual-TLS certificates in DIR/tls (common/tls.py),
for ``--listen tls/...`` and ``--connect tls/HOST:PORT`` across machines.

Exit codes: 0 written; 2 bad config, run id or DIR.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common.config import ConfigError
from ddfsim.cli import UsageError, add_world_arguments, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p)
    p.add_argument("--run-id", required=True, metavar="ID", help="the run's id (ddf/ID/...)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="folder for the credentials (created; its files are replaced)")
    p.add_argument("--pools", type=int, default=None, metavar="P",
                   help="agents in P pool processes (default: one process per robot)")
    p.add_argument("--tls", default=None, metavar="HOST[,HOST...]",
                   help="also make the run's mutual-TLS certificates (DIR/tls/): its own CA, "
                   "the router's certificate for these host names or addresses (the ones "
                   "clients --connect tls/HOST:PORT by) and one per process")


def run(args: argparse.Namespace) -> int:
    from common import credentials, keys
    from ddfsim.launcher import format_robots, split_robots

    cfg = load_config(args)
    try:
        keys.check_run(args.run_id)
    except ValueError as exc:
        raise UsageError(f"--run-id: {exc}") from None
    robots = list(range(cfg.robots.count))
    if args.pools is not None and not 1 <= args.pools <= len(robots):
        raise ConfigError(f"--pools {args.pools}: must be in [1, {len(robots)}]")
    groups = [[r] for r in robots] if args.pools is None else split_robots(robots, args.pools)
    hosts = None if args.tls is None else args.tls.split(",")
    try:
        folder = credentials.write(args.out, args.run_id, groups, tls_hosts=hosts)
    except OSError as exc:
        raise UsageError(f"--out {args.out}: cannot write credentials: {exc.strerror}") from None
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    names = ", ".join(credentials.group_user(g) for g in groups)
    print(f"ddfsim credentials: {folder}: router.json, world.json, {names} "
          f"({', '.join(format_robots(g) for g in groups)})"
          + ("" if hosts is None else f"; mTLS certificates in tls/ for {', '.join(hosts)}"))
    return 0
