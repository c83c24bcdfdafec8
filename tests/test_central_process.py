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
