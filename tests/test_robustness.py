"""Robustness of the process modes: dead agents, silent agents, failed processes, bad input.

- an agent process SIGKILLed mid-run: the run completes, the robot is dead from the first
  step it did not complete, the others go on;
- an agent that holds its liveliness token but stops answering: the report timeout marks it
  dead from that step, its late messages are rejected, the run completes;
- a failing process (not tolerated): the launcher stops everything and names it;
- garbage, truncated, oversized, wrong-version, non-finite and spoofed messages on every key
  the processes subscribe to: every one rejected and counted exactly, nothing crashes, and
  the estimates equal the clean run's;
- ``--detach-robot``: the printed command, run by hand, completes the run with the same
  estimates.

The pool's own rejection rules are checked first on a MemoryBus (fast).
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time

import msgspec
import numpy as np
import pytest
from e2e_util import CAP, LIGHT, ROOT, auth, launcher, load_cfg, memory_run, set_args

from common import keys
from common.messages import (
    EMPTY_NEIGHBORHOOD,
    SCHEMA_VERSION,
    Array,
    Control,
    MapRef,
    MessageError,
    Metrics,
    Odometry,
    Outgoing,
    StepInput,
    StepReport,
    decode,
    encode,
)
from common.transport import MemoryBus, ZenohBus
from ddfsim.launcher import CHILD_ENV, LaunchError
from robot_agent.pool import AgentPool

V = SCHEMA_VERSION


# --- forged messages ----------------------------------------------------------------------


def step_input(robot: int, step: int, **kw) -> StepInput:
    base = dict(v=V, robot=robot, step=step, odometry=None,
                measurements=Array.of(np.zeros((0, 2))), sigma_bearing=0.02,
                sigma_range=0.05, contacts=[], delivered=[])
    return StepInput(**{**base, **kw})


def step_report(robot: int, step: int, **kw) -> StepReport:
    base = dict(v=V, robot=robot, step=step, metrics=Metrics(),
                associations=Array.of(np.zeros(0), "<i8"), local_ids=Array.of(np.zeros(0), "<i8"),
                local_xy=Array.of(np.zeros((0, 2))), neighborhood=EMPTY_NEIGHBORHOOD)
    return StepReport(**{**base, **kw})


def _broken(valid: bytes, version_bumped: bytes, seed: int) -> list[bytes]:
    """The kinds of damage every key gets: garbage, random bytes, truncation, oversize,
    a wrong schema version, a map keyed by a string that is not UTF-8."""
    rng = np.random.default_rng(seed)
    return [b"\xc1 not msgpack \x00\xff", rng.bytes(200), valid[: len(valid) // 2],
            b"\x00" * (CAP + 1), version_bumped, bytes([0x81, 0xA1, 0xFF, 0x00])]


def forgeries(run: str, robots: int, step: int) -> dict[str, list[tuple[str, bytes]]]:
    """Bad messages per audience: ``agents`` (robot in keys and control), ``world`` (out and
    report keys). Each would change the run if accepted (a next step, a stop, ...)."""
    agents: list[tuple[str, bytes]] = []
    world: list[tuple[str, bytes]] = []
    for r in range(robots):
        other = (r + 1) % robots
        si = step_input(r, step)
        key = keys.in_key(run, r)
        agents += [(key, b) for b in _broken(
            encode(si), encode(msgspec.structs.replace(si, v=V + 1)), r)]
        agents.append((key, encode(step_input(other, step))))  # spoofed recipient
        nan = Array.of(np.array([[0.1, np.nan]]))
        agents.append((key, encode(step_input(r, step, measurements=nan))))  # non-finite
        out = Outgoing(v=V, robot=r, step=step, maps=[], messages=[])
        key = keys.out_key(run, r)
        world += [(key, b) for b in _broken(
            encode(out), encode(msgspec.structs.replace(out, v=V + 1)), 100 + r)]
        world.append((key, encode(Outgoing(v=V, robot=other, step=step, maps=[], messages=[]))))
        dangling = MapRef(to=other, maps=[0])  # names a map the Outgoing does not carry
        world.append((key, encode(Outgoing(v=V, robot=r, step=step, maps=[],
                                           messages=[dangling]))))
        rep = step_report(r, step)
        key = keys.report_key(run, r)
        world += [(key, b) for b in _broken(
            encode(rep), encode(msgspec.structs.replace(rep, v=V + 1)), 200 + r)]
        world.append((key, encode(step_report(other, step))))
        nan_xy = Array.of(np.array([[np.inf, 0.0]]))
        world.append((key, encode(step_report(r, step, local_ids=Array.of([0], "<i8"),
                                              local_xy=nan_xy))))
    # A robot the run does not have.
    world.append((keys.out_key(run, 77),
                  encode(Outgoing(v=V, robot=77, step=step, maps=[], messages=[]))))
    world.append((keys.report_key(run, 77), encode(step_report(77, step))))
    stop = Control(v=V, command="stop", run=run)
    control = _broken(encode(stop), encode(msgspec.structs.replace(stop, v=V + 1)), 300)
    control += [encode(Control(v=V, command="stop", run="another-run")),
                encode(Control(v=V, command="explode", run=run))]
    return {"agents": agents, "world": world,
            "control": [(keys.control_key(run), b) for b in control]}


def test_every_forgery_fails_decoding_or_the_pool_checks():
    """Sanity of the forgeries themselves (pure decode): none is a valid message for its
    key, except the two control messages the pool refuses on run / command."""
    f = forgeries("r1", 3, 5)
    for key, payload in f["agents"]:
        rid = keys.robot_of(key)
        with pytest.raises(Exception):  # noqa: B017 - MessageError, by construction
            decode(payload, StepInput, robot=rid, max_bytes=CAP)
    for key, payload in f["world"]:
        rid = keys.robot_of(key)
        kind = Outgoing if key.endswith("/out") else StepReport
        if rid == 77:
            continue  # well-formed, but of no robot of the run
        with pytest.raises(Exception):  # noqa: B017
            decode(payload, kind, robot=rid, max_bytes=CAP)


# --- the pool's rules (MemoryBus, fast) ---------------------------------------------------


def _pool(robots=(0, 1)):
    cfg = load_cfg(LIGHT, steps=10)
    bus = MemoryBus()
    pool = AgentPool(cfg, list(robots), bus.connect(), "r1", declare_tokens=False)
    return cfg, bus, pool


def test_pool_runs_a_step_once_and_reports_its_rejections():
    cfg, bus, pool = _pool()
    reports = bus.subscribe(keys.report_key("r1", 0))
    si = encode(step_input(0, 0))
    bus.publish(keys.in_key("r1", 0), si)
    bus.publish(keys.in_key("r1", 0), si)  # the same step twice in one batch: a replay
    bus.publish(keys.in_key("r1", 0), b"garbage")
    assert pool.poll() == 1
    assert pool.rejected == 2 and pool.rejected_by_robot == {0: 2, 1: 0}
    first = [p for _, p in reports.drain()]
    odo = Odometry(dx=0.5, dy=0.0, dtheta=0.0, sigma_xy=0.05, sigma_theta=0.01)
    # The step just run, sent again byte for byte (the world does after a router outage):
    # answered again with the same bytes, not stepped again, not a rejection.
    bus.publish(keys.in_key("r1", 0), si)
    assert pool.poll() == 0 and pool.steps_run == 1 and pool.rejected == 2
    assert [p for _, p in reports.drain()] == first
    bus.publish(keys.in_key("r1", 0), encode(step_input(0, 0, contacts=[1])))  # step 0 again,
    # other bytes: not the world's
    bus.publish(keys.in_key("r1", 0), encode(step_input(0, 2, odometry=odo)))  # a skip
    bus.publish(keys.in_key("r1", 0), encode(step_input(0, 1)))  # no odometry after step 0
    assert pool.poll() == 0
    assert reports.drain() == []
    bus.publish(keys.in_key("r1", 0), encode(step_input(0, 1, odometry=odo)))
    assert pool.poll() == 1
    got = [decode(p, StepReport, robot=0) for _, p in reports.drain()]
    assert [(r.step, r.metrics.rejected) for r in got] == [(1, 5)]
    assert [decode(p, StepReport, robot=0).metrics.rejected for p in first] == [2]
    assert pool.rejected_by_robot == {0: 5, 1: 0} and pool.resent == 1


def test_pool_control_rules():
    cfg, bus, pool = _pool()
    for _, payload in forgeries("r1", 2, 0)["control"]:
        bus.publish(keys.control_key("r1"), payload)
    pool.poll()
    assert not pool.stopped
    # Charged to the pool's lowest robot, so per-robot counts add up to the total.
    assert pool.rejected == 8 and pool.rejected_by_robot == {0: 8, 1: 0}
    bus.publish(keys.control_key("r1"), encode(Control(v=V, command="start", run="r1")))
    pool.poll()
    assert not pool.stopped and pool.rejected == 8
    bus.publish(keys.control_key("r1"), encode(Control(v=V, command="stop", run="r1")))
    pool.poll()
    assert pool.stopped


def test_pool_refuses_a_config_other_than_the_worlds():
    import yaml

    from common import config as cfgmod

    cfg, bus, pool = _pool()
    same = yaml.safe_dump(cfgmod.to_dict(cfg), sort_keys=False)
    bus.publish(keys.control_key("r1"), encode(Control(v=V, command="start", run="r1",
                                                       config_yaml=same)))
    pool.poll()
    assert pool.refused is None and not pool.stopped
    other = cfgmod.load(None, {**cfgmod.parse_set(LIGHT), "run.seed": 7, "neighborhood.k": 2})
    bus.publish(keys.control_key("r1"), encode(Control(
        v=V, command="start", run="r1",
        config_yaml=yaml.safe_dump(cfgmod.to_dict(other), sort_keys=False))))
    bus.publish(keys.in_key("r1", 0), encode(step_input(0, 0)))
    assert pool.poll() == 0  # no step under the wrong config
    assert pool.stopped and pool.serve() is False
    assert "neighborhood.k: world 2, agent 3" in pool.refused
    assert "run.seed: world 7, agent 0" in pool.refused


# --- end to end over Zenoh ----------------------------------------------------------------


class StepWatch:
    """A test-side Zenoh client following one robot's reports (the step it has done)."""

    def __init__(self, endpoint: str, run: str, robot: int,
                 auth: tuple[str, str] | None = None) -> None:
        self.bus = ZenohBus.connect(endpoint, auth=auth)
        self.robot = robot
        self.sub = self.bus.subscribe(keys.report_key(run, robot))
        self.last = -1

    def poll(self) -> int:
        for _, payload in self.sub.drain():
            try:
                step = decode(payload, StepReport, robot=self.robot).step
            except MessageError:
                continue  # the forgeries this test publishes come back to it, too
            self.last = max(self.last, step)
        return self.last

    def wait_step(self, step: int, timeout_s: float = 60.0) -> int:
        deadline = time.monotonic() + timeout_s
        while self.poll() < step:
            left = deadline - time.monotonic()
            assert left > 0, f"robot {self.robot} did not reach step {step} in {timeout_s} s"
            self.sub.wait(min(left, 0.5))
        return self.last

    def close(self) -> None:
        self.bus.close()


def _final(run_dir):
    import json

    return json.loads((run_dir / "final_estimates.json").read_text())


@pytest.mark.slow
def test_sigkill_one_agent_mid_run(tmp_path):
    """Robot 2's process is SIGKILLed at about step 20 of 60: the run completes, robot 2 is
    dead from the first step it did not report, the other four run to the end."""
    la = launcher(tmp_path, "processes", LIGHT, steps=60, tolerate_agent_exit=True)
    watch = None
    try:
        la.start()
        watch = StepWatch(la.endpoint, la.run_id, 2, auth(la))
        watch.wait_step(20)
        os.kill(la.child("agent 2").pid, signal.SIGKILL)
        summary = la.wait()
        last = watch.poll()  # every report robot 2 got out before it died is in by now
    finally:
        la.stop()
        if watch is not None:
            watch.close()
    assert summary["steps"] == 60 and summary["dead_robots"] == [2]
    assert summary["dead_since"] == {"2": last + 1}
    assert summary["scored_until"] == {"2": last}  # its scores are of its last report
    assert 20 <= last + 1 <= 23
    codes = {p["role"]: p["exit_code"] for p in summary["processes"]}
    assert codes.pop("agent 2") == -signal.SIGKILL
    assert set(codes.values()) == {0}
    robots = _final(la.out)["robots"]
    assert robots["2"]["step"] == last
    assert {r: robots[r]["step"] for r in "0134"} == dict.fromkeys("0134", 59)
    assert "robot 2 dead from step" in la.stream.text()


@pytest.mark.slow
def test_silent_agent_is_marked_dead_by_the_report_timeout(tmp_path):
    """Robot 2's agent (here, in the test process) keeps its session and token but stops
    stepping after step 4: the world's report timeout marks it dead from step 5 and the run
    goes on; when it resumes, its late messages are rejected and it leaves on stop."""
    overrides = [*LIGHT, "robots.count=3"]
    la = launcher(tmp_path, "processes", overrides, steps=30, detach_robot=2,
                  report_timeout_s=1.5)
    bus = pool = None
    try:
        la.start()
        bus = ZenohBus.connect(la.endpoint, auth=auth(la, "agent-2"))
        pool = AgentPool(load_cfg(overrides, steps=30), [2], bus, la.run_id)
        deadline = time.monotonic() + 60
        while pool.last_step[2] < 4:
            assert time.monotonic() < deadline, "robot 2 never reached step 4"
            if not pool.poll():
                pool._subs[2].wait(0.2)
        la.stream.wait_for(r"robot 2 dead from step 5: no report within 1.5 s", 30)

        def resume() -> None:
            pool.serve(idle_timeout_s=60)
            pool.close()  # at once: the world waits for the tokens to go

        t = threading.Thread(target=resume, daemon=True)
        t.start()
        summary = la.wait()
        t.join(timeout=30)
        assert pool.stopped
    finally:
        la.stop()
        if bus is not None:
            bus.close()
    assert summary["dead_robots"] == [2] and summary["dead_since"] == {"2": 5}
    assert summary["steps"] == 30
    # Its late Outgoing and StepReport of step 5, from a robot already dead.
    assert summary["messages_rejected"] == 2
    robots = _final(la.out)["robots"]
    assert (robots["0"]["step"], robots["1"]["step"], robots["2"]["step"]) == (29, 29, 4)


@pytest.mark.slow
def test_failed_process_stops_the_run_and_is_named(tmp_path):
    la = launcher(tmp_path, "processes", [*LIGHT, "robots.count=3"], steps=300)
    watch = None
    try:
        la.start()
        watch = StepWatch(la.endpoint, la.run_id, 1, auth(la))
        watch.wait_step(2)
        pid = la.child("agent 1").pid
        os.kill(pid, signal.SIGKILL)
        with pytest.raises(LaunchError, match=rf"agent 1 \(pid {pid}\) killed by SIGKILL"):
            la.wait()
    finally:
        la.stop()
        if watch is not None:
            watch.close()
    assert all(c.poll() is not None for c in la.children)
    assert not (la.out / "final_estimates.json").exists()


@pytest.mark.slow
def test_bad_messages_on_every_key_are_rejected_and_counted(tmp_path):
    """Two rounds of forgeries (at steps 10 and 40) on every robot's in / out / report key
    and on the control key: the world and the agents reject each exactly once, no process
    dies, and the estimates are byte-identical to the clean run's."""
    clean = memory_run()
    la = launcher(tmp_path, "processes", LIGHT, steps=100)
    watch = None
    sent = {"agents": 0, "world": 0, "control": 0}
    try:
        la.start()
        watch = StepWatch(la.endpoint, la.run_id, 0, auth(la))
        for at in (10, 40):
            step = watch.wait_step(at) + 1
            for audience, msgs in forgeries(la.run_id, 5, step).items():
                for key, payload in msgs:
                    watch.bus.publish(key, payload)
                sent[audience] += len(msgs)
        summary = la.wait()
    finally:
        la.stop()
        if watch is not None:
            watch.close()
    assert sent == {"agents": 2 * 5 * 8, "world": 2 * (5 * 16 + 2), "control": 2 * 8}
    assert summary["messages_rejected"] == sent["world"]
    # Each of the 5 agent processes rejects every control forgery once.
    assert summary["agent_messages_rejected"] == sent["agents"] + 5 * sent["control"]
    assert summary["dead_robots"] == [] and summary["steps"] == 100
    assert all(p["exit_code"] == 0 for p in summary["processes"])
    assert (la.out / "final_estimates.json").read_bytes() == (
        clean / "final_estimates.json").read_bytes()
    text = la.stream.text()
    for r in range(5):
        assert f"agent {r}: stopped by the world after 100 steps; 32 messages rejected" in text
    assert "rejected message on" in text  # the world logs each one with its reason


@pytest.mark.slow
def test_detached_robot_run_by_hand_gives_the_same_estimates(tmp_path):
    la = launcher(tmp_path, "pool", LIGHT, steps=100, detach_robot=3)
    log = tmp_path / "agent3.log"
    proc = None
    try:
        la.start()
        m = la.stream.wait_for(r"^\s+(ddfsim agent .*--robot 3 .*--debug)$", 10)
        cmd = m.group(1)
        assert cmd == la.detached_command()
        with open(log, "w") as f:
            proc = subprocess.Popen(shlex.split(cmd), stdout=f, stderr=subprocess.STDOUT,
                                    cwd=ROOT, env={**os.environ, **CHILD_ENV})
        summary = la.wait()
        assert proc.wait(timeout=30) == 0
    finally:
        la.stop()
        if proc is not None and proc.poll() is None:
            proc.kill()
    assert summary["detached_robots"] == [3] and summary["dead_robots"] == []
    assert [p["role"] for p in summary["processes"]] == ["router", "world", "pool 0-1",
                                                         "pool 2,4"]
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run() / "final_estimates.json").read_bytes()
    debug = log.read_text()
    assert re.search(r"robot 3 step 0 in: odometry none, \d+ measurements", debug)
    assert re.search(r"robot 3 step 99 out: .* step total [\d.]+ ms", debug)
    assert "agent 3: stopped by the world after 100 steps" in debug


def _popen(args: list[str], log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "ddfsim", *args], stdout=log,
                            stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, **CHILD_ENV})


class ByHand:
    """The README's by-hand topology without credentials: a router on a free port, the
    world (400 steps of the light default.yaml, run folder ``tmp/run``) and two agent
    processes ``a`` (robots 0-2) and ``b`` (3-4), each logging to ``tmp/NAME.log``; robot
    4's reports followed by ``watch``. A context manager: every process still up is killed
    on exit."""

    def __init__(self, tmp_path, run_id: str, extra: tuple[str, ...] = ()) -> None:
        self.tmp, self.run_id, self.extra = tmp_path, run_id, list(extra)
        self.procs: dict[str, subprocess.Popen] = {}
        self.watch: StepWatch | None = None
        self.logs = {n: open(tmp_path / f"{n}.log", "w+") for n in ("world", "a", "b")}
        try:
            self._start(run_id)
        except BaseException:
            self.__exit__()
            raise

    def _start(self, run_id: str) -> None:
        tmp_path = self.tmp
        self.procs["router"] = subprocess.Popen(
            [sys.executable, "-m", "ddfsim", "router", "--listen", "tcp/127.0.0.1:0"],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
            env={**os.environ, **CHILD_ENV})
        line = self.procs["router"].stdout.readline()
        self.endpoint = re.search(r"router listening on (\S+)", line).group(1)
        common = ["default.yaml", *set_args(LIGHT), "--connect", self.endpoint,
                  "--run-id", run_id, *self.extra]
        self.procs["world"] = _popen(["world", *common, "--steps", "400", "--out",
                                      str(tmp_path / "run")], self.logs["world"])
        self.procs["a"] = _popen(["agent", *common, "--robots", "0-2"], self.logs["a"])
        self.procs["b"] = _popen(["agent", *common, "--robots", "3-4"], self.logs["b"])
        self.watch = StepWatch(self.endpoint, run_id, 4)

    def kill_at(self, step: int, role: str, wait_for: tuple[str, ...]) -> tuple[dict, float]:
        """SIGKILL ``role`` once robot 4 reported ``step``; the exit codes of ``wait_for``
        and the seconds from the kill until the last of them exited."""
        self.watch.wait_step(step, timeout_s=120)
        self.watch.close()
        self.watch = None
        os.kill(self.procs[role].pid, signal.SIGKILL)
        killed = time.monotonic()
        codes = {n: self.procs[n].wait(timeout=30) for n in wait_for}
        return codes, time.monotonic() - killed

    def log(self, name: str) -> str:
        self.logs[name].seek(0)
        return self.logs[name].read()

    def __enter__(self) -> ByHand:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.watch is not None:
            self.watch.close()
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.mark.slow
def test_agents_exit_non_zero_within_seconds_when_the_world_dies(tmp_path):
    """The by-hand topology (router, world, two agent processes). The world is SIGKILLed
    once robot 4 reported step 120 of 400: both agents exit 3 within 5 s naming the world
    (without the world's token they would idle to their 600 s timeout), and metrics.csv,
    written and flushed as each step is scored, holds every finished step: at least 0-118
    (step 120's input goes out after step 119 is gated, before it is recorded)."""
    with ByHand(tmp_path, "worldkill") as run:
        codes, took = run.kill_at(120, "world", ("a", "b"))
    assert codes == {"a": 3, "b": 3}, codes
    assert took < 5.0, took
    for n in ("a", "b"):
        text = run.log(n)
        assert f"the world server of run {run.run_id} went away" in text, text
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[1:]
    written = sorted({int(r.split(",")[0]) for r in rows})
    assert written == list(range(len(written))) and len(written) >= 119, written[-3:]
    assert all(len([r for r in rows if r.startswith(f"{k},")]) == 5 for k in written)


def test_a_run_whose_every_robot_died_stops_and_says_so(tmp_path, monkeypatch):
    """Every agent fails from step 3 on (memory mode, report timeout 0.2 s): the world stops
    after step 3 with AllRobotsDeadError naming the last robot and the step, instead of
    running the remaining steps alone and reporting a run; metrics.csv keeps steps 0-2 (step 3
    has no report to score)."""
    from robot_agent.agent import Agent
    from world_server.recorder import Recorder
    from world_server.server import AllRobotsDeadError, ServerOptions, WorldServer
    from world_server.world import World

    real = Agent.step

    def failing(self, si):
        if si.step >= 3:
            raise RuntimeError("injected")
        return real(self, si)

    monkeypatch.setattr(Agent, "step", failing)
    cfg = load_cfg(LIGHT, steps=20)
    bus = MemoryBus()
    pool = AgentPool(cfg, list(range(cfg.robots.count)), bus, "r1", declare_tokens=False)
    world = World(cfg)
    rec = Recorder(cfg, tmp_path, world, mode="memory")
    server = WorldServer(cfg, bus, "r1", world, rec, ServerOptions(
        wait_for_tokens=False, pump=pool.poll, report_timeout_s=0.2))
    with pytest.raises(AllRobotsDeadError, match=r"robot 4, from step 3\): the run stops "
                                                 r"after step 3 of 20"):
        server.run()
    rec.abort()
    rows = (tmp_path / "metrics.csv").read_text().splitlines()[1:]
    assert sorted({int(r.split(",")[0]) for r in rows}) == [0, 1, 2]
    assert not (tmp_path / "summary.json").exists()


@pytest.mark.slow
def test_every_process_names_the_router_when_it_dies(tmp_path):
    """The by-hand topology with ``--router-wait 3``; the router is SIGKILLed at about step
    60 of 400 and not started again: the world and both agents exit 6 after waiting for it,
    within the wait plus 5 s, each naming the router (the robots' tokens vanish with the
    router: without the check the world would take them all for dead)."""
    with ByHand(tmp_path, "routerkill", extra=("--router-wait", "3")) as run:
        codes, took = run.kill_at(60, "router", ("world", "a", "b"))
    assert codes == {"world": 6, "a": 6, "b": 6}, codes
    assert 3.0 < took < 3.0 + 5.0, took
    for n in ("world", "a", "b"):
        text = run.log(n)
        assert "lost the router" in text and "did not come back within 3 s" in text, text
        assert n == "world" or run.endpoint in text, text
    assert not (tmp_path / "run" / "summary.json").exists()


@pytest.mark.slow
def test_a_router_started_again_within_the_wait_changes_no_estimate(tmp_path):
    """``ddfsim run`` (pool mode, access control on): the router is SIGKILLed once robot 4
    reported step 24 of 100; the launcher starts it again on the same endpoint, world and
    agents resume the step they were at (inputs and answers lost with the router are sent
    again), and the run completes with final_estimates.json byte for byte the undisturbed
    memory run's; no step is lost or doubled, no robot is dead, and the summary says when
    the router was down."""
    la = launcher(tmp_path, "pool", LIGHT, steps=100)
    watch = None
    try:
        la.start()
        watch = StepWatch(la.endpoint, la.run_id, 4, auth(la))
        watch.wait_step(24, timeout_s=120)
        watch.close()
        watch = None
        os.kill(la.child("router").pid, signal.SIGKILL)
        summary = la.wait()
    finally:
        la.stop()
        if watch is not None:
            watch.close()
    assert summary["steps"] == 100 and summary["dead_robots"] == []
    assert summary["messages_rejected"] == 0
    outages = summary["router_outages"]
    assert len(outages) == 1 and 24 <= outages[0]["step"] <= 27, outages
    routers = [p for p in summary["processes"] if p["role"] == "router"]
    assert [p["exit_code"] for p in routers] == [-signal.SIGKILL, 0]
    assert "starting it again on " + la.endpoint in la.stream.text()
    assert (la.out / "final_estimates.json").read_bytes() == (
        memory_run() / "final_estimates.json").read_bytes()
    rows = (la.out / "metrics.csv").read_text().splitlines()[1:]
    assert sorted(tuple(map(int, r.split(",")[:2])) for r in rows) == [
        (k, r) for k in range(100) for r in range(5)]
