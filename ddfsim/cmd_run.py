"""``ddfsim run [CONFIG] --mode memory --out DIR``: one whole experiment.

World, agents, link model, scoring; writes config.yaml, metrics.csv, summary.json,
final_estimates.json and recording.rrd (Rerun; ``ddfsim view DIR``) to DIR and ends with a
short summary table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ddfsim.cli import add_world_arguments, load_config

MODES = ("memory",)


def default_out(args: argparse.Namespace, cfg) -> Path:
    stem = Path(args.config).stem if args.config else "default"
    return Path("runs") / f"{stem}_s{cfg.run.seed}"


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_world_arguments(p, config_optional=True)
    p.add_argument("--mode", choices=MODES, default="memory",
                   help="memory: world and all agents in this process over an in-memory bus")
    p.add_argument("--out", type=Path, default=None,
                   help="run folder (default: runs/<config>_s<seed>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--rerun", choices=("none", "spawn", "connect"), default="none",
                   help="the Rerun recording is always written to DIR/recording.rrd; also "
                   "stream it to a viewer: spawn one, or connect to --rerun-url")
    p.add_argument("--rerun-url", default=None, metavar="URL",
                   help="viewer of --rerun connect (default rerun+http://127.0.0.1:9876/proxy)")


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from ddfsim.runner import run_memory
    from world_server.server import summary_table

    cfg = load_config(args)
    out = args.out or default_out(args, cfg)
    bar = tqdm(total=cfg.run.steps, unit="step", disable=args.quiet, leave=False)
    from common.viz import RerunSink
    from ddfsim.runner import new_run_id
    from world_server.recorder import METRIC_COLUMNS
    from world_server.world import World

    world = World(cfg, source=args.config)
    run_id = new_run_id()
    sink = RerunSink(out, cfg, columns=METRIC_COLUMNS, scenario=world.scenario,
                     viewer=args.rerun, url=args.rerun_url, recording_id=run_id)
    try:
        summary = run_memory(cfg, out, sinks=[sink], on_step=lambda k: bar.update(1),
                             mode=args.mode, world=world, run_id=run_id)
    finally:
        sink.close()
    bar.close()
    print(f"ddfsim run: {out}")
    print(summary_table(summary))
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return 0
