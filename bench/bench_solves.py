"""Neighborhood solves of a real run, timed again in one process: A/B of two versions.

    python bench/bench_solves.py [--config launch_configs/paper_50.yaml] [--steps 200]
                                 [--from-step 100] [--against CHECKOUT] [--passes 4]

Runs the config in memory mode for ``--steps`` steps and keeps every neighborhood solve
(its inputs and result) of the steps from ``--from-step`` on; then solves them all again,
``--passes`` times, and prints the milliseconds per solve (each pass and the best) and
whether every result equals the run's (landmarks, covariances, members, iterations).

``--against CHECKOUT``: that checkout's ``robot_agent/neighborhood.py`` too, loaded beside
this tree's (it must import the same modules), the two taking turns every 100 solves: on
this machine two whole runs side by side differ by up to 10 % at the same code, and its
speed drifts within seconds. The run itself uses this tree.
"""

from __future__ import annotations

import _one_thread  # noqa: F401  # one BLAS thread, before numpy loads (bench/_one_thread.py)

# isort: split

import argparse
import importlib.util
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import robot_agent.agent as agent_module  # noqa: E402
import robot_agent.neighborhood as this  # noqa: E402
from common.config import load  # noqa: E402
from ddfsim.runner import run_memory  # noqa: E402


def load_other(checkout: Path):
    """``checkout``'s neighborhood module, as a sibling of this tree's in ``robot_agent``."""
    path = checkout / "robot_agent" / "neighborhood.py"
    if not path.is_file():
        raise SystemExit(f"--against: no {path}")
    spec = importlib.util.spec_from_file_location("robot_agent._neighborhood_against", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def same(a, b) -> bool:
    """Whether two NeighborhoodResults hold the same solution, bit for bit."""
    return (a.members == b.members and a.iterations == b.iterations
            and np.array_equal(a.xy, b.xy)
            and (a.cov is None) == (b.cov is None)
            and (a.cov is None or np.array_equal(a.cov, b.cov)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="launch_configs/paper_50.yaml",
                    help="launch config (default launch_configs/paper_50.yaml)")
    ap.add_argument("--steps", type=int, default=200, help="steps of the run (default 200)")
    ap.add_argument("--from-step", type=int, default=100,
                    help="keep the solves of this step on (default 100)")
    ap.add_argument("--against", type=Path, default=None, metavar="CHECKOUT",
                    help="another checkout whose neighborhood solve takes turns with this "
                    "tree's")
    ap.add_argument("--passes", type=int, default=4,
                    help="times every kept solve is solved again (default 4)")
    args = ap.parse_args()
    versions = {"this tree": this}
    if args.against is not None:
        versions = {str(args.against): load_other(args.against), **versions}

    calls = []
    solve = agent_module.solve_neighborhood

    def keep(own, others, links, **kw):
        result = solve(own, others, links, **kw)
        if own.version >= args.from_step:
            calls.append((own, list(others), list(links), dict(kw), result))
        return result

    agent_module.solve_neighborhood = keep
    cfg = load(args.config, {"run.steps": args.steps})
    with tempfile.TemporaryDirectory() as tmp:
        run_memory(cfg, Path(tmp))
    agent_module.solve_neighborhood = solve
    if not calls:
        raise SystemExit(f"no neighborhood solve from step {args.from_step} on")
    print(f"{args.config}: {len(calls)} solves of steps {args.from_step}-{args.steps - 1}")

    times: dict[str, list[float]] = {name: [] for name in versions}
    equal = dict.fromkeys(versions, True)
    # The versions take turns every CHUNK solves: the machine's speed drifts within seconds.
    chunk = 100
    for _ in range(args.passes):
        spent = dict.fromkeys(versions, 0.0)
        for mod in versions.values():
            if hasattr(mod, "_PARTS"):
                mod._PARTS.clear()  # each pass starts cold, as a run does
        for lo in range(0, len(calls), chunk):
            part = calls[lo : lo + chunk]
            for name, mod in versions.items():
                t = time.process_time()
                out = [mod.solve_neighborhood(o, ot, ln, **kw) for o, ot, ln, kw, _ in part]
                spent[name] += time.process_time() - t
                equal[name] &= all(same(a, c[4]) for a, c in zip(out, part, strict=True))
        for name in versions:
            times[name].append(1e3 * spent[name] / len(calls))
    for name, ms in times.items():
        print(f"  {name}: {min(ms):.3f} ms per solve (best; passes "
              f"{', '.join(f'{x:.3f}' for x in ms)}); results equal to the run's: "
              f"{equal[name]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
