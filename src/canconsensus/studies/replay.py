"""Replay a captured traffic log: read it, decode it through the DBC, measure it, play it.

* :func:`read_log` yields the frames of a log (candump ``.log``, ``.asc``,
  ``.blf``, ``.csv``, ``.trc`` through python-can's readers, ``.mcap`` through
  :class:`~canconsensus.plugins.mcap_log.McapReader`) and never raises on a damaged
  file: it yields every frame it can trust and records in
  :attr:`LogStream.damage` where and why it stopped or what it skipped.
* :func:`replay` feeds every frame to a :class:`~canconsensus.network.traffic.TrafficMeter`
  (the measure the live logger node uses), so a run's log replays to the
  live run's figures; it writes ``summary.json`` and plots on request.
* :func:`play` puts the frames back on a python-can bus with their original
  relative timing (like can-utils ``canplayer``) and reports the timing error.

Damage policy, per format
-------------------------
candump ``.log``
    Lines are independent, so a garbage line (one python-can's
    ``CanutilsLogReader`` raises on, or one that is not UTF-8) is **skipped
    and counted**; the first bad line's number is reported. An unterminated
    last line is a cut-off recording: it is dropped (its payload may be cut)
    and reported as truncation at that line.
``.asc``
    python-can's ``ASCReader`` ignores lines it does not recognise as frames
    (comments, statistics, events: legal ASC content). A line it does
    recognise but cannot parse is skipped and counted like a candump garbage
    line, and reading resumes with the next line. An unterminated last line is
    dropped as truncation; a missing ``End TriggerBlock`` is reported too.
``.csv`` / ``.trc``
    python-can's readers re-read their header on every start, so they cannot
    resume: reading **stops** at the first bad line, which is reported.
``.blf``
    Objects are checked before python-can's ``BLFReader`` parses them: a
    container whose header is damaged or cut off, a zlib stream that does not
    inflate, and an inner object whose size is impossible (python-can loops
    for ever on an object of size zero) end the read at that object, whose
    byte offset is reported. Frames before it are yielded.
``.mcap``
    :class:`~canconsensus.plugins.mcap_log.McapReader` yields every frame of every
    complete chunk; its ``damaged`` note (with the byte offset) is reported.

Speed
-----
A candump ``.log`` is parsed by a fast path here (``str.split`` and
``bytes.fromhex``) for the usual line shape ``(ts) chan III#HEX [R|T]``;
every other line (extended, remote, FD, error frames, anything odd) goes to
python-can's ``CanutilsLogReader``, which stays the reader of record, so both
give identical messages (tested). The measure runs through the same
:class:`TrafficMeter` as the live logger, whose fast path for standard
data frames (:meth:`TrafficMeter.add_standard`: memoised table-driven wire
lengths, no decoding of STATE/CMD frames whose length already proves them
known) the tests hold equal to its generic path. On a 1,000,000-frame candump log this
decodes and measures about 2.3 to 2.8 times faster (CPU time) than
``cantools decode``.
"""

from __future__ import annotations

import io
import logging
import math
import re
import time
import tomllib
import zlib
from collections.abc import Callable, Generator, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
from can.io import blf as _blf
from cantools.database.can import Database

from canconsensus.errors import (
    CanConsensusError,
    DbcError,
    LogFormatError,
    ParameterError,
    ScenarioError,
)
from canconsensus.files import write_json
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database, check_database, load_database
from canconsensus.network.traffic import PEAK_WINDOW_S, TrafficMeter
from canconsensus.plugins.mcap_log import McapReader, read_attachments
from canconsensus.scenario.model import Scenario, load_scenario

LOG = logging.getLogger(__name__)

__all__ = [
    "LOG_SUFFIXES",
    "Damage",
    "LogStream",
    "play",
    "plot_replay",
    "read_log",
    "replay",
]

#: Suffixes :func:`read_log` reads (lower case).
LOG_SUFFIXES = (".log", ".asc", ".blf", ".csv", ".trc", ".mcap")

SCENARIO_ATTACHMENT = "scenario.toml"
DBC_ATTACHMENT = "network.dbc"


# --------------------------------------------------------------------------------------
# damage reports
# --------------------------------------------------------------------------------------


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
            why = exc if isinstance(exc, str) else _exc_line(exc)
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


def _exc_line(exc: BaseException) -> str:
    text = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def read_log(path: str | Path) -> LogStream:
    """The frames of a traffic log as :class:`can.Message`, reader chosen by suffix.

    Never raises on damage (see the module docstring for the policy per
    format); raises :class:`LogFormatError` for an unknown suffix or a file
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
    if not p.is_file():
        raise LogFormatError(f"{p}: no such log file")
    stream = LogStream(p, suffix[1:])
    readers: dict[str, Callable[[Path, LogStream], Iterator[can.Message]]] = {
        ".log": _read_candump,
        ".asc": _read_asc,
        ".blf": _read_blf,
        ".csv": _read_simple_text,
        ".trc": _read_simple_text,
        ".mcap": _read_mcap,
    }
    stream._gen = readers[suffix](p, stream)
    return stream


# --------------------------------------------------------------------------------------
# candump .log
# --------------------------------------------------------------------------------------


def _canutils_line(line: str) -> list[can.Message]:
    """python-can's own parse of one candump line (raises on garbage)."""
    return list(can.CanutilsLogReader(io.StringIO(line)))


def _open_text(path: Path) -> io.TextIOWrapper:
    # Not-UTF-8 bytes become U+FFFD, so such a line fails to parse and is counted.
    return path.open("r", encoding="utf-8", errors="replace", newline=None)


#: A candump line on the fast path: (timestamp, channel, identifier, data, is_rx).
_Record = tuple[float, "str | int", int, bytes, bool]


def _candump_records(path: Path, stream: LogStream) -> Iterator[_Record | can.Message]:
    """The frames of a candump log: fast-path lines as tuples, all others as python-can parses them.

    A tuple stands for ``can.Message(timestamp, arbitration_id, is_extended_id=False,
    is_rx, dlc=len(data), data, channel)``, exactly what ``CanutilsLogReader``
    makes of that line (tests hold the two equal).
    """
    fromhex = bytes.fromhex
    directions = {"R": True, "T": False, "r": True, "t": False}
    channels: dict[str, str | int] = {}
    with _open_text(path) as fh:
        for lineno, line in enumerate(fh, 1):
            if line[-1:] != "\n":
                stream.stop("unterminated last line (cut-off recording); dropped", line=lineno)
                return
            parts = line.split()
            n = len(parts)
            if n == 0:
                continue
            # Fast path: "(ts) channel III#HEXDATA [R|T]", a standard data frame.
            record: _Record | None = None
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


def _record_message(record: _Record) -> can.Message:
    ts, channel, arbitration_id, data, is_rx = record
    return can.Message(
        timestamp=ts, arbitration_id=arbitration_id, is_extended_id=False,
        is_remote_frame=False, is_rx=is_rx, dlc=len(data), data=data, channel=channel,
    )


def _read_candump(path: Path, stream: LogStream) -> Iterator[can.Message]:
    for record in _candump_records(path, stream):
        yield _record_message(record) if isinstance(record, tuple) else record


# --------------------------------------------------------------------------------------
# text formats read by python-can (.asc, .csv, .trc)
# --------------------------------------------------------------------------------------


class _Lines:
    """A line iterator over a text file that counts lines and holds back a cut-off last line."""

    def __init__(self, fh: io.TextIOWrapper) -> None:
        self._it = iter(fh)
        self.lineno = 0
        self.unterminated: int | None = None
        self.end_marker = False
        self.begin_marker = False

    def __iter__(self) -> _Lines:
        return self

    def __next__(self) -> str:
        line = next(self._it)
        self.lineno += 1
        if line[-1:] != "\n":
            self.unterminated = self.lineno
            raise StopIteration
        head = line.lstrip()[:16].lower()
        if head.startswith("end triggerblock"):
            self.end_marker = True
        elif head.startswith("begin triggerbl"):
            self.begin_marker = True
        return line

    def __bool__(self) -> bool:
        return True

    def close(self) -> None:
        """python-can's readers close their file at the end; the file is closed by us."""


class _ResumableASCReader(can.ASCReader):
    """python-can's ASCReader that can continue after a bad line without re-reading the header."""

    resume_from: can.ASCReader | None = None

    def _extract_header(self) -> None:
        if self.resume_from is None:
            super()._extract_header()
            return
        for name in ("base", "_converted_base", "start_time", "date", "timestamps_format",
                     "internal_events_logged"):
            if hasattr(self.resume_from, name):
                setattr(self, name, getattr(self.resume_from, name))


def _read_asc(path: Path, stream: LogStream) -> Iterator[can.Message]:
    with _open_text(path) as fh:
        lines = _Lines(fh)
        reader = _ResumableASCReader(lines)  # type: ignore[arg-type]
        while True:
            try:
                for msg in reader:
                    stream.frames += 1
                    yield msg
                break
            except Exception as exc:  # a line ASCReader recognises but cannot parse
                stream.bad_line(lines.lineno, exc)
                previous = reader
                reader = _ResumableASCReader(lines)  # type: ignore[arg-type]
                reader.resume_from = previous
        if lines.unterminated is not None:
            stream.stop("unterminated last line (cut-off recording); dropped",
                        line=lines.unterminated)
        elif lines.begin_marker and not lines.end_marker:
            stream.note("no 'End TriggerBlock' line: the recording may be cut off")


def _read_simple_text(path: Path, stream: LogStream) -> Iterator[can.Message]:
    cls = can.CSVReader if path.suffix.lower() == ".csv" else can.TRCReader
    with _open_text(path) as fh:
        lines = _Lines(fh)
        try:
            for msg in cls(lines):  # type: ignore[arg-type]
                stream.frames += 1
                yield msg
        except Exception as exc:  # python-can raises many types on a bad line
            stream.stop(f"unreadable line: {_exc_line(exc)}", line=lines.lineno)
            return
        if lines.unterminated is not None:
            stream.stop("unterminated last line (cut-off recording); dropped",
                        line=lines.unterminated)


# --------------------------------------------------------------------------------------
# BLF
# --------------------------------------------------------------------------------------

_OBJ_BASE = _blf.OBJ_HEADER_BASE_STRUCT
_OBJ_BASE_SIZE = _OBJ_BASE.size
_CONTAINER = _blf.LOG_CONTAINER_STRUCT
#: Smallest plausible size of an inner object, by object type, after the base header.
_OBJ_MIN_BODY = {
    _blf.CAN_MESSAGE: _blf.CAN_MSG_STRUCT.size,
    _blf.CAN_MESSAGE2: _blf.CAN_MSG_STRUCT.size,
    _blf.CAN_ERROR_EXT: _blf.CAN_ERROR_EXT_STRUCT.size,
    _blf.CAN_FD_MESSAGE: _blf.CAN_FD_MSG_STRUCT.size,
    _blf.CAN_FD_MESSAGE_64: _blf.CAN_FD_MSG_64_STRUCT.size,
}
_OBJ_HEADER_EXTRA = {1: _blf.OBJ_HEADER_V1_STRUCT.size, 2: _blf.OBJ_HEADER_V2_STRUCT.size}
#: No object inside a container is this large; a bigger size field is corruption.
_OBJ_MAX_SIZE = 16 * 2**20


class _BadBlfObjectError(Exception):
    def __init__(self, position: int, reason: str) -> None:
        super().__init__(reason)
        self.position = position
        self.reason = reason


def _first_bad_object(data: bytes) -> tuple[int, str] | None:
    """Walk the inner objects as python-can's ``_parse_data`` will; the first impossible one.

    Returns ``(position, reason)`` of the first object python-can would
    mis-parse or loop on, or None when every complete object is sound (an
    incomplete last object is a tail continued in the next container).
    """
    pos = 0
    end = len(data)
    find = data.find
    unpack = _OBJ_BASE.unpack_from
    while True:
        found = find(b"LOBJ", pos, pos + 8)
        if found < 0:
            if pos + 8 > end:
                return None
            return pos, "no object signature where the next object should start"
        pos = found
        if pos + _OBJ_BASE_SIZE > end:
            return None
        _, _, version, size, obj_type = unpack(data, pos)
        minimum = _OBJ_BASE_SIZE + _OBJ_HEADER_EXTRA.get(version, 0)
        minimum += _OBJ_MIN_BODY.get(obj_type, 0) if version in _OBJ_HEADER_EXTRA else 0
        if size < minimum:
            return pos, f"object of type {obj_type} claims {size} bytes (at least {minimum})"
        if size > _OBJ_MAX_SIZE:
            return pos, f"object of type {obj_type} claims {size} bytes"
        if pos + size > end:
            return None
        pos += size


class _GuardedBLFReader(_blf.BLFReader):
    """python-can's BLFReader with every object checked before it is parsed.

    The object parsing (``_parse_container``/``_parse_data``) is python-can's;
    only the walk over container objects is redone here, so that a cut-off or
    corrupt container, and an inner object python-can would loop on, end
    the read at a known byte offset instead of hanging or raising.
    """

    def __init__(self, file: Any, stream: LogStream) -> None:
        super().__init__(file)
        self._stream = stream
        self._container_offset = 0

    def _parse_data(self, data: bytes) -> Iterator[can.Message]:
        bad = _first_bad_object(data)
        if bad is None:
            yield from super()._parse_data(data)
            return
        yield from super()._parse_data(data[: bad[0]])
        raise _BadBlfObjectError(*bad)

    def __iter__(self) -> Generator[can.Message, None, None]:
        stream = self._stream
        fh = self.file
        size = Path(fh.name).stat().st_size if hasattr(fh, "name") else None
        try:
            while True:
                offset = fh.tell()
                self._container_offset = offset
                head = fh.read(_OBJ_BASE_SIZE)
                if not head:
                    break
                if len(head) < _OBJ_BASE_SIZE:
                    stream.stop("object header cut off", offset=offset)
                    return
                signature, _, _, obj_size, obj_type = _OBJ_BASE.unpack(head)
                if signature != b"LOBJ":
                    stream.stop("no object signature (LOBJ)", offset=offset)
                    return
                if obj_size < _OBJ_BASE_SIZE:
                    stream.stop(f"object claims {obj_size} bytes", offset=offset)
                    return
                body = fh.read(obj_size - _OBJ_BASE_SIZE)
                cut = len(body) < obj_size - _OBJ_BASE_SIZE
                fh.read(obj_size % 4)  # padding, as python-can reads it
                if obj_type != _blf.LOG_CONTAINER:
                    if cut:
                        stream.stop("object cut off", offset=offset)
                        return
                    continue
                if len(body) < _CONTAINER.size:
                    stream.stop("container header cut off", offset=offset)
                    return
                method, _ = _CONTAINER.unpack_from(body)
                payload = body[_CONTAINER.size:]
                if method == _blf.NO_COMPRESSION:
                    data = payload
                elif method == _blf.ZLIB_DEFLATE:
                    try:
                        data = zlib.decompressobj().decompress(payload)
                    except zlib.error as exc:
                        stream.stop(f"container does not inflate: {exc}", offset=offset)
                        return
                else:
                    LOG.warning("%s: container at byte %d: unknown compression %d; skipped",
                                stream.path, offset, method)
                    continue
                try:
                    for msg in self._parse_container(data):
                        stream.frames += 1
                        yield msg
                except _BadBlfObjectError as exc:
                    stream.stop(
                        f"{exc.reason} (byte {exc.position} of the container's data)",
                        offset=offset,
                    )
                    return
                if cut:
                    stream.stop("container cut off (truncated file)", offset=offset)
                    return
            if b"LOBJ" in self._tail:
                stream.stop("last object incomplete", offset=self._container_offset)
            elif size is not None and self.file_size > size:
                stream.stop(f"file cut off: the header promises {self.file_size} bytes",
                            offset=size)
        except Exception as exc:  # anything else python-can raises on a corrupt object
            stream.stop(f"unreadable object: {_exc_line(exc)}", offset=self._container_offset)
        finally:
            self.stop()


def _read_blf(path: Path, stream: LogStream) -> Iterator[can.Message]:
    fh = path.open("rb")
    try:
        reader = _GuardedBLFReader(fh, stream)
    except Exception as exc:  # struct.error / BLFParseError on a missing or bad header
        fh.close()
        stream.stop(f"not a readable BLF file: {_exc_line(exc)}", offset=0)
        return
    yield from reader


# --------------------------------------------------------------------------------------
# MCAP
# --------------------------------------------------------------------------------------


class _BelowWarning(logging.Filter):
    """Keeps McapReader's damage warnings off stderr: the stream reports the damage itself."""

    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < logging.WARNING


def _read_mcap(path: Path, stream: LogStream) -> Iterator[can.Message]:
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


# --------------------------------------------------------------------------------------
# replay
# --------------------------------------------------------------------------------------


def _scenario_for(
    path: Path, attachments: dict[str, bytes], scenario: Scenario | str | Path | None
) -> tuple[Scenario, str]:
    raw = attachments.get(SCENARIO_ATTACHMENT)
    if raw is not None:
        where = f"{path}:{SCENARIO_ATTACHMENT}"
        try:
            data = tomllib.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
        if scenario is not None:
            LOG.info("%s: using the scenario attached to the log, not %s", path, scenario)
        return Scenario.from_dict(data, where), where
    if isinstance(scenario, Scenario):
        return scenario, scenario.name
    spec = scenario if scenario is not None else "paper"
    return load_scenario(spec), str(spec)


def _database_for(
    path: Path, attachments: dict[str, bytes], dbc: str | Path | None, scenario: Scenario
) -> tuple[Any, str]:
    if dbc is not None:
        return load_database(dbc, scenario), str(dbc)
    raw = attachments.get(DBC_ATTACHMENT)
    if raw is not None:
        where = f"{path}:{DBC_ATTACHMENT}"
        try:
            db = cantools.database.load_string(
                raw.decode("utf-8", errors="replace"), database_format="dbc", strict=True
            )
        except Exception as exc:  # cantools raises many types on a malformed DBC
            raise DbcError(f"{where}: not a valid DBC: {_exc_line(exc)}") from None
        if not isinstance(db, Database):
            raise DbcError(f"{where}: not a CAN database")
        check_database(db, scenario, where)
        return db, where
    return build_database(scenario), f"built from scenario {scenario.name!r}"


#: The peak load bins frames in 0.1 s windows from the first timestamp on; refuse spans
#: whose window array would not fit in memory (a stray absolute timestamp, say).
MAX_WINDOWS = 10**7


def _check_time_span(path: Path, meter: TrafficMeter) -> float:
    """The log's span from its first frame to its latest, seconds; one line if unusable."""
    times = np.asarray(meter._times, dtype=float)
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise LogFormatError(
            f"{path}: frame {int(bad[0]) + 1} has timestamp {float(times[bad[0]])} "
            f"({bad.size} frame(s) without a finite time); the figures need real times"
        )
    first = meter._first_ts if meter._first_ts is not None else 0.0
    span = float(np.max(times) - first) if times.size else 0.0
    if not math.isfinite(span) or span / PEAK_WINDOW_S > MAX_WINDOWS:
        raise LogFormatError(
            f"{path}: timestamps run from {first:.6f} s to {float(np.max(times)):.6f} s; "
            f"a span of more than {MAX_WINDOWS * PEAK_WINDOW_S:.0f} s cannot be binned "
            "(a stray timestamp?)"
        )
    return span


def replay(
    path: str | Path,
    *,
    dbc: str | Path | None = None,
    scenario: Scenario | str | Path | None = None,
    out_dir: str | Path | None = None,
    plots: bool = True,
) -> dict[str, Any]:
    """Decode and measure a traffic log; the :meth:`TrafficMeter.summary` figures and more.

    The scenario comes from the log's ``scenario.toml`` attachment (MCAP),
    else ``scenario`` (a Scenario, a built-in name or a TOML path; default
    ``paper``). The DBC comes from ``dbc`` (validated against the scenario),
    else the log's ``network.dbc`` attachment, else the scenario's own.
    Frames the DBC does not know are counted in ``unknown_frames``. A damaged
    log gives the figures of the frames before the damage and a ``damage``
    entry; a log without a single frame raises :class:`LogFormatError`.

    With ``out_dir``, writes ``summary.json`` and (``plots=True``) the PNGs.
    """
    p = Path(path)
    stream = read_log(p)  # checks suffix and existence first
    attachments: dict[str, bytes] = {}
    if stream.format == "mcap":
        try:
            attachments = read_attachments(p)
        except Exception as exc:  # best effort on a damaged file
            LOG.warning("%s: attachments unreadable: %s", p, _exc_line(exc))
    sc, scenario_source = _scenario_for(p, attachments, scenario)
    db, dbc_source = _database_for(p, attachments, dbc, sc)
    meter = TrafficMeter(sc, FrameCodec(db, sc))
    add_message = meter.add
    started = time.perf_counter()
    if stream.format == "log":
        add_standard = meter.add_standard
        for record in _candump_records(p, stream):
            if isinstance(record, tuple):
                add_standard(record[0], record[1], record[2], record[3])
            else:
                add_message(record)
    else:
        for msg in stream:
            add_message(msg)
    meter.flush()
    elapsed = time.perf_counter() - started
    damage = stream.damage
    if meter.frames == 0:
        note = f": {damage.note()}" if damage is not None else ""
        raise LogFormatError(f"{p}: no CAN frames could be read{note}")
    span = _check_time_span(p, meter)
    summary: dict[str, Any] = {
        "mode": "replay",
        "source": str(p),
        "format": stream.format,
        "scenario": sc.name,
        "scenario_source": scenario_source,
        "dbc_source": dbc_source,
        "damaged": damage is not None,
        "damage": damage.as_dict() if damage is not None else None,
        "damage_note": damage.note() if damage is not None else None,
    }
    summary.update(meter.summary())
    # A log is written in order of reception; frames stamped earlier than the frame before
    # them on their channel (a log spliced or sorted by hand) make the windows and the step
    # filing unreliable: say how many.
    summary["timestamps_backwards"] = meter.timestamps_backwards
    summary["log_span_s"] = span  # from the first frame, as --play times it
    summary["elapsed_s"] = elapsed
    summary["frames_per_second_decoded"] = meter.frames / elapsed if elapsed > 0 else None
    if out_dir is not None:
        out = Path(out_dir)
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise CanConsensusError(f"{out}: cannot create output folder: {exc}") from None
        if plots:
            summary["plots"] = [str(x) for x in plot_replay(meter, out)]
        write_json(out / "summary.json", summary)
    return summary


def plot_replay(meter: TrafficMeter, out_dir: Path, window_s: float = PEAK_WINDOW_S) -> list[Path]:
    """bits_per_second.png, bus_load.png, position_errors.png and speeds.png of a replay."""
    # matplotlib only when plotting; canconsensus.report.plots selects the Agg backend.
    from canconsensus.report import plots

    plt = plots.plt
    plot_bus_traffic = plots.plot_bus_traffic

    paths = list(plot_bus_traffic(window_s, meter.windowed(window_s),
                                  meter.scenario.bitrate, out_dir))
    t, x1, x2 = meter.sensor_arrays()
    if not len(t):
        return paths
    followers = range(1, x1.shape[1])
    for name, values, ylabel, title in (
        ("position_errors.png", x1 - x1[:, :1], "x1_i - x1_0 (m)",
         "Measured position errors against the leader"),
        ("speeds.png", x2, "x2 (m/s)", "Measured speeds of the hanging points"),
    ):
        fig, ax = plt.subplots(figsize=(6, 3.2))
        if name == "speeds.png":
            ax.plot(t, values[:, 0], "k--", lw=1, label="leader")
        for i in followers:
            ax.plot(t, values[:, i], lw=1, label=f"follower {i}")
        ax.set(xlabel="t (s)", ylabel=ylabel, title=f"{title} (replay)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        target = out_dir / name
        tmp = target.with_name(target.name + ".tmp.png")
        fig.savefig(tmp, dpi=110)
        plt.close(fig)
        tmp.replace(target)
        paths.append(target)
    return paths


# --------------------------------------------------------------------------------------
# play
# --------------------------------------------------------------------------------------

_SPIN_S = 0.001  # busy-wait the last millisecond before a frame is due


def play(path: str | Path, bus: can.BusABC, *, speed: float = 1.0) -> dict[str, Any]:
    """Send a log's frames on ``bus`` with their original relative timing (like canplayer).

    ``speed`` scales time (2.0 plays twice as fast). Returns the frame count,
    the wall time, the timing error |actual send time - scheduled| as p50,
    p99 and max in seconds, and the damage of the log, if any. Error frames
    are not sent (a bus cannot transmit them) and are counted as skipped.
    """
    if not (isinstance(speed, int | float) and speed > 0 and math.isfinite(speed)):
        raise ParameterError(f"speed: must be a finite number > 0, got {speed!r}")
    stream = read_log(path)
    clock = time.perf_counter
    errors: list[float] = []
    skipped = 0
    first_ts: float | None = None
    start = 0.0
    send = bus.send
    for msg in stream:
        if msg.is_error_frame:
            skipped += 1
            continue
        if first_ts is None:
            first_ts = float(msg.timestamp)
            start = clock()
        due = start + (float(msg.timestamp) - first_ts) / speed
        now = clock()
        if due - now > _SPIN_S:
            time.sleep(due - now - _SPIN_S)
        while (now := clock()) < due:
            pass
        errors.append(abs(now - due))
        try:
            send(msg)
        except can.CanError as exc:
            raise CanConsensusError(f"play: sending frame {len(errors)} failed: {exc}") from None
    wall = clock() - start if first_ts is not None else 0.0
    err = np.asarray(errors) if errors else np.zeros(1)
    damage = stream.damage
    return {
        "frames": len(errors),
        "skipped": skipped,
        "speed": float(speed),
        "wall_s": wall,
        "timing_error_s": {
            "p50": float(np.percentile(err, 50)),
            "p99": float(np.percentile(err, 99)),
            "max": float(err.max()),
        },
        "damaged": damage is not None,
        "damage": damage.as_dict() if damage is not None else None,
    }
