"""candump ``.log``: a fast path for the usual line, python-can's ``CanutilsLogReader``
for every other; a garbage line is skipped and counted, a cut-off last line dropped."""

from __future__ import annotations

import io
from collections.abc import Iterator
from pathlib import Path

import can

from canconsensus.studies.logs.stream import LogStream
from canconsensus.studies.logs.text import open_text


def _canutils_line(line: str) -> list[can.Message]:
    """python-can's own parse of one candump line (raises on garbage)."""
    return list(can.CanutilsLogReader(io.StringIO(line)))


#: A candump line on the fast path: (timestamp, channel, identifier, data, is_rx).
Record = tuple[float, "str | int", int, bytes, bool]


def candump_records(path: Path, stream: LogStream) -> Iterator[Record | can.Message]:
    """The frames of a candump log: fast-path lines as tuples, all others as python-can parses them.

    A tuple stands for ``can.Message(timestamp, arbitration_id, is_extended_id=False,
    is_rx, dlc=len(data), data, channel)``, exactly what ``CanutilsLogReader``
    makes of that line (tests hold the two equal).
    """
    fromhex = bytes.fromhex
    directions = {"R": True, "T": False, "r": True, "t": False}
    channels: dict[str, str | int] = {}
    with open_text(path) as fh:
        for lineno, line in enumerate(fh, 1):
            if line[-1:] != "\n":
                stream.stop("unterminated last line (cut-off recording); dropped", line=lineno)
                return
            parts = line.split()
            n = len(parts)
            if n == 0:
                continue
            # Fast path: "(ts) channel III#HEXDATA [R|T]", a standard data frame.
            record: Record | None = None
            is_rx = directions.get(parts[3]) if n == 4 else (True if n == 3 else None)
            frame = parts[2] if is_rx is not None else ""
            if (
                is_rx is not None and len(frame) >= 4 and frame[3] == "#"
                and frame[4:5] not in ("#", "R", "r")
            ):
                try:
                    ch = parts[1]
                    channel = channels.get(ch)
                    if channel is None:
                        channel = channels[ch] = int(ch) if ch.isdigit() else ch
                    record = (float(parts[0][1:-1]), channel, int(frame[:3], 16),
                              fromhex(frame[4:]), is_rx)
                except ValueError:
                    record = None
            if record is None:
                # Anything else: python-can decides (and raises on garbage).
                try:
                    msgs = _canutils_line(line)
                except Exception as exc:  # python-can raises many types on a bad line
                    stream.bad_line(lineno, exc)
                    continue
                for msg in msgs:
                    stream.frames += 1
                    yield msg
                continue
            stream.frames += 1
            yield record


def _record_message(record: Record) -> can.Message:
    ts, channel, arbitration_id, data, is_rx = record
    return can.Message(
        timestamp=ts, arbitration_id=arbitration_id, is_extended_id=False,
        is_remote_frame=False, is_rx=is_rx, dlc=len(data), data=data, channel=channel,
    )


def read_candump(path: Path, stream: LogStream) -> Iterator[can.Message]:
    for record in candump_records(path, stream):
        yield _record_message(record) if isinstance(record, tuple) else record
