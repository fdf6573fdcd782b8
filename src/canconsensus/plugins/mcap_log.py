"""MCAP logging of CAN traffic as a python-can writer/reader plugin.

:class:`McapWriter` and :class:`McapReader` are registered through the
``can.io.message_writer`` / ``can.io.message_reader`` entry points for the ``.mcap``
suffix, so ``can.Logger("run.mcap")`` and ``can.LogReader("run.mcap")`` use them.

File layout written by :class:`McapWriter`:

* attachments (user files, and the DBC when one is given as text or path) and metadata
  records come right after the header, so they survive a truncated (crashed) recording;
* one JSON channel ``<prefix>/frames`` (schema ``can_msgs/Frame``, a JSON-schema shaped
  like ROS ``can_msgs/Frame``) carrying every raw frame;
* with a DBC, one JSON channel ``<prefix>/decoded/<MESSAGE_NAME>`` per DBC message
  carrying the physical signal values of every frame that decodes;
* zstd-compressed chunks (capped at ``chunk_size`` bytes) that are flushed to the file
  at least every ``flush_interval`` seconds of wall time, so a killed process loses at
  most about one second of traffic.

:class:`McapReader` reads the raw frame channel back sequentially (in file order) and
tolerates truncated files: it yields every frame of every complete chunk, then stops
cleanly and records what happened in :attr:`McapReader.damaged`.

python-can imports this module for *every* ``can.Logger(...)`` and ``can.LogReader(...)``
call, whatever the file suffix, so it imports nothing heavy at module level: cantools only
when a DBC is given (as a path or text, or its :class:`~canconsensus.network.packing.
SignalPacking` when decoded channels are registered), and never numpy or the scenario.
"""

from __future__ import annotations

import io
import json
import logging
import math
import operator
import re
import struct
import threading
import time
from collections.abc import Callable, Generator, Iterator, Mapping, Sequence
from dataclasses import dataclass
from json.encoder import encode_basestring_ascii
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, BinaryIO, Self, cast

import can
from can.io.generic import BinaryIOMessageReader, BinaryIOMessageWriter
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer

if TYPE_CHECKING:
    from canconsensus.network.packing import SignalPacking

try:  # optional: chunk compression
    import zstandard
except ImportError:  # pragma: no cover - zstandard is a declared dependency
    zstandard = None  # type: ignore[assignment]

LOG = logging.getLogger(__name__)

__all__ = [
    "DBC_MEDIA_TYPE",
    "DEFAULT_DBC_ATTACHMENT",
    "FRAME_SCHEMA",
    "FRAME_SCHEMA_NAME",
    "McapReader",
    "McapWriter",
    "frame_from_json",
    "frame_from_record",
    "frame_to_json",
    "read_attachments",
    "read_metadata",
]

#: Name of the JSON schema of the raw frame channel.
FRAME_SCHEMA_NAME = "can_msgs/Frame"
#: Media type of DBC attachments.
DBC_MEDIA_TYPE = "text/x-dbc"
#: Attachment name used for a DBC given as text (or as a Database object).
DEFAULT_DBC_ATTACHMENT = "network.dbc"
#: Schema name prefix of decoded-signal channels.
DECODED_SCHEMA_PREFIX = "canconsensus/decoded/"

_JSON = "json"
_JSONSCHEMA = "jsonschema"
_CLASSIC_PAYLOAD = 8
_MAX_PAYLOAD = 64  # CAN FD

#: JSON schema of one raw frame (ROS ``can_msgs/Frame`` plus python-can extras).
FRAME_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": FRAME_SCHEMA_NAME,
    "description": "A raw CAN frame, shaped like ROS can_msgs/Frame (data padded to 8 bytes).",
    "type": "object",
    "properties": {
        "timestamp": {"type": "number", "description": "python-can timestamp, seconds"},
        "id": {"type": "integer", "minimum": 0, "maximum": 0x1FFFFFFF},
        "is_extended": {"type": "boolean"},
        "is_error": {"type": "boolean"},
        "is_rtr": {"type": "boolean"},
        "dlc": {
            "type": "integer",
            "minimum": 0,
            "maximum": _MAX_PAYLOAD,
            "description": "payload length in bytes",
        },
        "data": {
            "type": "array",
            "items": {"type": "integer", "minimum": 0, "maximum": 255},
            "minItems": _CLASSIC_PAYLOAD,
            "maxItems": _MAX_PAYLOAD,
            "description": "payload, zero-padded to at least 8 bytes; the first dlc are valid",
        },
        "channel": {"type": "string", "description": "python-can channel, or empty"},
        "is_fd": {"type": "boolean"},
        "bitrate_switch": {"type": "boolean"},
        "error_state_indicator": {"type": "boolean"},
        "is_rx": {"type": "boolean"},
    },
    "required": ["id", "is_extended", "is_error", "is_rtr", "dlc", "data"],
}

#: Errors that mark the end of readable data in a damaged/truncated file.  A truncated zstd
#: chunk typically surfaces as a bare ``struct.error`` or ``EndOfFile`` (an McapError), a
#: corrupt one as a zstd error or a CRC ``ValueError``; lz4 raises ``RuntimeError``.
_END_OF_DATA_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    struct.error,
    EOFError,
    ValueError,
    KeyError,
    IndexError,
    RuntimeError,
    MemoryError,
    ArithmeticError,  # OverflowError from absurd corrupt lengths
    TypeError,
    *((zstandard.ZstdError,) if zstandard is not None else ()),
)

#: ... plus I/O errors, e.g. seeking before the start of a file too small for a footer.
_INDEX_ERRORS: tuple[type[BaseException], ...] = (*_END_OF_DATA_ERRORS, OSError)

#: Records larger than this are treated as corruption instead of being allocated.
_RECORD_SIZE_LIMIT = 256 * 2**20


# --------------------------------------------------------------------------------------
# frame <-> JSON
# --------------------------------------------------------------------------------------


def _to_ns(timestamp: float) -> int:
    """Convert python-can seconds to non-negative integer nanoseconds (MCAP uint64)."""
    if not math.isfinite(timestamp):
        return 0
    return max(0, round(timestamp * 1e9))


def frame_to_json(msg: can.Message) -> dict[str, Any]:
    """Return the ``can_msgs/Frame`` JSON object of a python-can message."""
    data = list(msg.data)
    if len(data) < _CLASSIC_PAYLOAD:
        data.extend([0] * (_CLASSIC_PAYLOAD - len(data)))
    return {
        "timestamp": float(msg.timestamp),
        "id": int(msg.arbitration_id),
        "is_extended": bool(msg.is_extended_id),
        "is_error": bool(msg.is_error_frame),
        "is_rtr": bool(msg.is_remote_frame),
        "dlc": int(msg.dlc),
        "data": data,
        "channel": "" if msg.channel is None else str(msg.channel),
        "is_fd": bool(msg.is_fd),
        "bitrate_switch": bool(msg.bitrate_switch),
        "error_state_indicator": bool(msg.error_state_indicator),
        "is_rx": bool(msg.is_rx),
    }


def frame_from_json(obj: Mapping[str, Any], log_time: int | None = None) -> can.Message:
    """Rebuild a python-can message from a ``can_msgs/Frame`` JSON object.

    The timestamp comes from the JSON ``timestamp`` field (exact float round trip) and
    falls back to ``log_time`` (nanoseconds) when absent.
    """
    dlc = int(obj["dlc"])
    is_rtr = bool(obj.get("is_rtr", False))
    data = b"" if is_rtr else bytes(obj.get("data", ())[:dlc])
    timestamp = float(obj["timestamp"]) if "timestamp" in obj else (log_time or 0) / 1e9
    channel = obj.get("channel") or None
    return can.Message(
        timestamp=timestamp,
        arbitration_id=int(obj["id"]),
        is_extended_id=bool(obj.get("is_extended", False)),
        is_remote_frame=is_rtr,
        is_error_frame=bool(obj.get("is_error", False)),
        channel=channel,
        dlc=dlc,
        data=data,
        is_fd=bool(obj.get("is_fd", False)),
        bitrate_switch=bool(obj.get("bitrate_switch", False)),
        error_state_indicator=bool(obj.get("error_state_indicator", False)),
        is_rx=bool(obj.get("is_rx", True)),
        check=False,
    )


# The frame JSON our writer writes (``_FRAME_JSON``), matched as a whole: a reader takes
# each field from its bytes, which costs about half of json.loads and the dict. Only JSON
# that means exactly what it says matches (numbers without leading zeros, printable ASCII
# in the channel, no spaces); anything else, a foreign writer's JSON among it, goes
# through the json module as before.
_INT = rb"(0|[1-9][0-9]*)"
_FLAG = rb"(true|false)"
_FRAME_RECORD = re.compile(
    rb'\{"timestamp":(-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?),"id":' + _INT
    + rb',"is_extended":' + _FLAG + rb',"is_error":' + _FLAG + rb',"is_rtr":' + _FLAG
    + rb',"dlc":' + _INT + rb',"data":\[((?:0|[1-9][0-9]*)(?:,(?:0|[1-9][0-9]*))*)?\]'
    + rb',"channel":"([ !#-\[\]-~]*)","is_fd":' + _FLAG + rb',"bitrate_switch":' + _FLAG
    + rb',"error_state_indicator":' + _FLAG + rb',"is_rx":' + _FLAG + rb"\}"
)


def frame_from_record(data: bytes, log_time: int | None = None) -> can.Message:
    """``frame_from_json(json.loads(data), log_time)``: a frame channel's message, read
    without the json module where it is the JSON our writer writes."""
    match = _FRAME_RECORD.fullmatch(data)
    if match is None:
        return frame_from_json(json.loads(data), log_time)
    timestamp, ident, ext, err, rtr, dlc, payload, channel, fd, brs, esi, rx = match.groups()
    size = int(dlc)
    remote = rtr == b"true"
    return can.Message(
        timestamp=float(timestamp),
        arbitration_id=int(ident),
        is_extended_id=ext == b"true",
        is_remote_frame=remote,
        is_error_frame=err == b"true",
        channel=channel.decode("ascii") or None,
        dlc=size,
        data=b"" if remote or payload is None else bytes(
            [int(x) for x in payload.split(b",")[:size]]),
        is_fd=fd == b"true",
        bitrate_switch=brs == b"true",
        error_state_indicator=esi == b"true",
        is_rx=rx == b"true",
        check=False,
    )


def _finite_or_none(value: Any) -> Any:
    """Map a decoded signal value to something strict JSON can carry."""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, int):
        return value
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


# json.dumps builds a new encoder on every call when given options: one, made once.
_JSON_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False)


def _dumps(obj: Any) -> bytes:
    return _JSON_ENCODER.encode(obj).encode()


# A log's every frame goes through the two encoders below, which write what
# ``_dumps(frame_to_json(msg))`` and ``_dumps`` of the decoded signals write, byte for
# byte, from one format string: building the dict and walking it in the json module cost
# about twice as much, and the writer process spends most of its time per frame.
_FRAME_JSON = (
    '{"timestamp":%s,"id":%d,"is_extended":%s,"is_error":%s,"is_rtr":%s,"dlc":%d,'
    '"data":[%s],"channel":%s,"is_fd":%s,"bitrate_switch":%s,"error_state_indicator":%s,'
    '"is_rx":%s}'
)
_JSON_BOOL = ("false", "true")
_PADDING = bytes(_CLASSIC_PAYLOAD)
#: A byte's JSON text by its value: str() of each of a payload's bytes, looked up
_BYTE_TEXT = tuple(map(str, range(256))).__getitem__


def _frame_json(msg: can.Message) -> bytes:
    """``_dumps(frame_to_json(msg))``, made faster."""
    timestamp = float(msg.timestamp)
    if not math.isfinite(timestamp):  # the json module's own error
        return _dumps(frame_to_json(msg))
    data: bytes | bytearray = msg.data
    if len(data) < _CLASSIC_PAYLOAD:
        data = bytes(data) + _PADDING[len(data):]
    channel = "" if msg.channel is None else str(msg.channel)
    return (_FRAME_JSON % (
        float.__repr__(timestamp), int(msg.arbitration_id), _JSON_BOOL[bool(msg.is_extended_id)],
        _JSON_BOOL[bool(msg.is_error_frame)], _JSON_BOOL[bool(msg.is_remote_frame)],
        int(msg.dlc), ",".join(map(_BYTE_TEXT, data)), encode_basestring_ascii(channel),
        _JSON_BOOL[bool(msg.is_fd)], _JSON_BOOL[bool(msg.bitrate_switch)],
        _JSON_BOOL[bool(msg.error_state_indicator)], _JSON_BOOL[bool(msg.is_rx)],
    )).encode()


def _json_number(value: Any) -> str:
    """What ``_dumps`` writes for a value of :func:`_finite_or_none` (int, finite float or
    None)."""
    if value is None:
        return "null"
    if isinstance(value, int):
        return int.__repr__(value)
    return float.__repr__(value)


# --------------------------------------------------------------------------------------
# writer
# --------------------------------------------------------------------------------------


def _use_fast_chunks(writer: Writer) -> Callable[..., None] | None:
    """Give an mcap Writer the fast chunk builder of :mod:`.mcap_chunks`, where this
    mcap's layout is the one it was written for, and return the ``add_message`` that
    writes to it (None: the Writer keeps its own builder and ``add_message``)."""
    try:
        from canconsensus.plugins.mcap_chunks import use_fast_chunks
    except ImportError:  # mcap without its private _chunk_builder module
        return None
    appender = use_fast_chunks(writer)
    return None if appender is None else appender.add_message


@dataclass(frozen=True)
class _DecodedChannel:
    """A DBC message and the MCAP channel its decoded signals go to.

    ``packing`` (plain little-endian integer signals) reads the raw values
    without cantools' general decoder; cantools' own per-signal conversions
    then scale them, exactly as ``Message.decode(decode_choices=False)`` does.
    When the names are unique, ``template`` writes the JSON (``_dumps`` of the decoded
    signals, byte for byte) from ``fields``: each signal's name and its conversion, None
    for an integer signal's identity conversion, whose value is the raw integer itself
    (``%d`` in the template; the others' ``%s`` takes :func:`_json_number`). ``raw_values``
    takes the values of a message whose every signal is such an integer (most of ours)
    from the unpacked dict in one call.
    """

    message: Any  # cantools.database.can.Message
    channel_id: int
    packing: SignalPacking | None = None
    conversions: tuple[tuple[str, Any], ...] = ()
    fields: tuple[tuple[str, Any], ...] = ()
    template: str = ""
    raw_values: Callable[[Mapping[str, int]], Any] | None = None

    @classmethod
    def of(cls, message: Any, channel_id: int, packing: SignalPacking | None) -> Self:
        """The channel of ``message``, with its template where its signals' names are
        unique (else the dict keeps the last of a name: the general path)."""
        if packing is None:
            return cls(message, channel_id)
        signals = message.signals
        conversions = tuple((sig.name, sig.conversion) for sig in signals)
        names = [sig.name for sig in signals]
        if not signals or len(set(names)) != len(names):
            return cls(message, channel_id, packing, conversions)
        fields = tuple((sig.name, None if _is_integer_identity(sig) else sig.conversion)
                       for sig in signals)
        template = "{" + ",".join(
            encode_basestring_ascii(name).replace("%", "%%") + (":%d" if conv is None else ":%s")
            for name, conv in fields) + "}"
        integers = all(conv is None for _, conv in fields)
        return cls(message, channel_id, packing, conversions, fields, template,
                   operator.itemgetter(*names) if integers else None)


def _load_database(
    database: Any, dbc_path: str | Path | None, dbc_text: str | None
) -> tuple[Any, bytes | None]:
    """Return ``(cantools Database or None, DBC file bytes or None)`` from the writer kwargs."""
    given = [x is not None for x in (database, dbc_path, dbc_text)]
    if sum(given) > 1:
        raise ValueError("give at most one of database=, dbc_path=, dbc_text=")
    if dbc_path is None and dbc_text is None:
        return database, None
    import cantools  # only when a DBC is to be parsed

    if dbc_path is not None:
        raw = Path(dbc_path).read_bytes()  # attached byte for byte
        text = raw.decode("utf-8", errors="replace")
        return cantools.database.load_string(text, database_format="dbc"), raw
    if dbc_text is not None:
        db = cantools.database.load_string(dbc_text, database_format="dbc")
        return db, dbc_text.encode("utf-8")
    return database, None


def _is_integer_identity(signal: Any) -> bool:
    """A cantools signal whose decoded value is its raw integer (scale 1, offset 0)."""
    from cantools.database.conversion import IdentityConversion

    return type(signal.conversion) is IdentityConversion and not signal.is_float


class McapWriter(BinaryIOMessageWriter):
    """Write CAN frames (and optionally DBC-decoded signals) to an MCAP file.

    Usable directly or as ``can.Logger("run.mcap", **kwargs)``.

    :param file: path or binary file object to write to (truncated; append is unsupported).
    :param topic_prefix: prefix of all channel topics (default ``"/can"``).
    :param database: a cantools ``Database``; enables ``<prefix>/decoded/<NAME>`` channels.
    :param dbc_path: path of a DBC file (alternative to ``database``); also attached.
    :param dbc_text: DBC source text (alternative to ``database``); also attached.
    :param dbc_attachment_name: attachment name of the DBC (default: the file name of
        ``dbc_path``, else ``"network.dbc"``).
    :param attach_dbc: attach the DBC (for ``database=`` its ``as_dbc_string()``, best effort).
    :param attachments: ``{name: bytes | str}`` written as MCAP attachments at file start.
    :param metadata: ``{name: {key: value}}`` written as MCAP metadata records at file start.
    :param chunk_size: chunk size cap in (uncompressed) bytes, default 256 KiB.
    :param flush_interval: max wall-time seconds between chunk flushes (default 1.0);
        ``None`` or ``<= 0`` disables time-based flushing.
    :param background_flush: also flush from a helper thread while the bus is idle
        (default ``True``); otherwise flushing happens only in ``on_message_received``.
    :param compression: ``"zstd"`` (default, falls back to none if zstandard is
        missing), ``"lz4"`` or ``"none"``.
    :param clock: the monotonic clock, in seconds, that ``flush_interval`` is measured on
        (default :func:`time.monotonic`; a test can pass one it steps by hand).
    """

    def __init__(
        self,
        file: str | Path | BinaryIO | io.BufferedIOBase,
        *,
        topic_prefix: str = "/can",
        database: Any = None,
        dbc_path: str | Path | None = None,
        dbc_text: str | None = None,
        dbc_attachment_name: str | None = None,
        attach_dbc: bool = True,
        attachments: Mapping[str, bytes | str] | None = None,
        metadata: Mapping[str, Mapping[str, str]] | None = None,
        chunk_size: int = 256 * 1024,
        flush_interval: float | None = 1.0,
        background_flush: bool = True,
        compression: str = "zstd",
        append: bool = False,
        clock: Callable[[], float] = time.monotonic,
        **kwargs: Any,
    ) -> None:
        if append:
            raise ValueError("McapWriter cannot append to an existing MCAP file")
        if kwargs:
            LOG.debug("McapWriter ignores unknown keyword arguments %s", sorted(kwargs))
        # Resolve everything that can fail before the file is created/truncated.
        db, dbc_bytes = _load_database(database, dbc_path, dbc_text)
        mcap_compression = self._compression(compression)

        super().__init__(file, mode="wb")
        self._lock = threading.RLock()
        self._closed = False
        self._prefix = "/" + topic_prefix.strip("/") if topic_prefix.strip("/") else ""
        try:
            self._writer = Writer(
                cast(IO[bytes], self.file), chunk_size=chunk_size, compression=mcap_compression
            )
            self._add_message: Callable[..., None] = (
                _use_fast_chunks(self._writer) or self._writer.add_message)
            self._writer.start(profile="", library=f"canconsensus; {LIBRARY_IDENTIFIER}")
            self._write_attachments_and_metadata(
                db=db,
                dbc_bytes=dbc_bytes,
                dbc_path=dbc_path,
                dbc_name=dbc_attachment_name,
                attach_dbc=attach_dbc,
                attachments=attachments,
                metadata=metadata,
            )
            frame_schema = self._writer.register_schema(
                FRAME_SCHEMA_NAME, _JSONSCHEMA, _dumps(FRAME_SCHEMA)
            )
            self.frames_topic = f"{self._prefix}/frames"
            self._frame_channel = self._writer.register_channel(
                self.frames_topic, _JSON, frame_schema
            )
            self._decoded: dict[int, _DecodedChannel] = {}
            if db is not None:
                self._register_decoded_channels(db)
            # Make header, attachments, metadata visible on disk right away.
            self.file.flush()
        except BaseException:
            self.file.close()
            raise

        self.frame_count = 0
        self.decoded_count = 0
        self._pending = 0
        self._flush_interval = flush_interval if flush_interval and flush_interval > 0 else None
        self._clock = clock
        self._last_flush = clock()
        self._stop_event = threading.Event()
        self._flusher: threading.Thread | None = None
        if self._flush_interval is not None and background_flush:
            self._flusher = threading.Thread(
                target=self._flush_loop, name="McapWriter-flush", daemon=True
            )
            self._flusher.start()

    # -- setup -------------------------------------------------------------------------

    @staticmethod
    def _compression(name: str) -> CompressionType:
        name = name.lower()
        if name == "zstd":
            if zstandard is None:  # pragma: no cover - zstandard is a dependency
                LOG.warning("zstandard is not installed; writing uncompressed MCAP chunks")
                return CompressionType.NONE
            return CompressionType.ZSTD
        if name == "lz4":
            return CompressionType.LZ4
        if name in {"none", ""}:
            return CompressionType.NONE
        raise ValueError(f"unknown MCAP compression {name!r} (use zstd, lz4 or none)")

    def _write_attachments_and_metadata(
        self,
        *,
        db: Any,
        dbc_bytes: bytes | None,
        dbc_path: str | Path | None,
        dbc_name: str | None,
        attach_dbc: bool,
        attachments: Mapping[str, bytes | str] | None,
        metadata: Mapping[str, Mapping[str, str]] | None,
    ) -> None:
        """Write attachments and metadata right after the header (truncation-proof)."""
        now = time.time_ns()
        items: dict[str, tuple[str, bytes]] = {}
        for name, content in (attachments or {}).items():
            is_text = isinstance(content, str)
            data = content.encode("utf-8") if isinstance(content, str) else bytes(content)
            if name.lower().endswith(".dbc"):
                media = DBC_MEDIA_TYPE
            else:
                media = "text/plain" if is_text else "application/octet-stream"
            items[name] = (media, data)
        if db is not None and attach_dbc:
            name = (
                dbc_name
                or (Path(dbc_path).name if dbc_path is not None else "")
                or DEFAULT_DBC_ATTACHMENT
            )
            if dbc_bytes is None:
                try:
                    dbc_bytes = db.as_dbc_string().encode("utf-8")
                except Exception:  # best effort: not every Database is DBC-representable
                    LOG.debug("could not render database as DBC; not attaching it", exc_info=True)
            if dbc_bytes is not None and name not in items:
                items[name] = (DBC_MEDIA_TYPE, dbc_bytes)
        for name, (media, data) in items.items():
            self._writer.add_attachment(
                create_time=now, log_time=now, name=name, media_type=media, data=data
            )
        for name, record in (metadata or {}).items():
            self._writer.add_metadata(name, {str(k): str(v) for k, v in record.items()})

    def _register_decoded_channels(self, db: Any) -> None:
        """One JSON channel per DBC message, cached by arbitration id."""
        from canconsensus.network.packing import SignalPacking  # cantools: only with a DBC

        for message in db.messages:
            signals = {
                sig.name: {
                    "type": ["number", "null"],
                    **({"description": f"[{sig.unit}]"} if sig.unit else {}),
                }
                for sig in message.signals
            }
            schema = {
                "$schema": "https://json-schema.org/draft/2020-12/schema",
                "title": message.name,
                "type": "object",
                "properties": signals,
            }
            schema_id = self._writer.register_schema(
                DECODED_SCHEMA_PREFIX + message.name, _JSONSCHEMA, _dumps(schema)
            )
            channel_id = self._writer.register_channel(
                f"{self._prefix}/decoded/{message.name}",
                _JSON,
                schema_id,
                metadata={
                    "frame_id": hex(message.frame_id),
                    "is_extended": str(bool(message.is_extended_frame)).lower(),
                },
            )
            packing = SignalPacking(message) if SignalPacking.fits(message) else None
            self._decoded[int(message.frame_id)] = _DecodedChannel.of(message, channel_id,
                                                                      packing)

    def write_events(
        self, topic: str, events: Sequence[Mapping[str, Any]], *, time_key: str = "t"
    ) -> int:
        """Append JSON events (e.g. injected faults) on their own channel; returns the count.

        Each event's ``time_key`` (seconds, the frames' time base) becomes its
        log time. The channel's schema lists the keys of the first event.
        """
        if not events:
            return 0
        properties: dict[str, dict[str, Any]] = {key: {} for key in events[0]}
        schema = {
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": topic,
            "type": "object",
            "properties": properties,
        }
        with self._lock:
            if self._closed:
                return 0
            schema_id = self._writer.register_schema(
                f"canconsensus{topic}", _JSONSCHEMA, _dumps(schema)
            )
            channel_id = self._writer.register_channel(f"{self._prefix}{topic}", _JSON, schema_id)
            for event in events:
                log_time = _to_ns(float(event.get(time_key, 0.0)))
                self._writer.add_message(
                    channel_id, log_time=log_time, data=_dumps(dict(event)),
                    publish_time=log_time,
                )
        return len(events)

    # -- Listener API ------------------------------------------------------------------

    def on_message_received(self, msg: can.Message) -> None:
        """Append one frame (and its decoded signals, if any) to the current chunk."""
        log_time = _to_ns(msg.timestamp)
        payload = _frame_json(msg)
        decoded = self._decode(msg)
        with self._lock:
            if self._closed:
                LOG.debug("McapWriter: message after stop() dropped")
                return
            self._add_message(self._frame_channel, log_time, payload, log_time,
                              self.frame_count & 0xFFFFFFFF)
            self.frame_count += 1
            if decoded is not None:
                channel_id, data = decoded
                self._add_message(channel_id, log_time, data, log_time)
                self.decoded_count += 1
            self._pending += 1
            if (
                self._flush_interval is not None
                and self._clock() - self._last_flush >= self._flush_interval
            ):
                self._flush_locked()

    def _decode(self, msg: can.Message) -> tuple[int, bytes] | None:
        """Return ``(channel_id, json)`` of the decoded signals, or None."""
        if not self._decoded or msg.is_error_frame or msg.is_remote_frame:
            return None
        entry = self._decoded.get(msg.arbitration_id)
        if entry is None or bool(entry.message.is_extended_frame) != bool(msg.is_extended_id):
            return None
        data = bytes(msg.data)
        if entry.packing is not None:
            if len(data) < entry.packing.length:
                return None  # as cantools: a frame too short for its message
            raw = entry.packing.unpack(data)
            if entry.raw_values is not None:  # one value (not a tuple) for one signal
                return entry.channel_id, (entry.template % entry.raw_values(raw)).encode()
            if entry.fields:
                return entry.channel_id, (entry.template % tuple([
                    raw[name] if conversion is None else _json_number(
                        _finite_or_none(conversion.raw_to_scaled(raw[name], False)))
                    for name, conversion in entry.fields
                ])).encode()
            values = {name: conversion.raw_to_scaled(raw[name], False)
                      for name, conversion in entry.conversions}
            return entry.channel_id, _dumps({k: _finite_or_none(v) for k, v in values.items()})
        try:
            values = entry.message.decode(data, decode_choices=False)
        except Exception:  # cantools raises DecodeError, ValueError, KeyError, ...
            return None
        if not isinstance(values, dict):  # container messages decode to lists
            return None
        return entry.channel_id, _dumps({k: _finite_or_none(v) for k, v in values.items()})

    # -- flushing ----------------------------------------------------------------------

    def _flush_locked(self) -> None:
        """Close the open chunk and push it to the OS. Caller holds ``self._lock``."""
        flush = getattr(self._writer, "flush", None)
        if callable(flush):
            # mcap 1.6.0 has a public Writer.flush(): it runs the private
            # Writer.__finalize_chunk (only if the open chunk has messages), writes the
            # buffered records and flushes the stream (no fsync).
            flush()
        else:  # pragma: no cover - older mcap releases
            # Older mcap has no public flush: rely on the name-mangled private
            # Writer.__finalize_chunk (writes chunk + message indexes to the stream).
            self._writer._Writer__finalize_chunk()  # type: ignore[attr-defined]
            self.file.flush()
        self._pending = 0
        self._last_flush = self._clock()

    def flush(self) -> None:
        """Finish the current chunk and flush it to the file now."""
        with self._lock:
            if not self._closed:
                self._flush_locked()

    def _flush_loop(self) -> None:
        """Helper thread: flush pending frames even when no new frame arrives."""
        interval = self._flush_interval or 1.0
        tick = min(0.1, interval / 4)
        while not self._stop_event.wait(tick):
            with self._lock:
                if (
                    self._closed
                    or self._pending == 0
                    or self._clock() - self._last_flush < interval
                ):
                    continue
                try:
                    self._flush_locked()
                except (OSError, ValueError):
                    LOG.exception("McapWriter: background flush failed; stopping it")
                    return

    # -- teardown ----------------------------------------------------------------------

    def stop(self) -> None:
        """Write the last chunk, the summary and footer, and close the file."""
        self._stop_event.set()
        if self._flusher is not None and self._flusher is not threading.current_thread():
            self._flusher.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self.file.flush()
            finally:
                super().stop()


# --------------------------------------------------------------------------------------
# reader
# --------------------------------------------------------------------------------------


class _CountingReader:
    """``read()`` wrapper that counts consumed bytes and bounds read sizes.

    Corrupt length fields inside a record (e.g. a chunk's data length) are not checked
    against the record length by mcap, and ``BufferedReader.read(n)`` allocates ``n``
    bytes up front; so reads are clamped to the bytes left in the file (when it is
    seekable) and to the record size limit.  Works on pipes too.
    """

    def __init__(self, stream: IO[bytes]) -> None:
        self._stream = stream
        self.count = 0
        self._available: int | None = None
        try:
            if stream.seekable():
                here = stream.tell()
                self._available = stream.seek(0, io.SEEK_END) - here
                stream.seek(here)
        except (OSError, ValueError, AttributeError):
            self._available = None

    def read(self, size: int = -1) -> bytes:
        if size is None or size < 0:
            size = _RECORD_SIZE_LIMIT
        size = min(size, _RECORD_SIZE_LIMIT)
        if self._available is not None:
            size = max(0, min(size, self._available - self.count))
        data = self._stream.read(size) if size else b""
        self.count += len(data)
        return data


def _check_chunk(chunk: Chunk) -> None:
    """Reject chunks whose sizes are implausible before anything is decompressed.

    mcap hands ``uncompressed_size`` to zstd as the output bound, and zstd trusts the
    frame header's content size, so a corrupt header could otherwise allocate gigabytes.
    """
    if chunk.uncompressed_size > _RECORD_SIZE_LIMIT:
        raise McapError(f"chunk claims {chunk.uncompressed_size} uncompressed bytes")
    if chunk.compression == "zstd" and zstandard is not None:
        content_size = zstandard.frame_content_size(chunk.data)
        if content_size >= 0 and content_size != chunk.uncompressed_size:
            raise McapError(
                f"zstd frame holds {content_size} bytes, chunk claims {chunk.uncompressed_size}"
            )


def _fast_reading() -> tuple[type[StreamReader], Callable[..., list[Any]]]:
    """The stream reader and chunk reader of :mod:`.mcap_chunks`, where this mcap has the
    private parts they use, else mcap's own (the same records, more slowly)."""
    try:
        from canconsensus.plugins.mcap_chunks import IndexSkippingStreamReader, read_chunk
    except ImportError:  # mcap without its private modules
        return StreamReader, breakup_chunk
    return IndexSkippingStreamReader, read_chunk


def _iter_records(
    counter: _CountingReader, *, validate_crcs: bool, fast: bool = True
) -> Generator[Any, None, None]:
    """Top-level records, with chunks checked and expanded into their inner records
    (``fast``: through :func:`_fast_reading`'s readers)."""
    reader, chunk_records = _fast_reading() if fast else (StreamReader, breakup_chunk)
    stream = reader(
        counter,  # type: ignore[arg-type]
        emit_chunks=True,
        validate_crcs=validate_crcs,
        record_size_limit=_RECORD_SIZE_LIMIT,
    )
    for record in stream.records:
        if isinstance(record, Chunk):
            _check_chunk(record)
            yield from chunk_records(record, validate_crc=validate_crcs)
        else:
            yield record


class McapReader(BinaryIOMessageReader):
    """Iterate the raw CAN frames of an MCAP file as ``can.Message`` in file order.

    Usable directly or as ``can.LogReader("run.mcap")``.  Truncated or damaged files are
    read up to the last complete chunk; then iteration stops without raising,
    :attr:`damaged` describes where, and a warning is logged.

    :param file: path or binary file object to read from.
    :param topic: topic of the frame channel; default: every channel whose schema is
        ``can_msgs/Frame`` (whatever topic prefix the writer used).
    :param validate_crcs: check chunk CRCs (default ``True``).
    """

    def __init__(
        self,
        file: str | Path | BinaryIO | io.BufferedIOBase,
        *,
        topic: str | None = None,
        validate_crcs: bool = True,
        **kwargs: Any,
    ) -> None:
        if kwargs:
            LOG.debug("McapReader ignores unknown keyword arguments %s", sorted(kwargs))
        super().__init__(file, mode="rb")
        self.topic = topic
        self.validate_crcs = validate_crcs
        #: ``None`` for an intact file, else a description of where reading stopped.
        self.damaged: str | None = None
        #: Frames yielded by the last iteration.
        self.frames_read = 0
        #: Frames on the frame channel that could not be parsed (skipped).
        self.frames_skipped = 0

    #: Read through :mod:`.mcap_chunks`' readers (False: mcap's own, as the tests compare).
    _fast_records = True

    def _is_frame_channel(self, channel: Channel, schemas: Mapping[int, Schema]) -> bool:
        if self.topic is not None:
            return channel.topic == self.topic
        schema = schemas.get(channel.schema_id)
        return schema is not None and schema.name == FRAME_SCHEMA_NAME

    def __iter__(self) -> Iterator[can.Message]:
        counter = _CountingReader(cast(IO[bytes], self.file))
        schemas: dict[int, Schema] = {}
        frame_channels: set[int] = set()
        self.damaged = None
        self.frames_read = 0
        self.frames_skipped = 0
        good_offset = 0
        # Infinite-loop guard: every top-level record consumes >= 9 bytes, and one chunk
        # cannot hold more than limit/31 records (31 bytes = smallest message record).
        stall_limit = _RECORD_SIZE_LIMIT // 31 + 1
        stalled = 0
        last_count = -1
        records = _iter_records(counter, validate_crcs=self.validate_crcs,
                                fast=self._fast_records)
        while True:
            try:
                record = next(records)
            except StopIteration:
                break
            except _END_OF_DATA_ERRORS as exc:
                self._mark_damaged(
                    f"truncated after {good_offset} bytes, {self.frames_read} frames read "
                    f"({type(exc).__name__}: {str(exc) or 'end of data'})"
                )
                break
            except Exception as exc:  # a damaged file must never break iteration
                self._mark_damaged(
                    f"unreadable after {good_offset} bytes, {self.frames_read} frames read "
                    f"(unexpected {type(exc).__name__}: {exc})"
                )
                break
            if counter.count == last_count:
                stalled += 1
                if stalled > stall_limit:
                    self._mark_damaged(
                        f"reader stalled at {good_offset} bytes, {self.frames_read} frames read"
                    )
                    break
            else:
                stalled = 0
                last_count = counter.count
            good_offset = counter.count

            if isinstance(record, Message):
                if record.channel_id not in frame_channels:
                    continue
                try:
                    msg = frame_from_record(record.data, record.log_time)
                except (ValueError, KeyError, TypeError, AttributeError):
                    self.frames_skipped += 1
                    continue
                self.frames_read += 1
                yield msg
            elif isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel) and self._is_frame_channel(record, schemas):
                frame_channels.add(record.id)
        records.close()
        if self.frames_skipped:
            LOG.warning("%s: skipped %d malformed frames", self._name(), self.frames_skipped)
        # Like python-can's own readers: a fully consumed reader releases its file.
        self.stop()

    def _name(self) -> str:
        return str(getattr(self.file, "name", "<stream>"))

    def _mark_damaged(self, reason: str) -> None:
        self.damaged = reason
        LOG.warning("%s: damaged MCAP file, %s", self._name(), reason)


# --------------------------------------------------------------------------------------
# attachments / metadata helpers
# --------------------------------------------------------------------------------------


def _scan_records(path: str | Path, kind: type) -> list[Any]:
    """Linear best-effort scan for top-level records of ``kind`` (chunks not decompressed)."""
    found: list[Any] = []
    with Path(path).open("rb") as fh:
        records = StreamReader(
            _CountingReader(fh),  # type: ignore[arg-type]
            emit_chunks=True,
            record_size_limit=_RECORD_SIZE_LIMIT,
        ).records
        try:
            for record in records:
                if isinstance(record, kind):
                    found.append(record)
        except Exception as exc:  # best effort on damaged files
            LOG.debug("%s: record scan stopped early: %r", path, exc)
    return found


def _indexed_records(path: str | Path, kind: type) -> list[Any] | None:
    """Records of ``kind`` via the summary index, or None if the file has no usable index."""
    with Path(path).open("rb") as fh:
        try:
            reader = make_reader(fh)
            if reader.get_summary() is None:
                return None
            if kind is Attachment:
                return list(reader.iter_attachments())
            return list(reader.iter_metadata())
        except _INDEX_ERRORS:
            return None


def read_attachments(path: str | Path) -> dict[str, bytes]:
    """Return ``{name: data}`` of all attachments (best effort on truncated files)."""
    records = _indexed_records(path, Attachment)
    if records is None:
        records = _scan_records(path, Attachment)
    return {att.name: bytes(att.data) for att in records}


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    """Return ``{name: {key: value}}`` of all metadata records (best effort on truncation)."""
    records = _indexed_records(path, Metadata)
    if records is None:
        records = _scan_records(path, Metadata)
    return {rec.name: dict(rec.metadata) for rec in records}
