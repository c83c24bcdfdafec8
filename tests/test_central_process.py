"""The centralized reference in a child process gives the inline reference's numbers, and
losing the child loses the reference (NaN), never the run."""

from __future__ import annotations

import math

import numpy as np

from common import config as cfgmod
from world_server.central_process import InlineCentral, ProcessCentral
from world_server.world import World


def _args(world, cfg):
    return (np.asarray(world.scenario.starts, float), cfg.agent.prior_sigma_xy,
            cfg.agent.prior_sigma_theta, None, False,
            np.asarray(world.scenario.landmarks, float), True,
            (cfg.sensing.sigma_bearing, cfg.sensing.sigma_range))


def _feed(central, world, cfg, checkpoints):
    out = {}
    for _ in range(cfg.run.steps):
        ws = world.step()
        central.add_step(ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                   for r in range(cfg.robots.count)])
        if ws.step in checkpoints:
            central.request(ws.step)
            # The inline one answers at once; the process one in time.
            out[ws.step] = central.take(ws.step)
    for step in checkpoints:
        if out.get(step) is None:
            out[step] = central.take(step, wait=True)
    return out


def test_process_reference_equals_the_inline_one():
    cfg = cfgmod.load(None, {"run.steps": 20})
    inline = InlineCentral(*_args(World(cfg), cfg))
    a = _feed(inline, World(cfg), cfg, {0, 10, 19})
    la = inline.solve()
    proc = ProcessCentral(*_args(World(cfg), cfg))
    try:
        b = _feed(proc, World(cfg), cfg, {0, 10, 19})
        lb = proc.solve()
    finally:
        proc.close()
    assert a == b and all(math.isfinite(v) for v in a.values())
    assert la.keys() == lb.keys() and la
    assert all(np.array_equal(la[t], lb[t]) for t in la)


def test_a_lost_child_gives_nan_and_no_landmarks():
    cfg = cfgmod.load(None, {"run.steps": 5})
    world = World(cfg)
    proc = ProcessCentral(*_args(world, cfg))
    try:
        ws = world.step()
        proc.add_step(ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                for r in range(cfg.robots.count)])
        proc.request(ws.step)
        assert math.isfinite(proc.take(ws.step, wait=True))
        proc._proc.kill()
        proc._proc.join(5.0)
        ws = world.step()
        proc.add_step(ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                for r in range(cfg.robots.count)])
        proc.request(ws.step)
        assert math.isnan(proc.take(ws.step, wait=True))
        assert proc.solve() == {}
    finally:
        proc.close()


def test_a_silent_child_is_given_up_on_not_waited_for_forever(monkeypatch):
    """A child that stops answering (here: stopped) costs WAIT_S once, then the reference
    is lost: the next checkpoint and the final solve do not wait again."""
    import os
    import signal
    import time

    cfg = cfgmod.load(None, {"run.steps": 3})
    world = World(cfg)
    proc = ProcessCentral(*_args(world, cfg))
    monkeypatch.setattr(proc, "WAIT_S", 1.0)
    try:
        os.kill(proc._proc.pid, signal.SIGSTOP)
        t0 = time.monotonic()
        for _ in range(2):
            ws = world.step()
            proc.add_step(ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                    for r in range(cfg.robots.count)])
            proc.request(ws.step)
        assert math.isnan(proc.take(0, wait=True)) and math.isnan(proc.take(1, wait=True))
        assert proc.solve() == {}
        assert time.monotonic() - t0 < 5.0
    finally:
        os.kill(proc._proc.pid, signal.SIGCONT)
        proc.close()


def test_an_error_in_the_child_is_reported_and_costs_only_the_reference(caplog):
    """A reference that raises (here: a measurement of an unknown robot) ends the child; the
    world is told why and gets NaN."""
    cfg = cfgmod.load(None, {"run.steps": 3})
    world = World(cfg)
    proc = ProcessCentral(*_args(world, cfg))
    try:
        ws = world.step()
        proc.add_step(ws.step, [(99, None, ws.measurements[0], ws.truth_ids[0])])
        proc.request(ws.step)
        with caplog.at_level("WARNING", logger="ddfsim.world"):
            assert math.isnan(proc.take(ws.step, wait=True))
        assert "error in the child: IndexError" in caplog.text
    finally:
        proc.close()


def test_a_failed_run_keeps_every_scored_row(tmp_path, monkeypatch):
    """Rows of a checkpoint wait for the child's RMSE; a run that fails while they wait
    still writes them (the unanswered RMSE left empty), and every step before."""
    import contextlib
    import csv
    import os
    import signal

    import pytest

    import ddfsim.runner as runner
    from world_server.recorder import Recorder

    made = []

    def recorder(*a, **kw):
        made.append(Recorder(*a, **kw, central_process=True))
        return made[-1]

    def on_step(k):
        if k == 9:  # before the checkpoint of step 10 is asked for: it is never answered
            # Step 0's checkpoint answered first (or already written), whatever the speed of
            # the machine: only step 10's is left unanswered.
            rec = made[0]
            rec.central._wait(lambda: 0 in rec.central._ready
                              or all(s != 0 for s, *_ in rec._unwritten))
            os.kill(rec.central._proc.pid, signal.SIGSTOP)
        if k == 12:
            raise RuntimeError("stop here")

    monkeypatch.setattr(runner, "Recorder", recorder)
    cfg = cfgmod.load(None, {"run.steps": 20})
    try:
        with pytest.raises(RuntimeError, match="stop here"):
            runner.run_memory(cfg, tmp_path, on_step=on_step)
    finally:
        # The aborted run's close has killed the stopped child (ProcessCentral.close).
        with contextlib.suppress(ProcessLookupError):
            os.kill(made[0].central._proc.pid, signal.SIGCONT)
        made[0].central.close()
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted({int(r["step"]) for r in rows}) == list(range(13))
    assert len(rows) == 13 * cfg.robots.count
    assert {r["rmse_centralized_m"] != "" for r in rows if r["step"] == "0"} == {True}
    assert {r["rmse_centralized_m"] for r in rows if r["step"] == "10"} == {""}


def test_a_busy_child_never_blocks_the_world():
    """The world hands a step to the child without waiting for it to read: with the child
    stopped (as if busy with a long checkpoint), 20 steps of paper_50 (about 330 KB, five
    times the pipe's buffer) go in at once, and once it runs again its answer is the inline
    one."""
    import os
    import pickle
    import signal
    import threading

    cfg = cfgmod.load("launch_configs/paper_50.yaml", {"run.steps": 20})
    world = World(cfg)
    steps = []
    for _ in range(cfg.run.steps):
        ws = world.step()
        steps.append((ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                for r in range(cfg.robots.count)]))
    assert sum(len(pickle.dumps(("add", *s))) for s in steps) > 256_000
    inline = InlineCentral(*_args(World(cfg), cfg))
    for s in steps:
        inline.add_step(*s)
    inline.request(19)
    expected = inline.take(19)
    proc = ProcessCentral(*_args(World(cfg), cfg))
    try:
        os.kill(proc._proc.pid, signal.SIGSTOP)
        fed = threading.Event()

        def feed():
            for s in steps:
                proc.add_step(*s)
            proc.request(19)
            fed.set()

        threading.Thread(target=feed, daemon=True).start()
        # A send that waited for the child would hang here until SIGCONT.
        assert fed.wait(30.0), "a send blocked on the stopped child"
    finally:
        os.kill(proc._proc.pid, signal.SIGCONT)
    try:
        assert proc.take(19, wait=True) == expected and math.isfinite(expected)
    finally:
        proc.close()


def test_the_child_runs_at_the_lowest_priority():
    """Scoring only: the child yields the CPU to the world and the agents."""
    import os

    cfg = cfgmod.load(None, {"run.steps": 1})
    proc = ProcessCentral(*_args(World(cfg), cfg))
    try:
        ws = World(cfg).step()
        proc.add_step(ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                for r in range(cfg.robots.count)])
        proc.request(0)
        assert math.isfinite(proc.take(0, wait=True))  # nice is set before the first answer
        ours = os.getpriority(os.PRIO_PROCESS, 0)
        assert os.getpriority(os.PRIO_PROCESS, proc._proc.pid) == min(19, ours + 19)
    finally:
        proc.close()


def test_close_ends_a_stopped_child_and_its_blocked_write():
    """A child that never reads (stopped) with more queued than its pipe holds: close kills
    it within its bound and the sender's blocked write ends with it."""
    import os
    import signal
    import time

    cfg = cfgmod.load("launch_configs/paper_50.yaml", {"run.steps": 20})
    world = World(cfg)
    proc = ProcessCentral(*_args(world, cfg))
    bound = proc.CLOSE_S = 1.0
    os.kill(proc._proc.pid, signal.SIGSTOP)
    for _ in range(cfg.run.steps):  # about 330 KB: the sender blocks in a full pipe
        ws = world.step()
        proc.add_step(ws.step, [(r, ws.odometry[r], ws.measurements[r], ws.truth_ids[r])
                                for r in range(cfg.robots.count)])
    t0 = time.monotonic()
    proc.close()
    assert time.monotonic() - t0 < 3 * bound + 2.0
    assert not proc._proc.is_alive() and not proc._sender.is_alive()


def test_a_step_that_cannot_be_sent_loses_the_reference_at_once(caplog):
    """An entry the pipe cannot carry (here: not picklable) fails the reference with the
    reason; the world does not wait WAIT_S for an answer that cannot come."""
    import threading
    import time

    cfg = cfgmod.load(None, {"run.steps": 2})
    world = World(cfg)
    proc = ProcessCentral(*_args(world, cfg))
    try:
        ws = world.step()
        proc.add_step(ws.step, [(0, threading.Lock(), ws.measurements[0], ws.truth_ids[0])])
        proc.request(ws.step)
        t0 = time.monotonic()
        with caplog.at_level("WARNING", logger="ddfsim.world"):
            assert math.isnan(proc.take(ws.step, wait=True))
        assert time.monotonic() - t0 < 30.0
        assert "sending to the child: TypeError" in caplog.text
    finally:
        proc.close()
