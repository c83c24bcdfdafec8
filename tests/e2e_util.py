"""Helpers of the end-to-end tests of the process modes (test_modes.py, test_robustness.py).

Not a test module. Everything waits on a condition with a deadline; routers listen on port
0 and announce the port they bound.
"""

from __future__ import annotations

import functools
import json
import re
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from common import config as cfgmod
from ddfsim.launcher import Launcher
from ddfsim.runner import new_run_id

ROOT = Path(__file__).resolve().parents[1]

# 5 robots x 100 steps of default.yaml, lightened so one run takes a few seconds: fewer
# free landmarks, condense and neighborhood refresh every 5 steps, K = 3. The message cap
# is lowered (real messages here stay under 60 kB) so an "oversized" forgery costs 1 MB.
LIGHT = [
    "world.landmarks=15",
    "neighborhood.refresh_every=5",
    "agent.condense_every=5",
    "neighborhood.k=3",
    "comms.max_message_bytes=1000000",
]
CAP = 1_000_000


def set_args(overrides: list[str]) -> list[str]:
    out: list[str] = []
    for item in overrides:
        out += ["--set", item]
    return out


def load_cfg(overrides: list[str], steps: int | None = None):
    """default.yaml with ``overrides`` (``--set`` items) and ``steps``."""
    ov = cfgmod.parse_set(overrides)
    if steps is not None:
        ov["run.steps"] = steps
    return cfgmod.load(None, ov)


def ddfsim(*args: str, timeout: float = 180.0) -> subprocess.CompletedProcess:
    """``python -m ddfsim ARGS`` in a child process; output captured as text."""
    return subprocess.run([sys.executable, "-m", "ddfsim", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


@functools.cache
def memory_run(overrides: tuple[str, ...] = tuple(LIGHT), steps: int = 100) -> Path:
    """The run folder of a memory-mode run (run once per test session and reused)."""
    out = Path(tempfile.mkdtemp(prefix="ddfsim_mem_"))
    res = ddfsim("run", "--mode", "memory", "--quiet", "--steps", str(steps),
                 *set_args(list(overrides)), "--out", str(out))
    assert res.returncode == 0, res.stdout + res.stderr
    return out


class Lines:
    """A text stream for a Launcher: keeps every line, lets a test wait for one."""

    def __init__(self, echo=None) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._buf = ""
        self.echo = echo

    def write(self, text: str) -> None:
        with self._cond:
            self._buf += text
            *done, self._buf = self._buf.split("\n")
            self.lines.extend(done)
            self._cond.notify_all()
        if self.echo is not None:
            self.echo.write(text)

    def flush(self) -> None:
        pass

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        """The first line matching ``pattern`` (re.search); AssertionError at the deadline."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                for line in self.lines:
                    m = rx.search(line)
                    if m:
                        return m
                left = deadline - time.monotonic()
                if left <= 0:
                    tail = "\n".join(self.lines[-30:])
                    raise AssertionError(f"no line matching {pattern!r} in {timeout_s} s:\n{tail}")
                self._cond.wait(left)

    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)


def launcher(tmp_path: Path, mode: str, overrides: list[str], steps: int, **kw) -> Launcher:
    """A Launcher of the given layout writing to ``tmp_path/run`` (not started)."""
    kw.setdefault("stream", Lines(echo=sys.stdout))
    return Launcher(cfg=load_cfg(overrides, steps), mode=mode, out=tmp_path / "run",
                    run_id=new_run_id(), config=None, overrides=list(overrides),
                    steps=steps, **kw)


def auth(la: Launcher, name: str = "world") -> tuple[str, str] | None:
    """The ``(user, password)`` of identity ``name`` of a launched run with access control
    (the world's may read and publish every key of the run: the tests' observer), else None."""
    if not la.acl:
        return None
    from common.credentials import load_identity

    ident = load_identity(la.credentials_dir / f"{name}.json")
    return ident.user, ident.password


def summary(run_dir: Path) -> dict:
    return json.loads((run_dir / "summary.json").read_text())
