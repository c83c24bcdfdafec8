"""common.transport: MemoryBus semantics, and ZenohBus over a real router.

No fixed sleeps: everything waits on a condition with a deadline. Routers listen on port
0 and report the port they bound (no probe-then-bind race for a free port).
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh
from hypothesis import given
from hypothesis import strategies as st

from common import keys
from common.transport import (
    CLIENT_CONFIG,
    ROUTER_CONFIG,
    BusClosedError,
    MemoryBus,
    ZenohBus,
    check_key_expr,
    key_matches,
    zenoh_client_config,
    zenoh_router_config,
)
from ddfsim.cmd_router import bound_endpoint, router_locators, start_router

ROOT = Path(__file__).resolve().parents[1]
RUN = "test-run"


# --- helpers ----------------------------------------------------------------------------


def collect(sub, n: int, timeout_s: float = 10.0) -> list:
    """Drain ``sub`` until ``n`` items arrived or the deadline passes."""
    out: list = []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0 or not sub.wait(left):
            break
        out.extend(sub.drain())
    return out


def wait_for_event(watch, event, timeout_s: float = 10.0) -> float:
    """Seconds until liveliness ``event`` shows up on ``watch``; fails at the deadline."""
    t0 = time.monotonic()
    deadline = t0 + timeout_s
    seen = []
    while True:
        left = deadline - time.monotonic()
        if left <= 0 or not watch.wait(left):
            pytest.fail(f"no {event} within {timeout_s} s (saw {seen})")
        for ev in watch.drain():
            seen.append(ev)
            if ev == event:
                return time.monotonic() - t0


def ready(pub_bus, sub_bus, alive_key: str):
    """Make ``sub_bus``'s earlier subscriptions routable from ``pub_bus``.

    A subscription reaches the router asynchronously; a token declared after it travels
    the same ordered path, so once ``pub_bus`` sees the token alive the subscription is
    in place (the handshake agents and world use).
    """
    watch = pub_bus.liveliness(alive_key)
    token = sub_bus.declare_token(alive_key)
    wait_for_event(watch, (alive_key, True))
    watch.close()
    return token


# --- key expressions --------------------------------------------------------------------


@pytest.mark.parametrize(
    "expr, key, match",
    [
        ("a/b", "a/b", True),
        ("a/*", "a/b", True),
        ("a/*", "a", False),
        ("a/*", "a/b/c", False),
        ("a/**", "a", True),
        ("a/**", "a/b/c", True),
        ("**", "x/y/z", True),
        ("a/**/c", "a/c", True),
        ("a/**/c", "a/b/x/c", True),
        ("a/**/c", "a/b/x/d", False),
        ("a/*/**", "a", False),
        ("a/*/**", "a/b", True),
        ("ddf/r/robot/*/out", "ddf/r/robot/12/out", True),
        ("ddf/r/robot/*/out", "ddf/r/robot/12/in", False),
        ("ddf/r/**", "ddf/rr/control", False),
    ],
)
def test_key_matches(expr, key, match):
    assert key_matches(expr, key) is match


chunk = st.sampled_from(["a", "b", "c"])
pattern_chunk = st.sampled_from(["a", "b", "*", "**"])


@given(st.lists(pattern_chunk, min_size=1, max_size=6), st.lists(chunk, min_size=1, max_size=6))
def test_key_matching_agrees_with_zenoh(pat, key):
    expr = "/".join(pat)
    try:
        check_key_expr(expr)
    except ValueError:
        with pytest.raises(zenoh.ZError):
            zenoh.KeyExpr(expr)  # what we refuse, zenoh refuses too
        return
    concrete = "/".join(key)
    assert key_matches(expr, concrete) == zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(concrete))


@pytest.mark.parametrize(
    "expr", ["", "a//b", "/a", "a/", "a/**/**", "a/**/*", "a*", "a/b*c", "a?b", "a#b", "a/$*"]
)
def test_bad_key_exprs_rejected(expr):
    with pytest.raises(ValueError, match="^key_expr:"):
        check_key_expr(expr)


# --- MemoryBus ------------------------------------------------------------------------


def test_memory_wildcard_routing_and_fifo_order():
    world = MemoryBus()
    agent = world.connect()
    outs = world.subscribe(keys.out_wildcard(RUN))
    reports = world.subscribe(keys.report_wildcard(RUN))
    everything = world.subscribe(keys.run_prefix(RUN))
    only3 = agent.subscribe(keys.in_key(RUN, 3))
    other_run = world.subscribe(keys.run_prefix("other"))

    sent = []
    for step in range(20):
        for rid in (3, 1, 2):
            for key in (keys.out_key(RUN, rid), keys.report_key(RUN, rid)):
                payload = f"{key}@{step}".encode()
                agent.publish(key, payload)
                sent.append((key, payload))
        key = keys.in_key(RUN, 3)
        world.publish(key, f"in@{step}".encode())
        sent.append((key, f"in@{step}".encode()))

    assert outs.drain() == [s for s in sent if s[0].endswith("/out")]
    assert reports.drain() == [s for s in sent if s[0].endswith("/report")]
    assert everything.drain() == sent  # one global order: the order of the calls
    assert only3.drain() == [s for s in sent if s[0] == keys.in_key(RUN, 3)]
    assert other_run.drain() == []
    assert outs.drain() == []  # drained means gone


def test_memory_fifo_per_publisher_under_threads():
    bus = MemoryBus()
    sub = bus.subscribe("t/**")
    n_threads, n_msgs = 4, 500

    def pump(i: int) -> None:
        session = bus.connect()
        for j in range(n_msgs):
            session.publish(f"t/{i}", j.to_bytes(4, "little"))

    threads = [threading.Thread(target=pump, args=(i,)) for i in range(n_threads)]
    for t in threads:
        t.start()
    got = collect(sub, n_threads * n_msgs)
    for t in threads:
        t.join()
    assert len(got) == n_threads * n_msgs
    for i in range(n_threads):
        seq = [int.from_bytes(p, "little") for k, p in got if k == f"t/{i}"]
        assert seq == list(range(n_msgs))


def test_memory_drain_and_wait_do_not_block_when_empty():
    bus = MemoryBus()
    sub = bus.subscribe("x/*")
    t0 = time.monotonic()
    assert sub.drain() == []
    assert sub.wait(0) is False
    assert time.monotonic() - t0 < 0.05
    t0 = time.monotonic()
    assert sub.wait(0.1) is False
    assert 0.09 <= time.monotonic() - t0 < 1.0


def test_memory_wait_wakes_on_publish_from_another_thread():
    bus = MemoryBus()
    sub = bus.subscribe("x/*")
    go = threading.Event()

    def later() -> None:
        go.wait()
        bus.publish("x/1", b"hi")

    t = threading.Thread(target=later)
    t.start()
    go.set()
    assert sub.wait(5.0)
    assert sub.drain() == [("x/1", b"hi")]
    t.join()


def test_memory_payload_is_copied_and_checked():
    bus = MemoryBus()
    sub = bus.subscribe("x/1")
    buf = bytearray(b"abc")
    bus.publish("x/1", buf)
    buf[0] = ord("z")
    assert sub.drain() == [("x/1", b"abc")]
    with pytest.raises(TypeError, match="payload"):
        bus.publish("x/1", "text")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="concrete"):
        bus.publish("x/*", b"")
    with pytest.raises(ValueError, match="key_expr"):
        bus.subscribe("x//y")


def test_memory_liveliness_history_events_and_session_close():
    world = MemoryBus()
    a, b = world.connect(), world.connect()
    a.declare_token(keys.alive_key(RUN, 1))
    watch = world.liveliness(keys.alive_wildcard(RUN))
    assert watch.drain() == [(keys.alive_key(RUN, 1), True)]  # history
    tb = b.declare_token(keys.alive_key(RUN, 2))
    b.declare_token(keys.alive_key("other", 2))  # another run: not ours
    assert watch.drain() == [(keys.alive_key(RUN, 2), True)]
    both = {keys.alive_key(RUN, 1), keys.alive_key(RUN, 2)}
    assert world.alive_now(keys.alive_wildcard(RUN)) == both
    tb.undeclare()
    tb.undeclare()  # idempotent
    assert watch.drain() == [(keys.alive_key(RUN, 2), False)]
    a.close()  # the agent's session goes: so does its token
    assert watch.drain() == [(keys.alive_key(RUN, 1), False)]
    assert world.alive_now(keys.alive_wildcard(RUN)) == set()


def test_memory_tokens_count_per_key_like_zenoh():
    world = MemoryBus()
    watch = world.liveliness("k/*")
    t1 = world.connect().declare_token("k/1")
    t2 = world.connect().declare_token("k/1")
    assert watch.drain() == [("k/1", True)]
    t1.undeclare()
    assert watch.drain() == []  # still held by t2
    t2.undeclare()
    assert watch.drain() == [("k/1", False)]


def test_memory_closed_bus_and_subscription():
    bus = MemoryBus()
    sub = bus.subscribe("x/1")
    other = bus.connect()
    bus.close()
    bus.close()  # idempotent
    with pytest.raises(BusClosedError):
        bus.publish("x/1", b"")
    with pytest.raises(BusClosedError):
        bus.subscribe("x/1")
    other.publish("x/1", b"lost")  # the network lives on; the closed session hears nothing
    assert sub.drain() == []
    assert sub.wait(0.01) is False


# --- zenoh configs ----------------------------------------------------------------------


def test_client_config_sets_the_verified_keys():
    cfg = zenoh_client_config("tcp/127.0.0.1:7447")
    assert json.loads(cfg.get_json("mode")) == "client"
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("scouting/gossip/enabled")) is False
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 2000
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is False
    assert json.loads(cfg.get_json("timestamping/enabled")) is False
    cfg = zenoh_client_config("tcp/10.0.0.1:1", lease_ms=500, shm=True, connect_timeout_ms=0)
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 500
    assert json.loads(cfg.get_json("transport/shared_memory/enabled")) is True
    assert json.loads(cfg.get_json("connect/timeout_ms")) == 0


def test_router_config_sets_the_verified_keys():
    cfg = zenoh_router_config("tcp/127.0.0.1:0")
    assert json.loads(cfg.get_json("mode")) == "router"
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("adminspace/enabled")) is True


@pytest.mark.parametrize(
    "kw", [{"endpoint": "nonsense"}, {"endpoint": "tcp/"}, {"lease_ms": 0}, {"lease_ms": 2.5}]
)
def test_client_config_rejects_bad_values(kw):
    args = {"endpoint": "tcp/127.0.0.1:7447", **kw}
    with pytest.raises(ValueError):
        zenoh_client_config(**args)


def test_unknown_config_key_raises(tmp_path):
    bad = tmp_path / "bad.json5"
    bad.write_text(CLIENT_CONFIG.read_text().replace("lease:", "leese:"))
    with pytest.raises(ValueError, match="leese"):
        zenoh_client_config("tcp/127.0.0.1:7447", base=bad)
    assert ROUTER_CONFIG.exists()


# --- ZenohBus over a real router --------------------------------------------------------


@pytest.fixture(scope="module")
def endpoint():
    router = start_router("tcp/127.0.0.1:0")
    try:
        ep = bound_endpoint(router, "tcp/127.0.0.1:0")
        assert not ep.endswith(":0"), router_locators(router)
        yield ep
    finally:
        router.close()


@pytest.fixture
def two_clients(endpoint):
    a, b = ZenohBus.connect(endpoint), ZenohBus.connect(endpoint)
    yield a, b
    a.close()
    b.close()


def test_zenoh_200_messages_with_1mb_ones_arrive_complete_and_in_order(two_clients):
    a, b = two_clients
    sub = b.subscribe(keys.out_wildcard(RUN))
    ready(a, b, keys.alive_key(RUN, 0))
    sent = []
    for i in range(200):
        size = 1_000_000 if i % 10 == 0 else 100 + i
        payload = i.to_bytes(4, "little") + os.urandom(size)
        key = keys.out_key(RUN, i % 3)
        a.publish(key, payload)  # block=True: BLOCK + reliable
        sent.append((key, hashlib.sha256(payload).hexdigest()))
    got = collect(sub, 200, timeout_s=30)
    assert len(got) == 200, f"lost {200 - len(got)} of 200"
    assert [(k, hashlib.sha256(p).hexdigest()) for k, p in got] == sent
    assert sum(len(p) >= 1_000_000 for _, p in got) == 20
    assert sub.drain() == []


def test_zenoh_drain_is_nonblocking_and_wait_times_out(two_clients):
    a, b = two_clients
    sub = b.subscribe("nobody/publishes/here")
    t0 = time.monotonic()
    for _ in range(100):
        assert sub.drain() == []
    assert sub.wait(0) is False
    assert time.monotonic() - t0 < 0.1
    t0 = time.monotonic()
    assert sub.wait(0.2) is False
    assert 0.19 <= time.monotonic() - t0 < 2.0


def test_zenoh_wait_wakes_on_arrival_and_keeps_order(two_clients):
    a, b = two_clients
    sub = b.subscribe("order/x")
    ready(a, b, "order/alive")
    # The first wait finds nothing and arms the helper thread; the publisher thread then
    # streams while the reader alternates wait and drain: order must survive the hand-off.
    assert sub.wait(0.01) is False
    n = 2000
    done = threading.Event()

    def pump() -> None:
        for i in range(n):
            a.publish("order/x", i.to_bytes(4, "little"))
            if i % 100 == 0:
                done.wait(0.001)  # jitter so the reader catches the stream empty sometimes
        done.set()

    t = threading.Thread(target=pump)
    t0 = time.monotonic()
    t.start()
    got = [int.from_bytes(p, "little") for _, p in collect(sub, n, timeout_s=20)]
    t.join()
    assert got == list(range(n))
    assert time.monotonic() - t0 < 20


def test_zenoh_liveliness_history_new_tokens_and_undeclare(two_clients, endpoint):
    a, b = two_clients
    key1, key2 = keys.alive_key("live", 1), keys.alive_key("live", 2)
    t1 = b.declare_token(key1)
    watch = a.liveliness(keys.alive_wildcard("live"))
    wait_for_event(watch, (key1, True))  # already alive before the watch: history
    t2 = b.declare_token(key2)
    wait_for_event(watch, (key2, True))
    # alive_now from a session without a watch on these keys: in zenoh 1.10 a get on the
    # watching session itself comes back empty now and then for ~0.5 s after the watch
    # was declared (see ZenohBus.alive_now).
    with ZenohBus.connect(endpoint) as tool:
        assert tool.alive_now(keys.alive_wildcard("live")) == {key1, key2}
        t1.undeclare()
        wait_for_event(watch, (key1, False))
        assert tool.alive_now(keys.alive_wildcard("live")) == {key2}
    t2.undeclare()
    wait_for_event(watch, (key2, False))
    assert watch.drain() == []


def test_zenoh_subscription_routable_once_token_is_seen(two_clients):
    """The join handshake the world relies on, repeated: never loses the first input."""
    a, b = two_clients
    for i in range(20):
        key = keys.in_key("join", i)
        a.publish(key, b"before")  # publisher declared before the subscriber exists
        sub = b.subscribe(key)
        token = ready(a, b, keys.alive_key("join", i))
        a.publish(key, b"first")
        got = []
        deadline = time.monotonic() + 5
        while (key, b"first") not in got and sub.wait(deadline - time.monotonic()):
            got.extend(sub.drain())
        assert (key, b"first") in got
        sub.close()
        token.undeclare()


def test_zenoh_closed_bus(endpoint):
    bus = ZenohBus.connect(endpoint)
    sub = bus.subscribe("c/x")
    watch = bus.liveliness("c/*")
    assert sub.wait(0.01) is False  # leaves a helper blocked in recv: close must end it
    bus.close()
    bus.close()
    assert sub.drain() == [] and watch.drain() == []
    assert sub.wait(0.01) is False
    with pytest.raises(BusClosedError):
        bus.publish("c/x", b"")
    assert not any(t.name.startswith("bus-wait") for t in threading.enumerate())


HOLDER = """
import sys, time
from common.transport import ZenohBus
bus = ZenohBus.connect(sys.argv[1], lease_ms=2000)
bus.declare_token(sys.argv[2])
print("ready", flush=True)
time.sleep(120)
"""


def start_holder(endpoint: str, key: str) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, endpoint, key],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.parametrize("sig, within_s", [(signal.SIGKILL, 3.0), (signal.SIGSTOP, 5.0)])
def test_zenoh_token_of_dead_or_hung_process_vanishes(endpoint, sig, within_s):
    """SIGKILL: the router sees the socket close at once. SIGSTOP: only the 2 s lease."""
    watcher = ZenohBus.connect(endpoint)
    key = keys.alive_key("crash", sig.value)
    watch = watcher.liveliness(keys.alive_wildcard("crash"))
    proc = start_holder(endpoint, key)
    try:
        wait_for_event(watch, (key, True))
        proc.send_signal(sig)
        gone_after = wait_for_event(watch, (key, False), timeout_s=within_s + 5)
        assert gone_after < within_s
        if sig == signal.SIGSTOP:
            assert gone_after > 1.0  # it was the lease, not something faster
    finally:
        proc.kill()
        proc.wait()
        watcher.close()


def test_router_command_in_a_subprocess():
    proc = subprocess.Popen(
        [sys.executable, "-m", "ddfsim.cmd_router", "--listen", "tcp/127.0.0.1:0"],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline().strip()
        assert line.startswith("router listening on tcp/127.0.0.1:"), line
        ep = line.removeprefix("router listening on ")
        assert not ep.endswith(":0")
        a, b = ZenohBus.connect(ep), ZenohBus.connect(ep)
        sub = b.subscribe(keys.control_key(RUN))
        ready(a, b, keys.alive_key(RUN, 9))
        a.publish(keys.control_key(RUN), b"start")
        assert collect(sub, 1) == [(keys.control_key(RUN), b"start")]
        a.close()
        b.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_router_command_reports_a_taken_port(endpoint):
    proc = subprocess.run(
        [sys.executable, "-m", "ddfsim.cmd_router", "--listen", endpoint],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert proc.returncode == 1
    assert "cannot listen on" in proc.stderr
