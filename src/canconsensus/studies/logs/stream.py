"""The frames of one log as a stream, and the report of what was wrong with it."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can

from canconsensus.errors import first_line

# The readers log under the name they had when they were part of studies.replay, so that
# a damage message reads (and filters) as it always did.
LOG = logging.getLogger("canconsensus.studies.replay")


@dataclass
class Damage:
    """What was wrong with a log, and where.

    ``stopped`` is True when reading ended early (truncation, a corrupt
    object); then ``line`` (text formats, 1-based) or ``offset`` (binary
    formats, bytes from the file start) says where. ``bad_lines`` counts
    skipped garbage lines, ``first_bad_line`` names the first of them.
    """

    reason: str
    stopped: bool = False
    line: int | None = None
    offset: int | None = None
    bad_lines: int = 0
    first_bad_line: int | None = None
    frames_before: int = 0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    def note(self) -> str:
        """One short human line, e.g. for the CLI headline."""
        parts = []
        if self.bad_lines:
            plural = "s" if self.bad_lines != 1 else ""
            if self.first_bad_line is not None:
                parts.append(f"{self.bad_lines} garbage line{plural} skipped "
                             f"(first at line {self.first_bad_line})")
            else:
                parts.append(f"{self.bad_lines} unreadable record{plural} skipped")
        if self.stopped:
            where = (
                f"line {self.line}" if self.line is not None
                else f"byte {self.offset}" if self.offset is not None else "end"
            )
            parts.append(f"stopped at {where} after {self.frames_before} frames: {self.reason}")
        elif not self.bad_lines:
            parts.append(self.reason)
        return "; ".join(parts)


class LogStream(Iterator[can.Message]):
    """The frames of one log; :attr:`damage` is filled in as reading goes on.

    Iterate it once (a second iteration yields nothing). After the last
    frame, :attr:`damage` is ``None`` for an intact log.
    """

    def __init__(self, path: Path, fmt: str) -> None:
        self.path = path
        self.format = fmt
        self.frames = 0
        self.damage: Damage | None = None
        self._gen: Iterator[can.Message] = iter(())

    def __iter__(self) -> Iterator[can.Message]:
        return self._gen

    def __next__(self) -> can.Message:
        return next(self._gen)

    # -- used by the readers ------------------------------------------------------------
    def _damage(self) -> Damage:
        if self.damage is None:
            self.damage = Damage(reason="")
        return self.damage

    def bad_line(self, lineno: int, exc: BaseException | str) -> None:
        d = self._damage()
        d.bad_lines += 1
        if d.first_bad_line is None:
            d.first_bad_line = lineno
            why = exc if isinstance(exc, str) else exc_line(exc)
            LOG.info("%s: line %d: skipped garbage line (%s)", self.path, lineno, why)
            if not d.reason:
                d.reason = f"garbage line {lineno}: {why}"

    def stop(
        self, reason: str, *, line: int | None = None, offset: int | None = None
    ) -> None:
        d = self._damage()
        d.stopped = True
        d.reason = reason
        d.line = line
        d.offset = offset
        d.frames_before = self.frames
        LOG.info("%s: damaged log: %s", self.path, d.note())

    def note(self, reason: str) -> None:
        """A damage remark that neither stops reading nor skips a line."""
        d = self._damage()
        if not d.reason:
            d.reason = reason
        d.frames_before = self.frames


def exc_line(exc: BaseException) -> str:
    text = first_line(exc, "")
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
