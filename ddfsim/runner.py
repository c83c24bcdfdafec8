"""Run an experiment in one process: the world server and every agent on a MemoryBus.

Memory mode goes through the same encode / decode, keys and barrier as the process modes,
so its estimates are the ones a Zenoh run of the same seed gives.
"""

from __future__ import annotations

from pathlib import Path

from common.config import Config
from common.transport import MemoryBus
from ddfsim.run_id import new_run_id  # noqa: F401  # re-exported: the runners' run ids
from robot_agent.pool import AgentPool
from world_server.recorder import Recorder
from world_server.server import ServerOptions, WorldServer
from world_server.world import World


def run_memory(
    cfg: Config,
    out_dir: Path,
    sinks: list | None = None,
    on_step=None,
    mode: str = "memory",
    world: World | None = None,
    run_id: str | None = None,
) -> dict:
    """Run ``cfg`` in this process; write the run folder; return the summary.

    ``world``: a prepared world (e.g. a dataset replay); default ``World(cfg)``.
    """
    run_id = run_id or new_run_id()
    world = world if world is not None else World(cfg)
    bus = MemoryBus()
    pool = AgentPool(cfg, list(range(cfg.robots.count)), bus, run_id, declare_tokens=False)
    recorder = Recorder(cfg, out_dir, world, mode=mode, sinks=sinks)
    recorder.extra["run_id"] = run_id
    server = WorldServer(
        cfg,
        bus,
        run_id,
        world,
        recorder,
        ServerOptions(wait_for_tokens=False, pump=pool.poll, on_step=on_step),
    )
    completed = False
    try:
        summary = server.run()
        completed = True
        return summary
    finally:
        if not completed:
            recorder.abort()  # keep the steps scored so far
        bus.close()
