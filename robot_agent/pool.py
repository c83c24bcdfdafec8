"""Agents on a Bus: one robot (a node) or many stepped sequentially in one process (a pool).

The paper ran 50 robots by stepping every mapper in series in one process; a pool does the
same, over the same protocol as one agent per process. Inputs are drained at step
boundaries and handled in (step, robot) order, never on a transport callback thread.
A message that fails decoding is dropped, logged and counted; the pool goes on. The count
travels to the world in each robot's ``StepReport.metrics.rejected`` (cumulative), so the
run's summary shows agent-side rejections too.

Handshake (the order matters over Zenoh): every subscription is declared before the
liveliness tokens, so once the world sees a robot's token its input key is routable.
"""

from __future__ import annotations

import logging
import time

import msgspec
import yaml

from common import config as cfgmod
from common import keys
from common.config import Config
from common.messages import (
    Control,
    MessageError,
    StepInput,
    decode,
    encode,
    payload_digest,
)
from robot_agent import checkpoint, kernels
from robot_agent.agent import Agent
from robot_agent.decoded_maps import DecodedMaps

log = logging.getLogger("ddfsim.agent")

# Control commands an agent understands; anything else on the control key is rejected.
CONTROL_COMMANDS = ("start", "stop", "forget")
# Config keys an agent's estimates do not depend on (the world alone decides when the run
# ends), so an agent started without the world's --steps still runs.
CONFIG_KEYS_NOT_CHECKED = frozenset({("run", "steps")})
# s; after the world's token ends, how long a stop Control may still arrive (it is
# published just before a normal exit, on another channel than liveliness).
WORLD_GRACE_S = 1.0
# s; how long a lost router may take to come back, and the world's token after it, before
# the pool gives up (exit code 6: lost the router); the world waits as long.
ROUTER_WAIT_S = 15.0


class AgentPool:
    """Agents for ``robot_ids`` of run ``run_id`` on ``bus``.

    ``declare_tokens``: hold one liveliness token per robot (process modes; memory mode
    has no liveliness). ``debug``: log every input, output and timing of each agent at
    INFO. ``rejected`` is the total of dropped messages, ``rejected_by_robot`` the same per
    robot (a rejected control message is charged to the pool's lowest robot id, so the
    per-robot counts still add up to the total).
    """

    def __init__(
        self,
        cfg: Config,
        robot_ids: list[int],
        bus,
        run_id: str,
        declare_tokens: bool = True,
        debug: bool = False,
        on_step=None,
        router_wait_s: float = ROUTER_WAIT_S,
        checkpoint_dir=None,
        checkpoint_every: int = 10,
    ) -> None:
        """``on_step(agent, step_input, report)``: called after each agent step (the debug
        viewer stream hooks in here; the pool stays free of viewer code).

        ``checkpoint_dir``: each robot's journal of inputs (robot_agent/checkpoint.py),
        fsynced every ``checkpoint_every`` steps. A journal of this run and config found
        there is replayed before the tokens are declared, so a restarted process comes back
        as it was and the world re-admits it (``StepInput.resume_from``)."""
        if not robot_ids:
            raise ValueError("robot_ids: an agent pool needs at least one robot")
        self.cfg = cfgmod.agent_config(cfg)  # never the world's seed
        self.on_step = on_step
        self.bus = bus
        self.run_id = run_id
        self.debug = debug
        # Before the tokens: no step of the run waits for numba (robot_agent/kernels.py).
        kernels.warm_up()
        # One numpy form per received map version for all of this pool's agents: a version
        # reaches many of them, and each decoded and factored its own copy.
        self.maps = DecodedMaps()
        self._agent_cfg = cfg
        self.agents = {rid: Agent(rid, cfg, self.maps) for rid in sorted(robot_ids)}
        self._subs = {rid: bus.subscribe(keys.in_key(run_id, rid)) for rid in self.agents}
        self._control = bus.subscribe(keys.control_key(run_id))
        self.rejected = 0
        self.rejected_by_robot = {rid: 0 for rid in self.agents}
        self.stopped = False
        # Set when the world's start Control carries another config than ours: the pool
        # stops without stepping further (its estimates would not be the run's).
        self.refused: str | None = None
        self.steps_run = 0
        self.last_step = {rid: -1 for rid in self.agents}
        # Per robot: the digest of the last input stepped and the bytes sent for it. The
        # world sends an input again after a router outage (its first copy or the answer
        # may be lost): the same bytes get the same answer again, never a second step.
        self._answered: dict[int, tuple[bytes, bytes | None, bytes | None]] = {}
        self.resent = 0
        self.router_wait_s = router_wait_s
        self._routers = bus.router_ids()
        self._router_lost_at: float | None = None
        self._world_grace = WORLD_GRACE_S
        self._last_done = time.perf_counter()
        # The world's liveliness token (process modes): seen alive, then gone without a
        # stop, the world is dead and the pool leaves (``world_lost``) instead of idling.
        self._world = bus.liveliness(keys.world_key(run_id)) if declare_tokens else None
        self._world_seen = False
        self._world_gone_at: float | None = None
        self.world_lost = False
        self.router_lost = False  # the world's token went because the router did
        self.checkpoint_dir = checkpoint_dir
        self.checkpoint_every = checkpoint_every
        self._journals: dict[int, checkpoint.Journal] = {}
        self._journal_off: set[int] = set()  # robots whose journal could not be written
        self._digest = checkpoint.config_digest(yaml.safe_dump(
            cfgmod.to_dict(self.cfg), sort_keys=False))
        self.restored: dict[int, int] = {}  # robot -> the step its journal brought it to
        if checkpoint_dir is not None:
            for rid in self.agents:
                why = self._restore(rid)
                if why is not None and checkpoint.journal_path(checkpoint_dir, rid).exists():
                    log.warning("robot %d: starts afresh: %s", rid, why)
        # Tokens last: see the module docstring.
        self._tokens = (
            {rid: bus.declare_token(keys.alive_key(run_id, rid)) for rid in self.agents}
            if declare_tokens
            else {}
        )

    # --- checkpoints -----------------------------------------------------------------

    def _restore(self, rid: int, upto: int | None = None) -> str | None:
        """Rebuild robot ``rid`` from its journal (steps up to ``upto``; None: all);
        returns why it could not (None when the agent now holds the journal's last step,
        or ``upto``). The journal is reopened after the last step replayed."""
        if self.checkpoint_dir is None:
            return "no checkpoint (--checkpoint-dir)"
        path = checkpoint.journal_path(self.checkpoint_dir, rid)
        if not path.exists():
            return f"no checkpoint ({path})"
        agent = Agent(rid, self._agent_cfg, self.maps)
        prev, keep = -1, None
        try:
            for payload, end in checkpoint.read(path, self.run_id, rid, self._digest,
                                                self.cfg.comms.max_message_bytes):
                si = decode(payload, StepInput, robot=rid,
                            max_bytes=self.cfg.comms.max_message_bytes)
                if upto is not None and si.step > upto:
                    break
                # (A journal may begin with a resume input: its robot started over there,
                # and replaying it starts over the same way.)
                chained = (si.step == prev + 1 and si.resume_from is None) or (
                    si.resume_from is not None and prev in (si.resume_from, -1))
                if not chained:
                    return f"{path}: step {si.step} does not follow step {prev}"
                agent.step(si)
                prev, keep = si.step, end
        except (OSError, ValueError, MessageError) as exc:
            # JournalError is a ValueError; a step that fails is one too (or a gtsam error).
            return f"{path}: {exc}"
        except Exception as exc:  # noqa: BLE001 - a journal is input: it must not end the pool
            return f"{path}: replay failed: {type(exc).__name__}: {exc}"
        if keep is None or (upto is not None and prev != upto):
            return f"{path} reaches step {prev}, not {upto}"
        old = self._journals.pop(rid, None)
        try:
            if old is not None:
                old.close()
            self._journals[rid] = checkpoint.Journal.reopen(path, keep, self.checkpoint_every)
        except OSError as exc:
            return f"{path}: cannot be reopened: {exc.strerror or exc}"
        self.agents[rid] = agent
        self.last_step[rid] = prev
        self._answered.pop(rid, None)
        self.restored[rid] = prev
        log.warning("robot %d: rebuilt from its checkpoint %s up to step %d", rid, path, prev)
        return None

    def _journal(self, si: StepInput, payload: bytes) -> None:
        """Append ``payload`` (the input just stepped) to the robot's journal; step 0 starts
        a new one."""
        rid = si.robot
        if self.checkpoint_dir is None or rid in self._journal_off:
            return
        try:
            if si.step == 0 or rid not in self._journals:
                old = self._journals.pop(rid, None)
                if old is not None:
                    old.close()
                self._journals[rid] = checkpoint.Journal.create(
                    self.checkpoint_dir, rid, self.run_id, self._digest, self.checkpoint_every)
            self._journals[rid].append(payload)
        except OSError as exc:
            # A full or read-only disk costs the checkpoint, not the robot: it maps on, and
            # could not be rebuilt after a crash (its journal is removed, never half-used).
            self._journal_off.add(rid)
            # (A stale journal that cannot go ends before this step: a rebuild refuses to
            # resume from it.)
            self._drop_journal(rid)
            log.warning("robot %d: journal off from step %d: %s", rid, si.step,
                        exc.strerror or exc)

    def _prepare_resume(self, si: StepInput) -> None:
        """Make robot ``si.robot`` ready for a resume input: it holds step
        ``si.resume_from``, or is rebuilt to it from its journal, or else starts over (a
        fresh agent: robot_agent/agent.py takes its map back from its neighbours)."""
        rid, r = si.robot, si.resume_from
        if self.last_step[rid] == r:
            return
        why = self._restore(rid, upto=r)
        if why is None:
            return
        log.warning("robot %d: starts over at step %d (the world resumes it after step %d, "
                    "but it holds step %d and %s); it takes its map back from its "
                    "neighbours' caches", rid, si.step, r, self.last_step[rid], why)
        self.forget(rid)
        self.last_step[rid] = r

    def forget(self, rid: int) -> None:
        """Robot ``rid`` loses its state (its process died without a checkpoint; the
        emulation of ``faults.restart_from: neighbours``): a fresh agent, which starts
        over at its next (resume) input. Its journal goes too: it is part of the state."""
        self.agents[rid] = Agent(rid, self._agent_cfg, self.maps)
        self.last_step[rid] = -1
        self._answered.pop(rid, None)
        self.restored.pop(rid, None)
        # (One that cannot go is replayed at the resume: the state outlived the fault.)
        self._drop_journal(rid)

    def _drop_journal(self, rid: int) -> None:
        """Close robot ``rid``'s journal and remove its file (best effort: a disk that
        fails here fails quietly, the caller says what that leaves)."""
        journal = self._journals.pop(rid, None)
        if journal is not None:
            try:
                journal.close()
            except OSError:
                pass
        if self.checkpoint_dir is not None:
            try:
                checkpoint.journal_path(self.checkpoint_dir, rid).unlink(missing_ok=True)
            except OSError:
                pass

    def _reject(self, rid: int, why: str) -> None:
        self.rejected += 1
        self.rejected_by_robot[rid] += 1
        log.warning("robot %d: rejected %s", rid, why)

    def poll(self) -> int:
        """Handle every input received so far; returns how many steps were run.

        Control first: the world's start (and its config) precedes its first input.
        """
        inputs: list[StepInput] = []
        batch: set[tuple[int, int]] = set()
        cap = self.cfg.comms.max_message_bytes
        self._poll_control(cap)
        if self.refused is not None:
            return 0
        for rid, sub in self._subs.items():
            for key, payload in sub.drain():
                dig = payload_digest(payload)
                answered = self._answered.get(rid)
                if answered is not None and answered[0] == dig:
                    self._answer_again(rid, answered)
                    continue
                try:
                    si = decode(payload, StepInput, robot=rid, max_bytes=cap)
                except MessageError as exc:
                    self._reject(rid, f"input on {key}: {exc}")
                    continue
                # Lockstep: the world sends a live robot every step in order, the next only
                # after this one's report, so anything but the next step (a replay, a
                # second copy in this batch, a skip) is not the world's and is dropped.
                # So is a step that contradicts itself (odometry exactly after step 0),
                # which the agent would otherwise fail on.
                if si.resume_from is not None and (rid, si.step) not in batch \
                        and si.step > self.last_step[rid]:
                    # Re-admitted after it died: the odometry runs from resume_from.
                    self._prepare_resume(si)
                    batch.add((rid, si.step))
                    inputs.append((si, dig, payload))
                    continue
                if si.step == 0 and rid in self.restored and self.last_step[rid] >= 0:
                    # A run of the same id from step 0: the journal was of another run.
                    self.agents[rid] = Agent(rid, self._agent_cfg, self.maps)
                    self.last_step[rid] = -1
                    del self.restored[rid]
                expected = self.last_step[rid] + 1
                if si.step != expected or (rid, si.step) in batch:
                    self._reject(rid, f"input for step {si.step} on {key}, expected step "
                                 f"{expected} once")
                    continue
                if (si.odometry is None) != (si.step == 0):
                    self._reject(rid, f"input for step {si.step} on {key}: odometry "
                                 f"{'missing' if si.odometry is None else 'at step 0'}")
                    continue
                batch.add((rid, si.step))
                inputs.append((si, dig, payload))
        inputs.sort(key=lambda s: (s[0].step, s[0].robot))
        for si, dig, payload in inputs:
            self._step(si, dig, payload)
        return len(inputs)

    def _answer_again(self, rid: int, answered: tuple[bytes, bytes | None, bytes | None]) -> None:
        """Publish the Outgoing and StepReport of the last input again (nothing if that
        step failed: the world marks the robot dead either way)."""
        _, out_bytes, report_bytes = answered
        if out_bytes is None or report_bytes is None:
            return
        self.resent += 1
        log.info("robot %d: step %d's input came again: sending its answer again", rid,
                 self.last_step[rid])
        self.bus.publish(keys.out_key(self.run_id, rid), out_bytes)
        self.bus.publish(keys.report_key(self.run_id, rid), report_bytes)

    def _poll_control(self, cap: int) -> None:
        first = next(iter(self.agents))
        for key, payload in self._control.drain():
            try:
                ctl = decode(payload, Control, max_bytes=cap)
            except MessageError as exc:
                self._reject(first, f"control message on {key}: {exc}")
                continue
            if ctl.run != self.run_id or ctl.command not in CONTROL_COMMANDS:
                self._reject(first, f"control message on {key}: run {ctl.run!r}, "
                             f"command {ctl.command!r}")
                continue
            if ctl.command == "stop":
                self.stopped = True
            elif ctl.command == "forget":
                for rid in sorted(set(ctl.robots) & set(self.agents)):
                    log.warning("robot %d: forgets its state (an emulated kill)", rid)
                    self.forget(rid)
            elif ctl.command == "start" and ctl.config_yaml:
                self._check_config(ctl.config_yaml)

    def _check_config(self, config_yaml: str) -> None:
        """Compare the world's config with ours; on a difference set ``refused``."""
        try:
            theirs = yaml.safe_load(config_yaml)
        except yaml.YAMLError:
            theirs = None
        if isinstance(theirs, dict) and not all(isinstance(v, dict) for v in theirs.values()):
            theirs = None  # e.g. "agent: 5": not a config, refuse rather than crash
        if not isinstance(theirs, dict):
            self.refused = "the world's start Control carries no readable config"
        else:
            # Through YAML both ways, so the two sides compare in the same types; both as
            # an agent holds them (no world seed).
            ours = yaml.safe_load(yaml.safe_dump(
                cfgmod.to_dict(cfgmod.agent_config(self.cfg)), sort_keys=False))
            diff = sorted(
                f"{sec}.{key}: world {theirs.get(sec, {}).get(key)!r}, agent {val!r}"
                for sec, body in ours.items() for key, val in body.items()
                if (sec, key) not in CONFIG_KEYS_NOT_CHECKED
                and (not isinstance(theirs.get(sec), dict) or theirs[sec].get(key) != val)
            )
            if not diff:
                return
            self.refused = "config differs from the world's: " + "; ".join(diff)
        log.error("robots %s: %s", list(self.agents), self.refused)
        self.stopped = True

    def _step(self, si: StepInput, dig: bytes, payload: bytes) -> None:
        agent = self.agents[si.robot]
        t0 = time.perf_counter()
        waited = t0 - self._last_done
        try:
            out, report = agent.step(si)
        except Exception as exc:  # noqa: BLE001 - one robot's failure must not end the pool
            # The input is dropped and counted; this robot sends no report, so the world
            # marks it dead (report timeout) while the pool's other robots go on.
            self._reject(si.robot, f"step {si.step} failed: {type(exc).__name__}: {exc}")
            self.last_step[si.robot] = si.step
            self._answered[si.robot] = (dig, None, None)
            return
        self.last_step[si.robot] = si.step
        self.steps_run += 1
        n_rejected = self.rejected_by_robot[si.robot]
        if n_rejected:
            # The agent counts the maps it screened out; the pool, which drops malformed
            # transport messages, adds its own count.
            report = msgspec.structs.replace(
                report,
                metrics=msgspec.structs.replace(
                    report.metrics, rejected=report.metrics.rejected + n_rejected
                ),
            )
        # Outgoing first, then the report the world's barrier waits on.
        out_bytes = encode(out)
        report_bytes = encode(report)
        self._answered[si.robot] = (dig, out_bytes, report_bytes)
        # Before the answer: the journal holds every step the world may have taken.
        self._journal(si, payload)
        self.bus.publish(keys.out_key(self.run_id, si.robot), out_bytes)
        self.bus.publish(keys.report_key(self.run_id, si.robot), report_bytes)
        done = time.perf_counter()
        self._last_done = done
        if self.on_step is not None:
            self.on_step(agent, si, report)
        if self.debug:
            m = report.metrics
            odo = si.odometry
            log.info(
                "robot %d step %d in: odometry %s, %d measurements, %d delivered maps "
                "from %s (%d B), contacts %s; waited %.1f ms",
                si.robot, si.step,
                "none" if odo is None else f"[{odo.dx:.3f} {odo.dy:.3f} {odo.dtheta:.4f}]",
                si.measurements.shape[0], len(si.delivered),
                sorted({mm.sender for mm in si.delivered}),
                sum(len(encode(mm)) for mm in si.delivered), si.contacts,
                1e3 * waited,
            )
            log.info(
                "robot %d step %d out: %d messages to %s (%d B), report %d B; local %d "
                "landmarks, neighborhood %d robots / %d landmarks / %d correspondences "
                "(%d iterations), cache %d maps, %d rejected so far; local %.1f ms, "
                "condense %.1f ms, neighborhood %.1f ms, step total %.1f ms",
                si.robot, si.step, len(out.messages), [mm.to for mm in out.messages],
                len(out_bytes), len(report_bytes), m.local_landmarks, m.neighborhood_robots,
                m.neighborhood_landmarks, m.correspondences, m.neighborhood_iterations,
                m.cache_size, n_rejected, 1e3 * m.local_time_s, 1e3 * m.condense_time_s,
                1e3 * m.neighborhood_time_s, 1e3 * (done - t0),
            )

    def _world_gone(self, now: float) -> bool:
        """Whether the world's token ended ``WORLD_GRACE_S`` ago with no stop since (the
        grace lets a stop published just before a normal exit arrive).

        The token also ends when the router goes: then the pool waits up to
        ``router_wait_s`` for the router and, once it is back, as long again for the
        world's token to return (the world resumes the step it was at and sends its input
        again). Past the first wait it sets ``router_lost``.
        """
        if self._world is None:
            return False
        for _, alive in self._world.drain():
            if alive:
                self._world_seen, self._world_gone_at = True, None
                self._world_grace = WORLD_GRACE_S
                self._routers, self._router_lost_at = self.bus.router_ids(), None
            elif self._world_seen and self._world_gone_at is None:
                self._world_gone_at = now
        if self._world_gone_at is None:
            return False
        routers = self.bus.router_ids()
        if not routers:
            if self._router_lost_at is None:
                self._router_lost_at = now
                log.warning("robots %s: lost the router; waiting up to %.0f s for it",
                            list(self.agents), self.router_wait_s)
            if now - self._router_lost_at > self.router_wait_s:
                self.router_lost = True
                return True
            return False
        if self._router_lost_at is not None or routers != self._routers:
            log.warning("robots %s: the router is back; waiting for the world",
                        list(self.agents))
            self._routers, self._router_lost_at = routers, None
            self._world_gone_at, self._world_grace = now, self.router_wait_s
            return False
        return now - self._world_gone_at > self._world_grace

    def serve(self, idle_timeout_s: float | None = None) -> bool:
        """Step agents as inputs arrive until the world says stop (or an idle timeout).

        Returns True when stopped by the world's stop Control, False on the idle timeout
        (no input for ``idle_timeout_s`` seconds; None = wait forever), when the world's
        liveliness token ended without a stop (``world_lost``: the world process died), or
        when the pool refused the world's config (``refused`` says why).
        """
        last = time.monotonic()
        subs = list(self._subs.values())
        while not self.stopped:
            if self.poll():
                last = time.monotonic()
                continue
            if self._world_gone(time.monotonic()):
                self.poll()  # a stop that came in the grace wins
                if not self.stopped:
                    self.world_lost = True
                    if not self.router_lost:
                        log.warning("the world server is gone (its liveliness token ended "
                                    "without a stop)")
                    return False
            if idle_timeout_s is not None and time.monotonic() - last > idle_timeout_s:
                log.warning("no input for %.0f s: stopping", idle_timeout_s)
                return False
            if len(subs) == 1:
                # One robot: block on its input (the control key is polled each round).
                subs[0].wait(0.02)
            else:
                # A Bus waits on one subscription at a time; a short sleep keeps the
                # latency to a couple of milliseconds per step for any number of robots.
                time.sleep(0.002)
        return self.refused is None

    def close(self) -> None:
        """Withdraw the liveliness tokens, close the subscriptions and journals
        (idempotent)."""
        for tok in self._tokens.values():
            tok.undeclare()
        self._tokens = {}
        for journal in self._journals.values():
            try:
                journal.close()
            except OSError as exc:
                log.warning("journal %s: %s", journal.path, exc.strerror or exc)
        self._journals = {}
        for sub in (*self._subs.values(), self._control):
            sub.close()
        if self._world is not None:
            self._world.close()
