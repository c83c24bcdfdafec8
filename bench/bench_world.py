"""Benchmark of the pure world: motion + odometry + sensing + links, paper_50-like scale.

    python bench/bench_world.py [--config launch_configs/paper_50.yaml] [--steps 400]
                                [--robots 50] [--repeat 3] [--unbounded]

By default launch_configs/paper_50.yaml; with ``--config ''`` a built-in variant of
50 robots in a 100 m square with 40 obstacles and 120 free landmarks, sensing range 8 m,
comms range 20 m, exploration radius 10 m with circle bias 0.5 (``--unbounded``: no bound,
no bias), 400 steps after step 0. Prints the scenario build time, the stepping time (best
of ``--repeat``), robot-steps per second and the per-part split of one extra profiled run.
Target: under 5 s total on one core. Timing uses the wall clock; the world never does.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.config import Config  # noqa: E402
from world_server.world import World  # noqa: E402


def paper_like(robots: int, unbounded: bool, config: str | None = None) -> Config:
    if config:
        from common.config import load

        over = {"robots.count": robots}
        if unbounded:
            over.update({"exploration.radius": None, "exploration.circle_bias": 0.0})
        return load(config, over)
    over = {
        "world.size": 100.0, "world.obstacles": 40, "world.landmarks": 120,
        "world.obstacle_edge_mean": 2.0, "robots.count": robots,
        "robots.start_distance_min": 2.0, "robots.start_distance_max": 100.0,
        "sensing.range": 8.0, "comms.range": 20.0,
        "exploration.radius": None if unbounded else 10.0,
        "exploration.circle_bias": 0.0 if unbounded else 0.5,
    }
    return Config().with_overrides(over)


def run_once(cfg: Config, steps: int) -> tuple[float, float, int, int]:
    t0 = time.perf_counter()
    world = World(cfg)
    t1 = time.perf_counter()
    meas = links = 0
    for _ in range(steps + 1):
        ws = world.step()
        meas += sum(len(m) for m in ws.measurements)
        links += len(ws.links)
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1, meas, links


def split(cfg: Config, steps: int) -> dict[str, float]:
    """Seconds spent in motion, odometry, sensing and links over one run."""
    world = World(cfg)
    world.step()
    parts = dict.fromkeys(("motion", "odometry", "sensing", "links"), 0.0)
    from world_server.motion import relative_motion

    poses = world.poses
    for _ in range(steps):
        t = time.perf_counter()
        new = world.motion.step(poses)
        t_m = time.perf_counter()
        world.sensor.odometry(relative_motion(poses, new))
        t_o = time.perf_counter()
        world.sensor.measure(new)
        t_s = time.perf_counter()
        world._links(new)
        t_l = time.perf_counter()
        parts["motion"] += t_m - t
        parts["odometry"] += t_o - t_m
        parts["sensing"] += t_s - t_o
        parts["links"] += t_l - t_s
        poses = new
    return parts


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400, help="steps after step 0 (default 400)")
    ap.add_argument("--robots", type=int, default=50, help="robots.count (default 50)")
    ap.add_argument("--repeat", type=int, default=3,
                    help="timed runs; the best is printed (default 3)")
    ap.add_argument("--unbounded", action="store_true",
                    help="no exploration bound, no circle bias")
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="launch config to bench (default paper_50.yaml; '' = built-in)")
    args = ap.parse_args()
    cfg = paper_like(args.robots, args.unbounded, args.config)
    runs = [run_once(cfg, args.steps) for _ in range(args.repeat)]
    build, stepping, meas, links = min(runs, key=lambda r: r[1])
    robot_steps = args.robots * (args.steps + 1)
    print(f"world: {args.robots} robots, {cfg.world.size:.0f} m, {cfg.world.obstacles} "
          f"obstacles, {cfg.world.landmarks} free landmarks, {args.steps} steps, "
          f"exploration radius {cfg.exploration.radius}")
    print(f"scenario build   {build:.3f} s")
    print(f"stepping         {stepping:.3f} s (best of {args.repeat})")
    print(f"total            {build + stepping:.3f} s")
    print(f"robot-steps/s    {robot_steps / stepping:,.0f}")
    print(f"per step         {1e3 * stepping / (args.steps + 1):.2f} ms; "
          f"{meas / robot_steps:.1f} measurements per robot-step, "
          f"{links / (args.steps + 1):.0f} links per step")
    parts = split(cfg, args.steps)
    print("split            " + ", ".join(f"{k} {v:.2f} s" for k, v in parts.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
