"""The world server's tick loop over a Bus (DESIGN.md, "One step").

Step k: advance the world; send every live robot its StepInput (odometry, measurements,
contacts, the messages delivered to it); wait for every live robot's Outgoing and
StepReport of step k (the barrier); gate each outgoing map message through the link model,
counting its serialized bytes; score; then step k+1. Because agents see the world only
through StepInput and the world advances only on the barrier, a seed fixes every estimate
whatever the Bus or process layout.

An adapter over the pure world: it takes a Bus, never opens one itself.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from common import keys
from common.config import Config
from common.messages import (
    MessageError,
    Outgoing,
    StepReport,
    decode,
    encode,
)
from common.rng import generator
from world_server.comms import MessageQueue
from world_server.recorder import Recorder
from world_server.world import World

log = logging.getLogger("ddfsim.world")


@dataclass
class ServerOptions:
    """How the tick loop waits; none of this changes an estimate."""

    report_timeout_s: float = 30.0  # s; a live agent silent this long is marked dead
    join_timeout_s: float = 60.0  # s; to wait for every agent's liveliness token
    wait_for_tokens: bool = True  # False in memory mode, where no agent declares one
    pump: Callable[[], None] | None = None  # memory mode: step the in-process agents
    on_step: Callable[[int], None] | None = None  # progress callback


@dataclass
class Counters:
    messages_delivered: int = 0
    bytes_delivered: int = 0
    messages_dropped: int = 0
    messages_rejected: int = 0
    messages_no_link: int = 0
    reject_reasons: list[str] = field(default_factory=list)


class WorldServer:
    """Runs one experiment's ``world`` over ``bus`` and records it with ``recorder``."""

    def __init__(
        self,
        cfg: Config,
        bus,
        run_id: str,
        world: World,
        recorder: Recorder,
        options: ServerOptions | None = None,
    ) -> None:
        self.cfg = cfg
        self.bus = bus
        self.run_id = run_id
        self.recorder = recorder
        self.opt = options or ServerOptions()
        self.world = world
        self.queue = MessageQueue(cfg.comms, generator(cfg.run.seed, "comms"))
        self.robots = list(range(cfg.robots.count))
        self.live: set[int] = set(self.robots)
        self.dead_since: dict[int, int] = {}
        self.counters = Counters()
        self._reports = bus.subscribe(keys.report_wildcard(run_id))
        self._outs = bus.subscribe(keys.out_wildcard(run_id))
        self._alive = bus.liveliness(keys.alive_wildcard(run_id))
        self._alive_ids: set[int] = set()
        self._pending_reports: dict[tuple[int, int], StepReport] = {}
        self._pending_outs: dict[tuple[int, int], Outgoing] = {}

    # --- bus plumbing --------------------------------------------------------------

    def _reject(self, key: str, why: str) -> None:
        self.counters.messages_rejected += 1
        if len(self.counters.reject_reasons) < 1000:
            self.counters.reject_reasons.append(f"{key}: {why}")
        log.warning("rejected message on %s: %s", key, why)

    def _drain_alive(self) -> None:
        for key, alive in self._alive.drain():
            rid = keys.robot_of(key)
            if rid is None:
                continue
            if alive:
                self._alive_ids.add(rid)
            else:
                self._alive_ids.discard(rid)

    def _drain_agents(self) -> None:
        cap = self.cfg.comms.max_message_bytes
        for sub, kind, store in (
            (self._outs, Outgoing, self._pending_outs),
            (self._reports, StepReport, self._pending_reports),
        ):
            for key, payload in sub.drain():
                rid = keys.robot_of(key)
                if rid is None or rid not in self.live:
                    self._reject(key, "not a live robot's key")
                    continue
                try:
                    msg = decode(payload, kind, robot=rid, max_bytes=cap)
                except MessageError as exc:
                    self._reject(key, str(exc))
                    continue
                if (rid, msg.step) in store:
                    self._reject(key, f"duplicate {kind.__name__} for step {msg.step}")
                    continue
                store[(rid, msg.step)] = msg

    def wait_for_agents(self) -> None:
        """Block until every robot's liveliness token is seen (process modes)."""
        if not self.opt.wait_for_tokens:
            return
        deadline = time.monotonic() + self.opt.join_timeout_s
        while True:
            self._drain_alive()
            missing = set(self.robots) - self._alive_ids
            if not missing:
                return
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"agents {sorted(missing)} did not join within {self.opt.join_timeout_s} s"
                )
            self._alive.wait(0.05)

    def _barrier(self, step: int) -> None:
        """Wait for Outgoing + StepReport of ``step`` from every live robot."""
        deadline = time.monotonic() + self.opt.report_timeout_s
        while True:
            self._drain_agents()
            if self.opt.wait_for_tokens:
                self._drain_alive()
                for rid in sorted(self.live - self._alive_ids):
                    self._mark_dead(rid, step, "liveliness token gone")
            waiting = [
                r
                for r in sorted(self.live)
                if (r, step) not in self._pending_reports or (r, step) not in self._pending_outs
            ]
            if not waiting:
                return
            if time.monotonic() > deadline:
                for rid in waiting:
                    self._mark_dead(rid, step, f"no report within {self.opt.report_timeout_s} s")
                return
            self._reports.wait(0.02)

    def _mark_dead(self, rid: int, step: int, why: str) -> None:
        if rid in self.live:
            self.live.discard(rid)
            self.dead_since[rid] = step
            log.warning("robot %d dead from step %d: %s", rid, step, why)

    # --- the tick loop -------------------------------------------------------------

    def run(self) -> dict:
        """Run every step, write the outputs, return the summary."""
        cfg = self.cfg
        known_assoc = cfg.association.mode == "known"
        t0 = time.perf_counter()
        self.wait_for_agents()
        wall_start = time.perf_counter()
        for _ in range(cfg.run.steps):
            ws = self.world.step()
            k = ws.step
            delivered = self.queue.deliver(k)
            inbound: dict[int, tuple[int, int]] = {}
            for rid in sorted(self.live):
                msgs = delivered.get(rid, [])
                si = self.world.step_input(
                    ws,
                    rid,
                    [m for m, _ in msgs],
                    known_association=known_assoc,
                    known_start=cfg.agent.known_start,
                )
                inbound[rid] = (sum(n for _, n in msgs), len(msgs))
                self.bus.publish(keys.in_key(self.run_id, rid), encode(si))
            for rid, msgs in delivered.items():
                if rid not in self.live:
                    self.counters.messages_dropped += len(msgs)
            if self.opt.pump is not None:
                self.opt.pump()
            self._barrier(k)
            links = {(int(a), int(b)) for a, b in ws.links}
            reports: dict[int, StepReport] = {}
            for rid in sorted(self.live):
                reports[rid] = self._pending_reports.pop((rid, k))
                out = self._pending_outs.pop((rid, k))
                for mm in out.messages:
                    if mm.to not in self.live:
                        self.counters.messages_no_link += 1
                        continue
                    # Bytes on the wire: the serialized map message, as a relay would send it.
                    status = self.queue.submit(k, rid, mm.to, mm, len(encode(mm)), links)
                    if status == "dropped":
                        self.counters.messages_dropped += 1
                    elif status == "no_link":
                        self.counters.messages_no_link += 1
            for key in [key for key in self._pending_reports if key[1] <= k]:
                del self._pending_reports[key]
            for key in [key for key in self._pending_outs if key[1] <= k]:
                del self._pending_outs[key]
            for rid, (nbytes, nmsgs) in inbound.items():
                if rid in reports:
                    self.counters.bytes_delivered += nbytes
                    self.counters.messages_delivered += nmsgs
            self.recorder.record_step(ws, reports, inbound, self.live)
            if self.opt.on_step is not None:
                self.opt.on_step(k)
        wall = time.perf_counter() - wall_start
        return self.recorder.finish(
            counters=self.counters,
            dead_since=self.dead_since,
            wall_s=wall,
            setup_s=wall_start - t0,
        )

    def stop_agents(self) -> None:
        """Tell every agent process the run is over."""
        from common.messages import SCHEMA_VERSION, Control

        self.bus.publish(
            keys.control_key(self.run_id),
            encode(Control(v=SCHEMA_VERSION, command="stop", run=self.run_id)),
        )


def summary_table(summary: dict) -> str:
    """A short human-readable table of a run's summary."""
    rm = summary["landmark_rmse_m"]
    rows = [
        ("mode", summary.get("mode", "")),
        ("robots x steps", f"{summary['robots']} x {summary['steps']}"),
        ("wall time", f"{summary['wall_s']:.1f} s"),
        ("landmark RMSE local", f"{rm['local']:.3f} m"),
        ("landmark RMSE neighborhood", f"{rm['neighborhood']:.3f} m"),
        ("landmark RMSE centralized", f"{rm['centralized']:.3f} m"),
        ("NEES neighborhood", f"{summary['nees_neighborhood']:.2f} (2.0 = consistent)"),
        (
            "correspondences P / R",
            f"{summary['correspondences']['precision']:.3f} / "
            f"{summary['correspondences']['recall']:.3f}",
        ),
        ("bytes delivered", f"{summary['bytes_delivered']:,}"),
        ("messages dropped / rejected",
         f"{summary['messages_dropped']} / {summary['messages_rejected']}"),
        ("dead robots", ", ".join(map(str, summary["dead_robots"])) or "none"),
    ]
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a.ljust(w)}  {b}" for a, b in rows)


def _nan_to_none(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)
