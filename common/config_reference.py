"""The configuration reference, ``docs/configuration.md``, rendered from :mod:`common.config`.

Every section of :class:`~common.config.Config` (its class docstring as the intro) and every
key of it: name, type, default as written in YAML, unit and what the key does, the last two
from the key's doc string (``_k(default, "unit; what it does")``). The committed file is
this module's output; ``tests/test_config_reference.py`` fails when the two differ.

Regenerate with::

    python3 -m common.config_reference --write

(without ``--write`` it prints the reference to standard output).

Pure module: no transport, viewer or plotting imports.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
import types
import typing
from pathlib import Path
from typing import Any

import yaml

from common import config as cfgmod

REFERENCE = Path(__file__).resolve().parents[1] / "docs" / "configuration.md"
"""The committed reference this module writes with ``--write``."""

COMMAND = "python3 -m common.config_reference --write"
"""The command that regenerates :data:`REFERENCE` (run from the repository root)."""


@dataclasses.dataclass(frozen=True)
class KeyRef:
    """One key of a section as the reference shows it (all fields rendered text)."""

    name: str
    type: str
    default: str
    unit: str
    doc: str


def split_doc(doc: str) -> tuple[str, str]:
    """A key's doc string ``"unit; what it does"`` as ``(unit, what it does)``.

    Raises ValueError when the doc has no unit part or no description: every key must
    say both.
    """
    unit, sep, what = doc.partition("; ")
    if not sep or not unit.strip() or not what.strip():
        raise ValueError(f"doc string {doc!r} is not 'unit; what it does'")
    return unit.strip(), what.strip()


def type_name(tp: Any) -> str:
    """A key's annotation as a user reads it: ``float``, ``int or null``, ``str``."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        names = [type_name(a) for a in args if a is not type(None)]
        return " or ".join(names + (["null"] if type(None) in args else []))
    return getattr(tp, "__name__", str(tp))


def yaml_value(value: Any) -> str:
    """``value`` as it is written in a launch config (``null``, ``true``, ``0.001``)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**6)
    return text.removesuffix("\n").removesuffix("\n...").strip()


def section_intro(cls: type) -> str:
    """A section class's own docstring, dedented, in Markdown (empty when it has none:
    dataclasses make a signature docstring for classes without one, which is not an
    intro)."""
    doc = cls.__dict__.get("__doc__") or ""
    if doc.startswith(f"{cls.__name__}("):
        return ""
    return inspect.cleandoc(doc).replace("``", "`")  # reStructuredText literals as Markdown


def section_keys(section: str) -> list[KeyRef]:
    """Every key of ``section`` in declaration order."""
    cls = cfgmod.SECTIONS[section]
    hints = typing.get_type_hints(cls)
    defaults = cls()
    out = []
    for f in dataclasses.fields(cls):
        unit, what = split_doc(cfgmod.key_doc(section, f.name))
        out.append(KeyRef(f.name, type_name(hints[f.name]),
                          yaml_value(getattr(defaults, f.name)), unit, what))
    return out


def _cell(text: str) -> str:
    """Table cell text: a literal ``|`` escaped (GitHub tables split on it)."""
    return text.replace("|", "\\|")


HEADER = f"""\
# Configuration reference

<!-- Generated from common/config.py by `{COMMAND}`: do not edit by hand. -->

This file is generated from the keys' definitions in `common/config.py` (the section
intros are the classes' docstrings, the units and descriptions the keys' doc strings).
After changing a key, regenerate it from the repository root with

    {COMMAND}

`tests/test_config_reference.py` fails while it is out of date.

A launch config is a YAML file of sections, each a mapping of keys (the shipped ones are in
`launch_configs/`; a command takes a path, or a name in that folder). A key left out keeps
the default below. Unknown sections and keys, values of the wrong type and values out of
range are refused before anything starts, with one line naming the file and the key, and
exit code 2.

- **`base: other.yaml`** at the top level of a file: start from `other.yaml` (a path
  relative to this file; it may have a `base:` of its own), then this file's keys replace
  those of the base, key by key within each section.
- **`--set section.key=value`** on the command line (repeatable): replaces one key after
  the file is read, e.g. `--set neighborhood.k=8` or `--set exploration.radius=null`; the
  value is read as a YAML scalar. `--seed N` and `--steps N` then replace `run.seed` and
  `run.steps`.

Every run writes its resolved config (file, base and overrides applied) as `config.yaml`
in its run folder.

Frames and units: the world frame is the square area `[0, size] x [0, size]` (m) with x
east, y north, angles in radians counter-clockwise from x; a robot's body frame has x
forward. A step lasts `motion.dt` s in a simulated world and `replay.dt` s in a replay.
In the tables, the unit column is the part of a key's doc string before the first `;`
(`chi2 (2 dof)`: a squared Mahalanobis distance with 2 degrees of freedom; `a | b`: the
values the key takes); `null` means "off" or "unbounded" as each key says.
"""


def render() -> str:
    """The whole reference as Markdown (``\\n`` line ends, one final newline)."""
    parts = [HEADER, "## Sections\n"]
    for section, cls in cfgmod.SECTIONS.items():
        intro = section_intro(cls).split("\n\n")[0].replace("\n", " ")
        parts.append(f"- [`{section}`](#{section}): {intro}")
    parts.append("")
    for section, cls in cfgmod.SECTIONS.items():
        parts.append(f"## {section}\n")
        intro = section_intro(cls)
        if intro:
            parts.append(intro + "\n")
        parts.append("| key | type | default | unit | what it does |")
        parts.append("|---|---|---|---|---|")
        for k in section_keys(section):
            parts.append(f"| `{section}.{k.name}` | {k.type} | `{_cell(k.default)}` | "
                         f"{_cell(k.unit)} | {_cell(k.doc)} |")
        parts.append("")
    return "\n".join(parts)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python3 -m common.config_reference",
        description="Render the configuration reference (docs/configuration.md) from "
        "common/config.py.")
    parser.add_argument("--write", action="store_true",
                        help=f"write it to {REFERENCE.relative_to(REFERENCE.parents[1])} "
                        "instead of printing it")
    args = parser.parse_args(argv)
    text = render()
    if args.write:
        REFERENCE.parent.mkdir(parents=True, exist_ok=True)
        REFERENCE.write_text(text, newline="\n")
        print(f"wrote {REFERENCE}")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
