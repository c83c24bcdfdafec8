"""Every Zenoh key expression of ddfsim, built and parsed in one place.

All keys sit under a per-run prefix so two runs sharing a router never mix::

    ddf/{run}/robot/{id}/in       world -> agent   StepInput
    ddf/{run}/robot/{id}/out      agent -> world   Outgoing
    ddf/{run}/robot/{id}/report   agent -> world   StepReport (the barrier)
    ddf/{run}/alive/{id}          liveliness token of an agent
    ddf/{run}/world               liveliness token of the world server
    ddf/{run}/control             world -> all     Control (start / stop / forget)

Run ids match ``[A-Za-z0-9_-]{1,64}`` and robot ids are integers in ``[0, 10**6)``,
rendered in decimal without leading zeros, so every id has exactly one spelling: a key
built here always parses back to the same id, and no id can smuggle in a ``/``, a wildcard
(``*``, ``$*``) or a selector (``?``). Builders raise :class:`ValueError` naming the field;
parsers of keys that come from the network never trust them: :func:`parse` and
:func:`robot_of` return None, :func:`expect_robot` raises :class:`KeyFormatError`.

Pure module: no zenoh import.
"""

from __future__ import annotations

import operator
import re
from dataclasses import dataclass
from typing import Final

PREFIX: Final = "ddf"

# Channel names: the last chunk of a robot key, or the kind of a parsed key.
IN: Final = "in"
OUT: Final = "out"
REPORT: Final = "report"
ALIVE: Final = "alive"
CONTROL: Final = "control"
WORLD: Final = "world"
ROBOT_CHANNELS: Final = (IN, OUT, REPORT)
KINDS: Final = (IN, OUT, REPORT, ALIVE, CONTROL, WORLD)

MAX_ROBOT: Final = 10**6 - 1
# Longest key this module builds is well under this; anything longer is not ours.
MAX_KEY_LEN: Final = 256

_RUN_RE: Final = re.compile(r"[A-Za-z0-9_-]{1,64}")
# ASCII digits only (str.isdigit would accept other scripts' digits), no leading zeros,
# at most 6 digits: one spelling per id.
_ROBOT_RE: Final = re.compile(r"0|[1-9][0-9]{0,5}")


class KeyFormatError(ValueError):
    """A key that is not a well-formed ddfsim key (or not of the expected run / kind)."""


@dataclass(frozen=True, slots=True)
class ParsedKey:
    """A concrete ddfsim key taken apart: ``robot`` is None for ``control`` and ``world``."""

    run: str
    kind: str
    robot: int | None


# --- validation -------------------------------------------------------------------------


def check_run(run: object) -> str:
    """``run`` if it is a valid run id, else ValueError naming the field."""
    if not isinstance(run, str) or _RUN_RE.fullmatch(run) is None:
        raise ValueError(f"run: {run!r} is not a run id (1-64 of A-Z a-z 0-9 _ -)")
    return run


def check_robot(robot: object) -> int:
    """``robot`` as an int if it is a valid robot id, else ValueError naming the field.

    Accepts any integer type (numpy ints included) but not bool, float or str: a robot id
    that arrives as the wrong type is a bug upstream, not something to coerce.
    """
    if isinstance(robot, bool):
        raise ValueError(f"robot: {robot!r} is not a robot id (a bool)")
    try:
        rid = operator.index(robot)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"robot: {robot!r} is not a robot id (not an integer)") from None
    if not 0 <= rid <= MAX_ROBOT:
        raise ValueError(f"robot: {rid} is out of range [0, {MAX_ROBOT}]")
    return rid


# --- builders (concrete keys) -----------------------------------------------------------


def _robot_key(run: str, robot: int, channel: str) -> str:
    return f"{PREFIX}/{check_run(run)}/robot/{check_robot(robot)}/{channel}"


def in_key(run: str, robot: int) -> str:
    """``ddf/{run}/robot/{robot}/in``: the world's StepInput to one agent."""
    return _robot_key(run, robot, IN)


def out_key(run: str, robot: int) -> str:
    """``ddf/{run}/robot/{robot}/out``: one agent's Outgoing messages to the world."""
    return _robot_key(run, robot, OUT)


def report_key(run: str, robot: int) -> str:
    """``ddf/{run}/robot/{robot}/report``: one agent's StepReport (the barrier)."""
    return _robot_key(run, robot, REPORT)


def alive_key(run: str, robot: int) -> str:
    """``ddf/{run}/alive/{robot}``: the liveliness token an agent holds while it runs."""
    return f"{PREFIX}/{check_run(run)}/{ALIVE}/{check_robot(robot)}"


def control_key(run: str) -> str:
    """``ddf/{run}/control``: world -> all, start / stop."""
    return f"{PREFIX}/{check_run(run)}/{CONTROL}"


def world_key(run: str) -> str:
    """``ddf/{run}/world``: the liveliness token the world server holds while it runs (its
    end, without a stop, tells the agents the world is gone)."""
    return f"{PREFIX}/{check_run(run)}/{WORLD}"


# --- wildcard expressions (subscriptions, liveliness watches) ---------------------------


def in_wildcard(run: str) -> str:
    """``ddf/{run}/robot/*/in``: every agent's StepInput (tools, recorders)."""
    return f"{PREFIX}/{check_run(run)}/robot/*/{IN}"


def out_wildcard(run: str) -> str:
    """``ddf/{run}/robot/*/out``: what the world subscribes to for outgoing messages."""
    return f"{PREFIX}/{check_run(run)}/robot/*/{OUT}"


def report_wildcard(run: str) -> str:
    """``ddf/{run}/robot/*/report``: what the world subscribes to for the barrier."""
    return f"{PREFIX}/{check_run(run)}/robot/*/{REPORT}"


def alive_wildcard(run: str) -> str:
    """``ddf/{run}/alive/*``: the liveliness tokens of every agent of the run."""
    return f"{PREFIX}/{check_run(run)}/{ALIVE}/*"


def run_prefix(run: str) -> str:
    """``ddf/{run}/**``: everything of one run (debug taps, recorders)."""
    return f"{PREFIX}/{check_run(run)}/**"


# --- parsers (keys from the network) ----------------------------------------------------


def _parse_robot(text: str) -> int | None:
    return int(text) if _ROBOT_RE.fullmatch(text) else None


def parse(key: object) -> ParsedKey | None:
    """Take a concrete ddfsim key apart; None if it is not exactly one of ours.

    Rejects wildcards, other prefixes, bad run ids, non-canonical robot ids (``007``,
    ``+1``, ``1e3``, non-ASCII digits, ``>= 10**6``), unknown channels and extra chunks.
    """
    if not isinstance(key, str) or len(key) > MAX_KEY_LEN:
        return None
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != PREFIX or _RUN_RE.fullmatch(parts[1]) is None:
        return None
    run, rest = parts[1], parts[2:]
    if rest == [CONTROL]:
        return ParsedKey(run, CONTROL, None)
    if rest == [WORLD]:
        return ParsedKey(run, WORLD, None)
    if len(rest) == 2 and rest[0] == ALIVE:
        rid = _parse_robot(rest[1])
        return None if rid is None else ParsedKey(run, ALIVE, rid)
    if len(rest) == 3 and rest[0] == "robot" and rest[2] in ROBOT_CHANNELS:
        rid = _parse_robot(rest[1])
        return None if rid is None else ParsedKey(run, rest[2], rid)
    return None


def robot_of(key: object, *, run: str | None = None, kind: str | None = None) -> int | None:
    """The robot id a concrete robot or alive key names; None if the key is malformed.

    None also for ``control`` and ``world`` keys and, when ``run`` / ``kind`` are given, for keys of
    another run or kind. Meant for keys from the network: the caller drops the message
    and counts it, nothing raises. :func:`expect_robot` is the raising variant.
    """
    parsed = parse(key)
    if parsed is None or parsed.robot is None:
        return None
    if (run is not None and parsed.run != run) or (kind is not None and parsed.kind != kind):
        return None
    return parsed.robot


def expect_robot(key: object, *, run: str | None = None, kind: str | None = None) -> int:
    """Like :func:`robot_of` but raises :class:`KeyFormatError` saying what is wrong.

    ``run`` / ``kind``: when given, the key must also be of that run and kind.
    """
    parsed = parse(key)
    if parsed is None:
        raise KeyFormatError(f"key: {key!r} is not a well-formed ddfsim key")
    if parsed.robot is None:
        raise KeyFormatError(f"key: {key!r} names no robot")
    if run is not None and parsed.run != run:
        raise KeyFormatError(f"key: {key!r} is of run {parsed.run!r}, expected {run!r}")
    if kind is not None and parsed.kind != kind:
        raise KeyFormatError(f"key: {key!r} is a {parsed.kind!r} key, expected {kind!r}")
    return parsed.robot
