"""CPU that Zenoh spends moving big payloads: router, publisher and subscriber processes.

    python bench/bench_transport.py [--steps 200] [--messages 25] [--size 200000]
                                    [--queue N] [--repeat 2]

The shape of a pool run's traffic: each step the publisher puts ``--messages`` payloads of
``--size`` bytes on as many keys (condensed maps run 50-150 KB), the subscriber takes them
all and acknowledges the step, and only then does the next step go out, as at the world's
barrier. Every session loads the repository's configs (``launch_configs/zenoh/``
client.json5 and router.json5, through ``common.transport``); ``--queue N`` overrides the
data priority's transmit queue (batches of 64 KB per link) in all three, e.g. ``--queue 2``
for zenoh's default. Prints, per run, each process's CPU (user + system, s) and the sum per
GB moved. Timing uses the wall clock and process CPU; nothing here feeds a result.
"""

from __future__ import annotations

import argparse
import os
import queue
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import zenoh  # noqa: E402

from common.transport import zenoh_client_config, zenoh_router_config  # noqa: E402
from ddfsim.cmd_router import bound_endpoint  # noqa: E402

QUEUE_KEY = "transport/link/tx/queue/size/data"


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _with_queue(cfg: zenoh.Config, queue: int | None) -> zenoh.Config:
    if queue is not None:
        cfg.insert_json5(QUEUE_KEY, str(int(queue)))
    return cfg


def _router(queue: int | None) -> None:
    """Listen on a free port, print it, serve until stdin closes, print the CPU spent
    serving (start-up not counted)."""
    session = zenoh.open(_with_queue(zenoh_router_config("tcp/127.0.0.1:0"), queue))
    print(bound_endpoint(session, "tcp/127.0.0.1:0"), flush=True)
    c0 = _cpu()
    sys.stdin.read()
    print(f"{_cpu() - c0:.3f}", flush=True)
    session.close()


def _subscriber(endpoint: str, queue: int | None, steps: int, messages: int) -> None:
    """Take every payload, acknowledge each step; print the CPU spent taking them and
    the bytes taken."""
    session = zenoh.open(_with_queue(zenoh_client_config(endpoint), queue))
    sub = session.declare_subscriber("bench/data/**", zenoh.handlers.FifoChannel(1 << 20))
    ack = session.declare_publisher("bench/ack", congestion_control=zenoh.CongestionControl.BLOCK)
    # "ready" until the first payload comes: the publisher may not have subscribed to the
    # acknowledgements yet when this process is up.
    c0, taken = _cpu(), 0
    first = None
    while first is None:
        ack.put(b"ready")
        time.sleep(0.05)
        first = sub.try_recv()
    taken += len(first.payload.to_bytes())
    for k in range(steps):
        for _ in range(messages - (1 if k == 0 else 0)):
            taken += len(sub.recv().payload.to_bytes())
        ack.put(b"%d" % k)
    print(f"{_cpu() - c0:.3f} {taken}", flush=True)
    session.close()


STEP_TIMEOUT_S = 30.0


def _ack(acks: queue.Queue, want: bytes | None, sub: subprocess.Popen) -> None:
    """Wait for the acknowledgement ``want`` (any, when None); RuntimeError when the
    subscriber process ended or nothing came within STEP_TIMEOUT_S."""
    deadline = time.monotonic() + STEP_TIMEOUT_S
    while True:
        try:
            got = acks.get(timeout=0.5)  # blocks: no CPU of ours spent waiting
        except queue.Empty:
            if sub.poll() is not None:
                raise RuntimeError(
                    f"the subscriber process exited with {sub.returncode}") from None
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"no acknowledgement {want!r} within {STEP_TIMEOUT_S:.0f} s") from None
            continue
        if want is None or got == want:
            return


def one_run(args: argparse.Namespace) -> tuple[float, float, float, float, int]:
    """(publisher, subscriber, router CPU s, wall s, bytes) of one run; the router and
    subscriber processes are stopped whatever happens."""
    me = [sys.executable, __file__]
    q = [] if args.queue is None else ["--queue", str(args.queue)]
    router = subprocess.Popen([*me, "--role", "router", *q], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    sub = session = None
    try:
        endpoint = router.stdout.readline().strip()
        if not endpoint:
            raise RuntimeError(f"the router process exited with {router.wait()}")
        sub = subprocess.Popen([*me, "--role", "subscriber", "--connect", endpoint, *q,
                                "--steps", str(args.steps), "--messages", str(args.messages)],
                               stdout=subprocess.PIPE, text=True)
        session = zenoh.open(_with_queue(zenoh_client_config(endpoint), args.queue))
        acks: queue.Queue = queue.Queue()
        ack_sub = session.declare_subscriber(  # noqa: F841 - kept alive for the run
            "bench/ack", lambda sample: acks.put(sample.payload.to_bytes()))
        pubs = [session.declare_publisher(f"bench/data/{i}",
                                          congestion_control=zenoh.CongestionControl.BLOCK,
                                          reliability=zenoh.Reliability.RELIABLE)
                for i in range(args.messages)]
        _ack(acks, None, sub)  # the subscriber is up ("ready" repeats until a payload comes)
        deadline = time.monotonic() + STEP_TIMEOUT_S
        while not all(p.matching_status.matching for p in pubs):  # no put before it counts
            if time.monotonic() > deadline:
                raise RuntimeError("the publishers never matched the subscriber")
            time.sleep(0.01)
        payload = os.urandom(args.size)
        c0, t0 = _cpu(), time.perf_counter()
        for k in range(args.steps):
            for p in pubs:
                p.put(payload)
            _ack(acks, b"%d" % k, sub)
        wall, pub_cpu = time.perf_counter() - t0, _cpu() - c0
        sub_cpu, taken = sub.communicate(timeout=STEP_TIMEOUT_S)[0].split()
        router_cpu = float(router.communicate("", timeout=STEP_TIMEOUT_S)[0].split()[-1])
        return pub_cpu, float(sub_cpu), router_cpu, wall, int(taken)
    finally:
        if session is not None:
            session.close()
        for proc in (sub, router):
            if proc is not None and proc.poll() is None:
                proc.kill()
                proc.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=200, help="lockstep steps (default 200)")
    p.add_argument("--messages", type=int, default=25, help="payloads per step")
    p.add_argument("--size", type=int, default=200_000, help="bytes per payload")
    p.add_argument("--queue", type=int, default=None,
                   help="data queue batches per link (1-16; default: the configs')")
    p.add_argument("--repeat", type=int, default=2, help="runs, each with fresh processes "
                   "(default 2)")
    p.add_argument("--role", choices=("router", "subscriber"), help=argparse.SUPPRESS)
    p.add_argument("--connect", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.queue is not None and not 1 <= args.queue <= 16:
        p.error(f"--queue: {args.queue} is not in 1-16 (zenoh's range)")
    for name in ("steps", "messages", "size", "repeat"):
        if getattr(args, name) < 1:
            p.error(f"--{name}: {getattr(args, name)} must be >= 1")
    if args.role == "router":
        _router(args.queue)
        return 0
    if args.role == "subscriber":
        _subscriber(args.connect, args.queue, args.steps, args.messages)
        return 0
    queue = args.queue if args.queue is not None else zenoh_client_config(
        "tcp/127.0.0.1:7447").get_json(QUEUE_KEY)
    print(f"{args.steps} steps x {args.messages} puts of {args.size:,} B, data queue {queue}")
    for i in range(args.repeat):
        pub, sub, router, wall, taken = one_run(args)
        gb = taken / 1e9
        print(f"run {i}: CPU publisher {pub:.2f} s, subscriber {sub:.2f} s, router {router:.2f} s"
              f" = {(pub + sub + router) / gb:.2f} s per GB; wall {wall:.2f} s for {gb:.2f} GB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
