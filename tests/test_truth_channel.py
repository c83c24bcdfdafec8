"""No truth channel through the seed: an agent never holds the world's ``run.seed``.

The world's seed fixes its noise streams (common/rng.py), so an agent that knew it could
rebuild the noise-free bearings and ranges of its own StepInputs, and from the unshuffled
sensing order the true landmark ids. Every agent holds ``common.config.agent_config(cfg)``
instead: the world's config with the seed replaced by ``AGENT_SEED``. What is held here:
what each agent holds, what the world sends it, what the launcher passes it, and that the
world rebuilt from what an agent holds reproduces none of its measurements (while with the
world's own seed, the positive control, it reproduces them exactly). What is not excluded:
an agent guessing the seed by trying them all (seeds are small integers).
"""

from __future__ import annotations

import numpy as np
import pytest
import yaml

from common import config as cfgmod
from common.transport import MemoryBus
from ddfsim.launcher import Launcher
from robot_agent.agent import Agent
from robot_agent.pool import AgentPool
from world_server.world import World

SEEDS = (1, 5, 12345)


@pytest.mark.parametrize("seed", SEEDS)
def test_agents_hold_a_config_without_the_worlds_seed(seed):
    cfg = cfgmod.load(None, {"run.seed": seed})
    held = cfgmod.agent_config(cfg)
    assert held.run.seed == cfgmod.AGENT_SEED != seed
    # Only the seed differs.
    a, b = cfgmod.to_dict(cfg), cfgmod.to_dict(held)
    assert {(s, k) for s in a for k in a[s] if a[s][k] != b[s][k]} == {("run", "seed")}
    assert Agent(0, cfg).cfg.run.seed == cfgmod.AGENT_SEED
    pool = AgentPool(cfg, [0, 1], MemoryBus(), "r1", declare_tokens=False)
    assert pool.cfg.run.seed == cfgmod.AGENT_SEED
    assert all(ag.cfg.run.seed == cfgmod.AGENT_SEED for ag in pool.agents.values())


def test_the_launcher_never_passes_the_seed_to_an_agent(tmp_path):
    la = Launcher(cfg=cfgmod.load(None, {"run.seed": 5}), mode="pool", out=tmp_path / "o",
                  run_id="r1", seed=5)
    la.endpoint = "tcp/127.0.0.1:1"
    world, agent = la.world_command(), la.agent_command([0, 1])
    assert world[world.index("--seed") + 1] == "5"
    assert "--seed" not in agent


def test_agents_compare_configs_without_the_seed():
    """The start message's config is compared as agents hold it: an agent started with
    another --seed (or none) runs; any other difference still refuses it."""
    world = cfgmod.load(None, {"run.seed": 5})
    sent = yaml.safe_dump(cfgmod.to_dict(cfgmod.agent_config(world)), sort_keys=False)
    pool = AgentPool(cfgmod.load(None, {"run.seed": 7}), [0], MemoryBus(), "r1",
                     declare_tokens=False)
    pool._check_config(sent)
    assert not getattr(pool, "refused", None) and not pool.stopped
    other = AgentPool(cfgmod.load(None, {"neighborhood.k": 2}), [0], MemoryBus(), "r1",
                      declare_tokens=False)
    other._check_config(sent)
    assert "neighborhood.k" in other.refused and other.stopped


@pytest.mark.parametrize("seed", SEEDS)
def test_a_world_rebuilt_from_what_an_agent_holds_reproduces_no_measurement(seed):
    cfg = cfgmod.load(None, {"run.seed": seed, "run.steps": 5})
    real, rebuilt, control = World(cfg), World(Agent(0, cfg).cfg), World(cfg)
    same = exact = total = 0
    for _ in range(5):
        ws, wr, wc = real.step(), rebuilt.step(), control.step()
        for r in range(cfg.robots.count):
            z = np.asarray(ws.measurements[r])
            exact += z.shape == np.asarray(wc.measurements[r]).shape and np.array_equal(
                z, wc.measurements[r])
            zr = np.asarray(wr.measurements[r])
            same += z.shape == zr.shape and np.allclose(z, zr, atol=1e-9)
            total += 1
    assert exact == total  # with the world's seed, the rebuild is exact
    assert same == 0  # with the agent's, not one robot-step matches
    a, b = real.scenario.landmarks, rebuilt.scenario.landmarks
    assert a.shape != b.shape or not np.array_equal(a, b)
