"""The ``ddfsim`` command line: thin entry points over library functions.

Each sub-command lives in its own module ``ddfsim/cmd_<name>.py`` exposing
``add_arguments(parser)`` and ``run(args) -> int``. Known errors map to exit codes here and
only here: a bad config (:class:`~common.config.ConfigError`) or another bad input
(:class:`UsageError`: a flag, a path) is exit code 2 with its one-line message, before
anything starts; an output file that could not be written completely
(:class:`~common.atomic.OutputError`: disk full, read-only) is exit code 5, naming it.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from common import gc_policy
from common.atomic import OutputError
from common.config import ConfigError

# name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "scenario": ("ddfsim.cmd_scenario", "draw a scenario (and true trajectories) to PNG + JSON"),
    "run": ("ddfsim.cmd_run", "run a full experiment: world, agents, scoring, outputs"),
    "router": ("ddfsim.cmd_router",
               "run a Zenoh router (client sessions of world and agents connect to it)"),
    "world": ("ddfsim.cmd_world",
              "run the world server over Zenoh (waits for the agents, writes the run folder)"),
    "agent": ("ddfsim.cmd_agent",
              "run one robot's agent, or a pool of them, over Zenoh until the world stops"),
    "replay": ("ddfsim.cmd_replay",
               "replay a real multi-robot dataset (UTIAS MRCLAM) through the same agents"),
    "calibrate": ("ddfsim.cmd_calibrate", "fit an MRCLAM run's noise and odometry lag to Vicon"),
    "view": ("ddfsim.cmd_view", "open a run's Rerun recording (DIR/recording.rrd) in the viewer"),
    "sweep": ("ddfsim.cmd_sweep", "run a parameter grid x seeds in parallel; table and figures"),
    "plot": ("ddfsim.cmd_plot", "redraw the sweep figures (paper Fig. 3-6, accuracy) from DIR"),
    "credentials": ("ddfsim.cmd_credentials",
                    "write a run's Zenoh users and the router's access control list"),
}

EXIT_CONFIG = 2
# An output file could not be written completely (disk full, read-only): common/atomic.py.
EXIT_OUTPUT = 5


class UsageError(ValueError):
    """Bad user input that is not a config key (a flag, an output path, no display): its
    one-line message, prefixed ``ddfsim COMMAND:`` by :func:`main`, and exit code 2."""


def version() -> str:
    """The installed distribution's version (``ddfsim.__version__`` when not installed)."""
    from importlib import metadata

    try:
        return metadata.version("ddfsim")
    except metadata.PackageNotFoundError:
        from ddfsim import __version__

        return __version__


def add_world_arguments(p: argparse.ArgumentParser, config_optional: bool = False) -> None:
    """The arguments every command that runs a world takes: CONFIG, --set, --seed, --steps."""
    if config_optional:
        p.add_argument("config", nargs="?", default=None, help="launch config YAML "
                       "(default: launch_configs/default.yaml)")
    else:
        p.add_argument("config", help="launch config YAML (a path, or a name in launch_configs/)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help="override a config key (repeatable), e.g. --set neighborhood.k=8")
    p.add_argument("--seed", type=int, default=None, help="scenario seed (overrides run.seed)")
    p.add_argument("--steps", type=int, default=None, help="steps (overrides run.steps)")


def add_rerun_arguments(p: argparse.ArgumentParser) -> None:
    """--rerun and --rerun-url, as every command that writes a recording takes them."""
    p.add_argument("--rerun", choices=("none", "spawn", "connect"), default="none",
                   help="the Rerun recording is always written to DIR/recording.rrd; also "
                   "stream it to a viewer: spawn one, or connect to --rerun-url")
    p.add_argument("--rerun-url", default=None, metavar="URL",
                   help="viewer of --rerun connect (default rerun+http://127.0.0.1:9876/proxy)")


# s; the default of --router-wait (world and agents wait as long).
ROUTER_WAIT_S = 15.0


def add_router_wait_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--router-wait", type=float, default=ROUTER_WAIT_S, metavar="S",
                   help="when the router goes, wait up to S seconds for it to come back "
                   "and resume the step (`ddfsim run` restarts it); past that, exit 6 "
                   f"naming it (default {ROUTER_WAIT_S:g})")


def override_flags(args: argparse.Namespace) -> str:
    """The command-line flags that override the config file, e.g. ``"--set/--seed"``
    (empty when none was given)."""
    flags = [f for f, given in (("--set", bool(getattr(args, "set", None))),
                                ("--seed", getattr(args, "seed", None) is not None),
                                ("--steps", getattr(args, "steps", None) is not None)) if given]
    return "/".join(flags)


def load_config(args: argparse.Namespace):
    """The resolved config of a command: file, then --set, then --seed / --steps."""
    from common import config as cfgmod

    overrides = cfgmod.parse_set(getattr(args, "set", None))
    if getattr(args, "seed", None) is not None:
        overrides["run.seed"] = args.seed
    if getattr(args, "steps", None) is not None:
        overrides["run.steps"] = args.steps
    return cfgmod.load(args.config, overrides, override_flags(args))


def load_run_config(args: argparse.Namespace):
    """:func:`load_config` of a command that runs a world, checked by :func:`require_steps`;
    a ``--steps`` below 1 is refused naming the flag before the file is read."""
    steps = getattr(args, "steps", None)
    if steps is not None and steps < 1:
        raise ConfigError(f"--steps: must be >= 1 to run, got {steps}")
    cfg = load_config(args)
    require_steps(args, cfg)
    return cfg


def require_steps(args: argparse.Namespace, cfg) -> None:
    """ConfigError unless ``cfg`` runs at least one step. ``run.steps`` may be 0 in a
    config (a world built and never stepped, e.g. to read a dataset's length); a run of 0
    steps has nothing to score and would print empty results. The message names the file
    and the flags that overrode it. ``run.steps: null`` (every step of a dataset) passes for
    a replay (``--replay``), which resolves it against the dataset."""
    if cfg.run.steps is None and getattr(args, "replay", None):
        return
    if cfg.run.steps is not None and cfg.run.steps >= 1:
        return
    flags = override_flags(args)
    if cfg.run.steps is None:
        raise ConfigError(f"{config_file(args)}{' ' + flags if flags else ''}: run.steps: null "
                          "(every step of a dataset) is for replays; a simulation needs a "
                          "number of steps")
    raise ConfigError(f"{config_file(args)}{' ' + flags if flags else ''}: run.steps: must "
                      f"be >= 1 to run, got {cfg.run.steps}")


def config_file(args: argparse.Namespace) -> str:
    """The config file a command read, as given (the default's path when none was)."""
    from common.config import DEFAULT_CONFIG

    return str(args.config or DEFAULT_CONFIG)


def config_source(args: argparse.Namespace, cfg) -> str:
    """What a message about this command's world names: the config file
    (:func:`config_file`), the flags that overrode it, and the seed, e.g.
    ``"launch_configs/paper_50.yaml --set (seed 0)"``."""
    flags = override_flags(args)
    return f"{config_file(args)}{' ' + flags if flags else ''} (seed {cfg.run.seed})"


def connect_security(endpoint: str, path, robots: list[int] | None) -> dict:
    """``--credentials FILE`` of the world (``robots`` None) or of an agent process, for
    ``--connect endpoint``: the ``auth`` and ``tls`` keywords of
    :meth:`common.transport.ZenohBus.connect`; a ConfigError (exit code 2, before anything
    starts) when the file is unreadable or another process's
    (:func:`common.credentials.identity_for`), or a ``tls/`` endpoint has no TLS files."""
    from common.credentials import CredentialsError, identity_for

    if path is None:
        ident = None
    else:
        try:
            ident = identity_for(path, robots)
        except CredentialsError as exc:
            raise ConfigError(f"--credentials {exc}") from None
    if endpoint.startswith("tls/") and (ident is None or ident.tls is None):
        raise ConfigError(f"--connect {endpoint}: a TLS endpoint needs --credentials made "
                          "with `ddfsim credentials --tls HOST`")
    if ident is None:
        return {}
    return {"auth": (ident.user, ident.password), "tls": ident.tls}


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The parser; with ``only`` the named command's module alone is imported (a broken or
    slow-to-import command never costs another one)."""
    parser = argparse.ArgumentParser(
        prog="ddfsim", description="Decentralized SLAM (DDF-SAM) experiments over Zenoh."
    )
    parser.add_argument("--version", action="version", version=f"ddfsim {version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or name == only:
            mod = importlib.import_module(module)
            mod.add_arguments(p)
            p.set_defaults(_module=mod)
    return parser


# The exits of a mesh process that lost its run (world gone 3, every robot dead 4, router
# gone 6): everything is written and closed by then, and the interpreter's teardown of a
# world or agent (its graphs, numba, zenoh) takes about a second more, which the other
# processes and a launcher waiting on them would wait out.
FAST_EXITS = {"world": (4, 6), "agent": (3, 6)}


def _exit_at_once(code: int) -> None:
    """End the process with ``code`` now: streams flushed, no interpreter teardown."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def main(argv: list[str] | None = None) -> int:
    """The ``ddfsim`` command; ``argv`` None: the process's own arguments (then a mesh
    process that lost its run ends at once, ``FAST_EXITS``)."""
    as_command = argv is None
    argv = list(sys.argv[1:] if argv is None else argv)
    only = argv[0] if argv and argv[0] in COMMANDS else None
    parser = build_parser(only)
    args = parser.parse_args(argv)
    gc_policy.tune()  # every command runs long enough for it to matter (common/gc_policy.py)
    try:
        code = int(args._module.run(args) or 0)
        if as_command and code in FAST_EXITS.get(args.command, ()):
            _exit_at_once(code)
        return code
    except ConfigError as exc:
        print(f"ddfsim {args.command}: config error: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except UsageError as exc:
        print(f"ddfsim {args.command}: {exc}", file=sys.stderr)
        return EXIT_CONFIG
    except OutputError as exc:
        print(f"ddfsim {args.command}: output error: {exc}", file=sys.stderr)
        return EXIT_OUTPUT
    except KeyboardInterrupt:
        print(f"ddfsim {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
