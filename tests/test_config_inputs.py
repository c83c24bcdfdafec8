"""Hostile config files (issue 31, item 7): non-string names, deep nesting, YAML alias
bombs, huge files and values that would hang the world are refused with one line naming
the file and the key, before anything starts; and 400 seeded mutations of the shipped
configs raise nothing but ConfigError."""

from __future__ import annotations

import math
import random
from pathlib import Path

import pytest
import yaml

from common import config as cfgmod
from common.config import ConfigError

LAUNCH = Path(cfgmod.LAUNCH_DIR)
DEFAULT = LAUNCH / "default.yaml"


def _bomb(levels: int = 9) -> str:
    """A billion-laughs document: 9 ** levels leaves behind one alias."""
    lines = ['robots:', '  count: 3', 'laughs:', '  l0: &l0 ["x","x","x","x","x","x","x","x","x"]']
    for i in range(1, levels + 1):
        lines.append(f"  l{i}: &l{i} [" + ",".join([f"*l{i - 1}"] * 9) + "]")
    lines.append(f"run: {{seed: *l{levels}}}")
    return "\n".join(lines) + "\n"


PROBES = {
    # name: (file text, what the one-line error must name)
    "int section": ("1: {}\nrobots: {count: 3}\n", "names must be strings, got 1"),
    "int key": ("robots: {3: 4}\n", "robots: names must be strings, got 3"),
    "nesting 1000": ("robots: " + "[" * 1000 + "]" * 1000 + "\n", "nested deeper than"),
    "alias bomb": (_bomb(), "YAML alias"),
    "alias in a base file": (None, "YAML alias"),
    "robots.count 1e6": (f"base: {DEFAULT}\nrobots: {{count: 1000000}}\n", "robots.count"),
    "world.landmarks 1e9": (f"base: {DEFAULT}\nworld: {{landmarks: 1000000000}}\n",
                            "world.landmarks"),
    "world.size 1e9": (f"base: {DEFAULT}\nworld: {{size: 1.0e+9}}\n", "world.size"),
    "exploration.radius 1e9": (f"base: {DEFAULT}\nexploration: {{radius: 1.0e+9}}\n",
                               "exploration.radius"),
    "not UTF-8": (b"robots: {count: \xff}\n", "not UTF-8"),
    "key twice": ("robots:\n  count: 3\n  speed: 0.5\n  count: 40\n",
                  "line 4: key 'count' given twice (first on line 2)"),
    "section twice": ("robots: {count: 3}\nrun: {steps: 5}\nrobots: {count: 4}\n",
                      "line 3: key 'robots' given twice (first on line 1)"),
}


@pytest.mark.parametrize("name", sorted(PROBES))
def test_hostile_config_is_one_line_naming_what(tmp_path, name):
    text, expect = PROBES[name]
    path = tmp_path / "c.yaml"
    if text is None:  # the alias bomb in the base, a plain file on top
        (tmp_path / "bomb.yaml").write_text(_bomb())
        text = "base: bomb.yaml\nrobots: {count: 2}\n"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    with pytest.raises(ConfigError) as err:
        cfgmod.load(path)
    msg = str(err.value)
    assert "\n" not in msg and expect in msg and str(tmp_path) in msg, msg


def test_a_huge_file_is_refused_before_parsing(tmp_path):
    path = tmp_path / "huge.yaml"
    path.write_text("robots:\n  count: 3\n" + "# padding\n" * (cfgmod.MAX_CONFIG_BYTES // 10 + 1))
    with pytest.raises(ConfigError, match="larger than"):
        cfgmod.load(path)


def test_set_value_with_an_alias_is_refused():
    with pytest.raises(ConfigError, match="--set"):
        cfgmod.parse_set(["robots.count=*a"])


def test_the_bounds_admit_every_shipped_config_and_issue_33_scale():
    for path in sorted(LAUNCH.glob("*.yaml")):
        cfgmod.load(path)
    cfgmod.load(DEFAULT, {"robots.count": 1000, "world.size": 450.0,
                          "robots.start_distance_max": 450.0})
    cfgmod.load(DEFAULT, {"exploration.radius": 20.0 * math.sqrt(2)})


def _mutate(raw: dict, rnd: random.Random) -> object:
    """One random edit of a config's raw mapping: a value replaced by something hostile,
    a key renamed to a non-string, a section nested or replaced."""
    hostile = [None, -1, 0, 10**12, -1e308, 1e308, "x" * 1000, [], {}, [[[]]], {"a": {"b": 1}},
               True, "nan", 1.5, 2**63, -(2**63), "", {1: 2}]
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    sections = [k for k, v in out.items() if isinstance(v, dict) and v]
    op = rnd.randrange(4)
    sec = rnd.choice(sections)
    key = rnd.choice(sorted(out[sec]))
    if op == 0:
        out[sec][key] = rnd.choice(hostile)
    elif op == 1:
        out[sec][rnd.choice([1, 2.5, None, True])] = out[sec].pop(key)
    elif op == 2:
        out[sec] = rnd.choice(hostile)
    else:
        out[sec][key] = rnd.choice(hostile)
        other = rnd.choice(sections)
        out[other][rnd.choice(sorted(out[other]))] = rnd.choice(hostile)
    return out


def test_mutated_configs_raise_only_config_errors(tmp_path):
    """400 seeded mutations of the shipped configs (resolved: every key present): each
    loads or raises ConfigError with one line; nothing else escapes."""
    rnd = random.Random(31)
    shipped = [cfgmod.to_dict(cfgmod.load(p)) for p in sorted(LAUNCH.glob("*.yaml"))]
    refused = 0
    for i in range(400):
        path = tmp_path / f"m{i}.yaml"
        path.write_text(yaml.safe_dump(_mutate(rnd.choice(shipped), rnd), sort_keys=False))
        try:
            cfgmod.load(path)
        except ConfigError as exc:
            assert "\n" not in str(exc)
            refused += 1
    assert refused > 300  # most edits are invalid: the test exercises the refusals
