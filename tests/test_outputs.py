"""Outputs written whole or not at all (common/atomic.py): a full disk is exit code 5 naming
the file, and never leaves a truncated summary or a temporary file behind."""

from __future__ import annotations

import errno
import os

import pytest

from common import atomic
from common.atomic import OutputError, write_atomic
from ddfsim import cli


def _full_for(monkeypatch, name: str) -> None:
    """Make the fsync of any temporary file of ``name`` fail as a full disk would."""
    real = os.fsync

    def fsync(fd):
        if os.readlink(f"/proc/self/fd/{fd}").rsplit("/", 1)[-1].startswith(f".{name}."):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return real(fd)

    monkeypatch.setattr(atomic.os, "fsync", fsync)


def test_write_atomic_replaces_whole_or_keeps_the_old(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    write_atomic(path, "old")
    write_atomic(path, "new")
    assert path.read_text() == "new"
    _full_for(monkeypatch, "summary.json")
    with pytest.raises(OutputError, match=rf"{path}: cannot write: No space left on device"):
        write_atomic(path, "x" * 10_000)
    assert path.read_text() == "new"  # not truncated, not replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["summary.json"]


def test_a_run_whose_summary_cannot_be_written_exits_5_naming_it(tmp_path, monkeypatch,
                                                                    capsys):
    _full_for(monkeypatch, "summary.json")
    out = tmp_path / "run"
    code = cli.main(["run", "--mode", "memory", "--quiet", "--steps", "3", "--set",
                     "robots.count=2", "--set", "world.landmarks=10", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == cli.EXIT_OUTPUT == 5
    assert f"output error: {out / 'summary.json'}: cannot write: No space left" in err, err
    assert not (out / "summary.json").exists()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]
    # What was written whole stays: the metrics of the 3 steps and the final estimates
    # (written before the summary, which marks a complete run).
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 3 * 2
    assert (out / "final_estimates.json").exists()


def test_a_path_that_cannot_hold_a_file_names_it(tmp_path):
    """A parent that is a file (as a read-only or vanished folder would): OutputError naming
    the file, nothing left behind."""
    (tmp_path / "afile").write_text("")
    with pytest.raises(OutputError, match=rf"{tmp_path / 'afile' / 'x.json'}: cannot write"):
        write_atomic(tmp_path / "afile" / "x.json", "{}")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_metrics_that_cannot_be_written_are_an_output_error_naming_the_file(tmp_path,
                                                                           monkeypatch):
    """A full disk under metrics.csv (its flush fails) ends the run with OutputError naming
    metrics.csv, not an OSError traceback."""
    from common import config as cfgmod
    from ddfsim.runner import run_memory
    from world_server import recorder as rec

    real_open = open

    class Full:
        def __init__(self, f):
            self._f = f

        def write(self, s):
            return self._f.write(s)

        def flush(self):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def close(self):
            self._f.close()

    def fake_open(path, *a, **kw):
        f = real_open(path, *a, **kw)
        return Full(f) if str(path).endswith("metrics.csv") else f

    monkeypatch.setattr(rec, "open", fake_open, raising=False)
    cfg = cfgmod.load(None, {"run.steps": 3, "robots.count": 2, "world.landmarks": 10})
    with pytest.raises(OutputError, match=r"metrics\.csv: cannot write: No space left"):
        run_memory(cfg, tmp_path / "run")


def _fsize_limit(limit: int):
    def setup() -> None:
        import resource
        import signal

        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past it fails (EFBIG)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
    return setup


def test_a_recording_cut_short_by_a_full_disk_is_exit_code_5_naming_it(tmp_path):
    """A file-size limit of 400 kB (every other output is smaller; recording.rrd is not):
    the Rerun SDK's background writer fails silently, the file ends without its footer, and
    the run checks it back (``rerun rrd verify``) and exits 5 naming recording.rrd; without
    the limit the same run exits 0 with a recording that verifies."""
    import subprocess
    import sys

    from common.viz import verify_recording

    args = [sys.executable, "-m", "ddfsim", "run", "--mode", "memory", "--quiet", "--steps",
            "40"]
    res = subprocess.run([*args, "--out", str(tmp_path / "full")], capture_output=True,
                         text=True, preexec_fn=_fsize_limit(400_000), timeout=300)
    assert res.returncode == 5, res.stdout + res.stderr
    assert "recording.rrd: incomplete recording (disk full?)" in res.stderr, res.stderr
    assert verify_recording(tmp_path / "full" / "recording.rrd") is not None
    ok = subprocess.run([*args, "--out", str(tmp_path / "ok")], capture_output=True,
                        text=True, timeout=300)
    assert ok.returncode == 0, ok.stderr
    assert verify_recording(tmp_path / "ok" / "recording.rrd") is None
