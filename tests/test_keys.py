"""common.keys: every key builds, parses back, and nothing malformed gets through."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common import keys

RUN_ALPHABET = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789_-"
runs = st.text(alphabet=RUN_ALPHABET, min_size=1, max_size=64)
robots = st.integers(min_value=0, max_value=keys.MAX_ROBOT)

BUILDERS = {
    keys.IN: keys.in_key,
    keys.OUT: keys.out_key,
    keys.REPORT: keys.report_key,
    keys.ALIVE: keys.alive_key,
}


def test_layout_matches_design():
    assert keys.in_key("r1", 7) == "ddf/r1/robot/7/in"
    assert keys.out_key("r1", 7) == "ddf/r1/robot/7/out"
    assert keys.report_key("r1", 7) == "ddf/r1/robot/7/report"
    assert keys.alive_key("r1", 7) == "ddf/r1/alive/7"
    assert keys.control_key("r1") == "ddf/r1/control"
    assert keys.in_wildcard("r1") == "ddf/r1/robot/*/in"
    assert keys.out_wildcard("r1") == "ddf/r1/robot/*/out"
    assert keys.report_wildcard("r1") == "ddf/r1/robot/*/report"
    assert keys.alive_wildcard("r1") == "ddf/r1/alive/*"
    assert keys.run_prefix("r1") == "ddf/r1/**"


@given(run=runs, robot=robots, kind=st.sampled_from(sorted(BUILDERS)))
def test_build_parse_round_trip(run, robot, kind):
    key = BUILDERS[kind](run, robot)
    assert keys.parse(key) == keys.ParsedKey(run, kind, robot)
    assert keys.robot_of(key) == robot
    assert keys.robot_of(key, run=run, kind=kind) == robot
    assert keys.expect_robot(key, run=run, kind=kind) == robot


@given(run=runs)
def test_control_round_trip(run):
    assert keys.parse(keys.control_key(run)) == keys.ParsedKey(run, keys.CONTROL, None)
    assert keys.robot_of(keys.control_key(run)) is None
    with pytest.raises(keys.KeyFormatError, match="names no robot"):
        keys.expect_robot(keys.control_key(run))


def test_numpy_integer_ids_are_accepted_and_rendered_plainly():
    assert keys.in_key("r", np.int64(12)) == "ddf/r/robot/12/in"
    assert keys.alive_key("r", np.uint16(0)) == "ddf/r/alive/0"


@pytest.mark.parametrize(
    "run",
    ["", "a" * 65, "a/b", "a*", "**", "a b", "a.b", "a?x", "a#x", "a$*", "ü", "run\n", None, 3],
)
def test_bad_run_ids_raise_naming_the_field(run):
    with pytest.raises(ValueError, match="^run:"):
        keys.in_key(run, 1)
    with pytest.raises(ValueError, match="^run:"):
        keys.control_key(run)
    with pytest.raises(ValueError, match="^run:"):
        keys.report_wildcard(run)


@pytest.mark.parametrize("robot", [-1, 10**6, 2**63, True, False, 1.0, "1", None, np.float64(2)])
def test_bad_robot_ids_raise_naming_the_field(robot):
    for build in BUILDERS.values():
        with pytest.raises(ValueError, match="^robot:"):
            build("run", robot)


@given(robot=st.one_of(st.integers(max_value=-1), st.integers(min_value=10**6)))
def test_out_of_range_robot_ids_raise(robot):
    with pytest.raises(ValueError, match="^robot:"):
        keys.out_key("run", robot)


MALFORMED = [
    "",
    "ddf",
    "ddf/r",
    "ddf/r/robot",
    "ddf/r/robot/1",
    "ddf/r/robot/1/in/x",  # extra chunk
    "ddf/r/robot/1/sideways",  # unknown channel
    "ddf/r/robot/*/out",  # wildcard, not a concrete key
    "ddf/r/robot/**",
    "ddf/*/robot/1/out",
    "ddf/r/alive/*",
    "ddf/r/robot/01/out",  # leading zero: a second spelling of robot 1
    "ddf/r/robot/00/out",
    "ddf/r/robot/-1/out",
    "ddf/r/robot/+1/out",
    "ddf/r/robot/1e3/out",
    "ddf/r/robot/ 1/out",
    "ddf/r/robot/1 /out",
    "ddf/r/robot/\u0661/out",  # ARABIC-INDIC DIGIT ONE: isdigit() but not ASCII
    "ddf/r/robot/\uff11/out",  # FULLWIDTH DIGIT ONE
    "ddf/r/robot/1000000/out",  # >= 10**6
    "ddf/r/robot/0x1/out",
    "ddf/r/robot//out",
    "ddf/r/alive/",
    "ddf/r/alive/1/2",
    "ddf/r/control/1",
    "ddf//robot/1/out",
    "ddf/a b/robot/1/out",
    "ddf/" + "a" * 65 + "/robot/1/out",
    "xdf/r/robot/1/out",
    "DDF/r/robot/1/out",
    "/ddf/r/robot/1/out",
    "ddf/r/robot/1/out/",
    "ddf/r/robot/1/out\n",
    "ddf/r/" + "x/" * 200 + "control",  # over the length cap
]


@pytest.mark.parametrize("key", MALFORMED)
def test_malformed_keys_are_rejected(key):
    assert keys.parse(key) is None
    assert keys.robot_of(key) is None
    with pytest.raises(keys.KeyFormatError, match="^key:"):
        keys.expect_robot(key)


@pytest.mark.parametrize("key", [None, b"ddf/r/robot/1/out", 1, ["ddf", "r"]])
def test_non_string_keys_are_rejected(key):
    assert keys.parse(key) is None
    assert keys.robot_of(key) is None
    with pytest.raises(keys.KeyFormatError):
        keys.expect_robot(key)


def test_robot_of_checks_run_and_kind_when_asked():
    key = keys.report_key("runA", 3)
    assert keys.robot_of(key, run="runA", kind=keys.REPORT) == 3
    assert keys.robot_of(key, run="runB") is None
    assert keys.robot_of(key, kind=keys.OUT) is None
    with pytest.raises(keys.KeyFormatError, match="of run 'runA', expected 'runB'"):
        keys.expect_robot(key, run="runB")
    with pytest.raises(keys.KeyFormatError, match="'report' key, expected 'out'"):
        keys.expect_robot(key, kind=keys.OUT)


@given(st.text(max_size=80))
def test_parse_never_raises_and_only_accepts_canonical_keys(text):
    parsed = keys.parse(text)
    if parsed is not None:
        # Anything accepted must be exactly what the builder makes of its parts.
        if parsed.kind == keys.CONTROL:
            assert keys.control_key(parsed.run) == text
        else:
            assert BUILDERS[parsed.kind](parsed.run, parsed.robot) == text


def test_keys_module_is_pure():
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(keys))
    imported = {
        alias.name.split(".")[0]
        for node in ast.walk(tree)
        if isinstance(node, (ast.Import, ast.ImportFrom))
        for alias in (node.names if isinstance(node, ast.Import) else [ast.alias(node.module)])
    }
    assert not imported & {"zenoh", "rerun", "matplotlib", "time"}
