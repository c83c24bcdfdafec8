"""Local process orchestration of ``ddfsim run --mode pool|processes``.

A :class:`Launcher` starts, as OS processes of this machine:

1. the router, ``python -m ddfsim router --listen tcp/127.0.0.1:0`` (``tls/`` with
   ``tls``; the OS picks a free port; the router prints ``router listening on <endpoint>``
   and the launcher reads it: no probe-then-bind race), with the run's credentials and
   access control list (``acl``);
2. the world, ``python -m ddfsim world CONFIG --connect <endpoint> --run-id ID --out DIR``;
3. the agents: ``processes`` mode one ``ddfsim agent --robot i`` per robot, ``pool`` mode P
   ``ddfsim agent --robots a-b`` pools over contiguous ranges of robots.

Every message of the run then crosses Zenoh. Each child's output (stdout and stderr
merged) is copied line by line, prefixed with its role (``[world]``, ``[agent 3]``,
``[pool 0-2]``), by one reader thread per child. The launcher watches them: when the world
exits 0 the run is done (the agents leave on the world's stop; stragglers and the router
are then terminated); a router that exits mid-run is started again on its endpoint (world
and agents wait ``--router-wait`` for it; at most ``MAX_ROUTER_RESTARTS`` unplanned times,
``restart_router`` False: never); the faults a world announces (``FAULT`` lines) are
applied to the processes (:meth:`Launcher._apply_fault`); when any other process fails
(exits non-zero, unless ``tolerate_agent_exit`` or a fault killed it) or on Ctrl-C /
SIGTERM everything is stopped and the failure is named. Children run in their own session (a
Ctrl-C reaches the launcher alone, which then stops them in order: agents, world, router)
and, on Linux, get SIGTERM should the launcher itself die (``PR_SET_PDEATHSIG``), so no
router outlives its run.

Children get ``OPENBLAS_NUM_THREADS=1`` / ``OMP_NUM_THREADS=1``: with dozens of processes
on a few cores, numpy's BLAS threads would only starve each other.

The run folder is checked when the launcher is made, before any process starts
(:mod:`ddfsim.outdir`: writable, and no previous run there unless ``force``, which the
world is then given as ``--force``). The world writes the run folder; the launcher then
adds ``processes`` (role, pid, exit code of each OS process it ran) to summary.json.
``detach_robot``: that robot's agent is not started; :meth:`Launcher.detached_command` is
the command to run it by hand (the world waits ``DETACH_TIMEOUT_S`` for it to join and for
each of its reports).
"""

from __future__ import annotations

import ctypes
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from common import credentials
from common.atomic import write_atomic
from common.config import DEFAULT_CONFIG, LAUNCH_DIR, Config
from common.tls import DEFAULT_HOSTS as DEFAULT_TLS_HOSTS
from ddfsim import outdir
from ddfsim.cmd_agent import format_robots
from ddfsim.cmd_world import FAULT_PREFIX

ROUTER_READY = "router listening on "
ROUTER_START_TIMEOUT_S = 30.0
DETACH_TIMEOUT_S = 600.0  # join and report timeout of the world while a robot is detached
AGENT_EXIT_GRACE_S = 5.0  # after the world is done (it waited for the agents to leave already)
TERM_GRACE_S = 5.0  # between SIGTERM and SIGKILL when stopping
POLL_S = 0.05
# A router that exits mid-run is started again on its endpoint (world and agents wait
# --router-wait seconds for it and resume the step); more exits than this end the run.
MAX_ROUTER_RESTARTS = 3
# The signal each fault a world announces sends (restart starts a process instead).
FAULT_SIGNALS = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT,
                 "router_restart": signal.SIGKILL, "restart": None}
CHILD_ENV = {
    "OPENBLAS_NUM_THREADS": "1",
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "PYTHONUNBUFFERED": "1",  # lines reach the reader threads as they are printed
}
MODES = ("pool", "processes")


class LaunchError(RuntimeError):
    """A process of the run failed (or could not start); the message names it."""


def split_robots(robots: Sequence[int], pools: int) -> list[list[int]]:
    """``robots`` in ``pools`` contiguous chunks of near-equal size (the first ones larger).

    ``split_robots(range(5), 2) == [[0, 1, 2], [3, 4]]``; never an empty chunk.
    """
    robots = list(robots)
    if pools < 1:
        raise ValueError(f"pools: {pools} must be >= 1")
    pools = min(pools, len(robots))
    size, extra = divmod(len(robots), pools)
    out, i = [], 0
    for p in range(pools):
        n = size + (1 if p < extra else 0)
        out.append(robots[i:i + n])
        i += n
    return out


def config_path(config: str | os.PathLike | None) -> str:
    """How the children (and a person in another terminal) should name the config.

    A file of launch_configs/ by its name there (``default.yaml``: :func:`common.config.load`
    finds it from any working directory), unless the working directory has another file
    of that name; anything else by its absolute path.
    """
    p = DEFAULT_CONFIG if config is None else Path(config)
    if not p.exists() and not p.is_absolute() and (LAUNCH_DIR / p).exists():
        p = LAUNCH_DIR / p
    p = p.resolve()
    try:
        name = p.relative_to(LAUNCH_DIR.resolve())
    except ValueError:
        return str(p)
    if name.exists() and name.resolve() != p:
        return str(p)
    return str(name)


def _pdeathsig():
    """A preexec_fn asking Linux to SIGTERM the child when the launcher dies (else None)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, before any fork
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig = 1

    def setup() -> None:
        prctl(pr_set_pdeathsig, int(signal.SIGTERM))

    return setup


@dataclass
class Child:
    """One OS process of the run."""

    role: str
    argv: list[str]
    popen: subprocess.Popen | None = None
    reader: threading.Thread | None = None
    returncode: int | None = None
    tolerated: bool = False  # may exit non-zero without failing the run

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def poll(self) -> int | None:
        if self.returncode is None and self.popen is not None:
            self.returncode = self.popen.poll()
        return self.returncode

    def record(self) -> dict:
        return {"role": self.role, "pid": self.pid, "exit_code": self.poll()}


def describe_exit(code: int | None) -> str:
    """``exited with code 1`` / ``killed by SIGKILL`` / ``still running``."""
    if code is None:
        return "still running"
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exited with code {code}"


@dataclass
class Launcher:
    """The processes of one run in ``pool`` or ``processes`` mode (see the module doc).

    ``config`` / ``overrides`` (the ``--set`` items) / ``seed`` / ``steps``: passed as
    given to the world and to every agent, so all load the same config; ``cfg`` is that
    config already loaded by the caller (robot count; a bad config fails before anything
    starts). ``out``: the run folder; ``force``: it may hold a previous run (the world
    overwrites it). ``tolerate_agent_exit``: an agent process that dies
    does not stop the run (the world marks its robots dead and goes on), for failure
    experiments. ``stream``: where the prefixed output goes.

    Use :meth:`run` (start, wait, stop on Ctrl-C), or :meth:`start` then :meth:`wait`; call
    both from the same long-lived thread (PR_SET_PDEATHSIG is tied to the thread that
    forked).
    """

    cfg: Config
    mode: str
    out: Path
    run_id: str
    config: str | None = None
    overrides: Sequence[str] = ()
    seed: int | None = None
    steps: int | None = None
    pools: int = 2
    detach_robot: int | None = None
    report_timeout_s: float | None = None
    join_timeout_s: float | None = None
    router_wait_s: float | None = None  # --router-wait of world and agents (None: theirs)
    restart_router: bool = True  # start a router that exited mid-run again, same endpoint
    checkpoint_every: int = 0  # > 0: agents journal their inputs in out/checkpoints
    rerun: str = "none"
    rerun_url: str | None = None
    quiet: bool = False
    tolerate_agent_exit: bool = False
    stream: TextIO | None = None
    python: str = sys.executable
    endpoint: str | None = None
    world_extra: Sequence[str] = ()  # more arguments of the world only (e.g. --replay)
    force: bool = False
    # Per-run credentials and the router's ACL (common/credentials.py) in out/credentials:
    # only the run's processes may join, each on its own keys.
    acl: bool = True
    # Mutual TLS on the router's link (common/tls.py), certificates in out/credentials/tls.
    tls: bool = False
    children: list[Child] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode: {self.mode!r} is not one of {MODES}")
        n = self.cfg.robots.count
        if self.detach_robot is not None and not 0 <= self.detach_robot < n:
            raise ValueError(f"--detach-robot {self.detach_robot}: the config has robots "
                             f"0-{n - 1}")
        if self.pools < 1:
            raise ValueError(f"--pools {self.pools}: must be >= 1")
        if self.tls and not self.acl:
            raise ValueError("--tls needs the run's credentials: not with --no-acl")
        self.out = Path(self.out).resolve()
        # A UsageError is a ValueError: the caller's one-line message and exit code 2.
        outdir.check_writable(self.out)
        outdir.check_previous(self.out, self.force)
        self.config_file = config_path(self.config)
        self.fault_actions = {"processes": "all", "pool": "router"}[self.mode] \
            if self.mode in ("processes", "pool") else "none"
        if self.fault_actions == "all" and self.cfg.faults.restart and \
                self.cfg.faults.restart_from == "checkpoint" and self.checkpoint_every <= 0:
            # A restarted agent rebuilds its robot from the journal.
            self.checkpoint_every = 10
        self._lock = threading.Lock()
        self._planned_router_kills = 0  # routers killed by a faults.router_restart
        self._ready = threading.Event()
        self._stopping = False

    # --- commands -----------------------------------------------------------------

    def _world_args(self, seed: bool = True) -> list[str]:
        """CONFIG, --set, --seed, --steps: what world and agents must agree on (``seed``:
        with the world's --seed; the agents are never given it, common.config.agent_config)."""
        args = [self.config_file]
        for item in self.overrides:
            args += ["--set", item]
        if seed and self.seed is not None:
            args += ["--seed", str(self.seed)]
        if self.steps is not None:
            args += ["--steps", str(self.steps)]
        return args

    def agent_groups(self) -> list[list[int]]:
        """The robots of each agent process this launcher starts (the detached one not)."""
        robots = [r for r in range(self.cfg.robots.count) if r != self.detach_robot]
        if not robots:
            return []
        if self.mode == "processes":
            return [[r] for r in robots]
        return split_robots(robots, self.pools)

    def _timeouts(self) -> tuple[float | None, float | None]:
        join, report = self.join_timeout_s, self.report_timeout_s
        if self.detach_robot is not None:
            # A person starts the detached agent by hand and may sit at a breakpoint.
            join = DETACH_TIMEOUT_S if join is None else join
            report = DETACH_TIMEOUT_S if report is None else report
        elif join is None:
            # Each agent process imports gtsam and numpy (about 1-2 s of CPU): on a small
            # machine 50 processes take a while to all declare their tokens.
            join = 60.0 + 2.0 * len(self.agent_groups())
        return join, report

    @property
    def credentials_dir(self) -> Path:
        """Where :meth:`start` writes the run's credentials with ``acl``."""
        return self.out / "credentials"

    def _credentials(self, name: str) -> list[str]:
        return ["--credentials", str(self.credentials_dir / f"{name}.json")] if self.acl else []

    def world_command(self) -> list[str]:
        join, report = self._timeouts()
        cmd = [self.python, "-m", "ddfsim", "world", *self._world_args(),
               "--connect", self._endpoint(), "--run-id", self.run_id, "--out", str(self.out),
               "--mode", self.mode, "--no-table", "--rerun", self.rerun, *self.world_extra,
               *self._credentials("world")]
        if join is not None:
            cmd += ["--join-timeout", str(join)]
        if report is not None:
            cmd += ["--report-timeout", str(report)]
        cmd += self._router_wait()
        if any(v for v in vars(self.cfg.faults).values()):
            cmd += ["--fault-actions", self.fault_actions]
        if self.rerun_url:
            cmd += ["--rerun-url", self.rerun_url]
        if self.quiet:
            cmd.append("--quiet")
        if self.force:
            cmd.append("--force")
        return cmd

    def agent_command(self, robots: list[int], *, python: str | None = None,
                      debug: bool = False, checkpoint: bool = True) -> list[str]:
        who = ["--robot", str(robots[0])] if len(robots) == 1 else [
            "--robots", format_robots(robots)]
        prog = ["ddfsim"] if python == "" else [python or self.python, "-m", "ddfsim"]
        # The launcher owns the agents' lifetime (it stops them with the run): no idle
        # timeout, a slow join of 50 processes must not make the first ones give up.
        cmd = [*prog, "agent", *self._world_args(seed=False), *who, "--connect", self._endpoint(),
               "--run-id", self.run_id, *self._credentials(credentials.group_user(robots))]
        if debug:
            cmd.append("--debug")
        else:
            cmd += ["--idle-timeout", "0"]
        if self.checkpoint_every > 0 and checkpoint:
            cmd += ["--checkpoint-dir", str(self.out / "checkpoints"),
                    "--checkpoint-every", str(self.checkpoint_every)]
        return cmd + self._router_wait()

    def _router_wait(self) -> list[str]:
        return [] if self.router_wait_s is None else ["--router-wait", str(self.router_wait_s)]

    def detached_command(self) -> str | None:
        """The shell command that runs the detached robot's agent (None if none is)."""
        if self.detach_robot is None:
            return None
        return shlex.join(self.agent_command([self.detach_robot], python="", debug=True))

    def _endpoint(self) -> str:
        if self.endpoint is None:
            raise LaunchError("the router is not up yet")
        return self.endpoint

    # --- processes ----------------------------------------------------------------

    def _emit(self, line: str) -> None:
        stream = self.stream if self.stream is not None else sys.stdout
        with self._lock:
            stream.write(line + "\n")
            stream.flush()

    def _read(self, child: Child) -> None:
        prefix = f"[{child.role}] "
        assert child.popen is not None and child.popen.stdout is not None
        for raw in child.popen.stdout:
            line = raw.rstrip("\n")
            if child.role == "router" and self.endpoint is None and line.startswith(
                    ROUTER_READY):
                self.endpoint = line[len(ROUTER_READY):].strip()
                self._ready.set()
            self._emit(prefix + line)
            if child.role == "world" and line.startswith(FAULT_PREFIX):
                self._apply_fault(line[len(FAULT_PREFIX):])
        child.popen.stdout.close()

    def _apply_fault(self, text: str) -> None:
        """Apply one fault the world announced (``ddfsim world --fault-actions``) to the
        processes: SIGKILL / start again / SIGSTOP / SIGCONT an agent, SIGKILL the router
        (which :meth:`wait` then starts again). The line is the world's, but read as any
        input: anything but a known fault naming robots of the run is logged and ignored."""
        try:
            fault = json.loads(text)
            kind = fault["fault"]
            robots = fault.get("robots", [])
            ok = (isinstance(kind, str) and kind in FAULT_SIGNALS and isinstance(robots, list)
                  and all(type(r) is int and 0 <= r < self.cfg.robots.count for r in robots)
                  and (kind == "router_restart" or robots))
        except Exception:  # noqa: BLE001 - one bad line must not end the reader thread
            ok = False
        if not ok:
            self._emit(f"[run] ignored a fault line from the world: {text[:200]!r}")
            return
        step = fault.get("step")
        if kind == "restart":
            for r in robots:
                old = self._latest(f"agent {r}")
                if old is None or old.poll() is None:
                    self._emit(f"[run] fault at step {step}: agent {r} is not down; not "
                               "starting it again")
                    continue
                fresh = self.cfg.faults.restart_from == "neighbours"
                self._emit(f"[run] fault at step {step}: starting agent {r} again"
                           + (" without its checkpoint" if fresh else ""))
                self._spawn(f"agent {r}", self.agent_command([r], checkpoint=not fresh),
                            tolerated=True)
            return
        if kind == "router_restart":
            self._planned_router_kills += 1
        roles = ["router"] if kind == "router_restart" else [f"agent {r}" for r in robots]
        for c in (c for c in map(self._latest, roles) if c is not None):
            self._emit(f"[run] fault at step {step}: {kind} {c.role} (pid {c.pid})")
            if kind == "kill":
                c.tolerated = True  # its exit is the fault's
            try:
                c.popen.send_signal(FAULT_SIGNALS[kind])
            except ProcessLookupError:
                pass

    def _spawn(self, role: str, argv: list[str], tolerated: bool = False) -> Child:
        env = {**os.environ, **CHILD_ENV}
        popen = subprocess.Popen(
            argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, bufsize=1, env=env, start_new_session=True, preexec_fn=_pdeathsig(),
        )
        child = Child(role, argv, popen, tolerated=tolerated)
        child.reader = threading.Thread(target=self._read, args=(child,), daemon=True,
                                        name=f"launcher reader {role}")
        child.reader.start()
        self.children.append(child)
        return child

    def _router_command(self, listen: str) -> list[str]:
        cmd = [self.python, "-m", "ddfsim", "router", "--listen", listen]
        if self.acl:
            cmd += ["--credentials", str(self.credentials_dir / "router.json")]
        return cmd

    def _restart_router(self, old: Child) -> None:
        """Start the router again on the endpoint world and agents use (they wait
        --router-wait seconds for it); raises LaunchError past MAX_ROUTER_RESTARTS."""
        # Restarts a faults.router_restart asked for do not count against the cap.
        restarts = sum(1 for c in self.children if c.role == "router") - 1 \
            - self._planned_router_kills
        if not self.restart_router or restarts >= MAX_ROUTER_RESTARTS:
            self.stop()
            raise LaunchError(f"router (pid {old.pid}) {describe_exit(old.returncode)}"
                              + (f" (restarted {restarts} times already)" if restarts else ""))
        old.tolerated = True  # seen and handled: the run goes on
        self._emit(f"[run] router (pid {old.pid}) {describe_exit(old.returncode)}: "
                   f"starting it again on {self.endpoint}")
        self._spawn("router", self._router_command(self._endpoint()))

    def start(self) -> None:
        """Start router, world and agents; returns once all are spawned.

        Raises LaunchError if the router does not come up.
        """
        if self.acl:
            groups = self.agent_groups() + ([[self.detach_robot]]
                                            if self.detach_robot is not None else [])
            try:
                credentials.write(self.credentials_dir, self.run_id, groups,
                                  tls_hosts=list(DEFAULT_TLS_HOSTS) if self.tls else None)
            except OSError as exc:
                raise LaunchError(f"{self.credentials_dir}: cannot write the run's "
                                  f"credentials: {exc.strerror or exc}") from None
        router = self._spawn("router", self._router_command(
            f"{'tls' if self.tls else 'tcp'}/127.0.0.1:0"))
        deadline = time.monotonic() + ROUTER_START_TIMEOUT_S
        while not self._ready.wait(POLL_S):
            if router.poll() is not None:
                self.stop()
                raise LaunchError(f"router (pid {router.pid}) {describe_exit(router.poll())} "
                                  "before listening")
            if time.monotonic() > deadline:
                self.stop()
                raise LaunchError(f"router (pid {router.pid}) not listening after "
                                  f"{ROUTER_START_TIMEOUT_S:.0f} s")
        groups = self.agent_groups()
        if len(groups) > (os.cpu_count() or 1):
            # More agent processes than cores: compiled here once, the agents load numba's
            # cache instead of each compiling it (robot_agent/kernels.py). Up to one process
            # per core, compiles on a cold cache run side by side in the same wall time, and
            # on a warm one this would only load the kernels once more (about 0.7 s of CPU).
            from robot_agent import kernels

            kernels.warm_up()
        self._emit(f"[run] mode {self.mode}: router {self.endpoint}, run id {self.run_id}, "
                   f"{len(groups)} agent process{'es' if len(groups) != 1 else ''}, "
                   f"out {self.out}")
        self._spawn("world", self.world_command())
        for robots in groups:
            role = (f"agent {robots[0]}" if self.mode == "processes"
                    else f"pool {format_robots(robots)}")
            self._spawn(role, self.agent_command(robots), tolerated=self.tolerate_agent_exit)
        if self.detach_robot is not None:
            self._emit(
                f"[run] robot {self.detach_robot} is detached: the world waits up to "
                f"{DETACH_TIMEOUT_S:.0f} s for it. Run it in another terminal with:\n\n"
                f"    {self.detached_command()}\n"
            )

    def _latest(self, role: str) -> Child | None:
        with self._lock:
            children = list(self.children)
        return next((c for c in reversed(children) if c.role == role), None)

    def child(self, role: str) -> Child:
        """The child of ``role`` (``world``, ``agent 3``, ``pool 0-2``, ``router``); the
        latest one of a process started again."""
        c = self._latest(role)
        if c is None:
            raise KeyError(role)
        return c

    def wait(self) -> dict:
        """Watch the children until the world is done; returns the amended summary.

        Raises LaunchError naming the first process that failed (everything is stopped
        by then).
        """
        world = self.child("world")
        while True:
            code = world.poll()
            if code is not None:
                if code != 0:
                    self.stop()
                    raise LaunchError(f"world (pid {world.pid}) {describe_exit(code)}")
                break
            for c in list(self.children):
                if c is world or c.poll() is None or c.tolerated:
                    continue
                if c.role == "router":
                    self._restart_router(c)
                elif c.returncode != 0:
                    self.stop()
                    raise LaunchError(f"{c.role} (pid {c.pid}) {describe_exit(c.returncode)}")
            time.sleep(POLL_S)
        # The world published stop and waited for the agents; give stragglers a moment.
        agents = [c for c in self.children if c.role not in ("router", "world")]
        deadline = time.monotonic() + AGENT_EXIT_GRACE_S
        while any(c.poll() is None for c in agents) and time.monotonic() < deadline:
            time.sleep(POLL_S)
        late = [c.role for c in agents if c.poll() is None]
        if late:
            self._emit(f"[run] {', '.join(late)} still running after the world's stop: "
                       "terminating")
        self.stop()
        failed = [c for c in agents if c.returncode not in (0, None) and not c.tolerated
                  and c.role not in late]
        if failed:
            c = failed[0]
            raise LaunchError(f"{c.role} (pid {c.pid}) {describe_exit(c.returncode)}")
        return self._amend_summary()

    def _amend_summary(self) -> dict:
        path = self.out / "summary.json"
        summary = json.loads(path.read_text())
        summary["mode"] = self.mode
        summary["processes"] = [c.record() for c in self.children]
        if self.detach_robot is not None:
            summary["detached_robots"] = [self.detach_robot]
        write_atomic(path, json.dumps(summary, indent=2))
        return summary

    def stop(self) -> None:
        """Stop every child still running: agents, then the world, then the router.

        SIGTERM first (each closes its session), SIGKILL after ``TERM_GRACE_S``.
        Idempotent; reader threads are joined so all output is out when this returns.
        """
        order = ([c for c in self.children if c.role not in ("router", "world")]
                 + [c for c in self.children if c.role == "world"]
                 + [c for c in self.children if c.role == "router"])
        # Agents and world together, the router alone last: they close their sessions
        # while it still answers.
        for group in (order[:-1], order[-1:]):
            running = [c for c in group if c.poll() is None]
            for c in running:
                try:
                    c.popen.send_signal(signal.SIGTERM)
                    # A stopped (SIGSTOP, Ctrl-Z, debugger) child handles it once continued.
                    c.popen.send_signal(signal.SIGCONT)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + TERM_GRACE_S
            for c in running:
                try:
                    c.popen.wait(timeout=max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    c.popen.kill()
                    c.popen.wait()
                c.poll()
        for c in self.children:
            if c.reader is not None:
                c.reader.join(timeout=5.0)

    def run(self) -> dict:
        """:meth:`start` + :meth:`wait`; Ctrl-C stops every child and re-raises."""
        try:
            self.start()
            return self.wait()
        except BaseException:
            self.stop()
            raise
