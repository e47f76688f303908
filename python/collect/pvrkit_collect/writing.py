"""How the Python writers put their files in place — a temporary name,
synced, renamed, the directory synced; a log line appended and synced — and
the crash tests' fault injection into them (docs/RELIABILITY.md), the twin of
src/atomic.rs's `PVRKIT_FAULT_KILL_AT_WRITE`.

With `PVRKIT_FAULT_PY_KILL_AT_WRITE=K` or `K:PHASE` set, the K-th write (counted
from 1) of each Python process that writes — the recorder's episode files
(episode_file.py, in its workers), the evaluation log's lines and the rollouts'
episode files (evaluate.py), the figures (figures.py), the rerun recording
(inspect_rrd.py) — kills the command in PHASE:

- `during-write`: part of the bytes written under the temporary name (an
  episode's records up to its last step, without outcome, summary and footer;
  half a PNG; the rerun recording's logged data before it is synced), or, for a
  log line, half the line in the log itself;
- `before-rename` (the default): the temporary file complete and synced, not
  yet renamed; for a log line, the line complete, not yet synced;
- `after-rename`: the file under its final name (a log line synced), before
  the writer goes on.

Writes are counted per process: workers each count their own, so with N
processes writing T files in all, some process reaches its write
ceil(T / N) whatever the order jobs fall in. The kill is SIGKILL to the whole
process group (the crash tests start each command as a group leader): the
pvrkit that started Python and every worker die at that moment, as in a crash
of the machine, rather than one worker whose death the pool would report.
While the variable is set, every write is traced on stderr
(`fault injection: python write K (pid P): PATH`).
"""

from __future__ import annotations

import os
import signal
import sys
from functools import lru_cache
from pathlib import Path

from .errors import UsageError

KILL_AT_WRITE_ENV = "PVRKIT_FAULT_PY_KILL_AT_WRITE"
PHASES = ("during-write", "before-rename", "after-rename")

_writes = 0


@lru_cache(maxsize=1)
def _kill_point() -> tuple[int, str] | None:
    value = os.environ.get(KILL_AT_WRITE_ENV)
    if value is None:
        return None
    count, _, phase = value.partition(":")
    phase = phase or "before-rename"
    if not count.isdigit() or int(count) < 1:
        raise UsageError(f"{KILL_AT_WRITE_ENV}={value}: the write's number must be 1 or more")
    if phase not in PHASES:
        raise UsageError(f"{KILL_AT_WRITE_ENV}={value}: the phase must be {', '.join(PHASES)}")
    return int(count), phase


class Write:
    """One write of a file (or of a log line) to `path`, numbered under fault
    injection; the writer calls `reached(phase)` at each of the three phases."""

    def __init__(self, path: Path):
        global _writes
        self.number: int | None = None
        if _kill_point() is None:
            return
        _writes += 1
        self.number = _writes
        print(f"fault injection: python write {self.number} (pid {os.getpid()}): {path}", file=sys.stderr, flush=True)

    @property
    def injecting(self) -> bool:
        """Whether this write is counted (then writers split their bytes for `during-write`)."""
        return self.number is not None

    def reached(self, phase: str) -> None:
        """Kills the command if this is the write and `phase` the phase to die at."""
        if self.number is not None and (self.number, phase) == _kill_point():
            os.killpg(os.getpgrp(), signal.SIGKILL)


def split_point(write: Write, size: int) -> int:
    """Where a writer breaks its bytes for the `during-write` phase: the middle
    under injection, else 0 (one write, as without it)."""
    return size // 2 if write.injecting else 0


def write_then_rename(path: Path, partial: Path, data: bytes) -> None:
    """Writes `data` to `partial`, syncs it and renames it to `path` (then
    syncs the directory): the file is under its name whole or not at all."""
    write = Write(path)
    half = split_point(write, len(data))
    with open(partial, "wb") as stream:
        stream.write(data[:half])
        stream.flush()
        write.reached("during-write")
        stream.write(data[half:])
        stream.flush()
        os.fsync(stream.fileno())
    write.reached("before-rename")
    os.replace(partial, path)
    fsync_directory(path.parent)
    write.reached("after-rename")


def append_synced(stream, path: Path, data: bytes) -> None:
    """Appends `data` (one log line) to `stream`, the binary append-mode file
    open at `path`, and syncs it: a crash keeps every line before it whole."""
    write = Write(path)
    half = split_point(write, len(data))
    stream.write(data[:half])
    stream.flush()
    write.reached("during-write")
    stream.write(data[half:])
    stream.flush()
    write.reached("before-rename")
    os.fsync(stream.fileno())
    write.reached("after-rename")


def fsync_file(path: Path) -> None:
    """Syncs a file another library wrote and closed (the rerun recording)."""
    with open(path, "rb") as stream:
        os.fsync(stream.fileno())


def fsync_directory(directory: Path) -> None:
    """Makes a rename in `directory` durable (a no-op where directories cannot be opened)."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
