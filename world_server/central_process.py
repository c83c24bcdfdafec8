"""The world's centralized reference, in this process or in a child process.

The reference (:class:`~world_server.scoring.CentralizedReference`: every robot's raw
measurements with true ids, solved in batch at every checkpoint) is scoring only. Brought
up to date every ``run.centralized_every`` steps, one checkpoint of paper_50 takes seconds
(from 1 s at step 50 to about 10 s at step 399). gtsam holds the GIL, so in the world's
loop such a solve stalled the agents: they finish the one step the pipelined loop gives
them ahead and wait.
:class:`ProcessCentral` runs the reference in a child process instead; the Recorder
writes a checkpoint's rows once its RMSE arrives. :class:`InlineCentral` (memory mode,
where nothing overlaps anyway) computes it at once. Both run the same code on the same
inputs in the same order, so they give identical numbers. Where the reference itself fails
(gtsam raises), inline ends the run, as it always did; in a child it costs only the
reference (NaN, and a warning with the error).

The child is the world's own (``multiprocessing``, spawn): its pipe carries the world's
per-step truth and sensing to it, and RMSEs and landmarks back, never a mesh message.
"""

from __future__ import annotations

import logging
import math
import multiprocessing as mp
import time
from collections.abc import Sequence

import numpy as np

from world_server.scoring import CentralizedReference, landmark_rmse

log = logging.getLogger("ddfsim.world")

# (robot, odometry or None, measurements (m, 2), truth ids (m,)) of one robot's step.
Entry = tuple[int, object, np.ndarray, np.ndarray]


class InlineCentral:
    """The reference in this process: a requested checkpoint is computed at once.

    ``starts`` (robots, 3) true start poses (world frame), prior sigmas (m, rad),
    ``robust_kernel``, ``known_start``: as :class:`CentralizedReference`. ``truth`` (n, 2)
    m: true landmarks, to score against (``fit``: after a rigid fit). ``sigmas``:
    (bearing rad, range m) of every measurement.
    """

    def __init__(self, starts, prior_sigma_xy: float, prior_sigma_theta: float,
                 robust_kernel: float | None, known_start: bool, truth: np.ndarray, fit: bool,
                 sigmas: tuple[float, float]) -> None:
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

    def close(self) -> None:
        pass


def _serve(conn, args: tuple) -> None:
    """The child's loop: the messages of :class:`ProcessCentral`, in order. An error in
    the reference is sent back (the world says so and goes on without it)."""
    central = InlineCentral(*args)
    while True:
        try:
            msg = conn.recv()
        except (EOFError, KeyboardInterrupt):
            return  # the world is gone (or interrupted with it: it cleans up)
        kind = msg[0]
        try:
            if kind == "add":
                central.add_step(msg[1], msg[2])
            elif kind == "update":
                central.request(msg[1])
                conn.send(("rmse", msg[1], central.take(msg[1])))
            elif kind == "solve":
                conn.send(("landmarks", -1, central.solve()))
            else:
                return
        except Exception as exc:  # noqa: BLE001 - reported to the world, which goes on
            conn.send(("error", -1, f"{type(exc).__name__}: {exc}"))
            return


class ProcessCentral:
    """:class:`InlineCentral` in a child process (same arguments).

    Requests are answered in order; :meth:`take` returns what has arrived. If the child
    dies, fails (its error is in the warning) or stays silent for ``WAIT_S`` while waited
    for, the reference is lost, not the run: every RMSE still to come is NaN and the final
    landmarks are empty (a warning says why). A full pipe blocks a send: the world then
    waits for the child, as it did with the reference in its own loop.
    """

    # s; how long finish waits for a checkpoint or the final solve before giving up on it.
    # Paper scale: a checkpoint takes seconds, the final solve of 20,000 poses ~20 s.
    WAIT_S = 3600.0

    def __init__(self, *args) -> None:
        ctx = mp.get_context("spawn")  # the world runs Zenoh threads: never fork it
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_serve, args=(child, args), name="ddfsim-central",
                                 daemon=True)
        self._proc.start()
        child.close()
        self._ready: dict[int, float] = {}
        self._landmarks: dict[int, np.ndarray] | None = None
        self._failed: str | None = None

    def _fail(self, why: str) -> None:
        if self._failed is None:
            self._failed = why
            log.warning("centralized reference lost (%s): its RMSEs are NaN from here", why)

    def _send(self, msg: tuple) -> None:
        if self._failed is not None:
            return
        try:
            self._conn.send(msg)
        except (BrokenPipeError, OSError) as exc:
            self._fail(f"pipe: {exc}")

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

    def close(self) -> None:
        """Stop the child (idempotent)."""
        if self._conn.closed:
            return
        if self._proc.is_alive():
            self._send(("stop",))
            self._proc.join(5.0)
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(5.0)
        self._conn.close()
