"""Agents on a Bus: one robot (a node) or many stepped sequentially in one process (a pool).

The paper ran 50 robots by stepping every mapper in series in one process; a pool does the
same, over the same protocol as one agent per process. Inputs are drained at step
boundaries and handled in (step, robot) order, never on a transport callback thread.
A message that fails decoding is dropped, logged and counted; the pool goes on.
"""

from __future__ import annotations

import logging
import time

from common import keys
from common.config import Config
from common.messages import (
    Control,
    MessageError,
    StepInput,
    decode,
    encode,
)
from robot_agent.agent import Agent

log = logging.getLogger("ddfsim.agent")


class AgentPool:
    """Agents for ``robot_ids`` of run ``run_id`` on ``bus``.

    ``debug``: log every input, output and timing of each agent at INFO.
    """

    def __init__(
        self,
        cfg: Config,
        robot_ids: list[int],
        bus,
        run_id: str,
        declare_tokens: bool = True,
        debug: bool = False,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.run_id = run_id
        self.debug = debug
        self.agents = {rid: Agent(rid, cfg) for rid in sorted(robot_ids)}
        self._subs = {rid: bus.subscribe(keys.in_key(run_id, rid)) for rid in self.agents}
        self._control = bus.subscribe(keys.control_key(run_id))
        self._tokens = (
            [bus.declare_token(keys.alive_key(run_id, rid)) for rid in self.agents]
            if declare_tokens
            else []
        )
        self.rejected = 0
        self.stopped = False
        self.last_step = {rid: -1 for rid in self.agents}

    def poll(self) -> int:
        """Handle every input received so far; returns how many steps were run."""
        inputs: list[StepInput] = []
        cap = self.cfg.comms.max_message_bytes
        for rid, sub in self._subs.items():
            for key, payload in sub.drain():
                try:
                    si = decode(payload, StepInput, robot=rid, max_bytes=cap)
                except MessageError as exc:
                    self.rejected += 1
                    log.warning("robot %d: rejected input on %s: %s", rid, key, exc)
                    continue
                if si.step <= self.last_step[rid]:
                    self.rejected += 1
                    log.warning("robot %d: stale input for step %d", rid, si.step)
                    continue
                inputs.append(si)
        inputs.sort(key=lambda s: (s.step, s.robot))
        for si in inputs:
            self._step(si)
        for _key, payload in self._control.drain():
            try:
                ctl = decode(payload, Control)
            except MessageError as exc:
                self.rejected += 1
                log.warning("rejected control message: %s", exc)
                continue
            if ctl.command == "stop" and ctl.run == self.run_id:
                self.stopped = True
        return len(inputs)

    def _step(self, si: StepInput) -> None:
        agent = self.agents[si.robot]
        t0 = time.perf_counter()
        out, report = agent.step(si)
        self.last_step[si.robot] = si.step
        # Outgoing first, then the report the world's barrier waits on.
        self.bus.publish(keys.out_key(self.run_id, si.robot), encode(out))
        self.bus.publish(keys.report_key(self.run_id, si.robot), encode(report))
        if self.debug:
            m = report.metrics
            log.info(
                "robot %d step %d: %d measurements, %d delivered maps, contacts %s -> "
                "%d messages out; local %d landmarks, neighborhood %d robots / %d landmarks / "
                "%d correspondences; local %.1f ms, neighborhood %.1f ms, total %.1f ms",
                si.robot, si.step, si.measurements.shape[0], len(si.delivered), si.contacts,
                len(out.messages), m.local_landmarks, m.neighborhood_robots,
                m.neighborhood_landmarks, m.correspondences, 1e3 * m.local_time_s,
                1e3 * m.neighborhood_time_s, 1e3 * (time.perf_counter() - t0),
            )

    def serve(self, idle_timeout_s: float | None = None) -> None:
        """Step agents as inputs arrive until the world says stop (or an idle timeout)."""
        last = time.monotonic()
        subs = list(self._subs.values())
        while not self.stopped:
            if self.poll():
                last = time.monotonic()
                continue
            if idle_timeout_s is not None and time.monotonic() - last > idle_timeout_s:
                log.warning("no input for %.0f s: stopping", idle_timeout_s)
                return
            # Wait on any of our subscriptions; the control key is polled each round.
            subs[0].wait(0.02) if len(subs) == 1 else time.sleep(0.002)

    def close(self) -> None:
        for tok in self._tokens:
            tok.undeclare()
        self._tokens = []
