"""The Bus seam: pub/sub and liveliness, in memory or over Zenoh.

World and agents talk only through a :class:`Bus`:

- ``publish(key, payload)`` sends bytes on a concrete key;
- ``subscribe(key_expr)`` returns a :class:`Subscription`, a pull-style queue the owner
  drains at step boundaries (``drain``) or blocks on for a barrier (``wait``);
- ``declare_token(key)`` holds a liveliness token while the holder lives, and
  ``liveliness(key_expr)`` / ``alive_now(key_expr)`` watch or query tokens.

Two implementations accept exactly the same key expressions (chunks split by ``/``,
``*`` = one chunk, ``**`` = any number of chunks, zenoh's canonical form) and deliver in
the same per-publisher FIFO order:

- :class:`MemoryBus`: in-process, synchronous, deterministic; ``bus.connect()`` opens
  another "session" on the same in-memory network, so a test can close one agent's
  session and see its token vanish.
- :class:`ZenohBus`: a zenoh session (client mode against ``ddfsim router``, see
  :func:`zenoh_client_config`). Subscribers use FIFO channel handlers, so Zenoh's threads
  only enqueue and all logic runs on the owner's thread when it drains; publishers are
  declared once per key with congestion control BLOCK and reliable reliability, because
  the default DROP silently loses big messages under load.

This is an adapter module: it imports zenoh. Pure modules use a Bus they are handed.
"""

from __future__ import annotations

import abc
import atexit
import json
import logging
import threading
import weakref
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

log = logging.getLogger(__name__)

ZENOH_CONFIG_DIR = Path(__file__).resolve().parents[1] / "launch_configs" / "zenoh"
CLIENT_CONFIG = ZENOH_CONFIG_DIR / "client.json5"
ROUTER_CONFIG = ZENOH_CONFIG_DIR / "router.json5"

# FIFO capacity per subscriber. Large on purpose: a full FifoChannel blocks the zenoh
# thread that feeds it, which stalls that session's whole receive path, and a publisher
# blocked for longer than transport/link/tx/queue/congestion_control/block/
# wait_before_close (5 s by default) gets its link closed. Flume channels do not
# preallocate, so a big bound costs nothing until used.
DEFAULT_FIFO_CAPACITY = 1 << 20

# A lease below this leaves too little slack for keep-alives (sent every lease/4) on a
# loaded 2-core machine: sessions would drop each other while merely starved of CPU.
MIN_LEASE_MS = 100

_FORBIDDEN_CHARS = frozenset("?#$")

Item = TypeVar("Item")


class BusClosedError(RuntimeError):
    """An operation on a closed Bus (or a closed Subscription / watch)."""


# --- key expressions --------------------------------------------------------------------


def check_key_expr(expr: object, *, concrete: bool = False) -> tuple[str, ...]:
    """The chunks of a key expression in zenoh's canonical form, else ValueError.

    Canonical form (as zenoh enforces it): non-empty chunks; ``*`` and ``**`` only as
    whole chunks; no ``**/**`` and no ``**/*`` (write ``*/**``). ``?`` and ``#`` are
    forbidden by zenoh, and ``$`` (zenoh's partial-chunk wildcard ``$*``) is refused here
    so the MemoryBus need not implement it. ``concrete``: no wildcard at all (what
    publish and tokens take).
    """
    if not isinstance(expr, str) or not expr:
        raise ValueError(f"key_expr: {expr!r} is not a non-empty string")
    chunks = tuple(expr.split("/"))
    for i, chunk in enumerate(chunks):
        if not chunk:
            raise ValueError(f"key_expr: {expr!r} has an empty chunk")
        if _FORBIDDEN_CHARS.intersection(chunk):
            raise ValueError(f"key_expr: {expr!r} contains one of '?', '#', '$'")
        if "*" in chunk:
            if chunk not in ("*", "**"):
                raise ValueError(f"key_expr: {expr!r}: '*' must be a whole chunk")
            if concrete:
                raise ValueError(f"key: {expr!r} must be concrete (no wildcards)")
            if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
                raise ValueError(f"key_expr: {expr!r} is not canonical ('**/*' or '**/**')")
    return chunks


def key_matches(expr: str, key: str) -> bool:
    """Whether concrete ``key`` matches ``expr`` (``*`` one chunk, ``**`` zero or more)."""
    pat = check_key_expr(expr)
    k = check_key_expr(key, concrete=True)
    return _match(pat, k)


def _match(pat: tuple[str, ...], key: tuple[str, ...]) -> bool:
    # Dynamic programming over (pattern index, key index): linear in practice for the
    # short keys used here, and never exponential on adversarial '**' runs.
    n, m = len(pat), len(key)
    reach = [False] * (m + 1)  # reach[j]: pat[:i] matches key[:j]
    reach[0] = True
    for i in range(n):
        p = pat[i]
        nxt = [False] * (m + 1)
        if p == "**":
            seen = False
            for j in range(m + 1):
                seen = seen or reach[j]
                nxt[j] = seen
        else:
            for j in range(m):
                if reach[j] and (p == "*" or p == key[j]):
                    nxt[j + 1] = True
        reach = nxt
    return reach[m]


def _check_payload(payload: object) -> bytes:
    if isinstance(payload, bytes):
        return payload
    if isinstance(payload, (bytearray, memoryview)):
        # Copy: a receiver must never see the sender mutate its buffer afterwards.
        return bytes(payload)
    raise TypeError(f"payload: expected bytes, got {type(payload).__name__}")


# --- the seam -----------------------------------------------------------------------------


class _Queue(abc.ABC, Generic[Item]):
    """A pull-style queue: what a subscription or a liveliness watch returns."""

    key_expr: str

    @abc.abstractmethod
    def drain(self) -> list[Item]:
        """Everything received so far, oldest first; never blocks; [] when empty."""

    @abc.abstractmethod
    def wait(self, timeout_s: float) -> bool:
        """Block until at least one item can be drained (True) or ``timeout_s`` passes.

        Does not consume: call :meth:`drain` afterwards. Returns False at once on a
        closed queue, and on ``timeout_s <= 0`` with nothing there (a poll).
        """

    @abc.abstractmethod
    def close(self) -> None:
        """Stop receiving (idempotent). Items not yet drained are discarded."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Subscription(_Queue[tuple[str, bytes]]):
    """Samples of one subscription: ``(concrete key, payload)`` pairs."""


class LivelinessWatch(_Queue[tuple[str, bool]]):
    """Liveliness events ``(token key, alive)``, starting with the tokens already alive."""


class Token(abc.ABC):
    """A liveliness token: alive until :meth:`undeclare` or until its session goes."""

    key: str

    @abc.abstractmethod
    def undeclare(self) -> None:
        """Withdraw the token (idempotent)."""


# The router id of an in-process bus: it has none to lose.
MEMORY_ROUTER = frozenset({"memory"})


class Bus(abc.ABC):
    """Publish/subscribe plus liveliness; every transport of ddfsim implements this."""

    @abc.abstractmethod
    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        """Send ``payload`` on concrete ``key``.

        ``block=True`` (maps, inputs, reports): wait for queue space rather than drop.
        ``block=False``: may be dropped under congestion (telemetry only).
        """

    @abc.abstractmethod
    def subscribe(self, key_expr: str) -> Subscription:
        """Start receiving every later publication whose key matches ``key_expr``."""

    @abc.abstractmethod
    def declare_token(self, key: str) -> Token:
        """Declare a liveliness token on concrete ``key``."""

    @abc.abstractmethod
    def liveliness(self, key_expr: str) -> LivelinessWatch:
        """Watch tokens matching ``key_expr``; the first events are those alive now."""

    @abc.abstractmethod
    def alive_now(self, key_expr: str, timeout_s: float = 2.0) -> set[str]:
        """Keys of the tokens matching ``key_expr`` alive now (a one-off query)."""

    def router_ids(self) -> frozenset[str]:
        """The ids of the routers this session is connected to now (in memory: one fixed
        id). A router that restarts comes back under a new id, so a change of this set
        tells an outage apart from a robot's death even when the outage was too short to
        be seen empty."""
        return MEMORY_ROUTER

    def router_connected(self) -> bool:
        """Whether the session is connected to a router now."""
        return bool(self.router_ids())

    @abc.abstractmethod
    def close(self) -> None:
        """Undeclare everything this bus declared and disconnect (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --- in memory -----------------------------------------------------------------------------


class _MemQueue(_Queue[Item]):
    """A deque behind a condition variable; filled synchronously by the hub."""

    def __init__(self, key_expr: str, chunks: tuple[str, ...], on_close: Callable[[], None]):
        self.key_expr = key_expr
        self.chunks = chunks
        self._on_close = on_close
        self._cond = threading.Condition()
        self._items: deque[Item] = deque()
        self._closed = False

    def _push(self, item: Item) -> None:
        with self._cond:
            if not self._closed:
                self._items.append(item)
                self._cond.notify_all()

    def drain(self) -> list[Item]:
        with self._cond:
            out = list(self._items)
            self._items.clear()
            return out

    def wait(self, timeout_s: float) -> bool:
        with self._cond:
            self._cond.wait_for(lambda: self._items or self._closed, max(0.0, timeout_s))
            return bool(self._items) and not self._closed

    def close(self) -> None:
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._items.clear()
            self._cond.notify_all()
        self._on_close()


class _MemSubscription(_MemQueue[tuple[str, bytes]], Subscription):
    pass


class _MemWatch(_MemQueue[tuple[str, bool]], LivelinessWatch):
    pass


class _MemToken(Token):
    def __init__(self, key: str, on_undeclare: Callable[[], None]):
        self.key = key
        self._on_undeclare = on_undeclare
        self._done = False
        self._lock = threading.Lock()

    def undeclare(self) -> None:
        with self._lock:
            if self._done:
                return
            self._done = True
        self._on_undeclare()


class _Hub:
    """The in-memory "network" the sessions of a MemoryBus family share.

    One lock orders every publication and liveliness change, so all subscribers see one
    global order: the order of the calls. Tokens are counted per key like zenoh does: a
    watch sees a key come alive on its first token and go on its last.
    """

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subs: list[_MemSubscription] = []
        self.watches: list[_MemWatch] = []
        self.tokens: dict[str, int] = {}
        # concrete key -> the subscriptions it matches, in subscription order; cleared on
        # every (un)subscribe, so a publication is matched against every subscription only
        # the first time its key is seen.
        self.routes: dict[str, list[_MemSubscription]] = {}


class MemoryBus(Bus):
    """In-process Bus: synchronous delivery, deterministic order, thread-safe.

    ``MemoryBus()`` creates a new in-memory network and a session on it; ``connect()``
    opens another session on the same network (world and each agent get their own, so
    closing one behaves like that process leaving). Publishing delivers to every matching
    subscription before returning, so a ``drain`` right after a ``publish`` sees it.
    """

    def __init__(self, _hub: _Hub | None = None) -> None:
        self._hub = _hub if _hub is not None else _Hub()
        self._lock = threading.Lock()
        self._closed = False
        self._queues: list[_MemQueue[Any]] = []
        self._tokens: list[_MemToken] = []

    def connect(self) -> MemoryBus:
        """Another session on the same in-memory network."""
        return MemoryBus(self._hub)

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("bus: closed")

    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        # block is moot here: nothing is ever dropped in memory.
        chunks = check_key_expr(key, concrete=True)
        data = _check_payload(payload)
        self._check_open()
        hub = self._hub
        with hub.lock:
            route = hub.routes.get(key)
            if route is None:
                route = hub.routes[key] = [s for s in hub.subs if _match(s.chunks, chunks)]
            for sub in route:
                sub._push((key, data))

    def subscribe(self, key_expr: str) -> Subscription:
        chunks = check_key_expr(key_expr)
        self._check_open()
        sub: _MemSubscription

        def unlink() -> None:
            with self._hub.lock:
                if sub in self._hub.subs:
                    self._hub.subs.remove(sub)
                    self._hub.routes.clear()

        sub = _MemSubscription(key_expr, chunks, unlink)
        with self._hub.lock:
            self._hub.subs.append(sub)
            self._hub.routes.clear()
        with self._lock:
            self._queues.append(sub)
        return sub

    def declare_token(self, key: str) -> Token:
        check_key_expr(key, concrete=True)
        self._check_open()
        hub = self._hub
        chunks = tuple(key.split("/"))

        def withdraw() -> None:
            with hub.lock:
                n = hub.tokens.get(key, 0) - 1
                if n > 0:
                    hub.tokens[key] = n
                    return
                hub.tokens.pop(key, None)
                for w in hub.watches:
                    if _match(w.chunks, chunks):
                        w._push((key, False))

        token = _MemToken(key, withdraw)
        with hub.lock:
            n = hub.tokens.get(key, 0)
            hub.tokens[key] = n + 1
            if n == 0:
                for w in hub.watches:
                    if _match(w.chunks, chunks):
                        w._push((key, True))
        with self._lock:
            self._tokens.append(token)
        return token

    def liveliness(self, key_expr: str) -> LivelinessWatch:
        chunks = check_key_expr(key_expr)
        self._check_open()
        hub = self._hub
        watch: _MemWatch

        def unlink() -> None:
            with hub.lock:
                if watch in hub.watches:
                    hub.watches.remove(watch)

        watch = _MemWatch(key_expr, chunks, unlink)
        with hub.lock:
            # History and registration under one lock: no token can slip in between.
            for key in sorted(hub.tokens):
                if _match(chunks, tuple(key.split("/"))):
                    watch._push((key, True))
            hub.watches.append(watch)
        with self._lock:
            self._queues.append(watch)
        return watch

    def alive_now(self, key_expr: str, timeout_s: float = 2.0) -> set[str]:
        chunks = check_key_expr(key_expr)
        self._check_open()
        with self._hub.lock:
            return {k for k in self._hub.tokens if _match(chunks, tuple(k.split("/")))}

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            queues, tokens = self._queues, self._tokens
            self._queues, self._tokens = [], []
        for token in tokens:
            token.undeclare()
        for q in queues:
            q.close()


# --- zenoh -------------------------------------------------------------------------------


class _FifoReader(_Queue[Item]):
    """A pull-style queue over a zenoh subscriber with a FifoChannel handler.

    Zenoh's threads only push samples into the Rust FIFO; conversion and all logic run on
    the caller's thread in :meth:`drain`. zenoh-python 1.10's handler has ``try_recv``
    and a blocking ``recv`` but no receive with a timeout, so :meth:`wait` arms a helper
    thread that blocks in ``recv`` (which releases the GIL) and parks the one sample it
    gets in ``_pending``. While the helper is armed it owns the head of the FIFO, so
    :meth:`drain` takes only ``_pending`` then: that keeps FIFO order without a lock
    around ``recv``. (A drain racing the helper's wake-up may return the newest samples
    one call later; never out of order.) Undeclaring the subscriber closes the channel
    and makes ``recv`` raise, which ends the helper.

    The helper calls ``recv`` on the *handler* object, not on the Subscriber: a
    ``Subscriber.recv`` in progress holds a borrow of the Subscriber, and undeclaring it
    from another thread then fails with ``RuntimeError: Already borrowed`` and leaves the
    helper blocked (and a thread blocked in Rust at interpreter exit aborts the process).
    """

    def __init__(self, zsub: Any, key_expr: str, convert: Callable[[Any], Item]):
        self.key_expr = key_expr
        self._zsub = zsub
        self._handler = zsub.handler
        self._convert = convert
        self._cond = threading.Condition()
        self._pending: deque[Item] = deque()  # older than anything still in the FIFO
        self._armed = False  # the helper is (about to be) inside recv()
        self._helper: threading.Thread | None = None
        self._closed = False

    def drain(self) -> list[Item]:
        with self._cond:
            out = list(self._pending)
            self._pending.clear()
            if self._armed or self._closed:
                return out
            try:
                while (sample := self._handler.try_recv()) is not None:
                    out.append(self._convert(sample))
            except zenoh.ZError:
                # Undeclared under us (session closed): what we have is all there is.
                self._closed = True
            return out

    def wait(self, timeout_s: float) -> bool:
        with self._cond:
            if self._pending:
                return True
            if self._closed:
                return False
            if not self._armed:
                try:
                    sample = self._handler.try_recv()
                except zenoh.ZError:
                    self._closed = True
                    return False
                if sample is not None:
                    self._pending.append(self._convert(sample))
                    return True
                if timeout_s <= 0:
                    return False
                self._armed = True
                if self._helper is None:
                    self._helper = threading.Thread(
                        target=self._helper_loop, name=f"bus-wait {self.key_expr}", daemon=True
                    )
                    self._helper.start()
                self._cond.notify_all()
            self._cond.wait_for(lambda: self._pending or self._closed, timeout_s)
            return bool(self._pending) and not self._closed

    def _helper_loop(self) -> None:
        while True:
            with self._cond:
                self._cond.wait_for(lambda: self._armed or self._closed)
                if self._closed:
                    return
            try:
                sample = self._handler.recv()  # blocks with the GIL released
            except zenoh.ZError:  # undeclared: the reader is closing
                with self._cond:
                    self._armed = False
                    self._closed = True
                    self._cond.notify_all()
                return
            item = self._convert(sample)
            with self._cond:
                self._pending.append(item)
                self._armed = False
                self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            if self._closed and self._zsub is None:
                return
            self._closed = True
            self._pending.clear()
            self._cond.notify_all()
            zsub, self._zsub = self._zsub, None
        if zsub is not None:
            try:
                zsub.undeclare()
            except zenoh.ZError:
                pass  # session already closed: nothing left to undeclare
        helper = self._helper
        if helper is not None and helper is not threading.current_thread():
            helper.join(timeout=1.0)


class _ZenohSubscription(_FifoReader[tuple[str, bytes]], Subscription):
    pass


class _ZenohWatch(_FifoReader[tuple[str, bool]], LivelinessWatch):
    pass


def _sample_data(sample: Any) -> tuple[str, bytes]:
    return str(sample.key_expr), sample.payload.to_bytes()


def _sample_alive(sample: Any) -> tuple[str, bool]:
    return str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT


class _ZenohToken(Token):
    def __init__(self, key: str, ztoken: Any):
        self.key = key
        self._ztoken = ztoken
        self._lock = threading.Lock()

    def undeclare(self) -> None:
        with self._lock:
            ztoken, self._ztoken = self._ztoken, None
        if ztoken is not None:
            try:
                ztoken.undeclare()
            except zenoh.ZError:
                pass  # session already closed: the token went with it


# Buses still open at interpreter exit are closed by an atexit hook (which runs before
# daemon threads are stopped): a wait() helper still blocked in zenoh's recv() when the
# interpreter finalizes would abort the process ("FATAL: exception not rethrown").
_open_buses: weakref.WeakSet[ZenohBus] = weakref.WeakSet()


@atexit.register
def _close_open_buses() -> None:
    for bus in list(_open_buses):
        try:
            bus.close()
        except Exception:  # best effort at exit: nothing else can be done now
            log.debug("closing a bus at exit failed", exc_info=True)


class ZenohBus(Bus):
    """A Bus over one zenoh session.

    ``config``: normally :func:`zenoh_client_config` (client mode against the run's
    router); any zenoh config is accepted, so tests may use peers. ``fifo_capacity``:
    the bound of every subscriber's FIFO channel (see DEFAULT_FIFO_CAPACITY).
    Thread-safe; publishers are declared once per (key, block) and reused.
    """

    def __init__(self, config: zenoh.Config, *, fifo_capacity: int = DEFAULT_FIFO_CAPACITY,
                 publishers: bool = True):
        if fifo_capacity < 1:
            raise ValueError(f"fifo_capacity: {fifo_capacity} must be >= 1")
        self._fifo_capacity = fifo_capacity
        # Declared publishers (one per key), or plain session puts. A declared publisher
        # sends only while it knows of a matching subscriber, and a router with access
        # control (default deny) does not pass the world's subscriber declarations on to
        # an agent, so an agent's declared publishers drop their puts (zenoh 1.10.2,
        # measured); a session put always goes to the router, which applies the ACL. So
        # an authenticated session puts directly.
        self._use_publishers = bool(publishers)
        self.session = zenoh.open(config)
        self._lock = threading.Lock()
        self._closed = False
        self._publishers: dict[tuple[str, bool], Any] = {}
        self._readers: list[_FifoReader[Any]] = []
        self._tokens: list[_ZenohToken] = []
        _open_buses.add(self)

    @classmethod
    def connect(cls, endpoint: str, **config_kw: Any) -> ZenohBus:
        """A client session on ``endpoint``: ``ZenohBus(zenoh_client_config(...))`` (with
        ``auth``, without declared publishers: see ``__init__``)."""
        return cls(zenoh_client_config(endpoint, **config_kw),
                   publishers=config_kw.get("auth") is None)

    def _check_open(self) -> None:
        if self._closed:
            raise BusClosedError("bus: closed")

    def _publisher(self, key: str, block: bool) -> Any:
        with self._lock:
            self._check_open()
            pub = self._publishers.get((key, block))
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=(
                        zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP
                    ),
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[(key, block)] = pub
            return pub

    def publish(self, key: str, payload: bytes, *, block: bool = True) -> None:
        check_key_expr(key, concrete=True)
        data = _check_payload(payload)
        if not self._use_publishers:
            self._check_open()
            self.session.put(key, data, congestion_control=(
                zenoh.CongestionControl.BLOCK if block else zenoh.CongestionControl.DROP))
            return
        self._publisher(key, block).put(data)

    def _add_reader(self, reader: _FifoReader[Any]) -> None:
        with self._lock:
            if self._closed:
                reader.close()
                raise BusClosedError("bus: closed")
            self._readers.append(reader)

    def subscribe(self, key_expr: str) -> Subscription:
        check_key_expr(key_expr)
        self._check_open()
        zsub = self.session.declare_subscriber(
            key_expr, zenoh.handlers.FifoChannel(self._fifo_capacity)
        )
        sub = _ZenohSubscription(zsub, key_expr, _sample_data)
        self._add_reader(sub)
        return sub

    def declare_token(self, key: str) -> Token:
        check_key_expr(key, concrete=True)
        with self._lock:
            self._check_open()
            token = _ZenohToken(key, self.session.liveliness().declare_token(key))
            self._tokens.append(token)
            return token

    def liveliness(self, key_expr: str) -> LivelinessWatch:
        check_key_expr(key_expr)
        self._check_open()
        zsub = self.session.liveliness().declare_subscriber(
            key_expr, zenoh.handlers.FifoChannel(self._fifo_capacity), history=True
        )
        watch = _ZenohWatch(zsub, key_expr, _sample_alive)
        self._add_reader(watch)
        return watch

    def router_ids(self) -> frozenset[str]:
        """zenoh's ``info.routers_zid``: empty while the router is lost (the session keeps
        retrying it, and re-declares its subscribers and tokens once it is back)."""
        self._check_open()
        return frozenset(str(z) for z in self.session.info.routers_zid())

    def alive_now(self, key_expr: str, timeout_s: float = 2.0) -> set[str]:
        """Keys of the tokens matching ``key_expr`` alive now (a liveliness get).

        zenoh 1.10 quirk, measured here: on a session that also holds a liveliness watch
        matching ``key_expr``, a get can come back empty although the watch already
        reported the tokens, for roughly 0.5 s after the watch was declared (10 of 60
        fresh sessions at once, 3 of 60 after 100 ms, 0 of 60 after 500 ms; sessions
        without such a watch: 0 of 150). Where a watch exists it is the source of truth;
        alive_now is for tools and sessions that do not watch.
        """
        check_key_expr(key_expr)
        self._check_open()
        replies = self.session.liveliness().get(key_expr, timeout=timeout_s)
        alive: set[str] = set()
        for reply in replies:  # ends when the query completes or times out
            sample = reply.ok
            if sample is not None:
                alive.add(str(sample.key_expr))
        return alive

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            readers, tokens = self._readers, self._tokens
            publishers = list(self._publishers.values())
            self._readers, self._tokens, self._publishers = [], [], {}
        _open_buses.discard(self)
        for token in tokens:
            token.undeclare()
        for reader in readers:
            reader.close()
        for pub in publishers:
            try:
                pub.undeclare()
            except (zenoh.ZError, RuntimeError):
                # RuntimeError: another thread is inside put() on it (pyo3 borrow); the
                # session close below undeclares it anyway.
                pass
        self.session.close()


# --- zenoh configs --------------------------------------------------------------------


def _insert(cfg: zenoh.Config, key: str, value: object) -> None:
    """``cfg.insert_json5`` with the key named in the error (zenoh's says only where)."""
    try:
        cfg.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config {key}: {value!r} rejected: {exc}") from None


def _load(base: str | Path) -> zenoh.Config:
    try:
        return zenoh.Config.from_file(str(base))
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh config {base}: {exc}") from None


def _insert_tls(cfg: zenoh.Config, what: str, endpoint: str, tls, side: str) -> None:
    """Mutual TLS on ``cfg``'s links: the run's CA (the peer's certificate must be signed by
    it) and this side's own certificate and key; ``side`` ``connect`` (a client) or
    ``listen`` (the router). ValueError naming ``what`` for a ``tls/`` endpoint without."""
    if endpoint.startswith("tls/") and tls is None:
        raise ValueError(f"{what}: {endpoint} is TLS: it needs credentials made with "
                         "`ddfsim credentials --tls HOST`")
    if tls is not None:
        _insert(cfg, "transport/link/tls/root_ca_certificate", tls.ca)
        _insert(cfg, f"transport/link/tls/{side}_certificate", tls.cert)
        _insert(cfg, f"transport/link/tls/{side}_private_key", tls.key)
        _insert(cfg, "transport/link/tls/enable_mtls", True)


def zenoh_client_config(
    endpoint: str,
    lease_ms: int = 2000,
    shm: bool = False,
    *,
    connect_timeout_ms: int | None = None,
    base: str | Path = CLIENT_CONFIG,
    auth: tuple[str, str] | None = None,
    tls=None,
) -> zenoh.Config:
    """Config of a client session connecting to the router at ``endpoint``.

    Loads ``launch_configs/zenoh/client.json5`` (client mode, multicast scouting and
    gossip off, timestamping off, connect retries) then sets ``connect/endpoints``,
    ``transport/link/tx/lease`` (how long the router waits before it declares a silent
    session, and its liveliness tokens, gone: a SIGKILLed process goes at once, a hung
    one after about ``lease_ms``) and ``transport/shared_memory/enabled``.
    ``connect_timeout_ms``: how long opening retries while no router listens (the file
    says 10 s; 0 fails at once). ``auth``: ``(user, password)`` for a router with access
    control (common/credentials.py). ``tls``: a :class:`common.credentials.TlsFiles` for a
    ``tls/`` endpoint: the run's CA (the router's certificate must be signed by it) and this
    process's certificate and key (mutual TLS). Raises ValueError on a malformed endpoint
    or value, and for a ``tls/`` endpoint without ``tls``.
    """
    if isinstance(lease_ms, bool) or not isinstance(lease_ms, int) or lease_ms < MIN_LEASE_MS:
        raise ValueError(f"lease_ms: {lease_ms!r} must be an integer >= {MIN_LEASE_MS}")
    if not isinstance(endpoint, str) or "/" not in endpoint:
        raise ValueError(f"endpoint: {endpoint!r} is not of the form proto/address")
    cfg = _load(base)
    _insert(cfg, "mode", "client")
    _insert(cfg, "connect/endpoints", [endpoint])
    _insert(cfg, "transport/link/tx/lease", lease_ms)
    _insert(cfg, "transport/shared_memory/enabled", bool(shm))
    if connect_timeout_ms is not None:
        _insert(cfg, "connect/timeout_ms", int(connect_timeout_ms))
    if auth is not None:
        _insert(cfg, "transport/auth/usrpwd", {"user": auth[0], "password": auth[1]})
    _insert_tls(cfg, "endpoint", endpoint, tls, "connect")
    return cfg


def zenoh_router_config(listen: str, *, base: str | Path = ROUTER_CONFIG,
                        auth: dict | None = None) -> zenoh.Config:
    """Config of the run's router session listening on ``listen`` (e.g. tcp/127.0.0.1:7447).

    Loads ``launch_configs/zenoh/router.json5`` (router mode, multicast scouting and
    gossip off) then sets ``listen/endpoints``. ``auth``: a router credentials document
    (:func:`common.credentials.load_router`): user and password authentication against its
    dictionary file, and its access control block. Raises ValueError on a malformed
    endpoint.
    """
    if not isinstance(listen, str) or "/" not in listen:
        raise ValueError(f"listen: {listen!r} is not of the form proto/address")
    cfg = _load(base)
    _insert(cfg, "mode", "router")
    _insert(cfg, "listen/endpoints", [listen])
    if auth is not None:
        _insert(cfg, "transport/auth/usrpwd", {
            "user": auth["user"], "password": auth["password"],
            "dictionary_file": auth["dictionary_file"]})
        _insert(cfg, "access_control", auth["access_control"])
    _insert_tls(cfg, "listen", listen, None if auth is None else auth.get("tls"), "listen")
    return cfg
