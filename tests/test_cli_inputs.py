"""Bad user input on the real command line: each is one stderr line ``ddfsim CMD: ...``
naming the problem (flag, file, key) and exit code 2, before anything starts.

Covers ``--out`` (an existing file, a path under a file, a folder that cannot be written,
a folder holding a previous run without ``--force``), an empty config file, ``--steps``
below 1, ``ddfsim view`` without a display, ``ddfsim plot`` / ``view`` / ``replay`` on
folders that are not what they expect, ``--version``, and the results table that ends
``ddfsim sweep``. The commands run in this process through :func:`ddfsim.cli.main`.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import sys
import tempfile
import tomllib
from pathlib import Path

import pytest

import ddfsim
from common import config as cfgmod
from ddfsim import cmd_view, launcher, outdir
from ddfsim.cli import main

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared/data/mrclam6"
HAVE_DATA = (DATA / "Barcodes.dat").is_file()
needs_data = pytest.mark.skipif(not HAVE_DATA, reason=f"MRCLAM run 6 not found at {DATA}")

# A run of a second or two: 2 robots, few landmarks, few steps.
TINY = ["--set", "robots.count=2", "--set", "world.landmarks=8", "--steps", "6", "--quiet"]


def one_error(capsys, command: str) -> str:
    """The single stderr line of a refused command (asserted to be one line, prefixed)."""
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(err) == 1, err
    assert err[0].startswith(f"ddfsim {command}: "), err[0]
    return err[0]


def run_quiet(argv: list[str]) -> tuple[int, str, str]:
    """``main(argv)`` with stdout / stderr captured (for module-scoped fixtures, where
    capsys is not available)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def no_process(monkeypatch):
    """Fail the test if anything starts an OS process (the launcher's Popen)."""
    def refuse(*args, **kwargs):
        raise AssertionError(f"a process was started: {args[0] if args else kwargs}")

    monkeypatch.setattr(launcher.subprocess, "Popen", refuse)


def _unwritable_dir() -> Path | None:
    """A folder this process cannot create a file in (None if there is none here): /sys
    refuses even root; a chmod 555 folder refuses everyone but root."""
    for cand in (Path("/sys"),):
        if cand.is_dir():
            try:
                fd, p = tempfile.mkstemp(dir=cand)
            except OSError:
                return cand
            os.close(fd)
            os.unlink(p)
    return None


# --- --out --------------------------------------------------------------------------

# Every command with --out, with the rest of a valid command line.
OUT_COMMANDS = {
    "run memory": ["run", "--mode", "memory", *TINY],
    "run pool": ["run", "--mode", "pool", *TINY],
    "run processes": ["run", "--mode", "processes", *TINY],
    "world": ["world", "default.yaml", "--run-id", "r1", "--steps", "6",
              "--connect", "tcp/127.0.0.1:9"],
    "scenario": ["scenario", "default.yaml"],
    "sweep": ["sweep", "default.yaml", "--vary", "neighborhood.k=2,3", *TINY],
    "replay memory": ["replay", "mrclam", str(DATA), "--steps", "5", "--quiet"],
    "replay pool": ["replay", "mrclam", str(DATA), "--steps", "5", "--quiet", "--mode",
                    "pool"],
}


def _out_case(tmp_path: Path, case: str) -> tuple[Path, str]:
    """(the --out path, a fragment its error must hold) of a bad --out ``case``."""
    file = tmp_path / "a_file"
    file.write_text("not a folder\n")
    if case == "file":
        return file, "is an existing file, not a folder"
    if case == "under_file":
        return file / "run", f"{file} is a file, not a folder"
    if case == "unwritable":
        bad = _unwritable_dir()
        if bad is None:
            pytest.skip("no folder here that this user cannot write")
        return bad / "ddfsim_run", f"cannot write in {bad}"
    if case == "read_only":
        if os.geteuid() == 0:
            pytest.skip("root writes into a read-only folder (the /sys case covers it)")
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro / "run", f"cannot write in {ro}"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["file", "under_file", "unwritable", "read_only"])
@pytest.mark.parametrize("name", list(OUT_COMMANDS))
def test_bad_out_is_one_line_before_anything_starts(tmp_path, capsys, no_process, name,
                                                    case):
    if name.startswith("replay") and not HAVE_DATA:
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    out, why = _out_case(tmp_path, case)
    before = sorted(p.name for p in tmp_path.iterdir())
    argv = [*OUT_COMMANDS[name], "--out", str(out)]
    assert main(argv) == 2
    line = one_error(capsys, argv[0])
    assert f"--out {out}: " in line and why in line, line
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing written


@pytest.mark.parametrize("case", ["file", "under_file", "unwritable"])
def test_plot_out_that_cannot_be_written(previous_run, tmp_path, capsys, case):
    out, why = _out_case(tmp_path, case)
    assert main(["plot", str(previous_run), "--out", str(out)]) == 2
    line = one_error(capsys, "plot")
    assert f"--out {out}: " in line and why in line
    assert not list(previous_run.glob("*.png"))


def test_launcher_checks_its_folder_before_any_process(tmp_path, no_process):
    """The launcher itself (also used as a library) refuses a bad or used folder when it is
    made; with force it passes --force on to the world."""
    cfg = cfgmod.load(None)
    (tmp_path / "f").write_text("x")
    with pytest.raises(ValueError, match="is a file, not a folder"):
        launcher.Launcher(cfg=cfg, mode="pool", out=tmp_path / "f" / "run", run_id="r1")
    used = tmp_path / "used"
    used.mkdir()
    (used / "summary.json").write_text("{}")
    with pytest.raises(ValueError, match="pass --force"):
        launcher.Launcher(cfg=cfg, mode="pool", out=used, run_id="r1")
    la = launcher.Launcher(cfg=cfg, mode="pool", out=used, run_id="r1", force=True)
    la.endpoint = "tcp/127.0.0.1:1"
    assert "--force" in la.world_command()
    fresh = launcher.Launcher(cfg=cfg, mode="pool", out=tmp_path / "new", run_id="r1")
    fresh.endpoint = "tcp/127.0.0.1:1"
    assert "--force" not in fresh.world_command()
    assert not (tmp_path / "new").exists()


def test_check_writable_probe_leaves_nothing(tmp_path):
    outdir.check_writable(tmp_path / "a" / "b")
    outdir.check_writable(tmp_path)
    assert list(tmp_path.iterdir()) == []  # the probe file is gone, no folder was made


# --- a previous run in --out ---------------------------------------------------------


@pytest.fixture(scope="module")
def previous_run(tmp_path_factory):
    """A finished memory-mode run folder and its summary."""
    out = tmp_path_factory.mktemp("prev") / "run"
    code, _, err = run_quiet(["run", "--mode", "memory", *TINY, "--out", str(out)])
    assert code == 0, err
    return out


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir()) if p.is_file()}


@pytest.mark.parametrize("argv", [
    ["run", "--mode", "memory", *TINY],
    ["run", "--mode", "pool", *TINY],
    ["world", "default.yaml", "--run-id", "r1", "--steps", "6", "--connect",
     "tcp/127.0.0.1:9"],
    ["replay", "mrclam", str(DATA), "--steps", "5", "--quiet"],
], ids=["run_memory", "run_pool", "world", "replay"])
def test_a_previous_run_is_refused_without_force(previous_run, capsys, no_process, argv):
    if argv[0] == "replay" and not HAVE_DATA:
        pytest.skip(f"MRCLAM run 6 not found at {DATA}")
    before = _snapshot(previous_run)
    assert main([*argv, "--out", str(previous_run)]) == 2
    line = one_error(capsys, argv[0])
    assert f"--out {previous_run}: holds a previous run (" in line and "--force" in line
    assert "summary.json" in line
    assert _snapshot(previous_run) == before  # untouched


def test_only_run_files_count_as_a_previous_run(tmp_path, capsys):
    """An existing folder with other files is used as it is (no --force needed)."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me\n")
    assert main(["run", "--mode", "memory", *TINY, "--out", str(out)]) == 0
    assert "--force" not in capsys.readouterr().out
    assert (out / "notes.txt").read_text() == "keep me\n"
    assert (out / "summary.json").is_file()


def test_force_overwrites_and_says_so_once(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    assert main(["run", "--mode", "memory", *TINY, "--out", str(out)]) == 0
    first = json.loads((out / "summary.json").read_text())
    capsys.readouterr()
    assert main(["run", "--mode", "memory", *TINY, "--seed", "1", "--out", str(out),
                 "--force"]) == 0
    stdout = capsys.readouterr().out
    said = [line for line in stdout.splitlines() if "overwriting" in line]
    assert said == [f"ddfsim run: --force: overwriting the previous run in {out}"]
    second = json.loads((out / "summary.json").read_text())
    assert (first["seed"], second["seed"]) == (0, 1)
    assert first["run_id"] != second["run_id"]
    assert cfgmod.load(out / "config.yaml").run.seed == 1
    # A forced run that dies leaves none of the previous run's files behind it.
    import ddfsim.runner

    def die(*args, **kwargs):
        raise RuntimeError("stopped")

    monkeypatch.setattr(ddfsim.runner, "run_memory", die)
    with pytest.raises(RuntimeError, match="stopped"):
        main(["run", "--mode", "memory", *TINY, "--out", str(out), "--force"])
    left = {p.name for p in out.iterdir()}
    assert not left & {"summary.json", "metrics.csv", "final_estimates.json", "config.yaml"}


@needs_data
def test_replay_force_overwrites(tmp_path, capsys):
    out = tmp_path / "rp"
    argv = ["replay", "mrclam", str(DATA), "--steps", "4", "--quiet", "--out", str(out)]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(argv) == 2
    one_error(capsys, "replay")
    assert main([*argv, "--force"]) == 0
    assert "ddfsim replay: --force: overwriting the previous run in" in capsys.readouterr().out


# --- config files and --steps --------------------------------------------------------


@pytest.mark.parametrize("text", ["", "\n\n", "# only a comment\n# and another\n"],
                         ids=["empty", "blank", "comments"])
@pytest.mark.parametrize("command", ["scenario", "run"])
def test_empty_config_is_refused(tmp_path, capsys, text, command):
    path = tmp_path / "empty.yaml"
    path.write_text(text)
    with pytest.raises(cfgmod.ConfigError, match="empty config"):
        cfgmod.load(path)
    argv = [command, str(path), "--out", str(tmp_path / "o")]
    if command == "run":
        argv += ["--mode", "memory", "--quiet"]
    assert main(argv) == 2
    line = one_error(capsys, command)
    assert line == f"ddfsim {command}: config error: {path}: empty config (no sections, " \
        "only comments or nothing)"
    assert not (tmp_path / "o").exists()


def test_base_only_config_is_fine_and_an_empty_base_is_not(tmp_path):
    only_base = tmp_path / "mine.yaml"
    only_base.write_text(f"# the shipped defaults\nbase: {cfgmod.DEFAULT_CONFIG}\n")
    assert cfgmod.load(only_base) == cfgmod.load(None)
    (tmp_path / "blank.yaml").write_text("# nothing\n")
    only_base.write_text("base: blank.yaml\n")
    with pytest.raises(cfgmod.ConfigError) as info:
        cfgmod.load(only_base)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(str(only_base)) and "blank.yaml" in msg
    assert "empty config" in msg


STEPS_COMMANDS = {
    "run": ["run", "--mode", "memory", "--quiet"],
    "world": ["world", "default.yaml", "--run-id", "r1", "--connect", "tcp/127.0.0.1:9"],
    "sweep": ["sweep", "default.yaml", "--vary", "neighborhood.k=2,3"],
    "replay": ["replay", "mrclam", str(DATA)],
}


@pytest.mark.parametrize("steps", ["0", "-3"])
@pytest.mark.parametrize("name", list(STEPS_COMMANDS))
def test_steps_below_one_is_refused(tmp_path, capsys, no_process, name, steps):
    out = tmp_path / "o"
    assert main([*STEPS_COMMANDS[name], "--steps", steps, "--out", str(out)]) == 2
    line = one_error(capsys, name)
    assert f"--steps: must be >= 1 to run, got {steps}" in line, line
    assert not out.exists()


def test_zero_steps_in_the_config_file_is_refused(tmp_path, capsys):
    path = tmp_path / "zero.yaml"
    path.write_text(f"base: {cfgmod.DEFAULT_CONFIG}\nrun: {{steps: 0}}\n")
    assert main(["run", str(path), "--mode", "memory", "--out", str(tmp_path / "o")]) == 2
    line = one_error(capsys, "run")
    assert line == (f"ddfsim run: config error: {path}: run.steps: must be >= 1 to run, "
                    "got 0")
    # --steps overriding it to a positive count runs.
    assert main(["run", str(path), "--mode", "memory", *TINY, "--out",
                 str(tmp_path / "o")]) == 0


def test_sweep_varying_steps_to_zero_is_refused(tmp_path, capsys):
    assert main(["sweep", "default.yaml", "--vary", "run.steps=5,0", "--out",
                 str(tmp_path / "o")]) == 2
    assert "--vary run.steps=0: must be >= 1 to run" in one_error(capsys, "sweep")
    assert not (tmp_path / "o").exists()


# --- ddfsim view ---------------------------------------------------------------------


@pytest.fixture
def recording(tmp_path):
    (tmp_path / "recording.rrd").write_bytes(b"")
    return tmp_path


@pytest.fixture
def calls(monkeypatch):
    """The viewer commands ``ddfsim view`` would have started (none is)."""
    seen: list[list[str]] = []
    monkeypatch.setattr(cmd_view.subprocess, "call", lambda cmd: seen.append(cmd) or 0)
    return seen


def test_has_display():
    assert not cmd_view.has_display({}, "linux")
    assert cmd_view.has_display({"DISPLAY": ":0"}, "linux")
    assert cmd_view.has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert not cmd_view.has_display({"DISPLAY": ""}, "linux")
    assert cmd_view.has_display({}, "darwin") and cmd_view.has_display({}, "win32")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the X11 / Wayland check")
def test_view_without_display_suggests_web(recording, capsys, monkeypatch, calls):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(recording)]) == 2
    line = one_error(capsys, "view")
    assert "no display" in line and f"ddfsim view {recording} --web" in line
    assert calls == []
    # --print still prints the command; --web starts the web viewer.
    assert main(["view", str(recording), "--print"]) == 0
    assert f"-m rerun {recording / 'recording.rrd'}" in capsys.readouterr().out
    assert main(["view", str(recording), "--web"]) == 0
    assert calls == [[sys.executable, "-m", "rerun", str(recording / "recording.rrd"),
                      "--web-viewer"]]


def test_view_with_display_opens_the_window(recording, monkeypatch, calls):
    monkeypatch.setenv("DISPLAY", ":0")
    assert main(["view", str(recording)]) == 0
    assert calls == [[sys.executable, "-m", "rerun", str(recording / "recording.rrd")]]


def test_view_help_documents_web(capsys):
    with pytest.raises(SystemExit) as info:
        main(["view", "--help"])
    assert info.value.code == 0
    text = " ".join(capsys.readouterr().out.split())
    assert "--web" in text and "without a display" in text and "browser" in text


@pytest.mark.parametrize("case", ["missing", "no_recording"])
def test_view_bad_folder_is_exit_2(tmp_path, capsys, calls, case):
    target = tmp_path / "nope" if case == "missing" else tmp_path
    assert main(["view", str(target)]) == 2
    line = one_error(capsys, "view")
    assert str(target) in line
    assert ("no such run folder" if case == "missing" else "no recording at") in line
    assert calls == []


# --- ddfsim plot ---------------------------------------------------------------------


def _plot_case(tmp_path: Path, case: str) -> tuple[Path, str]:
    d = tmp_path / "d"
    if case == "missing":
        return d, f"{d}: no such folder or file"
    d.mkdir()
    if case == "no_table":
        return d, f"{d}: no metrics.csv"
    table = d / "metrics.csv"
    if case == "binary":
        table.write_bytes(b"\x00\xff\xfe\x81 not text")
        return d, f"{table}: not a text file"
    if case == "empty":
        table.write_text("")
        return d, f"{table}: empty file"
    if case == "not_metrics":
        table.write_text("a,b\n1,2\n")
        return d, f"{table}: no 'step' column"
    if case == "missing_column":
        table.write_text("step,robot\n0,0\n")
        return d, f"{d}: no 'neighborhood_time_s' column"
    raise AssertionError(case)


@pytest.mark.parametrize("case", ["missing", "no_table", "binary", "empty", "not_metrics",
                                  "missing_column"])
def test_plot_bad_input_is_exit_2(tmp_path, capsys, case):
    src, why = _plot_case(tmp_path, case)
    assert main(["plot", str(src)]) == 2
    line = one_error(capsys, "plot")
    assert why in line, line
    assert not list(tmp_path.rglob("*.png"))


def test_plot_bad_where_is_exit_2(previous_run, capsys):
    assert main(["plot", str(previous_run), "--where", "nokey"]) == 2
    assert "--where nokey: expected section.key=value" in one_error(capsys, "plot")
    assert main(["plot", str(previous_run), "--where", "no.such=1"]) == 2
    assert "--where no.such: no such column" in one_error(capsys, "plot")


# --- ddfsim replay on a folder that is not a dataset ---------------------------------


@pytest.mark.parametrize("case", ["missing", "empty_folder", "a_file"])
def test_replay_not_a_dataset_is_exit_2(tmp_path, capsys, case):
    path = tmp_path / case
    if case == "empty_folder":
        path.mkdir()
    elif case == "a_file":
        path.write_text("x\n")
    out = tmp_path / "o"
    assert main(["replay", "mrclam", str(path), "--out", str(out)]) == 2
    line = one_error(capsys, "replay")
    assert f"dataset error: {path}: " in line and "MRCLAM" in line, line
    assert not out.exists()


# --- --version -----------------------------------------------------------------------


def test_version(capsys):
    from importlib import metadata

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    version = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert capsys.readouterr().out == f"ddfsim {version}\n"
    assert metadata.version("ddfsim") == ddfsim.__version__ == version


# --- ddfsim sweep's results table ----------------------------------------------------


# The tests of the shared sweep below are one xdist group: one worker makes it once.
on_tiny_sweep = pytest.mark.xdist_group("tiny_sweep")


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory):
    """``ddfsim sweep`` over 2 landmark counts x 1 seed, a few steps: (folder, stdout)."""
    out = tmp_path_factory.mktemp("sweep") / "sw"
    code, stdout, err = run_quiet([
        "sweep", "default.yaml", "--vary", "world.landmarks=8,14", "--set", "robots.count=2",
        "--steps", "8", "--jobs", "2", "--quiet", "--no-figures", "--out", str(out)])
    assert code == 0, err
    return out, stdout


@on_tiny_sweep
def test_sweep_ends_with_a_results_table(tiny_sweep):
    out, stdout = tiny_sweep
    lines = stdout.rstrip("\n").splitlines()
    header, rows = lines[-3].split(), [line.split() for line in lines[-2:]]
    assert " ".join(header) == ("world.landmarks seeds RMSE local m RMSE neighborhood m RMSE "
                                "centralized m bytes delivered wall s/run")
    assert lines[-4].startswith("ddfsim sweep: results")
    report = json.loads((out / "sweep.json").read_text())
    assert [r["cells"] for r in report["points"]] == [{"world.landmarks": "8"},
                                                      {"world.landmarks": "14"}]
    for row, landmarks in zip(rows, ("8", "14"), strict=True):
        run = next(r for r in report["runs"] if r["cells"]["world.landmarks"] == landmarks)
        s = json.loads((out / "runs" / run["name"] / "summary.json").read_text())
        rm = s["landmark_rmse_m"]
        assert row == [landmarks, "1", f"{rm['local']:.3f}", f"{rm['neighborhood']:.3f}",
                       f"{rm['centralized']:.3f}", f"{s['bytes_delivered']:,}",
                       f"{run['wall_s']:.1f}"]
        assert s["bytes_delivered"] > 0 and s["steps"] == 8
    # The two points are different worlds: their rows differ.
    assert rows[0][2:5] != rows[1][2:5] or rows[0][5] != rows[1][5]


def test_point_rows_average_over_seeds():
    from ddfsim.sweep import format_points, point_rows

    def run(k, seed, local, nb, central, nbytes, wall, status="ok"):
        r = {"cells": {"neighborhood.k": k, "exploration.radius": "none"}, "seed": seed,
             "status": status, "wall_s": wall}
        if status == "ok":
            r["summary"] = {"landmark_rmse_m": {"local": local, "neighborhood": nb,
                                                "centralized": central},
                            "bytes_delivered": nbytes}
        return r

    report = {"vary": {"neighborhood.k": [2, 4]}, "runs": [
        run("2", 0, 0.1, 0.2, 0.3, 100, 1.0), run("2", 1, 0.3, 0.4, None, 300, 3.0),
        run("4", 0, 0.5, 0.6, 0.7, 1000, 2.0), run("4", 1, 9, 9, 9, 9, 9.0, "failed")]}
    rows = point_rows(report)
    assert rows[0] == {"cells": {"neighborhood.k": "2"}, "seeds": 2, "failed": 0,
                       "rmse_local_m": pytest.approx(0.2),
                       "rmse_neighborhood_m": pytest.approx(0.3),
                       "rmse_centralized_m": pytest.approx(0.3),  # the one seed with a value
                       "bytes_delivered": 200.0, "wall_s": 2.0}
    assert rows[1]["seeds"] == 1 and rows[1]["failed"] == 1 and rows[1]["wall_s"] == 2.0
    assert rows[1]["rmse_local_m"] == 0.5  # the failed run is not averaged in
    text = format_points(rows).splitlines()
    assert text[1].split() == ["2", "2", "0.200", "0.300", "0.300", "200", "2.0"]
    assert text[2].split() == ["4", "1", "(1", "failed)", "0.500", "0.600", "0.700", "1,000",
                               "2.0"]


@on_tiny_sweep
def test_sweep_into_a_previous_sweep_needs_force(tiny_sweep, capsys):
    out, _ = tiny_sweep
    before = (out / "sweep.json").read_bytes()
    argv = ["sweep", "default.yaml", "--vary", "world.landmarks=8,14", "--set",
            "robots.count=2", "--steps", "8", "--jobs", "2", "--quiet", "--no-figures",
            "--out", str(out)]
    assert main(argv) == 2
    line = one_error(capsys, "sweep")
    assert f"--out {out}: holds a previous sweep (sweep.json, metrics.csv, runs)" in line
    assert "--force" in line
    assert (out / "sweep.json").read_bytes() == before
    assert main([*argv, "--force"]) == 0
    stdout = capsys.readouterr().out
    assert f"ddfsim sweep: --force: overwriting the previous sweep in {out}" in stdout
    assert json.loads((out / "sweep.json").read_text())["failed"] == []
