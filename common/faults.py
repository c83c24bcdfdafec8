"""Faults injected into a run at given steps: the ``faults`` config section, parsed.

Each key of the section is a string of entries separated by ``;`` (empty or null: none):

- ``kill: "3@30; 0-1@80"``: the agents of robots 3 (at step 30) and 0-1 (at 80) die;
- ``restart: "3@60"``: robot 3's agent comes back at step 60 (it must be down then) and
  resumes from the last step it completed (its checkpoint journal);
- ``stop: "2@40+10"``: robot 2's agent stops (a hung process) at step 40 and continues
  at step 50;
- ``partition: "0-1|2-4@50+20"``: from step 50 for 20 steps, links only within the groups
  (robots in no group are alone);
- ``router_restart: "80; 200"``: the router is killed and started again at those steps.

ROBOTS is ``--robots`` syntax (``0-2,4``). A fault at step k acts before step k's inputs
go out: a robot killed or stopped at k completes step k - 1 and nothing after; one
restarted or continued at k steps k (from the pose of its last completed step). Pure:
no transport, no processes; world_server/server.py applies them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

KINDS = ("kill", "restart", "stop", "partition", "router_restart")


class FaultError(ValueError):
    """A malformed or impossible fault; the message names the key and the entry."""


@dataclass(frozen=True)
class Fault:
    """One injected event. ``kind``: kill, restart, stop, cont (the end of a stop),
    partition, heal (its end) or router_restart; ``robots`` for the robot faults;
    ``groups`` for a partition."""

    step: int
    kind: str
    robots: tuple[int, ...] = ()
    groups: tuple[tuple[int, ...], ...] = ()

    def describe(self) -> dict:
        d: dict = {"step": self.step, "fault": self.kind}
        if self.robots:
            d["robots"] = list(self.robots)
        if self.groups:
            d["groups"] = [list(g) for g in self.groups]
        return d


_DIGITS = re.compile(r"[0-9]{1,12}")  # ASCII digits only (str.isdigit takes '²')


def parse_robot_ids(spec: str, where: str, robots: int) -> list[int]:
    """Robot ids of ``0-24`` / ``0-2,4`` / ``7`` in a team of ``robots``: sorted, unique;
    FaultError if malformed or outside the team (checked before a range is expanded)."""
    ids: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        if not _DIGITS.fullmatch(lo) or (sep and not _DIGITS.fullmatch(hi)):
            raise FaultError(f"{where}: {part!r} is not a robot N or a range N-M")
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise FaultError(f"{where}: robot range {part!r} is empty")
        if b >= robots:
            raise FaultError(f"{where}: robots {part} are not in the team (0-{robots - 1})")
        ids.update(range(a, b + 1))
    return sorted(ids)


def _int(text: str, where: str, what: str) -> int:
    text = text.strip()
    if not _DIGITS.fullmatch(text):
        raise FaultError(f"{where}: {what} {text!r} is not a whole number")
    return int(text)


def _entries(text: str | None) -> list[str]:
    return [e.strip() for e in (text or "").split(";") if e.strip()]


def parse(section: dict[str, str | None], robots: int, steps: int | None) -> list[Fault]:
    """The faults of ``section`` (key -> spec string) for a team of ``robots`` over
    ``steps`` (None: unknown), sorted by step; FaultError naming ``faults.KEY`` and the
    entry for anything malformed or impossible (a robot outside the team, a step outside
    the run, a restart of a robot that is not down, a robot down twice at once)."""
    events: list[Fault] = []
    for key in KINDS:
        for entry in _entries(section.get(key)):
            where = f"faults.{key}: {entry!r}"
            if key == "router_restart":
                events.append(Fault(_int(entry, where, "step"), key))
                continue
            who, at, when = entry.rpartition("@")
            if not at:
                raise FaultError(f"{where}: expected {'GROUPS' if key == 'partition' else 'ROBOTS'}"
                                 f"@STEP{'+STEPS' if key in ('stop', 'partition') else ''}")
            start, plus, span = when.partition("+")
            step = _int(start, where, "step")
            if key in ("stop", "partition"):
                if not plus:
                    raise FaultError(f"{where}: expected @STEP+STEPS (how many steps)")
                n = _int(span, where, "steps")
                if n < 1:
                    raise FaultError(f"{where}: lasts {n} steps; at least 1")
            elif plus:
                raise FaultError(f"{where}: {key} takes no +STEPS")
            if key == "partition":
                groups = tuple(tuple(parse_robot_ids(g, where, robots))
                               for g in who.split("|"))
                flat = [r for g in groups for r in g]
                if len(flat) != len(set(flat)):
                    raise FaultError(f"{where}: a robot is in two groups")
                events += [Fault(step, "partition", groups=groups), Fault(step + n, "heal")]
                continue
            ids = tuple(parse_robot_ids(who, where, robots))
            if key == "stop":
                events += [Fault(step, "stop", ids), Fault(step + n, "cont", ids)]
            else:
                events.append(Fault(step, key, ids))
    order = {"cont": 0, "restart": 1, "heal": 2, "partition": 3, "kill": 4, "stop": 5,
             "router_restart": 6}
    events.sort(key=lambda f: (f.step, order[f.kind], f.robots))
    _check_timeline(events, steps)
    return events


def _check_timeline(events: list[Fault], steps: int | None) -> None:
    """Robot faults alternate down (kill, stop) and up (restart, cont) per robot, a stop
    ending only by its own cont; partitions do not overlap; every step is in the run
    (a robot fault at step 0 or 1 leaves it nothing to resume from: from step 1 on for a
    kill or stop, its restart at least one step later)."""
    down: dict[int, tuple[str, int]] = {}
    partitioned = False
    for f in events:
        where = "faults." + {"cont": "stop", "heal": "partition"}.get(f.kind, f.kind)
        if steps is not None and f.step >= steps and f.kind not in ("cont", "heal"):
            raise FaultError(f"{where}: step {f.step} is not in the run (steps 0-{steps - 1})")
        if f.kind in ("kill", "stop", "router_restart", "partition") and f.step < 1:
            raise FaultError(f"{where}: step {f.step}: faults start at step 1")
        if f.kind == "partition":
            if partitioned:
                raise FaultError(f"{where}: two partitions overlap at step {f.step}")
            partitioned = True
        elif f.kind == "heal":
            partitioned = False
        for r in f.robots:
            if f.kind in ("kill", "stop"):
                if r in down:
                    raise FaultError(f"{where}: robot {r} at step {f.step} is already down "
                                     f"(since step {down[r][1]})")
                down[r] = (f.kind, f.step)
            else:
                was = down.get(r)
                if was is None or (f.kind == "restart") != (was[0] == "kill"):
                    raise FaultError(f"{where}: robot {r} at step {f.step} is not "
                                     f"{'killed' if f.kind == 'restart' else 'stopped'} then")
                if f.step <= was[1]:
                    raise FaultError(f"{where}: robot {r} comes back at step {f.step}, not "
                                     f"after it went down (step {was[1]})")
                del down[r]


def partition_of(groups: tuple[tuple[int, ...], ...]) -> dict[int, int]:
    """robot -> its group index (robots in no group get none: each is alone)."""
    return {r: i for i, g in enumerate(groups) for r in g}


def same_side(side: dict[int, int], a: int, b: int) -> bool:
    """Whether robots ``a`` and ``b`` may talk under a partition ``side``
    (:func:`partition_of`)."""
    return a in side and b in side and side[a] == side[b]
