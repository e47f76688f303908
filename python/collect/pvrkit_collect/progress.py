"""The progress bar over episodes and the run's one-line summary, on stderr.

On a terminal the bar redraws in place; in a log (CI, a pipe) it prints one
line per finished episode instead, so the log shows what was recorded.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

BAR_WIDTH = 24


def human_bytes(size: float) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    raise AssertionError("unreachable")


@dataclass
class RunTotals:
    """What this run recorded (skipped episodes are counted apart)."""

    episodes: int = 0
    successes: int = 0
    frames: int = 0
    bytes: int = 0
    skipped: int = 0
    started: float = field(default_factory=time.perf_counter)

    def add(self, success: bool, frames: int, size: int) -> None:
        self.episodes += 1
        self.successes += success
        self.frames += frames
        self.bytes += size

    def elapsed(self) -> float:
        return time.perf_counter() - self.started

    def frames_per_second(self) -> float:
        elapsed = self.elapsed()
        return self.frames / elapsed if elapsed > 0 else 0.0

    def summary(self, archive_bytes: int) -> str:
        """The one line printed at the end of a run."""
        skipped = f" ({self.skipped} already complete, skipped)" if self.skipped else ""
        return (
            f"recorded {self.episodes} episodes{skipped}, {self.successes} successes, "
            f"{self.frames} frames in {self.elapsed():.1f} s = {self.frames_per_second():.1f} frames/s, "
            f"{self.bytes} bytes on disk ({human_bytes(self.bytes)}; archive {human_bytes(archive_bytes)})"
        )


class ProgressBar:
    def __init__(self, totals: RunTotals, total: int, stream: TextIO = sys.stderr):
        self._totals = totals
        self._total = total
        self._stream = stream
        self._interactive = stream.isatty()
        if self._interactive:
            self._draw("")

    def grow(self, total: int) -> None:
        """Raises the expected number of episodes (a failed expert calls for another seed)."""
        self._total = max(self._total, total)

    def update(self, label: str) -> None:
        self._draw(label)

    def close(self) -> None:
        if self._interactive:
            self._stream.write("\n")
            self._stream.flush()

    def _draw(self, label: str) -> None:
        done, total = self._totals.episodes, max(self._total, self._totals.episodes)
        filled = BAR_WIDTH * done // total if total else BAR_WIDTH
        bar = "#" * filled + "." * (BAR_WIDTH - filled)
        line = (
            f"[{bar}] {done}/{total} episodes, {self._totals.frames} frames, "
            f"{self._totals.frames_per_second():.1f} frames/s"
        )
        if label:
            line += f"  {label}"
        if self._interactive:
            self._stream.write("\r\033[K" + line)
        else:
            self._stream.write(line + "\n")
        self._stream.flush()
