"""``.mcap``: :class:`~canconsensus.plugins.mcap_log.McapReader`, its damage reported."""

from __future__ import annotations

import logging
import re
from collections.abc import Iterator
from pathlib import Path

import can

from canconsensus.plugins.mcap_log import McapReader
from canconsensus.studies.logs.stream import LogStream


class _BelowWarning(logging.Filter):
    """Keeps McapReader's damage warnings off stderr: the stream reports the damage itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < logging.WARNING


def read_mcap(path: Path, stream: LogStream) -> Iterator[can.Message]:
    reader = McapReader(path)
    mcap_log = logging.getLogger(McapReader.__module__)
    quiet = _BelowWarning()
    mcap_log.addFilter(quiet)
    try:
        for msg in reader:
            stream.frames += 1
            yield msg
    finally:
        mcap_log.removeFilter(quiet)
    if reader.frames_skipped:
        d = stream._damage()
        d.bad_lines += reader.frames_skipped
        d.reason = d.reason or f"{reader.frames_skipped} unreadable frame records skipped"
    if reader.damaged:
        match = re.search(r"(\d+) bytes", reader.damaged)
        stream.stop(reader.damaged, offset=int(match.group(1)) if match else None)
