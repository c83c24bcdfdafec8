"""``ddfsim scenario CONFIG --out DIR [--steps N]``: draw a scenario to PNG + JSON.

Writes ``DIR/config.yaml`` (the resolved config), ``DIR/scenario.png`` and
``DIR/scenario.json``. With ``--steps N`` the world runs N steps after step 0 (no agents,
no transport) and the true trajectories and the links at the last step are drawn and
saved; without it there are no trajectories (``run.steps`` is not used here).

scenario.json: ``size`` m; ``obstacles``: list of polygons, each a list of ``[x, y]``
corners (counter-clockwise, not closed); ``landmarks``: list of ``[x, y]`` (index = truth
id); ``landmark_kinds``: per landmark ``area_corner | obstacle_corner | free``;
``min_landmark_separation`` m; ``exploration_radius`` m or null; ``robots``: list of
``{id, start: [x, y, theta]}`` plus ``trajectory`` (list of ``[x, y, theta]``, steps 0..N)
with ``--steps``; with ``--steps`` also ``links_last_step`` (list of ``[i, j]``). World
frame, metres, radians.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from common.atomic import write_atomic
from ddfsim import outdir
from ddfsim.cli import add_world_arguments, load_config


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p)
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="output directory (created): config.yaml, scenario.png, scenario.json")


def run(args: argparse.Namespace) -> int:
    from common import config as cfgmod
    from ddfsim.plot_scenario import plot_scenario
    from world_server.world import World

    # --steps draws trajectories here; it must not also be applied as run.steps.
    steps = args.steps
    args.steps = None
    if steps is not None and steps < 0:
        raise cfgmod.ConfigError(f"--steps: must be >= 0, got {steps}")
    cfg = load_config(args)
    out: Path = args.out
    outdir.check_writable(out)
    world = World(cfg, source=str(args.config))
    scen = world.scenario
    out.mkdir(parents=True, exist_ok=True)
    cfgmod.dump(cfg, out / "config.yaml")

    traj = None
    last_links = None
    if steps is not None:
        poses = []
        for _ in range(steps + 1):
            ws = world.step()
            poses.append(ws.poses)
        traj = np.stack(poses)
        last_links = ws.links

    doc = scen.to_dict()
    doc.pop("starts")
    robots = []
    for i in range(scen.robots):
        r = {"id": i, "start": scen.starts[i].tolist()}
        if traj is not None:
            r["trajectory"] = traj[:, i, :].tolist()
        robots.append(r)
    doc["robots"] = robots
    if last_links is not None:
        doc["links_last_step"] = last_links.tolist()
    write_atomic(out / "scenario.json", json.dumps(doc, indent=1))

    title = (
        f"{Path(str(args.config)).name}: seed {cfg.run.seed}, {scen.robots} robots, "
        f"{len(scen.obstacles)} obstacles, {len(scen.landmarks)} landmarks"
        + (f", {steps} steps" if steps is not None else "")
    )
    plot_scenario(scen, out / "scenario.png", trajectories=traj, links=last_links, title=title)
    print(f"wrote {out / 'scenario.png'}, {out / 'scenario.json'}, {out / 'config.yaml'}")
    return 0
