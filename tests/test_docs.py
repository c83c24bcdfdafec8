"""The user's docs stay true: README.md's commands parse, its size stays a guide's, and no
file in the repository narrates the project's development history."""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path

import pytest

from ddfsim.cli import COMMANDS, build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
MAX_README_LINES = 400

# A development narration: numbered work periods and past commits used as time marks. The
# docs give dates and current numbers; git log is the development record.
NARRATION = re.compile(r"session [0-9]+|(before|since|after|at) commit [0-9a-f]{7}", re.I)


def code_blocks(text: str) -> list[tuple[str, str]]:
    """The fenced code blocks of a markdown text: (language, contents)."""
    return re.findall(r"^```([^\n]*)\n(.*?)^```", text, flags=re.M | re.S)


def ddfsim_lines(text: str) -> list[str]:
    """Every ``ddfsim ...`` command line of the code blocks, backslash continuations joined.
    In a ``console`` block only the ``$ `` prompt lines are commands (the rest is what they
    print); in any other block every line that starts with ``ddfsim``."""
    lines: list[str] = []
    for lang, block in code_blocks(text):
        joined = re.sub(r"\s*\\\n\s*", " ", block)
        for line in joined.splitlines():
            line = line.strip()
            if lang.strip() == "console":
                if not line.startswith("$ "):
                    continue
                line = line.removeprefix("$ ").strip()
            if line.startswith("ddfsim "):
                lines.append(line)
    return lines


def test_code_block_extraction_on_a_known_text():
    text = ("intro `ddfsim inline` not a block\n```bash\nddfsim run --set a.b=1 \\\n"
            "    --seed 3   # comment\necho x\n```\n```console\n$ ddfsim plot d\n"
            "ddfsim plot: an error it prints\n```\n")
    assert ddfsim_lines(text) == ["ddfsim run --set a.b=1 --seed 3   # comment",
                                  "ddfsim plot d"]


def test_readme_is_a_guide_not_a_notebook():
    n = len(README.read_text().splitlines())
    assert n < MAX_README_LINES, f"README.md has {n} lines (at most {MAX_README_LINES - 1})"


def test_readme_shows_commands():
    # A README without command examples would pass the parse test below vacuously.
    assert len(ddfsim_lines(README.read_text())) >= 10


@pytest.mark.parametrize("line", ddfsim_lines(README.read_text()))
def test_every_readme_command_parses(line):
    argv = shlex.split(line, comments=True)[1:]
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's way of refusing (or of --version / --help)
        assert exc.code == 0 and argv[-1:] in (["--version"], ["--help"]), (
            f"README command does not parse: {line}")
        return
    assert args.command in COMMANDS


def test_readme_commands_table_names_real_commands():
    text = README.read_text()
    table = re.findall(r"^\| `ddfsim ([a-z-]+)", text, flags=re.M)
    assert table, "README has no commands table"
    for name in table:
        assert name in COMMANDS or name == "--version", f"README names no command {name!r}"
    missing = set(COMMANDS) - set(table)
    assert not missing, f"commands missing from README's table: {sorted(missing)}"


@pytest.mark.parametrize("doc", ["README.md", *sorted(
    str(p.relative_to(ROOT)) for p in (ROOT / "docs").glob("*.md"))])
def test_doc_links_resolve(doc):
    # Every relative link names a file that exists and, with a #fragment, one of its headings.
    path = ROOT / doc
    for target, fragment in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", path.read_text()):
        if "://" in target or target.startswith("mailto:"):
            continue
        file = path.parent / target if target else path
        assert file.exists(), f"{doc} links to a missing file: {target}"
        if fragment and file.suffix == ".md":
            assert fragment in heading_anchors(file.read_text()), (
                f"{doc} links to {target or doc}#{fragment}: no such heading")


def heading_anchors(markdown: str) -> set[str]:
    """GitHub's anchors of a Markdown text's headings: lower case, punctuation dropped,
    spaces as hyphens, a repeated anchor suffixed -1, -2, ... (code blocks skipped)."""
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    in_code = False
    for line in markdown.splitlines():
        if line.startswith("```"):
            in_code = not in_code
        m = None if in_code else re.match(r"#{1,6}\s+(.*?)\s*#*\s*$", line)
        if not m:
            continue
        slug = re.sub(r"[^\w\- ]", "", m.group(1).lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def test_heading_anchors_on_known_headings():
    text = ("# Real data: UTIAS MRCLAM run 6\n## Zenoh's data queue\n```\n# not a heading\n```\n"
            "### Measuring a run's noise: `ddfsim calibrate`\n## Zenoh's data queue\n")
    assert heading_anchors(text) == {
        "real-data-utias-mrclam-run-6", "zenohs-data-queue", "zenohs-data-queue-1",
        "measuring-a-runs-noise-ddfsim-calibrate"}


def tracked_text_files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
    files = [ROOT / p for p in out.stdout.decode().split("\0") if p]
    return [f for f in files if f.is_file() and f.suffix not in (".png", ".rrd")]


def test_narration_pattern_on_known_phrases():
    # Built from parts, so that this file holds no narration itself.
    assert NARRATION.search("measured in Session " + "22")
    assert NARRATION.search("the default since commit " + "7efd93c")
    assert not NARRATION.search("a session of the zenoh client; commit the transaction")


@pytest.mark.skipif(not (ROOT / ".git").exists(), reason="not a git checkout")
def test_no_file_narrates_development_history():
    hits = []
    for path in tracked_text_files():
        try:
            text = path.read_text()
        except UnicodeDecodeError:
            continue
        for i, line in enumerate(text.splitlines(), 1):
            if NARRATION.search(line):
                hits.append(f"{path.relative_to(ROOT)}:{i}: {line.strip()[:100]}")
    assert not hits, "history narration (git log is the record):\n" + "\n".join(hits)


def test_readme_paths_exist():
    # Every repository file the README names in backticks (the "where is" table, configs).
    text = README.read_text()
    named = set(re.findall(r"`((?:world_server|robot_agent|common|ddfsim|tests|bench|docs|"
                           r"launch_configs)/[\w./-]+\.(?:py|md|yaml))`", text))
    assert len(named) >= 20
    missing = sorted(p for p in named if not (ROOT / p).exists())
    assert not missing, f"README names files that do not exist: {missing}"
