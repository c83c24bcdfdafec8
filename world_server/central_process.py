"""The world's centralized reference, in this process or in a child process.

The reference (:class:`~world_server.scoring.CentralizedReference`: every robot's raw
measurements with true ids, solved in batch at every checkpoint) is scoring only. Brought
up to date every ``run.centralized_every`` steps, one checkpoint of paper_50 takes seconds
(from 1 s at step 50 to about 10 s at step 399). gtsam holds the GIL, so in the world's
loop such a solve would stall the agents: they finish the one step the pipelined loop
gives them ahead and wait.
:class:`ProcessCentral` runs the reference in a child process; the Recorder writes a
checkpoint's rows once its RMSE arrives. :class:`InlineCentral` (memory mode, where
nothing overlaps anyway) computes it at once. Both run the same code on the same inputs in
the same order, so they give identical numbers. Where the reference itself fails (gtsam
raises), inline ends the run; in a child it costs only the reference (NaN, and a warning
with the error).

The child is the world's own (``multiprocessing``, spawn): one pipe carries the world's
per-step truth and sensing to it, another RMSEs and landmarks back, never a mesh message.
Two things keep it off the agents' critical path. The world never waits to hand it a step:
a sender thread writes to the pipe and holds what the child has not read, so a child busy
with a checkpoint (seconds) does not block the world when the pipe is full (a Linux pipe
buffers 64 KB, four steps of paper_50 at 16 KB each), which would hold every
agent waiting for its next input. And the child runs at the lowest CPU priority
(``CHILD_NICE``): its work can wait, and takes the cores when the lockstep loop leaves one
idle (a pool done with its robots while the other finishes, the world gating). The
measurements are in docs/decisions.md, "The centralized reference in a niced child
process".
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import os
import queue
import threading
import time
from collections.abc import Sequence

import numpy as np

from common import gc_policy
from world_server.scoring import CentralizedReference, landmark_rmse

log = logging.getLogger("ddfsim.world")

# (robot, odometry or None, measurements (m, 2), truth ids (m,)) of one robot's step.
Entry = tuple[int, object, np.ndarray, np.ndarray]


class InlineCentral:
    """The reference in this process: a requested checkpoint is computed at once.

    ``starts`` (robots, 3) true start poses (world frame), prior sigmas (m, rad),
    ``robust_kernel``, ``known_start``: as :class:`CentralizedReference`. ``truth`` (n, 2)
    m: true landmarks, to score against (``fit``: after a rigid fit). ``sigmas``:
    (bearing rad, range m) of every measurement, and optionally the range std's growth per
    m of range (``sensing.sigma_range_per_m``).
    """

    def __init__(self, starts, prior_sigma_xy: float, prior_sigma_theta: float,
                 robust_kernel: float | None, known_start: bool, truth: np.ndarray, fit: bool,
                 sigmas: tuple) -> None:
        self.ref = CentralizedReference(starts, prior_sigma_xy, prior_sigma_theta,
                                        robust_kernel=robust_kernel, known_start=known_start)
        self.truth = np.asarray(truth, float)
        self.fit = fit
        self.sigmas = sigmas
        self._ready: dict[int, float] = {}

    def add_step(self, step: int, entries: Sequence[Entry]) -> None:
        """Fold one step of every robot in (its odometry and measurements)."""
        for robot, odometry, z, ids in entries:
            self.ref.add(robot, step, odometry, z, ids, *self.sigmas)

    def request(self, step: int) -> None:
        """Solve the reference after ``step`` (its checkpoint) and score it."""
        self.ref.checkpoint()
        self._ready[step] = landmark_rmse(self.ref.landmarks(), self.truth, fit=self.fit)

    def take(self, step: int, wait: bool = False) -> float | None:
        """The landmark RMSE (m) of the checkpoint at ``step``, or None if not ready."""
        return self._ready.pop(step, None)

    def solve(self) -> dict[int, np.ndarray]:
        """The final batch solve: truth id -> [x, y] (world frame) of every landmark seen."""
        return self.ref.landmarks(self.ref.solve())

    def close(self, drain: bool = True) -> None:
        pass


# The child's niceness (0 normal, 19 lowest): scoring only, it yields the CPU to the agents
# and the world and runs in the time the lockstep loop leaves idle (module docstring).
CHILD_NICE = 19


def _serve(requests, replies, args: tuple, nice: int = CHILD_NICE) -> None:
    """The child's loop: the messages of :class:`ProcessCentral` from ``requests``, in
    order, answers on ``replies``. An error in the reference is sent back (the world says so
    and goes on without it)."""
    try:
        os.nice(nice)
    except (AttributeError, OSError):  # no nice on this platform: normal priority
        pass
    gc_policy.tune()  # a spawned child does not run the command line's main
    central = InlineCentral(*args)
    while True:
        try:
            msg = requests.recv()
        except (EOFError, KeyboardInterrupt):
            return  # the world is gone (or interrupted with it: it cleans up)
        kind = msg[0]
        try:
            if kind == "add":
                central.add_step(msg[1], msg[2])
            elif kind == "update":
                central.request(msg[1])
                replies.send(("rmse", msg[1], central.take(msg[1])))
            elif kind == "solve":
                replies.send(("landmarks", -1, central.solve()))
            else:
                return
        except Exception as exc:  # noqa: BLE001 - reported to the world, which goes on
            replies.send(("error", -1, f"{type(exc).__name__}: {exc}"))
            return


class ProcessCentral:
    """:class:`InlineCentral` in a child process (same arguments).

    Requests are answered in order; :meth:`take` returns what has arrived. If the child
    dies, fails (its error is in the warning) or stays silent for ``WAIT_S`` while waited
    for, the reference is lost, not the run: every RMSE still to come is NaN and the final
    landmarks are empty (a warning says why). Sends never block the caller: a thread writes
    them to the pipe in order, holding what the child has not read yet (at most the run's
    truth and sensing, 16 KB a step at paper_50). ``nice``: the child's niceness
    (``CHILD_NICE``).
    """

    # s; how long finish waits for a checkpoint or the final solve before giving up on it.
    # Paper scale: a checkpoint takes seconds, the final solve of 20,000 poses ~20 s.
    WAIT_S = 3600.0

    def __init__(self, *args, nice: int = CHILD_NICE) -> None:
        ctx = mp.get_context("spawn")  # the world runs Zenoh threads: never fork it
        child_in, self._out = ctx.Pipe(duplex=False)  # world -> child
        self._conn, child_out = ctx.Pipe(duplex=False)  # child -> world
        self._proc = ctx.Process(target=_serve, args=(child_in, child_out, args, nice),
                                 name="ddfsim-central", daemon=True)
        self._proc.start()
        child_in.close()
        child_out.close()
        self._ready: dict[int, float] = {}
        self._landmarks: dict[int, np.ndarray] | None = None
        self._failed: str | None = None
        self._closing = False
        # The sender thread's queue; None ends it. A write that found the child gone sets
        # _broken (the receiving side then reads why: its error reply, or the pipe's end).
        self._outbox: queue.SimpleQueue[tuple | None] = queue.SimpleQueue()
        self._broken = False
        self._sender = threading.Thread(target=self._send_loop, name="ddfsim-central-send",
                                        daemon=True)
        self._sender.start()

    def _fail(self, why: str) -> None:
        if self._failed is None:
            self._failed = why
            if not self._closing:  # a child ended by close is no news
                log.warning("centralized reference lost (%s): its RMSEs are NaN from here",
                            why)

    def _send(self, msg: tuple) -> None:
        if self._failed is None:
            self._outbox.put(msg)

    def _send_loop(self) -> None:
        """The sender thread: the queued messages to the child, in order, until None. After
        a failed write it sends nothing more (the child would miss a step)."""
        while (msg := self._outbox.get()) is not None:
            if self._broken or self._failed is not None:
                continue  # lost: drain the queue
            try:
                self._out.send(msg)
            except OSError:  # EPIPE and the like: the child has gone
                self._broken = True
            except Exception as exc:  # noqa: BLE001 - e.g. an entry that cannot be pickled
                self._broken = True
                self._fail(f"sending to the child: {type(exc).__name__}: {exc}")

    def _receive(self, timeout: float) -> bool:
        """Take one reply within ``timeout`` s; False when none came (or the child died)."""
        if self._failed is not None:
            return False
        try:
            if not self._conn.poll(timeout):
                if not self._proc.is_alive():
                    self._fail(f"child exited with code {self._proc.exitcode}")
                return False
            kind, step, value = self._conn.recv()
        except (EOFError, OSError) as exc:
            self._fail(f"pipe: {exc!r}")
            return False
        if kind == "rmse":
            self._ready[step] = value
        elif kind == "landmarks":
            self._landmarks = value
        else:
            self._fail(f"error in the child: {value}")
            return False
        return True

    def _wait(self, done) -> None:
        """Receive until ``done()`` or ``WAIT_S`` seconds; a silent child counts as lost."""
        deadline = time.monotonic() + self.WAIT_S  # a bound on waiting, not logic
        while not done() and self._failed is None:
            if time.monotonic() > deadline:
                self._fail(f"no answer within {self.WAIT_S:.0f} s")
                return
            if not self._sender.is_alive():
                self._fail("the sender thread ended")  # nothing more reaches the child
                return
            self._receive(1.0)

    def add_step(self, step: int, entries: Sequence[Entry]) -> None:
        self._send(("add", step, list(entries)))

    def request(self, step: int) -> None:
        self._send(("update", step))

    def take(self, step: int, wait: bool = False) -> float | None:
        while step not in self._ready and self._receive(0.0):
            pass
        if wait:
            self._wait(lambda: step in self._ready)
        if step not in self._ready and (self._failed is not None or wait):
            return math.nan
        return self._ready.pop(step, None)

    def solve(self) -> dict[int, np.ndarray]:
        self._send(("solve",))
        self._wait(lambda: self._landmarks is not None)
        return self._landmarks if self._landmarks is not None else {}

    # s; how long close waits for the child to take what is queued and stop.
    CLOSE_S = 5.0

    def close(self, drain: bool = True) -> None:
        """Stop the child (idempotent): it takes what is queued, then "stop"; one that does
        not within ``CLOSE_S`` (hung, stopped, busy) is killed (SIGKILL: SIGTERM would wait
        for a stopped child to be continued), which also frees a write blocked on it.
        ``drain`` False (an aborted run, which reads no more answers): killed at once."""
        if self._conn.closed:
            return
        self._closing = True
        if drain:
            self._send(("stop",))
            self._outbox.put(None)
            deadline = time.monotonic() + self.CLOSE_S
            self._sender.join(max(0.0, deadline - time.monotonic()))
            self._proc.join(max(0.0, deadline - time.monotonic()))
        else:
            self._outbox.put(None)
            if self._proc.is_alive():
                # Not waited for, here nor by multiprocessing at interpreter exit: a child
                # holding a run's reference takes about 0.6 s to die (its memory freed at
                # niceness 19), which would hold up the exit of a world that failed.
                self._proc.kill()
                mp.process._children.discard(self._proc)
                self._conn.close()
                return
        if self._proc.is_alive():
            self._proc.kill()
            self._proc.join(self.CLOSE_S)
        self._sender.join(self.CLOSE_S)  # the child gone, a blocked write fails at once
        if not self._sender.is_alive():
            self._out.close()  # never under a write still in progress
        self._conn.close()
