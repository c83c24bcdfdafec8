"""The communication model: which robots can talk, and what happens to each message.

:func:`links`: robots a and b are linked at a step when their distance is <=
``comms.range`` m and, with ``comms.line_of_sight``, the segment between them passes through
no obstacle interior (touching a corner or running along an edge does not cut it; see
:class:`scenario.LineOfSight`).

:class:`MessageQueue`, per message submitted by ``sender`` after step k (while the agents
process step k) to ``to``:

1. No link between them at step k: ``"no_link"``, nothing is queued.
2. Dropped with probability ``comms.drop_probability`` (one uniform draw per linked
   message, from the generator given to the queue, in submit order): ``"dropped"``.
3. Otherwise ``"queued"``: it becomes due for step ``k + 1 + comms.delay_steps`` and is
   delivered into that step's StepInput, unless the byte budget holds it back.

Byte budget (``comms.byte_budget``, bytes per link per step, or null = unlimited): each link,
an unordered pair {a, b} shared by both directions, is a FIFO pipe (submit order) that
carries at most ``byte_budget`` bytes per step. At step t the pipe transmits, in FIFO
order, the bytes of the messages due by t; a message is delivered at the step its last byte
goes through, so messages beyond the budget wait for later steps, and one larger than the
budget takes ``ceil(nbytes / byte_budget)`` steps (it is never starved). A link with nothing
due transmits nothing and saves no credit.

A queued message is delivered even if the link breaks before it arrives: the link is checked
once, at submit (the message left the sender then; delay and budget model latency and
bandwidth, not loss).

Delivery order: :meth:`MessageQueue.deliver` gives each recipient its messages sorted by
(sender, submit order), independent of any arrival order.

Pure module.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Container, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from shapely import STRtree

from common.config import CommsConfig
from world_server.scenario import LineOfSight, segments_blocked

QUEUED = "queued"
DROPPED = "dropped"
NO_LINK = "no_link"


def links(
    positions: np.ndarray,
    obstacles: LineOfSight | STRtree | Iterable[Any] | None,
    comms_range: float,
    line_of_sight: bool,
) -> np.ndarray:
    """Links between robots at (N, 2) world positions (m).

    ``obstacles``: a :class:`~world_server.scenario.LineOfSight` (``Scenario.line_of_sight``,
    built once: the fast way), an STRtree over the obstacle polygons or a sequence of
    polygons (a LineOfSight is built on each call), or None. Returns (L, 2) int64 pairs
    ``[i, j]`` with i < j, sorted lexicographically.
    """
    pos = np.asarray(positions, dtype=float).reshape(-1, 2)
    i, j = np.triu_indices(pos.shape[0], k=1)
    d = pos[j] - pos[i]
    near = np.einsum("lk,lk->l", d, d) <= comms_range * comms_range
    i, j = i[near], j[near]
    if line_of_sight and obstacles is not None:
        keep = ~segments_blocked(obstacles, pos[i], pos[j])
        i, j = i[keep], j[keep]
    # triu_indices is already row-major, i.e. sorted by (i, j).
    return np.column_stack([i, j]).astype(np.int64).reshape(-1, 2)


def link_set(pairs: np.ndarray | Iterable[tuple[int, int]]) -> frozenset[tuple[int, int]]:
    """The links of one step as a set of ``(i, j)`` tuples with i < j."""
    return frozenset((int(min(a, b)), int(max(a, b))) for a, b in pairs)


_pairs = link_set  # MessageQueue.submit's parameter shadows the name


@dataclass
class _Pending:
    seq: int
    sender: int
    to: int
    payload: Any
    nbytes: int
    due: int
    remaining: int  # bytes still to transmit under the byte budget


@dataclass
class CommsCounters:
    """What the queue did (bytes are the serialized sizes given to ``submit``)."""

    submitted: int = 0
    queued: int = 0
    delivered: int = 0
    dropped: int = 0
    no_link: int = 0
    bytes_delivered: int = 0
    bytes_per_link: dict[tuple[int, int], int] = field(default_factory=dict)
    messages_per_link: dict[tuple[int, int], int] = field(default_factory=dict)


class MessageQueue:
    """Robot-to-robot messages in flight (see the module doc for the semantics).

    ``cfg``: the ``comms`` config section; ``rng``: the generator of drop decisions (e.g.
    ``rng.generator(seed, "comms")``). Call :meth:`deliver` once per step, in increasing
    order, before the step's StepInputs go out, and :meth:`submit` after the agents answered.
    """

    def __init__(self, cfg: CommsConfig, rng: np.random.Generator) -> None:
        self.drop_probability = float(cfg.drop_probability)
        self.delay_steps = int(cfg.delay_steps)
        self.byte_budget = None if cfg.byte_budget is None else int(cfg.byte_budget)
        self.rng = rng
        self.counters = CommsCounters()
        self._seq = 0
        self._last_delivered: int | None = None
        # Per link: FIFO of pending messages (submit order).
        self._pipes: dict[tuple[int, int], deque[_Pending]] = {}

    @property
    def pending(self) -> int:
        """Messages queued and not yet delivered."""
        return sum(len(q) for q in self._pipes.values())

    def submit(
        self,
        step: int,
        sender: int,
        to: int,
        payload: Any,
        nbytes: int,
        link_set: Container[tuple[int, int]],
    ) -> str:
        """Offer a message sent after step ``step``; ``link_set`` holds the ``(i, j)``
        (i < j) links of that step: a set of tuples (see :func:`link_set`; build it once per
        step) or the (L, 2) array of ``WorldStep.links`` (converted on every call).
        Returns ``"queued"``, ``"dropped"`` or ``"no_link"``."""
        if isinstance(link_set, np.ndarray):
            link_set = _pairs(link_set)
        if self._last_delivered is not None and step < self._last_delivered:
            raise ValueError(f"submit for step {step} after deliver({self._last_delivered})")
        if nbytes < 0:
            raise ValueError(f"nbytes must be >= 0, got {nbytes}")
        self.counters.submitted += 1
        pair = (min(sender, to), max(sender, to))
        if sender == to or pair not in link_set:
            self.counters.no_link += 1
            return NO_LINK
        if self.drop_probability > 0 and self.rng.random() < self.drop_probability:
            self.counters.dropped += 1
            return DROPPED
        msg = _Pending(
            seq=self._seq,
            sender=int(sender),
            to=int(to),
            payload=payload,
            nbytes=int(nbytes),
            due=int(step) + 1 + self.delay_steps,
            remaining=int(nbytes),
        )
        self._seq += 1
        self._pipes.setdefault(pair, deque()).append(msg)
        self.counters.queued += 1
        return QUEUED

    def deliver(self, step: int) -> dict[int, list[tuple[Any, int]]]:
        """The messages delivered into step ``step``'s input: recipient -> list of
        ``(payload, nbytes)`` sorted by (sender, submit order). Steps skipped since the last
        call are transmitted too (their messages arrive now)."""
        if self._last_delivered is not None and step <= self._last_delivered:
            raise ValueError(f"deliver({step}) after deliver({self._last_delivered})")
        first = step if self._last_delivered is None else self._last_delivered + 1
        self._last_delivered = step
        out: list[_Pending] = []
        for t in range(first, step + 1):
            out.extend(self._transmit(t))
        c = self.counters
        result: dict[int, list[tuple[Any, int]]] = {}
        for m in sorted(out, key=lambda m: (m.to, m.sender, m.seq)):
            result.setdefault(m.to, []).append((m.payload, m.nbytes))
            pair = (min(m.sender, m.to), max(m.sender, m.to))
            c.delivered += 1
            c.bytes_delivered += m.nbytes
            c.bytes_per_link[pair] = c.bytes_per_link.get(pair, 0) + m.nbytes
            c.messages_per_link[pair] = c.messages_per_link.get(pair, 0) + 1
        return result

    def _transmit(self, t: int) -> list[_Pending]:
        """One step of every pipe: the messages whose last byte goes through at step t."""
        done: list[_Pending] = []
        for pair in sorted(self._pipes):
            pipe = self._pipes[pair]
            if self.byte_budget is None:
                # Unlimited: everything due goes; not-yet-due messages stay in order.
                keep = deque(m for m in pipe if m.due > t)
                done.extend(m for m in pipe if m.due <= t)
                self._pipes[pair] = keep
                continue
            budget = self.byte_budget
            # FIFO: the head blocks the messages behind it (they were submitted later).
            while pipe and pipe[0].due <= t and budget > 0:
                head = pipe[0]
                sent = min(budget, head.remaining)
                head.remaining -= sent
                budget -= sent
                if head.remaining == 0:
                    done.append(pipe.popleft())
            # A zero-byte message costs nothing; let those at the head through.
            while pipe and pipe[0].due <= t and pipe[0].remaining == 0:
                done.append(pipe.popleft())
        for pair in [p for p, q in self._pipes.items() if not q]:
            del self._pipes[pair]
        return done
