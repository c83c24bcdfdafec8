"""``ddfsim router``: the run's Zenoh router, as a Python session in router mode.

World and agents open client sessions against it (see
:func:`common.transport.zenoh_client_config`); no zenohd binary is needed. The library
functions :func:`start_router` and :func:`router_locators` serve tests and the launcher.

``--listen tcp/127.0.0.1:0`` lets the OS pick a free port; the printed line
``router listening on <endpoint>`` then names the port actually bound, which is the
race-free way for a launcher to start a router on a free port.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from pathlib import Path

import zenoh

from common.transport import zenoh_router_config

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def start_router(listen: str = DEFAULT_LISTEN, auth: dict | None = None) -> zenoh.Session:
    """Open a router session listening on ``listen``; the caller closes it.

    Raises ValueError for a malformed endpoint and zenoh.ZError when it cannot listen
    (e.g. the port is taken).
    """
    return zenoh.open(zenoh_router_config(listen, auth=auth))


def router_locators(session: zenoh.Session, timeout_s: float = 2.0) -> list[str]:
    """The endpoints the router session actually listens on, from its admin space.

    Empty if the admin space is off (router.json5 turns it on, read-only).
    """
    zid = str(session.info.zid())
    for reply in session.get(f"@/{zid}/router", timeout=timeout_s):
        sample = reply.ok
        if sample is not None:
            info = json.loads(sample.payload.to_bytes())
            return [str(loc) for loc in info.get("locators", [])]
    return []


def bound_endpoint(session: zenoh.Session, listen: str) -> str:
    """The endpoint to announce for ``listen``: itself, unless it asked for port 0.

    With port 0 it is the bound locator on the same host (the first one if none matches).
    """
    proto, _, address = listen.partition("/")
    host, _, port = address.rpartition(":")
    if port != "0":
        return listen
    locators = router_locators(session)
    for loc in locators:
        if loc.startswith(f"{proto}/{host}:"):
            return loc
    return locators[0] if locators else listen


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN,
        metavar="ENDPOINT",
        help=f"endpoint to listen on (default {DEFAULT_LISTEN}; port 0 = any free port, "
        "printed on start; tcp/0.0.0.0:7447 to accept other hosts or containers)",
    )
    p.add_argument(
        "--credentials", type=Path, default=None, metavar="FILE",
        help="router.json of `ddfsim credentials`: accept only the run's users and enforce "
        "its access control list (default: anyone who reaches the router may join)",
    )


def run(args: argparse.Namespace) -> int:
    """Serve until SIGINT or SIGTERM, then close the session; 0 on a clean stop."""
    zenoh.try_init_log_from_env()  # RUST_LOG=info etc. for debugging, silent otherwise
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    auth = None
    if args.credentials is not None:
        from common.credentials import CredentialsError, load_router

        try:
            auth = load_router(args.credentials)
        except CredentialsError as exc:
            print(f"ddfsim router: --credentials {exc}", file=sys.stderr)
            return 2
    if args.listen.startswith("tls/") and (auth is None or auth["tls"] is None):
        print(f"ddfsim router: --listen {args.listen}: a TLS endpoint needs --credentials made "
              "with `ddfsim credentials --tls HOST`", file=sys.stderr)
        return 2
    try:
        try:
            session = start_router(args.listen, auth)
        except (ValueError, zenoh.ZError) as exc:
            print(f"ddfsim router: cannot listen on {args.listen}: {exc}", file=sys.stderr)
            return 1
        try:
            print(f"router listening on {bound_endpoint(session, args.listen)}", flush=True)
            # A timed wait, not a bare one: the signal handler runs between waits for sure.
            while not stop.wait(0.5):
                pass
        finally:
            session.close()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def main(argv: list[str] | None = None) -> int:
    """Standalone entry (``python -m ddfsim.cmd_router``): the command without the CLI."""
    parser = argparse.ArgumentParser(prog="ddfsim router", description=__doc__.splitlines()[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
