"""docs/configuration.md is the reference rendered from common/config.py, and complete.

The committed file must equal :func:`common.config_reference.render` byte for byte; every
section and key of :class:`common.config.Config` (read here from the dataclasses, not
through the renderer) must appear in it with its type, default, unit and doc string; and
every key and section must carry documentation.
"""

from __future__ import annotations

import dataclasses
import re
import typing

import pytest
import yaml

from common import config as cfgmod
from common import config_reference as ref

# Each section of Config and its class, straight from the dataclass.
CONFIG_SECTIONS = {f.name: typing.get_type_hints(cfgmod.Config)[f.name]
                   for f in dataclasses.fields(cfgmod.Config)}


def _rows(text: str) -> dict[str, list[str]]:
    """``section.key`` -> the cells of its table row in the rendered reference (unescaped)."""
    out = {}
    for line in text.splitlines():
        m = re.fullmatch(r"\| `([a-z_]+\.[a-z_0-9]+)` \|(.*)\|", line)
        if m:
            cells = [c.strip().replace("\\|", "|") for c in re.split(r"(?<!\\)\|", m.group(2))]
            out[m.group(1)] = cells
    return out


def _missing(text: str) -> list[str]:
    """Sections and keys of Config that ``text`` does not document in full."""
    rows = _rows(text)
    missing = []
    for section, cls in CONFIG_SECTIONS.items():
        if f"\n## {section}\n" not in text:
            missing.append(f"section {section}")
        defaults = cls()
        for f in dataclasses.fields(cls):
            name = f"{section}.{f.name}"
            cells = rows.get(name)
            if cells is None:
                missing.append(name)
                continue
            _type, default, unit, what = cells
            unit_doc, what_doc = f.metadata["doc"].split("; ", 1)
            if (yaml.safe_load(default.strip("`")) != getattr(defaults, f.name)
                    or unit != unit_doc or what != what_doc):
                missing.append(f"{name} (row {cells})")
    return missing


def test_committed_reference_is_current():
    committed = ref.REFERENCE.read_bytes() if ref.REFERENCE.exists() else b""
    assert committed == ref.render().encode(), (
        f"docs/configuration.md is out of date with common/config.py; regenerate it with "
        f"`{ref.COMMAND}` and commit it")


def test_every_section_and_key_is_in_the_reference():
    text = ref.render()
    assert not _missing(text), f"not documented in full: {_missing(text)}"
    # As many key rows as keys: no stray or duplicated rows either.
    n_keys = sum(len(dataclasses.fields(c)) for c in CONFIG_SECTIONS.values())
    assert len(_rows(text)) == n_keys == len(re.findall(r"^\| `[a-z_]+\.", text, re.M))


def test_the_completeness_check_finds_a_skipped_key_and_a_wrong_default():
    text = ref.render()
    skipped = "\n".join(ln for ln in text.splitlines()
                        if not ln.startswith("| `agent.condense_lag`"))
    assert _missing(skipped) == ["agent.condense_lag"]
    wrong = text.replace("| `world.size` | float | `20.0` |", "| `world.size` | float | `2.0` |")
    assert wrong != text and [m.split(" ")[0] for m in _missing(wrong)] == ["world.size"]
    no_section = text.replace("\n## replay\n", "\n## replays\n")
    assert _missing(no_section) == ["section replay"]


def test_every_key_has_a_unit_and_a_description():
    for section, cls in CONFIG_SECTIONS.items():
        for f in dataclasses.fields(cls):
            doc = f.metadata.get("doc", "")
            unit, what = ref.split_doc(doc)  # raises on a doc without "unit; what"
            assert len(what.split()) >= 3, f"{section}.{f.name}: doc {doc!r} says too little"
            assert cfgmod.key_doc(section, f.name) == doc


def test_every_section_has_an_intro():
    for section, cls in CONFIG_SECTIONS.items():
        intro = ref.section_intro(cls)
        assert len(intro.split()) >= 8, f"{section}: {cls.__name__} has no docstring intro"
        assert f"## {section}\n\n{intro}\n" in ref.render()


def test_docs_narrate_no_history_or_timings():
    # Doc strings say what and why; measurements of past versions go to docs/decisions.md.
    bad = re.compile(r"\bcommit\b|\bsession \d|\b\d+(\.\d+)?\s?(ms|us)\b|\bwas \d", re.I)
    texts = {f"{s}.{f.name}": f.metadata["doc"] for s, c in CONFIG_SECTIONS.items()
             for f in dataclasses.fields(c)}
    texts |= {s: ref.section_intro(c) for s, c in CONFIG_SECTIONS.items()}
    offenders = {k: t for k, t in texts.items() if bad.search(t)}
    assert not offenders, offenders


def test_split_doc_refuses_a_doc_without_unit_or_description():
    assert ref.split_doc("m; side length") == ("m", "side length")
    assert ref.split_doc("m or null; a; b") == ("m or null", "a; b")
    for doc in ("side length of the area", "m; ", "; side length", ""):
        with pytest.raises(ValueError):
            ref.split_doc(doc)


@pytest.mark.parametrize("value", [None, True, False, 0, 16_000_000, 0.001, 1e-12, 20.0,
                                   "condensed", "null", "true", "1.5", "a: b", [1, 2]])
def test_defaults_are_written_as_yaml_that_reads_back(value):
    text = ref.yaml_value(value)
    assert "\n" not in text and yaml.safe_load(text) == value
    assert type(yaml.safe_load(text)) is type(value)


def test_types_read_as_a_user_writes_them():
    assert ref.type_name(int) == "int"
    assert ref.type_name(float | None) == "float or null"
    assert ref.type_name(typing.Optional[str]) == "str or null"  # noqa: UP045
    hints = typing.get_type_hints(cfgmod.CommsConfig)
    assert ref.type_name(hints["byte_budget"]) == "int or null"


def test_the_reference_says_how_it_is_made_and_how_configs_combine():
    head = ref.render().split("\n## ")[0]
    assert "do not edit by hand" in head and ref.COMMAND in head
    assert "base: other.yaml" in head and "--set section.key=value" in head


def test_main_prints_the_reference_and_writes_it(capsys, monkeypatch, tmp_path):
    assert ref.main([]) == 0
    assert capsys.readouterr().out == ref.render()
    target = tmp_path / "docs" / "configuration.md"
    monkeypatch.setattr(ref, "REFERENCE", target)
    assert ref.main(["--write"]) == 0
    assert target.read_bytes() == ref.render().encode()
