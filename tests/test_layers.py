"""The layering rule of DESIGN.md: pure modules import no transport, viewer or plotting."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PURE = [
    "world_server/world.py", "world_server/scenario.py", "world_server/motion.py",
    "world_server/sensing.py", "world_server/comms.py", "world_server/scoring.py",
    "world_server/replay.py", "world_server/mrclam.py", "world_server/trajectory.py",
    "robot_agent/agent.py", "robot_agent/local_sam.py", "robot_agent/association.py",
    "robot_agent/condense.py", "robot_agent/cache.py", "robot_agent/neighborhood.py",
    "common/messages.py", "common/keys.py", "common/config.py", "common/rng.py",
    "common/geometry.py", "robot_agent/match_kernels.py", "robot_agent/fusion_kernels.py",
    "robot_agent/kernels.py", "world_server/scoring_kernels.py", "robot_agent/decoded_maps.py",
    "common/gc_policy.py",
]
FORBIDDEN = {"zenoh", "rerun", "matplotlib", "tqdm"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_pure_modules_import_no_adapters():
    checked = 0
    for rel in PURE:
        path = ROOT / rel
        if not path.exists():
            continue
        checked += 1
        bad = _imports(path) & FORBIDDEN
        assert not bad, f"{rel} imports {sorted(bad)}"
    assert checked >= 8


def test_no_global_rng():
    """No module draws from numpy's or Python's global random state."""
    offenders = []
    for path in ROOT.glob("*/*.py"):
        if path.parts[-2] in ("tests", "bench", ".git"):
            continue
        text = path.read_text()
        for bad in ("np.random.seed", "np.random.rand", "np.random.normal(",
                    "np.random.uniform(", "np.random.randint", "np.random.choice(",
                    "import random\n", "np.random.default_rng()"):
            if bad in text:
                offenders.append(f"{path.relative_to(ROOT)}: {bad.strip()}")
    assert not offenders, offenders
