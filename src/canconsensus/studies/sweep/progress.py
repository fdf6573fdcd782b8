"""The progress line of a sweep on stderr."""

from __future__ import annotations

import time
from typing import TextIO


class Progress:
    """One line on stderr: points done / total, elapsed, time left."""

    def __init__(self, stream: TextIO | None, total: int, skipped: int) -> None:
        self.stream = stream
        self.total = total
        self.skipped = skipped
        self.ran = 0
        self.failed = 0
        self.started = time.monotonic()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, *, failed: bool = False) -> None:
        if failed:
            self.failed += 1
        else:
            self.ran += 1
        self.show()

    def show(self) -> None:
        if self.stream is None:
            return
        done = self.skipped + self.ran + self.failed
        elapsed = time.monotonic() - self.started
        left = self.total - done
        if self.ran + self.failed and left:
            eta = f"~{_clock(elapsed / (self.ran + self.failed) * left)} left"
        elif left:
            eta = "estimating time left"
        else:
            eta = "done"
        extra = f", {self.skipped} resumed" if self.skipped else ""
        extra += f", {self.failed} failed" if self.failed else ""
        line = f"sweep: {done}/{self.total} points{extra}, {_clock(elapsed)} elapsed, {eta}"
        if self.tty:
            self.stream.write("\r" + line.ljust(78) + ("\n" if not left else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        unfinished = self.skipped + self.ran + self.failed < self.total
        if self.tty and self.stream is not None and unfinished:
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    seconds = max(0, round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"
