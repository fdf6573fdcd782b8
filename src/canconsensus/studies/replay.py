"""Replay a captured traffic log: read it, decode it through the DBC, measure it.

* :func:`replay` feeds every frame of a log (read by :func:`read_log`, see
  :mod:`canconsensus.studies.logs` for the readers and their damage policy) to a
  :class:`~canconsensus.network.traffic.TrafficMeter` (the measure the live logger
  node uses), so a run's log replays to the live run's figures; it writes
  ``summary.json`` and plots on request.
* :func:`play` (:mod:`canconsensus.studies.play`) puts the frames back on a
  python-can bus with their original relative timing (like can-utils ``canplayer``)
  and reports the timing error.

The readers and :func:`play` are importable from here too.

Any DBC
-------
``dbc`` may be any DBC: a site's, holding many other devices' messages. One that holds
our message set (it names one of the scenario's messages at its ID) is checked against
the scenario as before, and gives the accuracy figures; one that does not gives the wire
figures only, measured at the scenario's bitrate (``bitrate`` overrides it). Either way
the replay gives the wire figures per DBC message and per sender (:class:`MessageTraffic`,
:class:`SenderTraffic`; ``by_message`` and ``by_sender`` in the summary), counting every
frame exactly once: the frames of IDs the DBC does not name in the ``(unknown)`` bucket,
error frames in ``(error frames)``.

Speed
-----
A candump ``.log`` is parsed by a fast path (:mod:`canconsensus.studies.logs.candump`:
``str.split`` and ``bytes.fromhex``) for the usual line shape ``(ts) chan III#HEX [R|T]``;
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

import contextlib
import json
import logging
import math
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Self

import can
import cantools
import numpy as np
from cantools.database.can import Database, Message

from canconsensus.errors import (
    CanConsensusError,
    DbcError,
    LogFormatError,
    ParameterError,
    ScenarioError,
)
from canconsensus.files import loads_toml, write_json
from canconsensus.network.codec import CatalogueEntry, Decoded, FrameCodec
from canconsensus.network.dbc import build_database, check_database, read_dbc
from canconsensus.network.ids import SYNC_ID, MessageClass
from canconsensus.network.traffic import PEAK_WINDOW_S, TrafficMeter, as_sent
from canconsensus.network.wire import data_frame_bits, message_frame_bits
from canconsensus.report.plot_pool import PlotPool
from canconsensus.report.run_folder import previous_run_files, remove_stale_outputs
from canconsensus.scenario.model import Scenario, error_key, load_scenario
from canconsensus.studies.logs import LOG_SUFFIXES, Damage, LogStream, read_log
from canconsensus.studies.logs.candump import candump_records
from canconsensus.studies.logs.stream import exc_line
from canconsensus.studies.play import play

if TYPE_CHECKING:  # matplotlib only when plotting
    from canconsensus.report.plots import Sheet

LOG = logging.getLogger(__name__)

__all__ = [
    "ERROR_FRAMES",
    "LOG_SUFFIXES",
    "NO_SENDER",
    "UNKNOWN",
    "Damage",
    "LogStream",
    "MessageTraffic",
    "SenderTraffic",
    "WireBreakdown",
    "play",
    "plot_replay",
    "read_log",
    "replay",
]

SCENARIO_ATTACHMENT = "scenario.toml"
DBC_ATTACHMENT = "network.dbc"


def _scenario_for(
    path: Path, attachments: dict[str, bytes], scenario: Scenario | str | Path | None
) -> tuple[Scenario, str]:
    raw = attachments.get(SCENARIO_ATTACHMENT)
    if raw is not None:
        where = f"{path}:{SCENARIO_ATTACHMENT}"
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ScenarioError(f"{where}: not valid TOML: {exc}") from None
        data = loads_toml(text, where, ScenarioError)
        if scenario is not None:
            LOG.info("%s: using the scenario attached to the log, not %s", path, scenario)
        return Scenario.from_dict(data, where), where
    if isinstance(scenario, Scenario):
        return scenario, scenario.name
    spec = scenario if scenario is not None else "paper"
    return load_scenario(spec), str(spec)


#: The by_message and by_sender bucket of the frames whose ID the DBC does not name, the
#: bucket of error frames (they have no ID), and by_sender's bucket of the messages the
#: DBC gives no sender. No DBC message or node can be called so: DBC names are identifiers.
UNKNOWN = "(unknown)"
ERROR_FRAMES = "(error frames)"
NO_SENDER = "(no sender)"
_MAX_STANDARD_ID = 0x7FF


class _DbcChoice(NamedTuple):
    """The DBC a replay decodes with: where it came from, and which of its messages are
    ours (the scenario's message set, decoded for the accuracy figures) or anyone's."""

    db: Database
    source: str
    ours: tuple[Message, ...]  # empty for a DBC without our message set
    others: tuple[Message, ...]  # every other message: known, but not decoded

    @property
    def foreign(self) -> bool:
        """True for a DBC without our message set: wire figures only."""
        return not self.ours


def _read_dbc(source: str | Path) -> Database:
    """:func:`read_dbc`, and one line for a DBC without a message (nothing to measure by)."""
    db = read_dbc(source)
    if not db.messages:
        raise DbcError(f"{Path(source)}: not a valid DBC file: it defines no messages")
    return db


def _holds_our_messages(db: Database, expected: Database) -> bool:
    """Whether a DBC claims our message set: it names one of the scenario's messages at
    its ID. SYNC alone does not count: a CANopen network's SYNC has our name and ID."""
    named = {(m.frame_id, m.name) for m in db.messages if not m.is_extended_frame}
    return any((m.frame_id, m.name) in named for m in expected.messages if m.frame_id != SYNC_ID)


def _check_unique_ids(db: Database, where: str) -> None:
    """Two messages of one frame ID: cantools keeps the last and only warns."""
    seen: dict[tuple[int, bool], str] = {}
    for m in db.messages:
        other = seen.setdefault((m.frame_id, m.is_extended_frame), m.name)
        if other != m.name:
            raise DbcError(f"{where}: frame ID {_id_text(m.frame_id, m.is_extended_frame)} "
                           f"is given to two messages, {other} and {m.name}")


def _dbc_file(source: str | Path, scenario: Scenario) -> _DbcChoice:
    """A DBC given by the user: any DBC. One that holds our message set must fit the
    scenario (:func:`check_database`); its other messages, and every message of one that
    does not, are known to the meter but not decoded."""
    db = _read_dbc(source)
    where = str(source)
    expected = build_database(scenario)
    if _holds_our_messages(db, expected):
        check_database(db, scenario, where)
        ids = {m.frame_id for m in expected.messages}
        ours = tuple(m for m in db.messages if not m.is_extended_frame and m.frame_id in ids)
    else:
        _check_unique_ids(db, where)
        ours = ()
    mine = {id(m) for m in ours}
    return _DbcChoice(db, where, ours, tuple(m for m in db.messages if id(m) not in mine))


def _database_for(
    path: Path, attachments: dict[str, bytes], dbc: str | Path | None, scenario: Scenario
) -> _DbcChoice:
    if dbc is not None:
        return _dbc_file(dbc, scenario)
    raw = attachments.get(DBC_ATTACHMENT)
    if raw is not None:
        where = f"{path}:{DBC_ATTACHMENT}"
        try:
            db = cantools.database.load_string(
                raw.decode("utf-8", errors="replace"), database_format="dbc", strict=True
            )
        except Exception as exc:  # cantools raises many types on a malformed DBC
            raise DbcError(f"{where}: not a valid DBC: {exc_line(exc)}") from None
        if not isinstance(db, Database):
            raise DbcError(f"{where}: not a CAN database")
        check_database(db, scenario, where)
        return _DbcChoice(db, where, tuple(db.messages), ())
    db = build_database(scenario)
    return _DbcChoice(db, f"built from scenario {scenario.name!r}", tuple(db.messages), ())


#: What the site codec makes of a frame of a message that is not ours: known, no values.
_OTHER = Decoded(MessageClass.OTHER, 0, {})


class _SiteCodec(FrameCodec):
    """A codec for a DBC that holds other devices' messages (a site's DBC).

    Our messages, if it holds them, decode as ever, for the accuracy figures. Every other
    message is known, of class OTHER, without its values (the meter needs none of them):
    a frame of it is no ``unknown_frame``, and one shorter than the message is malformed,
    as for our messages. A name that merely looks like ours (``SENSOR_TEMP``) is not ours.
    """

    def __init__(self, choice: _DbcChoice, scenario: Scenario) -> None:
        super().__init__(Database(messages=list(choice.ours)), scenario)
        self.db = choice.db  # the meter reads every message's signals (information bits)
        self._other_standard: dict[int, int] = {}  # frame ID -> length
        self._other_extended: dict[int, int] = {}
        for m in choice.others:
            lengths = self._other_extended if m.is_extended_frame else self._other_standard
            lengths[m.frame_id] = m.length

    def decode(self, msg: can.Message) -> Decoded | None:
        if msg.is_remote_frame or msg.is_error_frame:
            return None
        if msg.is_extended_id or msg.arbitration_id > _MAX_STANDARD_ID:  # as the meter counts it
            length = self._other_extended.get(msg.arbitration_id)
            return _OTHER if length is not None and len(msg.data) >= length else None
        return self.decode_data(msg.arbitration_id, bytes(msg.data))

    def decode_data(self, arbitration_id: int, data: bytes) -> Decoded | None:
        length = self._other_standard.get(arbitration_id)
        if length is None:
            return super().decode_data(arbitration_id, data)
        return _OTHER if len(data) >= length else None

    def knows(self, arbitration_id: int) -> bool:
        return arbitration_id in self._other_standard or super().knows(arbitration_id)

    def catalogue(self) -> list[CatalogueEntry]:
        return [*super().catalogue(),
                *(CatalogueEntry(i, MessageClass.OTHER, 0) for i in self._other_standard)]


def _codec_for(choice: _DbcChoice, scenario: Scenario) -> FrameCodec:
    return FrameCodec(choice.db, scenario) if not choice.others else _SiteCodec(choice, scenario)


def _at_bitrate(scenario: Scenario, bitrate: int | None, data_bitrate: int | None) -> Scenario:
    """The scenario measured at another (data) bitrate: the bus a capture came from."""
    given = {key: value for key, value in (("bitrate", bitrate), ("data_bitrate", data_bitrate))
             if value is not None}
    if not given:
        return scenario
    try:
        return scenario.with_overrides(extra={"can": given})
    except ScenarioError as exc:
        found = error_key(exc, scenario.source)
        if found is not None:
            section, _, key = found[0].partition(".")
            if section == "can" and key in given:
                raise ParameterError(f"{key.replace('_', ' ')}: {found[1].strip()}") from None
        raise


# -- per message and per sender --------------------------------------------------------


@dataclass(frozen=True)
class MessageTraffic:
    """One DBC message's share of the wire in a replay; also the share of the frames of
    IDs the DBC does not name (:data:`UNKNOWN`) and of error frames (:data:`ERROR_FRAMES`),
    which have no ``frame_id``."""

    frame_id: int | None
    extended: bool
    senders: tuple[str, ...]
    frames: int
    wire_bits: int
    bits_per_second: float
    bus_load: float
    wire_bits_nominal: int = 0
    wire_bits_data: int = 0  # in CAN FD data phases, at the data bitrate
    bus_time_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "senders": list(self.senders)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        return cls(**{**data, "senders": tuple(data["senders"])})


@dataclass(frozen=True)
class SenderTraffic:
    """The share of the wire of the messages a DBC node sends (or a group of nodes that
    each may send them, or :data:`NO_SENDER`, :data:`UNKNOWN`, :data:`ERROR_FRAMES`)."""

    messages: tuple[str, ...]
    frames: int
    wire_bits: int
    bits_per_second: float
    bus_load: float
    wire_bits_nominal: int = 0
    wire_bits_data: int = 0
    bus_time_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "messages": list(self.messages)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Self:
        return cls(**{**data, "messages": tuple(data["messages"])})


class WireBreakdown(NamedTuple):
    """A replay's wire figures per DBC message and per sender. Every frame counts once in
    each: their frames and wire bits sum to the meter's ``frames`` and ``wire_bits``."""

    by_message: dict[str, MessageTraffic]
    by_sender: dict[str, SenderTraffic]
    unknown_ids: tuple[str, ...]  # the IDs of the UNKNOWN bucket, as candump writes them


def _id_text(frame_id: int, extended: bool) -> str:
    return f"0x{frame_id:08X}" if extended else f"0x{frame_id:03X}"


class _Tally:
    """Frames and wire bits per frame ID, counted exactly as the meter counts them: a frame
    no CAN controller would send, or an error frame, counts with no bits."""

    def __init__(self) -> None:
        #: standard data frames (the meter's fast path) by ID: [frames, bits]
        self.standard: dict[int, list[int]] = {}
        #: every other frame by (ID, extended), error frames under None:
        #: [frames, bits, data-phase bits]
        self.other: dict[tuple[int, bool] | None, list[int]] = {}

    def add(self, msg: can.Message) -> None:
        """One frame, routed as :meth:`TrafficMeter.add` routes it."""
        if not (
            msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd
            or msg.dlc != len(msg.data) or msg.arbitration_id > _MAX_STANDARD_ID
        ):
            self.add_standard(msg.arbitration_id, bytes(msg.data))
            return
        sent = as_sent(msg)
        try:
            phases = message_frame_bits(sent)
        except ValueError:  # not in the wire figures (the meter's malformed_frames)
            bits = data_bits = 0
        else:
            bits, data_bits = phases.total, phases.data
        key = None if msg.is_error_frame else (msg.arbitration_id, bool(sent.is_extended_id))
        counts = self.other.get(key)
        if counts is None:
            self.other[key] = [1, bits, data_bits]
        else:
            counts[0] += 1
            counts[1] += bits
            counts[2] += data_bits

    def add_standard(self, arbitration_id: int, data: bytes) -> None:
        """A standard data frame (inlined in :func:`_measure`'s candump loop)."""
        try:
            bits = data_frame_bits(arbitration_id, data, False)
        except ValueError:
            bits = 0
        counts = self.standard.get(arbitration_id)
        if counts is None:
            self.standard[arbitration_id] = [1, bits]
        else:
            counts[0] += 1
            counts[1] += bits

    def counts(self) -> dict[tuple[int, bool] | None, tuple[int, int, int]]:
        """(frames, bits, data-phase bits) by (ID, extended); error frames under None."""
        out: dict[tuple[int, bool] | None, tuple[int, int, int]] = {
            (i, False): (n, bits, 0) for i, (n, bits) in self.standard.items()
        }
        for key, (n, bits, data) in self.other.items():
            was = out.get(key, (0, 0, 0))
            out[key] = (was[0] + n, was[1] + bits, was[2] + data)
        return out


def _wire_breakdown(db: Database, tally: _Tally, meter: TrafficMeter) -> WireBreakdown:
    """The wire figures of a replay per DBC message and per sender, over the meter's
    duration and at its bitrate (so that they sum to its totals)."""
    duration = meter.duration_s()
    bitrate = meter.scenario.bitrate

    def figures(n: int, bits: int, data: int) -> dict[str, Any]:
        per_s = bits / duration if duration > 0 else math.nan
        if not data:  # as TrafficMeter.summary computes the totals
            load = per_s / bitrate
        else:
            load = meter.bus_time_s(bits, data) / duration if duration > 0 else math.nan
        return {"frames": n, "wire_bits": bits, "bits_per_second": per_s, "bus_load": load,
                "wire_bits_nominal": bits - data, "wire_bits_data": data,
                "bus_time_s": meter.bus_time_s(bits, data)}

    counts = tally.counts()
    by_message: dict[str, MessageTraffic] = {}
    for m in sorted(db.messages, key=lambda x: (x.is_extended_frame, x.frame_id)):
        n, bits, data = counts.pop((m.frame_id, m.is_extended_frame), (0, 0, 0))
        name = m.name
        if name in by_message:  # cantools loads two messages of one name
            name = f"{m.name} ({_id_text(m.frame_id, m.is_extended_frame)})"
        by_message[name] = MessageTraffic(m.frame_id, m.is_extended_frame,
                                          tuple(sorted(m.senders or ())), **figures(n, bits, data))
    error = counts.pop(None, None)
    unknown = [sum(c[k] for c in counts.values()) for k in range(3)]
    by_message[UNKNOWN] = MessageTraffic(None, False, (), **figures(*unknown))
    if error is not None:
        by_message[ERROR_FRAMES] = MessageTraffic(None, False, (), **figures(*error))
    groups: dict[str, list[str]] = {}
    for name, rec in by_message.items():
        if rec.frame_id is None:
            sender = name
        else:
            sender = ", ".join(rec.senders) if rec.senders else NO_SENDER
        groups.setdefault(sender, []).append(name)
    specials = (NO_SENDER, UNKNOWN, ERROR_FRAMES)  # after the nodes, in this order
    by_sender = {
        sender: SenderTraffic(tuple(groups[sender]), **figures(*(
            sum(getattr(by_message[x], f) for x in groups[sender])
            for f in ("frames", "wire_bits", "wire_bits_data"))))
        for sender in sorted(groups, key=lambda g: (
            specials.index(g) + 1 if g in specials else 0, g))
    }
    unknown_ids = tuple(_id_text(i, extended) for extended, i in sorted(
        (k[1], k[0]) for k in counts if k is not None))
    return WireBreakdown(by_message, by_sender, unknown_ids)


def _measure(p: Path, stream: LogStream, meter: TrafficMeter, tally: _Tally) -> None:
    """Every frame of the log into the meter and the tally."""
    add_message = meter.add
    add_other = tally.add
    if stream.format == "log":
        add_standard = meter.add_standard
        standard = tally.standard
        bits_of = data_frame_bits
        for record in candump_records(p, stream):
            if isinstance(record, tuple):
                arbitration_id, data = record[2], record[3]
                add_standard(record[0], record[1], arbitration_id, data)
                # _Tally.add_standard, inlined: this loop takes every frame of the log
                try:
                    bits = bits_of(arbitration_id, data, False)
                except ValueError:
                    bits = 0
                counts = standard.get(arbitration_id)
                if counts is None:
                    standard[arbitration_id] = [1, bits]
                else:
                    counts[0] += 1
                    counts[1] += bits
            else:
                add_message(record)
                add_other(record)
    else:
        for msg in stream:
            add_message(msg)
            add_other(msg)
    meter.flush()


#: Longer than any capture (three years): a span beyond it comes from a stray timestamp
#: (an epoch time among times from the log's start), whose figures would mean nothing.
MAX_SPAN_S = 1e8
#: The replay's traffic figures bin frames in 0.1 s windows, or in the least coarser ones
#: (1, 2 or 5 times a power of ten of 0.1 s) that keep a long log to this many. The peak load
#: in summary.json stays on 0.1 s windows whatever the span.
MAX_PLOT_WINDOWS = 10_000


def plot_window_s(span_s: float) -> float:
    """The window of the replay's traffic figures for a log spanning ``span_s`` seconds."""
    window = PEAK_WINDOW_S
    scale = 1
    while span_s / window > MAX_PLOT_WINDOWS:
        for factor in (2, 5, 10):
            window = PEAK_WINDOW_S * scale * factor
            if span_s / window <= MAX_PLOT_WINDOWS:
                return window
        scale *= 10
    return window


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
    if not math.isfinite(span) or span > MAX_SPAN_S:
        raise LogFormatError(
            f"{path}: timestamps run from {first:.6f} s to {float(np.max(times)):.6f} s; "
            f"no log spans more than {MAX_SPAN_S:g} s (a stray timestamp?)"
        )
    return span


def _check_not_a_run_folder(out: Path) -> None:
    """One line if ``out`` holds a run's summary.json (its ``mode`` not ``replay``)."""
    try:
        earlier = json.loads((out / "summary.json").read_text("utf-8"))
    except (OSError, ValueError):
        return  # none, or not ours: written over as before
    if isinstance(earlier, dict) and earlier.get("mode", "replay") != "replay":
        raise CanConsensusError(
            f"{out}: holds the output of a run (its summary.json); replay into another "
            "folder (--out)")


def replay(
    path: str | Path,
    *,
    dbc: str | Path | None = None,
    scenario: Scenario | str | Path | None = None,
    out_dir: str | Path | None = None,
    plots: bool = True,
    bitrate: int | None = None,
    data_bitrate: int | None = None,
) -> dict[str, Any]:
    """Decode and measure a traffic log; the :meth:`TrafficMeter.summary` figures and more.

    The scenario comes from the log's ``scenario.toml`` attachment (MCAP),
    else ``scenario`` (a Scenario, a built-in name or a TOML path; default
    ``paper``); ``bitrate`` and ``data_bitrate`` override its bus's. The DBC comes
    from ``dbc``, else the log's ``network.dbc`` attachment, else the scenario's own.
    ``dbc`` may be any DBC: one holding our message set is checked against the
    scenario; one without it gives the wire figures only (``foreign_dbc``).
    Frames the DBC does not know are counted in ``unknown_frames``; ``by_message``
    and ``by_sender`` give the wire figures per DBC message and per sender
    (:class:`MessageTraffic`, :class:`SenderTraffic` as dicts), every frame counted once
    (``unknown_frame_ids``: the IDs the DBC does not name). A damaged log gives the
    figures of the frames before the damage and a ``damage`` entry; a log without a
    single frame raises :class:`LogFormatError`.

    With ``out_dir``, writes ``summary.json`` and (``plots=True``) the PNGs, and takes
    away those of an earlier replay there that it does not write again. A folder holding
    a run's output (its summary.json) is refused: the replay would overwrite it.
    """
    p = Path(path)
    stream = read_log(p)  # checks suffix and existence first
    if out_dir is not None:
        _check_not_a_run_folder(Path(out_dir))
    attachments: dict[str, bytes] = {}
    if stream.format == "mcap":
        from canconsensus.plugins.mcap_log import read_attachments  # mcap: only here

        try:
            attachments = read_attachments(p)
        except Exception as exc:  # best effort on a damaged file
            LOG.warning("%s: attachments unreadable: %s", p, exc_line(exc))
    sc, scenario_source = _scenario_for(p, attachments, scenario)
    sc = _at_bitrate(sc, bitrate, data_bitrate)
    choice = _database_for(p, attachments, dbc, sc)
    # a worker imports matplotlib while the log is read, and the figures are drawn beside
    # this process (plot_replay's, the same files)
    with PlotPool() if out_dir is not None and plots else contextlib.nullcontext() as pool:
        meter = TrafficMeter(sc, _codec_for(choice, sc))
        tally = _Tally()
        started = time.perf_counter()
        _measure(p, stream, meter, tally)
        elapsed = time.perf_counter() - started
        damage = stream.damage
        if meter.frames == 0:
            note = f": {damage.note()}" if damage is not None else ""
            raise LogFormatError(f"{p}: no CAN frames could be read{note}")
        # The figures that depend on the scenario (bitrates, SecOC's share of a payload, the
        # accuracy) are the built-in paper's for a log that names none, whatever the run was:
        # the summary says so (and the command's headline).
        assumed = scenario is None and SCENARIO_ATTACHMENT not in attachments
        span = _check_time_span(p, meter)
        summary: dict[str, Any] = {
            "mode": "replay",
            "source": str(p),
            "format": stream.format,
            "scenario": sc.name,
            "scenario_source": scenario_source,
            "scenario_assumed": assumed,
            "dbc_source": choice.source,
            "foreign_dbc": choice.foreign,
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
        breakdown = _wire_breakdown(choice.db, tally, meter)
        summary["by_message"] = {k: v.as_dict() for k, v in breakdown.by_message.items()}
        summary["by_sender"] = {k: v.as_dict() for k, v in breakdown.by_sender.items()}
        summary["unknown_frame_ids"] = list(breakdown.unknown_ids)
        summary["elapsed_s"] = elapsed
        summary["frames_per_second_decoded"] = meter.frames / elapsed if elapsed > 0 else None
        if out_dir is not None:
            out = Path(out_dir)
            try:
                out.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise CanConsensusError(f"{out}: cannot create output folder: {exc}") from None
            previous = previous_run_files(out)
            written: list[Path] = []
            if pool is not None:
                _ask_for_figures(pool, meter, out)
                written = pool.paths()
            if plots:
                summary["plots"] = [str(x) for x in written]
            summary["files"] = sorted({p.name for p in written} | {"summary.json"})
            write_json(out / "summary.json", summary)
            # a rerun with --no-plots into the same folder: the earlier log's plots go
            remove_stale_outputs(out, previous, [*written, out / "summary.json"])
        return summary


class _ReplayFigures(NamedTuple):
    """What a replay's figures show, taken from its meter."""

    window_s: float
    bits_by_class: dict[str, list[int]]
    bitrate: float
    bits_by_bus: dict[str, list[int]]  # drawn where there are two buses or more
    t: np.ndarray  # the SENSOR frames' steps, and what they measured by agent:
    x1: np.ndarray
    x2: np.ndarray


def _replay_figures(meter: TrafficMeter, window_s: float | None) -> _ReplayFigures:
    if window_s is None:
        times = meter.frame_times()
        window_s = plot_window_s(float(times.max() - times[0]) if times.size else 0.0)
    t, x1, x2 = meter.sensor_arrays()
    return _ReplayFigures(window_s, meter.windowed(window_s), meter.scenario.bitrate,
                          meter.windowed_by_channel(window_s), t, x1, x2)


def _ask_for_figures(pool: PlotPool, meter: TrafficMeter, out_dir: Path) -> None:
    """A replay's figures to ``pool``: the traffic figures, and the measured trajectory's
    where the log has SENSOR frames."""
    figs = _replay_figures(meter, None)
    pool.bus_traffic(figs.window_s, figs.bits_by_class, figs.bitrate, out_dir, figs.bits_by_bus)
    if len(figs.t):
        pool.measured(figs.t, figs.x1, figs.x2, out_dir)


def plot_replay(
    meter: TrafficMeter, out_dir: Path, window_s: float | None = None,
    sheet: Sheet | None = None,
) -> list[Path]:
    """bits_per_second.png, bus_load.png, position_errors.png and speeds.png of a replay;
    the traffic figures on ``window_s`` windows (by default :func:`plot_window_s` of the
    log's span). All four are drawn on ``sheet`` (by default one of their own), as a
    run's figures are. (:func:`replay` draws them in a :class:`~canconsensus.report.
    plot_pool.PlotPool`'s processes, the same files.)"""
    # matplotlib only when plotting; canconsensus.report.plots selects the Agg backend.
    from canconsensus.report import plots

    figs = _replay_figures(meter, window_s)
    with contextlib.nullcontext(sheet) if sheet is not None else plots.Sheet() as page:
        paths = plots.plot_bus_traffic(figs.window_s, figs.bits_by_class, figs.bitrate,
                                       out_dir, figs.bits_by_bus, sheet=page)
        if len(figs.t):
            paths += plots.plot_measured(figs.t, figs.x1, figs.x2, out_dir, sheet=page)
    return paths
