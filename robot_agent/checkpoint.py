"""An agent's checkpoint: the journal of the inputs it stepped, to rebuild it after a crash.

An agent is a deterministic function of its StepInputs (no wall clock, no global RNG), so
the inputs it stepped, replayed through a fresh :class:`robot_agent.agent.Agent`, rebuild
its state exactly: its local SAM, condensed map, cache and neighborhood. The journal is
appended after each step and before the step's answer is published, so it always holds
every step the world has taken from this robot (and maybe one more, which a resume drops).
Written through to the OS each step (a killed process loses nothing) and fsynced every
``every`` steps (a machine crash loses at most that many).

File ``robot_{id}.journal``: the magic line, a length-prefixed msgpack header (run id,
robot, digest of the agent's config), then each input's encoded bytes, length-prefixed
(4 bytes, big endian). Read as hostile: a foreign run, robot or config is refused with one
line; an entry longer than the message cap or a torn tail (the process died mid-write)
ends the readable journal there. Pure: file IO only, no transport.
"""

from __future__ import annotations

import hashlib
import os
import struct
from collections.abc import Iterator
from pathlib import Path

import msgspec

MAGIC = b"DDFSIM-JOURNAL-1\n"
_LEN = struct.Struct(">I")
MAX_HEADER_BYTES = 4096


class JournalError(ValueError):
    """A journal that cannot be this robot's: names the file and what differs."""


def config_digest(config_yaml: str) -> str:
    """The digest of an agent config (as YAML) a journal is bound to."""
    return hashlib.blake2b(config_yaml.encode(), digest_size=16).hexdigest()


def journal_path(folder: str | os.PathLike, robot: int) -> Path:
    return Path(folder) / f"robot_{int(robot)}.journal"


def _header(run: str, robot: int, config: str) -> bytes:
    body = msgspec.msgpack.encode({"run": run, "robot": int(robot), "config": config})
    return MAGIC + _LEN.pack(len(body)) + body


class Journal:
    """The journal of one robot, open for appending.

    ``Journal.create`` starts an empty one (a run from step 0); ``Journal.reopen`` keeps
    the first ``keep_bytes`` of an existing one (up to the step a resume continues from)
    and appends after them.
    """

    def __init__(self, path: Path, handle, every: int) -> None:
        self.path, self._f, self.every = path, handle, max(1, int(every))
        self._since_sync = 0

    @classmethod
    def create(cls, folder, robot: int, run: str, config: str, every: int) -> Journal:
        Path(folder).mkdir(parents=True, exist_ok=True, mode=0o700)
        path = journal_path(folder, robot)
        f = open(path, "wb")  # noqa: SIM115 - held open for the run, closed by close()
        f.write(_header(run, robot, config))
        f.flush()
        return cls(path, f, every)

    @classmethod
    def reopen(cls, path: Path, keep_bytes: int, every: int) -> Journal:
        f = open(path, "r+b")  # noqa: SIM115 - held open for the run, closed by close()
        f.truncate(keep_bytes)
        f.seek(keep_bytes)
        return cls(path, f, every)

    def append(self, payload: bytes) -> None:
        self._f.write(_LEN.pack(len(payload)))
        self._f.write(payload)
        self._f.flush()  # to the OS: a killed process keeps it
        self._since_sync += 1
        if self._since_sync >= self.every:
            os.fsync(self._f.fileno())
            self._since_sync = 0

    def close(self) -> None:
        if not self._f.closed:
            self._f.flush()
            os.fsync(self._f.fileno())
            self._f.close()


def read(path: Path, run: str, robot: int, config: str,
         max_entry_bytes: int) -> Iterator[tuple[bytes, int]]:
    """Each entry's payload and the file offset just after it, in order; stops at a torn
    or oversized entry. Raises JournalError if the file is not this robot's journal (and
    OSError if it cannot be read)."""
    with open(path, "rb") as f:
        if f.read(len(MAGIC)) != MAGIC:
            raise JournalError(f"{path}: not a ddfsim journal")
        raw = f.read(_LEN.size)
        n = _LEN.unpack(raw)[0] if len(raw) == _LEN.size else MAX_HEADER_BYTES + 1
        if n > MAX_HEADER_BYTES:
            raise JournalError(f"{path}: journal header unreadable")
        try:
            head = msgspec.msgpack.decode(f.read(n))
        except msgspec.DecodeError:
            head = None
        want = {"run": run, "robot": int(robot), "config": config}
        if not isinstance(head, dict) or head != want:
            got = head if isinstance(head, dict) else "an unreadable header"
            raise JournalError(f"{path}: the journal of {got}, not of {want}")
        while True:
            raw = f.read(_LEN.size)
            if len(raw) < _LEN.size:
                return
            n = _LEN.unpack(raw)[0]
            if n > max_entry_bytes:
                return
            payload = f.read(n)
            if len(payload) < n:
                return
            yield payload, f.tell()
