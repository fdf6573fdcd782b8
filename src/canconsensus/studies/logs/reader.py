"""A traffic log's reader, chosen by its suffix."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import can

from canconsensus.errors import LogFormatError
from canconsensus.studies.logs.asc import read_asc
from canconsensus.studies.logs.blf import read_blf
from canconsensus.studies.logs.candump import read_candump
from canconsensus.studies.logs.csv_trc import read_csv_trc
from canconsensus.studies.logs.stream import LogStream

#: Suffixes :func:`read_log` reads (lower case).
LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mcap")


def read_log(path: str | Path) -> LogStream:
    """The frames of a traffic log as :class:`can.Message`, reader chosen by suffix.

    Never raises on damage (see :mod:`canconsensus.studies.logs` for the
    policy per format); raises :class:`LogFormatError` for an unknown suffix or a file
    that does not exist.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in LOG_SUFFIXES:
        raise LogFormatError(
            f"{p}: unknown log format {p.suffix or '(no suffix)'!r}; "
            f"use one of {', '.join(LOG_SUFFIXES)}"
        )
    if p.is_dir():
        raise LogFormatError(f"{p}: is a folder, not a log file")
    if not p.exists():
        raise LogFormatError(f"{p}: no such log file")
    if not p.is_file():  # the readers seek (MCAP, BLF) and replay reads a log twice
        raise LogFormatError(f"{p}: not a regular file (a FIFO or a device); give a log file")
    stream = LogStream(p, suffix[1:])
    stream._gen = _reader(suffix)(p, stream)
    return stream


def _reader(suffix: str) -> Callable[[Path, LogStream], Iterator[can.Message]]:
    if suffix == ".mcap":
        # Imported here, not at the top: the MCAP reader imports mcap (about 27 ms), and
        # every command imports this module through ``canconsensus replay``'s parser.
        from canconsensus.studies.logs.mcap_file import read_mcap

        return read_mcap
    return {
        ".log": read_candump,
        ".asc": read_asc,
        ".blf": read_blf,
        ".csv": read_csv_trc,
        ".trc": read_csv_trc,
    }[suffix]
