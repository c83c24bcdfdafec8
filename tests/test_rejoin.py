"""Rejoin: an agent rebuilt from its checkpoint journal (robot_agent/checkpoint.py) is the
agent it was, bit for bit; a journal that is not the robot's is refused, a torn one read up
to the tear; a robot whose process was killed and started again is re-admitted by the
world and maps on.
"""

from __future__ import annotations

import os
import shutil
import signal
import time

import msgspec
import pytest
from e2e_util import LIGHT, auth, launcher, load_cfg

from common import keys
from common.messages import StepInput, StepReport, decode, encode
from common.transport import MemoryBus
from robot_agent import checkpoint
from robot_agent.pool import AgentPool
from world_server.recorder import Recorder
from world_server.server import ServerOptions, WorldServer
from world_server.world import World


def _memory_run(tmp_path, steps: int):
    """A memory-mode run of ``steps`` steps whose pool journals into tmp/ckpt; returns the
    config, the world (to draw the next step from) and the pool."""
    cfg = load_cfg(LIGHT, steps=steps)
    bus = MemoryBus()
    pool = AgentPool(cfg, list(range(cfg.robots.count)), bus, "r1", declare_tokens=False,
                     checkpoint_dir=tmp_path / "ckpt", checkpoint_every=4)
    world = World(cfg)
    rec = Recorder(cfg, tmp_path / "run", world, mode="memory")
    WorldServer(cfg, bus, "r1", world, rec, ServerOptions(
        wait_for_tokens=False, pump=pool.poll)).run()
    return cfg, bus, world, pool


def _answers(bus, pool, si: StepInput) -> tuple[bytes, bytes]:
    out = bus.subscribe(keys.out_key("r1", si.robot))
    rep = bus.subscribe(keys.report_key("r1", si.robot))
    bus.publish(keys.in_key("r1", si.robot), encode(si))
    assert pool.poll() == 1
    (_, o), = out.drain()
    (_, r), = rep.drain()
    out.close()
    rep.close()
    # The report without its CPU timings (measured, never an estimate).
    report = decode(r, StepReport, robot=si.robot)
    untimed = msgspec.structs.replace(report.metrics, local_time_s=0.0, condense_time_s=0.0,
                                      neighborhood_time_s=0.0)
    return o, encode(msgspec.structs.replace(report, metrics=untimed))


def test_a_pool_rebuilt_from_its_journals_answers_the_next_step_bit_for_bit(tmp_path):
    """30 steps of the light world; a second pool on the same checkpoint folder replays
    every robot's journal to step 29, and both pools answer step 30 (the same input) with
    identical Outgoing and StepReport bytes (but the CPU timings), every robot."""
    cfg, bus, world, pool = _memory_run(tmp_path, 30)
    shutil.copytree(tmp_path / "ckpt", tmp_path / "copy")  # as a restarted process finds it
    bus2 = MemoryBus()
    again = AgentPool(cfg, list(range(cfg.robots.count)), bus2, "r1", declare_tokens=False,
                      checkpoint_dir=tmp_path / "copy")
    assert again.restored == dict.fromkeys(range(cfg.robots.count), 29)
    ws = world.step()
    for rid in range(cfg.robots.count):
        si = world.step_input(ws, rid, [], known_association=False, known_start=False)
        assert _answers(bus, pool, si) == _answers(bus2, again, si), rid
    pool.close()
    again.close()


def test_a_journal_of_another_run_or_config_is_refused_and_a_torn_one_read_to_the_tear(
        tmp_path):
    cfg, bus, world, pool = _memory_run(tmp_path, 12)
    pool.close()
    path = checkpoint.journal_path(tmp_path / "ckpt", 2)
    digest = pool._digest
    entries = list(checkpoint.read(path, "r1", 2, digest, 1 << 20))
    assert [decode(p, StepInput, robot=2).step for p, _ in entries] == list(range(12))
    with pytest.raises(checkpoint.JournalError, match="not of"):
        list(checkpoint.read(path, "r2", 2, digest, 1 << 20))
    with pytest.raises(checkpoint.JournalError, match="not of"):
        list(checkpoint.read(path, "r1", 2, "0" * 32, 1 << 20))
    # The process died in the middle of writing step 11: steps 0-10 remain.
    os.truncate(path, entries[-1][1] - 7)
    other = AgentPool(cfg, [2], MemoryBus(), "r1", declare_tokens=False,
                      checkpoint_dir=tmp_path / "ckpt")
    assert other.restored == {2: 10}
    other.close()
    # Another run id: the journal is not replayed, the robot starts afresh.
    fresh = AgentPool(cfg, [1], MemoryBus(), "r9", declare_tokens=False,
                      checkpoint_dir=tmp_path / "ckpt")
    assert fresh.restored == {} and fresh.last_step == {1: -1}
    fresh.close()
    # Garbage where the journal was: refused, never a crash.
    path.write_bytes(os.urandom(3000))
    garbage = AgentPool(cfg, [2], MemoryBus(), "r1", declare_tokens=False,
                        checkpoint_dir=tmp_path / "ckpt")
    assert garbage.restored == {}
    garbage.close()


def _metrics(run_dir, robot: int, step: int) -> dict:
    lines = (run_dir / "metrics.csv").read_text().splitlines()
    head = lines[0].split(",")
    for line in lines[1:]:
        row = dict(zip(head, line.split(","), strict=True))
        if int(row["step"]) == step and int(row["robot"]) == robot:
            return row
    raise AssertionError(f"no row for robot {robot} at step {step}")


def kill_robot_3_at_30(out, kill: bool, checkpoint_every: int = 0):
    """``ddfsim run`` (processes, access control on, 400 steps of the light world,
    journals every ``checkpoint_every`` steps, 0: none); with ``kill`` robot 3's process
    is SIGKILLed once it reported step 30 and started again with the same command.
    Returns the launcher and the summary."""
    from test_robustness import StepWatch

    la = launcher(out, "processes", LIGHT, steps=400, tolerate_agent_exit=True,
                  checkpoint_every=checkpoint_every)
    watch = None
    try:
        la.start()
        if kill:
            watch = StepWatch(la.endpoint, la.run_id, 3, auth(la))
            watch.wait_step(30, timeout_s=120)
            os.kill(la.child("agent 3").pid, signal.SIGKILL)
            time.sleep(1.0)  # the world marks it dead meanwhile
            la._spawn("agent 3", la.agent_command([3]), tolerated=True)
        summary = la.wait()
    finally:
        la.stop()
        if watch is not None:
            watch.close()
    return la, summary


@pytest.mark.slow
def test_a_killed_robot_started_again_rejoins_and_maps_as_well(tmp_path):
    """``ddfsim run`` (processes, access control on, journals fsynced every 5 steps): robot
    3's process is SIGKILLed once it reported step 30 of 400 and started again with the same
    command; it replays its journal, the world re-admits it from the step after its token
    returns (its odometry composed over the steps it missed), and it maps to the end: no
    robot dead at the end, summary.json ``rejoined`` says when, and robot 3's final local
    and neighborhood RMSE are within 1.5 x of the undisturbed run's."""
    la, summary = kill_robot_3_at_30(tmp_path / "killed", kill=True, checkpoint_every=5)
    assert summary["dead_robots"] == [] and summary["steps"] == 400
    (back,) = summary["rejoined"]["3"]
    assert 31 <= back["dead_from"] <= 34 and back["back_from"] > back["dead_from"], back
    text = la.stream.text()
    assert "robot 3: rebuilt from its checkpoint" in text
    assert f"robot 3 rejoins at step {back['back_from']}" in text
    base, _ = kill_robot_3_at_30(tmp_path / "undisturbed", kill=False, checkpoint_every=5)
    got, ref = _metrics(la.out, 3, 399), _metrics(base.out, 3, 399)
    for col in ("rmse_local_m", "rmse_neighborhood_m"):
        assert float(got[col]) <= 1.5 * float(ref[col]), (col, got[col], ref[col])


@pytest.mark.slow
def test_a_hung_agent_continued_rejoins(tmp_path):
    """Robot 2's process is SIGSTOPped 5 s at about step 30 of 400 (journals on): the
    router drops its session after the 2 s lease and the world marks it dead; continued,
    its session reconnects and declares its token again, the world re-admits it and it
    runs to the end (rebuilt from its journal if it had stepped an input the world no
    longer took from it)."""
    from test_robustness import StepWatch

    la = launcher(tmp_path, "processes", LIGHT, steps=400, tolerate_agent_exit=True,
                  checkpoint_every=5)
    watch = None
    try:
        la.start()
        watch = StepWatch(la.endpoint, la.run_id, 2, auth(la))
        watch.wait_step(30, timeout_s=120)
        pid = la.child("agent 2").pid
        os.kill(pid, signal.SIGSTOP)
        time.sleep(5.0)
        os.kill(pid, signal.SIGCONT)
        summary = la.wait()
    finally:
        la.stop()
        if watch is not None:
            watch.close()
    assert summary["dead_robots"] == [] and summary["steps"] == 400
    (back,) = summary["rejoined"]["2"]
    assert 31 <= back["dead_from"] <= 40 and back["back_from"] > back["dead_from"], back
    assert "agent 2: stopped by the world after 400 steps" in la.stream.text()


def test_only_a_token_that_went_and_came_back_outside_a_router_outage_rejoins(tmp_path):
    """The world's rule for a dead robot's token (world_server/server.py ``_drain_alive``):
    gone and back with the router unchanged is a fresh session (re-admission possible);
    gone and back around a router outage is the router's doing (every token goes and comes
    back with it, also a dead robot's whose process still runs), and is not; a token that
    never went (a robot dead by report timeout) is not either."""
    cfg = load_cfg(LIGHT, steps=10)
    bus = MemoryBus()
    world = World(cfg)
    server = WorldServer(cfg, bus, "r1", world, Recorder(cfg, tmp_path, world, mode="memory"),
                         ServerOptions(wait_for_tokens=True))
    tokens = {r: bus.declare_token(keys.alive_key("r1", r)) for r in range(3)}
    server._drain_alive()
    for r in range(3):
        server._mark_dead(r, 5, "test")
    tokens[0].undeclare()  # robot 0: its process died ...
    tokens[1].undeclare()  # robot 1: the same, but a router outage is seen meanwhile
    server._drain_alive()
    time.sleep(2 * 0.25)
    server._last_outage_at = time.monotonic()
    tokens[0] = bus.declare_token(keys.alive_key("r1", 0))  # ... and came back (restarted)
    tokens[1] = bus.declare_token(keys.alive_key("r1", 1))
    server._drain_alive()
    assert server._returned == set()  # an outage after both losses: neither is trusted
    server._last_outage_at = None
    for r in (0, 1):
        tokens[r].undeclare()
    server._drain_alive()
    server._last_outage_at = time.monotonic()  # an outage seen after the losses
    time.sleep(2 * 0.25)
    tokens[0] = bus.declare_token(keys.alive_key("r1", 0))
    server._drain_alive()
    # Robot 0's token went before the outage was seen: the outage may have taken it.
    assert 0 not in server._returned
    tokens[0].undeclare()
    server._drain_alive()  # gone again, now well after the outage
    tokens[0] = bus.declare_token(keys.alive_key("r1", 0))
    server._drain_alive()
    assert server._returned == {0} and 2 not in server._returned  # 2's token never went
