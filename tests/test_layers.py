"""The layering rule of DESIGN.md: pure modules import no transport, viewer or plotting."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PURE = [
    "world_server/world.py", "world_server/scenario.py", "world_server/motion.py",
    "world_server/sensing.py", "world_server/comms.py", "world_server/scoring.py",
    "world_server/replay.py", "world_server/mrclam.py", "world_server/trajectory.py",
    "world_server/mrclam_calibration.py", "world_server/victoria_park.py",
    "robot_agent/agent.py", "robot_agent/local_sam.py", "robot_agent/association.py",
    "robot_agent/condense.py", "robot_agent/cache.py", "robot_agent/neighborhood.py",
    "robot_agent/relocalize.py", "robot_agent/members.py", "robot_agent/reassociate.py",
    "robot_agent/cluster_pairs.py",
    "common/messages.py", "common/keys.py", "common/config.py", "common/rng.py",
    "common/credentials.py", "common/atomic.py", "common/faults.py", "common/tls.py",
    "world_server/missed_motion.py", "robot_agent/checkpoint.py",
    "robot_agent/match_kernels.py", "robot_agent/fusion_kernels.py",
    "robot_agent/kernels.py", "world_server/scoring_kernels.py", "robot_agent/decoded_maps.py",
    "common/gc_policy.py", "common/config_reference.py",
]
FORBIDDEN = {"zenoh", "rerun", "matplotlib", "tqdm", "ddfsim"}  # ddfsim: the application
# The repository's own adapters: a pure module reaching them would reach zenoh or rerun.
ADAPTERS = {"common.transport", "common.viz", "robot_agent.pool", "world_server.server",
            "world_server.recorder", "world_server.central_process"}


def _imports(path: Path) -> set[str]:
    """Every module ``path`` imports, dotted in full (see :func:`_imports_of`)."""
    return _imports_of(path.read_text(), path.relative_to(ROOT).parent.parts)


def _imports_of(text: str, package: tuple[str, ...]) -> set[str]:
    """Every module the source ``text`` of a module in ``package`` imports, dotted in full;
    relative imports resolved against the package (``from .pool import X`` in robot_agent
    is ``robot_agent.pool``), and each imported name as a possible submodule."""
    names = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module
            names.add(module)
            names |= {f"{module}.{a.name}" for a in node.names}
    return names


def test_the_checker_resolves_relative_and_from_imports():
    got = _imports_of("from .pool import AgentPool\nfrom . import cache\nimport zenoh.x\n"
                      "from common import viz\n", ("robot_agent",))
    assert {"robot_agent.pool", "robot_agent.cache", "zenoh.x", "common.viz"} <= got
    assert got & ADAPTERS == {"robot_agent.pool", "common.viz"}


def test_pure_modules_import_no_adapters():
    # Every module named must exist: a renamed one must not drop out of the check unseen.
    missing = [rel for rel in PURE if not (ROOT / rel).is_file()]
    assert not missing, f"PURE names modules that do not exist: {missing}"
    for rel in PURE:
        names = _imports(ROOT / rel)
        bad = {n.split(".")[0] for n in names} & FORBIDDEN
        assert not bad, f"{rel} imports {sorted(bad)}"
        reached = names & ADAPTERS
        assert not reached, f"{rel} imports the adapter(s) {sorted(reached)}"


def test_pure_modules_reach_no_adapter_through_others():
    # Transitively: every pure module imported in a fresh interpreter, and what it pulled in.
    mods = [rel[:-3].replace("/", ".") for rel in PURE]
    code = "import sys\n" + "".join(f"import {m}\n" for m in mods) + (
        "print(' '.join(sorted(sys.modules)))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    loaded = set(proc.stdout.split())
    assert "robot_agent.neighborhood" in loaded  # the probe imported what it was given
    bad = {m for m in loaded if m.split(".")[0] in FORBIDDEN} | (loaded & ADAPTERS)
    assert not bad, f"pure modules load {sorted(bad)}"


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
