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

import msgspec
import numpy as np
import yaml

from common import config as cfgmod
from common import keys
from common.config import Config
from common.faults import Fault, partition_of, same_side
from common.messages import (
    SCHEMA_VERSION,
    Control,
    MessageError,
    Outgoing,
    StepReport,
    decode,
    encode,
    payload_digest,
)
from common.rng import generator
from world_server.comms import MessageQueue
from world_server.missed_motion import missed_odometry
from world_server.recorder import Recorder
from world_server.world import World

log = logging.getLogger("ddfsim.world")


@dataclass
class ServerOptions:
    """How the tick loop waits; none of this changes an estimate."""

    report_timeout_s: float = 30.0  # s; a live agent silent this long is marked dead
    join_timeout_s: float = 60.0  # s; to wait for every agent's liveliness token
    # s; a lost router may come back this long after it went (``ddfsim run`` restarts it),
    # and after it is back the robots' tokens this long after that.
    router_wait_s: float = 15.0
    wait_for_tokens: bool = True  # False in memory mode, where no agent declares one
    pump: Callable[[], None] | None = None  # memory mode: step the in-process agents
    on_step: Callable[[int], None] | None = None  # progress callback
    # Who applies the config's faults (common/faults.py): "none" = the world emulates the
    # robot faults and skips router restarts (memory mode, a world run by hand); "router" =
    # ``on_fault`` restarts the router, robot faults emulated (pool mode); "all" =
    # ``on_fault`` also kills, restarts, stops and continues the agent processes.
    fault_actions: str = "none"
    on_fault: Callable[[Fault], None] | None = None  # announce a fault to its applier


@dataclass
class Counters:
    messages_delivered: int = 0
    bytes_delivered: int = 0
    messages_dropped: int = 0
    messages_rejected: int = 0
    messages_no_link: int = 0
    reject_reasons: list[str] = field(default_factory=list)


# s; a robot's token gone this long while the router stayed the same is the robot's death,
# not an outage (zenoh may report the tokens' end a moment before the router's).
TOKEN_GRACE_S = 0.25
# s; after a router outage, how often a step's input is sent again to a robot that has
# not answered it (the first copy, or the answer, may have been lost with the router).
RESEND_S = 0.5


class RouterLostError(RuntimeError):
    """The world's session lost its router and it did not come back within
    ``ServerOptions.router_wait_s``: robots whose tokens went with it are not dead, the
    mesh is. The run stops here."""


class AllRobotsDeadError(RuntimeError):
    """Every robot of the run is dead: the world stops (stepping on would measure nothing and
    report it as a run). Its message says since when and which robot went last."""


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
        # Agents in other processes watch it: its end without a stop is the world's death.
        self._token = bus.declare_token(keys.world_key(run_id)) if self.opt.wait_for_tokens \
            else None
        self._alive_ids: set[int] = set()
        self._lost_token_at: dict[int, float] = {}  # robot -> monotonic s its token ended
        self._routers = bus.router_ids()
        # Per robot: the step and encoded bytes of the last input sent (to send it again
        # after a router outage) and the digests of the messages kept for a step (an
        # identical copy is a retransmission, not a duplicate).
        self._inputs: dict[int, tuple[int, bytes]] = {}
        self._digests: dict[tuple[str, int, int], bytes] = {}
        self.router_outages: list[dict] = []
        # Re-admission of robots that died and came back (their token returned): the last
        # step gated from each robot, the odometry of the steps a dead one missed, and
        # each rejoin (for the summary).
        self._gated: dict[int, int] = {}
        self._missed: dict[int, list] = {}
        self._odometry_sent: dict[int, object] = {}
        self.rejoined: dict[int, list[dict]] = {}
        self._returned: set[int] = set()  # dead robots whose token came back since
        self._last_outage_at: float | None = None  # monotonic s a router outage was seen
        self.faults = cfgmod.fault_schedule(cfg)
        self.faults_applied: list[dict] = []
        self._fault_down: dict[int, str] = {}  # robot -> kill | stop, until it is back
        self._side: dict[int, int] | None = None  # robot -> group under a partition
        self._resend_next_barrier = False
        self._pending_reports: dict[tuple[int, int], StepReport] = {}
        self._pending_outs: dict[tuple[int, int], Outgoing] = {}
        # Last cumulative Metrics.rejected of each robot: what its agent process dropped.
        self.agent_rejected: dict[int, int] = {}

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
                lost = self._lost_token_at.pop(rid, None)
                # A dead robot's token that went and came back is a fresh session (a
                # restarted or continued process): it may be re-admitted. Not when a router
                # outage took it (every token goes and returns with the router, a dead
                # robot's whose process still runs too).
                if rid in self.dead_since and lost is not None and (
                        self._last_outage_at is None
                        or self._last_outage_at < lost - TOKEN_GRACE_S):
                    self._returned.add(rid)
            else:
                self._alive_ids.discard(rid)
                self._lost_token_at.setdefault(rid, time.monotonic())

    def _drain_agents(self, step: int | None = None) -> None:
        """Decode what the agents sent; with ``step``, only messages of that step are kept
        (an early or late one is rejected and counted, never stored)."""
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
                tag = (kind.__name__, rid, msg.step)
                dig = payload_digest(payload)
                if self._digests.get(tag) == dig:
                    # The agent answered an input sent again after a router outage: the
                    # same bytes as kept (or gated, a step ago), nothing new.
                    continue
                if step is not None and msg.step != step:
                    self._reject(key, f"{kind.__name__} for step {msg.step} while at {step}")
                    continue
                if (rid, msg.step) in store:
                    self._reject(key, f"duplicate {kind.__name__} for step {msg.step}")
                    continue
                store[(rid, msg.step)] = msg
                self._digests[tag] = dig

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
        """Wait for Outgoing + StepReport of ``step`` from every live robot.

        A robot still missing one is marked dead from ``step`` on when its liveliness
        token is gone (process modes) or when ``report_timeout_s`` has passed. Tokens are
        drained before messages: an agent's last messages reach us before its token's
        removal does (same router, same link), so a robot that did complete ``step`` just
        before dying keeps that step and is marked dead from the next one.
        """
        deadline = time.monotonic() + self.opt.report_timeout_s
        recovering_until = None  # after an outage: the robots' tokens may still return
        resend_at = None
        if self._resend_next_barrier:
            # Robots just brought back by a fault may reconnect (a continued process whose
            # session the router dropped): handled like the end of a router outage.
            self._resend_next_barrier = False
            recovering_until = time.monotonic() + self.opt.router_wait_s
            deadline = max(deadline, recovering_until + self.opt.report_timeout_s)
            resend_at = time.monotonic() + RESEND_S
        while True:
            if self.opt.wait_for_tokens and self.bus.router_ids() != self._routers:
                # The router went (and maybe came back under a new id): no robot is dead
                # for that. Wait for it, then give every robot the outage's wait to come
                # back and answer this step, its input sent again until it does.
                self._wait_for_router(step)
                now = time.monotonic()
                recovering_until = now + self.opt.router_wait_s
                deadline = max(deadline, recovering_until + self.opt.report_timeout_s)
                resend_at = now
            if self.opt.wait_for_tokens:
                self._drain_alive()
            self._drain_agents(step)
            waiting = [
                r
                for r in sorted(self.live)
                if (r, step) not in self._pending_reports or (r, step) not in self._pending_outs
            ]
            now = time.monotonic()
            if self.opt.wait_for_tokens:
                gone = [r for r in waiting if r not in self._alive_ids
                        and now - self._lost_token_at.get(r, now) >= TOKEN_GRACE_S]
                if gone and (recovering_until is None or now > recovering_until) \
                        and self.bus.router_ids() == self._routers:
                    for rid in gone:
                        self._mark_dead(rid, step, "liveliness token gone")
                waiting = [r for r in waiting if r in self.live]
            if not waiting:
                return
            if resend_at is not None and now >= resend_at:
                for rid in waiting:
                    sent = self._inputs.get(rid)
                    if rid in self._alive_ids and sent is not None and sent[0] == step:
                        self.bus.publish(keys.in_key(self.run_id, rid), sent[1])
                resend_at = now + RESEND_S
            if now > deadline:
                for rid in waiting:
                    self._mark_dead(rid, step, f"no report within {self.opt.report_timeout_s} s")
                return
            self._reports.wait(0.02)

    def _wait_for_router(self, step: int) -> None:
        """Block until the session has a router again (a new one, or the same one after a
        short break); raise RouterLostError past ``router_wait_s``. Logs the outage and
        keeps it for the summary."""
        lost = self._last_outage_at = time.monotonic()
        log.warning("step %d: lost the router; waiting up to %.0f s for it to come back",
                    step, self.opt.router_wait_s)
        while not self.bus.router_connected():
            if time.monotonic() - lost > self.opt.router_wait_s:
                raise RouterLostError(f"lost the router at step {step}; it did not come "
                                      f"back within {self.opt.router_wait_s:g} s")
            time.sleep(0.02)
        self._routers = self.bus.router_ids()
        down = time.monotonic() - lost
        self.router_outages.append({"step": step, "down_s": round(down, 3)})
        log.warning("step %d: the router is back after %.1f s; resuming the step", step, down)

    def _mark_dead(self, rid: int, step: int, why: str) -> None:
        if rid in self.live:
            self.live.discard(rid)
            self.dead_since[rid] = step
            # The odometry of the step it did not complete is the first it missed.
            self._missed[rid] = [self._odometry_sent[rid]] if rid in self._odometry_sent \
                else []
            log.warning("robot %d dead from step %d: %s", rid, step, why)

    # --- the tick loop -------------------------------------------------------------

    def _apply_faults(self, ws) -> set[int]:
        """The faults due at step ``ws.step``, before its inputs go out; returns the robots
        a restart or the end of a stop brings back now."""
        up: set[int] = set()
        real = self.opt.fault_actions == "all"
        for f in [f for f in self.faults if f.step == ws.step]:
            applied = "emulated"
            if f.kind in ("kill", "stop"):
                for rid in f.robots:
                    if rid in self.live:
                        self._mark_dead(rid, ws.step, f"fault: {f.kind}")
                        self._missed[rid] = []  # it completed the step before: none missed
                    self._fault_down[rid] = f.kind
                if real:
                    self._announce(f)
                    applied = "process"
                elif f.kind == "kill" and self.cfg.faults.restart_from == "neighbours":
                    # Emulated: the agents of the killed robots lose their state.
                    self.bus.publish(keys.control_key(self.run_id), encode(Control(
                        v=SCHEMA_VERSION, command="forget", run=self.run_id,
                        robots=list(f.robots))))
            elif f.kind in ("restart", "cont"):
                if real:
                    self._announce(f)
                    self._wait_back(f)
                    applied = "process"
                    self._resend_next_barrier = True
                for rid in f.robots:
                    self._fault_down.pop(rid, None)
                up |= set(f.robots)
            elif f.kind == "partition":
                self._side = partition_of(f.groups)
            elif f.kind == "heal":
                self._side = None
            elif f.kind == "router_restart":
                if self.opt.fault_actions in ("router", "all"):
                    self._announce(f)
                    applied = "process"
                else:
                    applied = "none"
            log.warning("step %d: fault %s%s (%s)", ws.step, f.kind,
                        f" robots {list(f.robots)}" if f.robots else "", applied)
            self.faults_applied.append({**f.describe(), "applied": applied})
        return up

    def _announce(self, f: Fault) -> None:
        if self.opt.on_fault is not None:
            self.opt.on_fault(f)

    def _wait_back(self, f: Fault) -> None:
        """Wait (up to the join timeout) until the agents a restart or continue brings back
        hold their tokens again: a restarted one's token must be new (it returned after the
        kill), a continued one's merely present."""
        deadline = time.monotonic() + self.opt.join_timeout_s
        while True:
            self._drain_alive()
            pending = [r for r in f.robots if r not in self._alive_ids
                       or (f.kind == "restart" and r not in self._returned)]
            if not pending:
                return
            if time.monotonic() > deadline:
                log.warning("step %d: robots %s did not come back within %.0f s (fault %s)",
                            f.step, pending, self.opt.join_timeout_s, f.kind)
                return
            self._alive.wait(0.05)

    def _readmit(self, ws, up: set[int] = frozenset()) -> dict[int, int]:
        """Robots dead whose token is back (a restarted or resumed agent process), and
        those a fault brings back (``up``): live again from step ``ws.step``; returns each
        one's resume step (its last gated step, from which its first input's odometry
        runs). One that never completed a step, died at the step before, or is down by a
        fault not yet over, is not re-admitted (yet)."""
        if self.opt.wait_for_tokens:
            self._drain_alive()
        for rid in self.dead_since:
            if rid in self._gated:  # one that never completed a step cannot resume
                self._missed.setdefault(rid, []).append(ws.odometry[rid])
        back: dict[int, int] = {}
        candidates = set(up) & set(self.dead_since)
        if self.opt.wait_for_tokens:
            candidates |= (set(self.dead_since) & self._alive_ids & self._returned) \
                - set(self._fault_down)
        for rid in sorted(candidates):
            r = self._gated.get(rid)
            if r is None or r != self.dead_since[rid] - 1 or r >= ws.step - 1:
                continue
            back[rid] = r
            self._returned.discard(rid)
            dead_from = self.dead_since.pop(rid)
            self.live.add(rid)
            self.rejoined.setdefault(rid, []).append(
                {"dead_from": dead_from, "back_from": ws.step})
            log.warning("robot %d rejoins at step %d (dead from step %d; it resumes after "
                        "step %d)", rid, ws.step, dead_from, r)
        return back

    def _note_frame(self, rid: int, k: int, frame_step: int) -> None:
        """In the robot's last ``rejoined`` entry: whether it started over (its report of
        the step it came back at begins a new frame there) and the step it took its old
        map back (its frame begins at 0 again)."""
        events = self.rejoined.get(rid)
        if not events:
            return
        ev = events[-1]
        if k == ev["back_from"]:
            ev["started_over"] = frame_step == k
            ev["map_back_at"] = None
        elif ev.get("started_over") and ev["map_back_at"] is None and frame_step == 0:
            ev["map_back_at"] = k
            log.warning("robot %d took its map back from its neighbours' caches at step %d",
                        rid, k)

    def _send_inputs(self, ws) -> dict[int, tuple[int, int]]:
        """Publish step ``ws.step``'s StepInput to every live robot; returns, per robot,
        the (bytes, count) of the map messages delivered to it in that input."""
        cfg = self.cfg
        k = ws.step
        back = self._readmit(ws, self._apply_faults(ws))
        delivered = self.queue.deliver(k)
        inbound: dict[int, tuple[int, int]] = {}
        for rid in sorted(self.live):
            msgs = delivered.get(rid, [])
            si = self.world.step_input(
                ws,
                rid,
                [m for m, _ in msgs],
                known_association=cfg.association.mode == "known",
                known_start=cfg.agent.known_start,
            )
            self._odometry_sent[rid] = ws.odometry[rid]
            if rid in back:
                # The motion since its last completed step, composed, from that pose; with
                # agent.known_start the true pose now (the start of an agent that starts
                # over: robot_agent/agent.py).
                si = msgspec.structs.replace(
                    si, resume_from=back[rid], odometry=missed_odometry(self._missed.pop(rid)),
                    start=None if si.start is None else [float(v) for v in ws.poses[rid]])
            if any(c not in self.live or not self._may_talk(rid, c) for c in si.contacts):
                # A dead robot's body is no contact: nobody should send to it; nor is one
                # across a partition.
                si = msgspec.structs.replace(
                    si, contacts=[c for c in si.contacts
                                  if c in self.live and self._may_talk(rid, c)]
                )
            inbound[rid] = (sum(n for _, n in msgs), len(msgs))
            payload = encode(si)
            self._inputs[rid] = (k, payload)
            self.bus.publish(keys.in_key(self.run_id, rid), payload)
        for rid, msgs in delivered.items():
            if rid not in self.live:
                self.counters.messages_dropped += len(msgs)
        return inbound

    def _may_talk(self, a: int, b: int) -> bool:
        """Whether a partition (a fault) lets robots ``a`` and ``b`` link now."""
        return self._side is None or same_side(self._side, a, b)

    def _gate(self, ws) -> dict[int, StepReport]:
        """Take step ``ws.step``'s reports and gate its outgoing messages (after the
        barrier); returns the reports of the robots still live."""
        k = ws.step
        links = {(int(a), int(b)) for a, b in ws.links if self._may_talk(int(a), int(b))}
        reports: dict[int, StepReport] = {}
        for rid in sorted(self.live):
            rep = self._pending_reports.pop((rid, k))
            out = self._pending_outs.pop((rid, k))
            n_meas = len(ws.truth_ids[rid])
            if rep.associations.shape != (n_meas,) or rep.local_xy.shape != (
                rep.local_ids.shape[0], 2,
            ):
                # Well formed but not about this step's measurements: unusable for
                # scoring; the robot is broken, so it is dead from here on.
                self._reject(keys.report_key(self.run_id, rid),
                             f"{rep.associations.shape[0]} associations for {n_meas} "
                             "measurements (or local map shapes disagree)")
                self._mark_dead(rid, k, "inconsistent report")
                continue
            reports[rid] = rep
            self._gated[rid] = k
            self.agent_rejected[rid] = rep.metrics.rejected
            self._note_frame(rid, k, rep.frame_step)
            # The robot's own condensed map, when it sent one (to score its consistency).
            for cm in out.maps:
                if cm.robot == rid:
                    self.recorder.own_map(rid, cm)
            for mm in out.map_messages() if rid in reports else []:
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
        for tag in [tag for tag in self._digests if tag[2] < k]:
            del self._digests[tag]
        return reports

    def run(self) -> dict:
        """Run every step, write the outputs, return the summary.

        With agents in other processes (no ``pump``) the loop is pipelined: once step k's
        barrier and gating are done, step k+1's inputs go out *before* step k is scored
        and recorded, so the agents compute k+1 while the world records k. Nothing an
        agent sees changes (the inputs of k+1 depend only on the world, the link queue
        and the live set, all final at that point), so estimates equal memory mode's,
        where the in-process agents leave nothing to overlap and the loop is sequential.
        """
        cfg = self.cfg
        steps = cfg.run.steps
        pipelined = self.opt.pump is None
        t0 = time.perf_counter()
        self.wait_for_agents()
        if self.opt.wait_for_tokens:
            # Agents in other processes load their config themselves; they check it against
            # this one and refuse to run on a mismatch (a forgotten --set, another seed).
            self.bus.publish(keys.control_key(self.run_id), encode(Control(
                v=SCHEMA_VERSION, command="start", run=self.run_id,
                config_yaml=yaml.safe_dump(cfgmod.to_dict(cfgmod.agent_config(cfg)),
                                          sort_keys=False))))
        wall_start = time.perf_counter()
        ws = self.world.step() if steps > 0 else None
        inbound = self._send_inputs(ws) if ws is not None else {}
        # Pipelined, the ground truth of the step after the agents' is made while they
        # work (it depends on nothing they send), not between their barrier and the next
        # inputs, where every agent waits for it. The world steps in the same order either
        # way, so its random streams do too.
        ahead = self.world.step() if pipelined and steps > 1 else None
        for i in range(steps):
            k = ws.step
            if self.opt.pump is not None:
                self.opt.pump()
            self._barrier(k)
            reports = self._gate(ws)
            for rid, (nbytes, nmsgs) in inbound.items():
                if rid in reports:
                    self.counters.bytes_delivered += nbytes
                    self.counters.messages_delivered += nmsgs
                else:
                    # Sent to a robot that died during the step: never applied.
                    self.counters.messages_dropped += nmsgs
            live = set(self.live)
            nxt = nxt_inbound = None
            if ahead is not None:
                nxt, ahead = ahead, None
                nxt_inbound = self._send_inputs(nxt)
            self.recorder.record_step(ws, reports, inbound, live)
            if self.opt.on_step is not None:
                self.opt.on_step(k)
            if not self.live:
                last = max(self.dead_since, key=lambda r: (self.dead_since[r], r))
                raise AllRobotsDeadError(
                    f"every robot is dead (the last, robot {last}, from step "
                    f"{self.dead_since[last]}): the run stops after step {k} of {steps}")
            if i + 1 < steps:
                if nxt is None:
                    nxt = self.world.step()
                    nxt_inbound = self._send_inputs(nxt)
                if pipelined and i + 2 < steps:
                    ahead = self.world.step()
                ws, inbound = nxt, nxt_inbound
        wall = time.perf_counter() - wall_start
        self.recorder.extra["agent_messages_rejected"] = sum(self.agent_rejected.values())
        if self.router_outages:
            self.recorder.extra["router_outages"] = self.router_outages
        if self.faults_applied:
            self.recorder.extra["faults"] = self.faults_applied
        if self.rejoined:
            self.recorder.extra["rejoined"] = {str(r): v for r, v in sorted(self.rejoined.items())}
        return self.recorder.finish(
            counters=self.counters,
            dead_since=self.dead_since,
            wall_s=wall,
            setup_s=wall_start - t0,
        )

    def stop_agents(self, wait_s: float = 0.0) -> list[int]:
        """Tell every agent process the run is over; returns the robots still alive.

        ``wait_s`` > 0 (process modes): wait up to that long for every agent's liveliness
        token to go, i.e. for the agents to have received the stop and left, so closing
        the world's session right after cannot lose the stop on its way out.
        """
        self.bus.publish(
            keys.control_key(self.run_id),
            encode(Control(v=SCHEMA_VERSION, command="stop", run=self.run_id)),
        )
        if wait_s <= 0 or not self.opt.wait_for_tokens:
            return []
        deadline = time.monotonic() + wait_s
        while True:
            self._drain_alive()
            alive = sorted(self._alive_ids & set(self.robots))
            left = deadline - time.monotonic()
            if not alive or left <= 0:
                return alive
            self._alive.wait(min(left, 0.05))


def _num(x, fmt: str, unit: str = "") -> str:
    """``x`` formatted, or ``n/a`` when it is missing (no report was ever scored)."""
    return "n/a" if x is None else f"{x:{fmt}}{unit}"


def _nees_text(summary: dict, key: str = "nees_neighborhood") -> str:
    """The pooled NEES ``key`` and the band a consistent estimate falls in (95 %)."""
    band = summary.get(f"{key}_band_95") or [None, None]
    text = _num(summary.get(key), ".2f", "")
    if None not in band:
        text += f" (consistent: 2.0, 95 % band {band[0]:.2f}-{band[1]:.2f})"
    return text


def _coverage_text(summary: dict) -> str:
    cov = summary.get("landmark_coverage") or {}
    if not cov.get("observed"):
        return "-"
    return (f"{_num(cov['local'], '.2f')} / {_num(cov['neighborhood'], '.2f')} of the "
            f"{cov['observed']} landmarks the team detected")


def summary_table(summary: dict) -> str:
    """A short human-readable table of a run's summary."""
    rm = summary["landmark_rmse_m"]
    cor = summary["correspondences"]
    rows = [
        ("mode", summary.get("mode", "")),
        ("robots x steps", f"{summary['robots']} x {summary['steps']}"),
        ("wall time", f"{summary['wall_s']:.1f} s"),
        ("landmark RMSE local", _num(rm["local"], ".3f", " m")),
        ("landmark RMSE neighborhood", _num(rm["neighborhood"], ".3f", " m")),
        ("landmark RMSE centralized", _num(rm["centralized"], ".3f", " m")),
        ("landmark coverage local / nb", _coverage_text(summary)),
        ("NEES neighborhood", _nees_text(summary)),
        ("NEES local", _nees_text(summary, "nees_local")),
        (
            "correspondences P / R",
            f"{_num(cor['precision'], '.3f')} / {_num(cor['recall'], '.3f')}",
        ),
        ("bytes delivered", f"{summary['bytes_delivered']:,}"),
        ("messages dropped / rejected",
         f"{summary['messages_dropped']} / {summary['messages_rejected']}"),
        ("dead robots", ", ".join(map(str, summary["dead_robots"])) or "none"),
    ]
    # Rows shown only when non-zero (agent-side rejections happen in the process modes).
    if summary.get("agent_messages_rejected"):
        rows.insert(-1, ("rejected by agents", str(summary["agent_messages_rejected"])))
    if summary.get("cycle_drops"):
        rows.insert(-1, ("matches dropped by cycle_check", str(summary["cycle_drops"])))
    if summary.get("relabels") or summary.get("bad_relabels"):
        rows.insert(-1, ("relabels applied (bad ones dropped)",
                         f"{summary['relabels']} ({summary.get('bad_relabels', 0)})"))
    if summary.get("rejoined"):
        def _back(e: dict) -> str:
            if not e.get("started_over"):
                return f"{e['dead_from']}-{e['back_from']}"
            got = e.get("map_back_at")
            return (f"{e['dead_from']}-{e['back_from']} (started over, "
                    + (f"map back at {got})" if got is not None else "no map back)"))

        rows.append(("rejoined (dead from, back from)", "; ".join(
            f"robot {r} " + ", ".join(_back(e) for e in ev)
            for r, ev in summary["rejoined"].items())))
    if summary.get("router_outages"):
        rows.append(("router outages (step, s)", ", ".join(
            f"{o['step']} ({o['down_s']:.1f} s)" for o in summary["router_outages"])))
    if summary.get("processes"):
        procs = summary["processes"]
        failed = [p["role"] for p in procs if p.get("exit_code") not in (0, None)]
        rows.append(("processes", f"{len(procs)} ({', '.join(_roles(procs))})"
                     + (f"; exited non-zero: {', '.join(failed)}" if failed else "")))
    w = max(len(a) for a, _ in rows)
    return "\n".join(f"  {a.ljust(w)}  {b}" for a, b in rows)


def _roles(procs: list[dict]) -> list[str]:
    """``router, world, 5 agents`` rather than every role."""
    kinds: dict[str, int] = {}
    for p in procs:
        kind = p["role"].split()[0]
        kinds[kind] = kinds.get(kind, 0) + 1
    return [k if n == 1 else f"{n} {k}s" for k, n in kinds.items()]


def _nan_to_none(x: float) -> float | None:
    return None if x is None or not np.isfinite(x) else float(x)
