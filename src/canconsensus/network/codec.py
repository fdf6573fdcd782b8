"""Frames in and out: a node's quantities encoded into CAN frames through the DBC and back.

For messages of plain little-endian integer signals (all of ours)
:class:`~canconsensus.network.packing.SignalPacking` reads each signal's start bit, length
and sign off the cantools message and packs the frame as one integer, held byte for byte
equal to cantools by the tests; any other layout goes through cantools itself. Written by
hand because cantools' general code path is several times slower per frame, and every node
encodes or decodes every frame it handles.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from copy import deepcopy
from typing import TYPE_CHECKING, Any, Final, NamedTuple, cast

import can
from can.message import Message as CanMessage
from cantools.database.can import Database, Message
from mypy_extensions import mypyc_attr

from canconsensus.network.e2e import e2e_crc, e2e_crc_for
from canconsensus.network.ids import (
    CMD_BASE,
    COUNTER_BITS,
    COUNTER_MOD,
    REFRESH_BASE,
    SENSOR_BASE,
    STATE_BASE,
    SYNC_COUNTER_BITS,
    SYNC_ID,
    MessageClass,
    sender_of,
)
from canconsensus.network.packing import SignalPacking
from canconsensus.scenario.model import Scenario

if TYPE_CHECKING:  # the SecOC module (and cryptography) only where frames are signed
    from canconsensus.network.secoc import SecocSender

__all__ = ["CatalogueEntry", "Decoded", "FrameCodec", "SentFrame", "sent_frame"]

#: The message classes the codec reads (by the DBC message's name before ``_``).
_KINDS = {kind.value: kind for kind in (
    MessageClass.SYNC, MessageClass.STATE, MessageClass.REFRESH, MessageClass.CMD,
    MessageClass.SENSOR,
)}


class Decoded(NamedTuple):
    """One frame read through the DBC (a tuple: cheap to make for every frame received)."""

    kind: MessageClass  # SYNC, STATE, REFRESH, CMD, SENSOR
    agent: int  # agent index (0 for SYNC)
    values: dict[str, Any]  # raw signal values by short name (COUNTER, BETA, POS, ...)
    crc_ok: bool | None = None  # E2E check of a protected frame (None: unprotected)


# Final: compiled, a C static rather than a look-up in the module dict (once per frame)
_new_decoded: Final = tuple.__new__
#: decoded frames kept per message: every receiver of a frame decodes the same bytes, and
#: on python-can's virtual bus each gets a copy of its own (the meter reads SYNC and SENSOR
#: frames again a poll later)
_RECENT_PER_MESSAGE: Final = 64


def _no_unpack(data: bytes) -> dict[str, Any] | None:  # pragma: no cover - replaced in init
    return None


class CatalogueEntry(NamedTuple):
    """A message the codec reads: frame ID, kind and agent (0 for SYNC)."""

    frame_id: int
    kind: MessageClass
    agent: int


class _MessageEntry(NamedTuple):
    """What the codec keeps of one DBC message."""

    message: Message
    kind: MessageClass
    agent: int
    short: dict[str, str]  # signal name -> short name (COUNTER, BETA, POS, ...)
    length: int  # the message's bytes (cantools' Message.length is a property: per frame)
    #: the values of a frame's bytes (:meth:`SignalPacking.unpack`, or through cantools)
    unpack: Callable[[bytes], dict[str, Any] | None]
    protected: bool  # E2E: a CRC and counter to check
    #: the latest frames' bytes -> what they decoded to (see FrameCodec.decode_data)
    recent: dict[bytes, Decoded]


class _TxPlan(NamedTuple):
    """How the codec builds one message's frames, looked up once per frame."""

    encode: Callable[[dict[str, Any]], bytes]  # values by short name -> bytes
    protected: bool  # E2E: write the CRC
    crc_in_byte0: bool  # the CRC is byte 0: written over the encoded bytes, no re-encode
    secured: bool  # SecOC: an authenticator after the payload


@mypyc_attr(native_class=False)
class SentFrame(CanMessage):  # from can.message: mypyc 1.19 needs the module named
    """A frame this package builds to send: a ``can.Message`` that copies itself cheaply.

    python-can's virtual bus deep-copies a sent frame once for every other bus on the
    channel. ``can.Message.__deepcopy__`` runs the constructor and ``copy.deepcopy`` of the
    payload, and a bytearray's deep copy goes through ``__reduce_ex__`` and copyreg: in
    py-spy, the paper run on the virtual bus spent some 45% of its time in those copies.
    This copy is the same value made directly: a plain ``can.Message`` (not a SentFrame),
    every attribute as python-can's copy has it and a bytearray of its own, so receivers
    see exactly what they saw before.
    """

    __slots__ = ()

    def __deepcopy__(self, memo: dict[int, Any] | None) -> can.Message:
        copy = _new_can_message(can.Message)
        copy.timestamp = self.timestamp
        copy.arbitration_id = self.arbitration_id
        copy.is_extended_id = self.is_extended_id
        copy.is_remote_frame = self.is_remote_frame
        copy.is_error_frame = self.is_error_frame
        copy.channel = deepcopy(self.channel, memo)
        copy.dlc = self.dlc
        copy.data = bytearray(self.data)
        copy.is_fd = self.is_fd
        copy.is_rx = self.is_rx
        copy.bitrate_switch = self.bitrate_switch
        copy.error_state_indicator = self.error_state_indicator
        return copy


_new_can_message: Final = CanMessage.__new__


_SENT_FRAME: Final = SentFrame
_DECODED: Final = Decoded  # (compiled, a C static: the class is named once per frame)


def sent_frame(frame_id: int, data: bytes, timestamp: float, fd: bool = False,
               brs: bool = False) -> SentFrame:
    """``SentFrame(arbitration_id=frame_id, data=data, is_extended_id=False,
    timestamp=timestamp, is_fd=fd, bitrate_switch=brs)``, every attribute as that
    constructor sets it, without its keyword parsing (once for every frame a node sends)."""
    frame: SentFrame = _new_can_message(_SENT_FRAME)
    frame.timestamp = timestamp
    frame.arbitration_id = frame_id
    frame.is_extended_id = False
    frame.is_remote_frame = False
    frame.is_error_frame = False
    frame.channel = None
    frame.is_fd = fd
    frame.is_rx = True  # can.Message's default
    frame.bitrate_switch = brs
    frame.error_state_indicator = False
    frame.data = bytearray(data)
    frame.dlc = len(data)
    return frame


@mypyc_attr(allow_interpreted_subclasses=True)  # compiled; replay's site codec extends it
class FrameCodec:
    """Encode a node's quantities into frames and decode frames back, through the DBC.

    Values are raw integers (``scaling=False``); the physical meaning (k,
    steps, resolutions) is applied by the pure-math layer, identically in
    the reference loop. Every value is range-checked before it gets here
    (codebooks and clamps), so encoding does not check again (cantools'
    ``strict=False``). Messages of plain little-endian integer signals go
    through :class:`SignalPacking`; anything else (float32 signals, a loaded DBC
    laid out otherwise) through cantools itself.
    """

    def __init__(self, db: Database, scenario: Scenario) -> None:
        self.db = db
        self.scenario = scenario
        self._by_id: dict[int, _MessageEntry] = {}
        self._full: dict[int, dict[str, str]] = {}
        self._packing: dict[int, SignalPacking] = {}
        self._protected: set[int] = set()
        self._crc: dict[int, Any] = {}  # frame ID -> CRC of bytes 1.. (counter in byte 1)
        self._crc_in_byte0: set[int] = set()
        for m in db.messages:
            prefix_name, _, number = m.name.partition("_")
            kind = _KINDS.get(prefix_name)
            if kind is None:
                continue
            agent = int(number) if number.isdigit() else 0
            prefix = f"{m.name}_"
            short = {sig.name: sig.name[len(prefix):] for sig in m.signals}
            # (unpack and protected are filled in below, once every table is built)
            self._by_id[m.frame_id] = _MessageEntry(m, kind, agent, short, m.length,
                                                    _no_unpack, False, {})
            self._full[m.frame_id] = {v: k for k, v in short.items()}
            if SignalPacking.fits(m):
                self._packing[m.frame_id] = SignalPacking(m, short)
            if "CRC" in short.values():
                self._protected.add(m.frame_id)
                crc = m.get_signal_by_name(f"{m.name}_CRC")
                if (crc.start, crc.length, crc.byte_order, crc.is_signed) == (
                    0, 8, "little_endian", False
                ):
                    self._crc_in_byte0.add(m.frame_id)
                cnt = m.get_signal_by_name(f"{m.name}_CNT")
                if (cnt.start, cnt.length, cnt.byte_order) == (8, COUNTER_BITS, "little_endian"):
                    self._crc[m.frame_id] = e2e_crc_for(m.frame_id)
        # SecOC: frame ID -> the payload's length (the authenticator follows it), and the
        # signers (one per sending node) once keys are given (sign_with)
        self._payload_len: dict[int, int] = {}
        for frame_id, entry in self._by_id.items():
            if "MAC" in entry.short.values():
                fv = entry.message.get_signal_by_name(f"{entry.message.name}_FV")
                self._payload_len[frame_id] = fv.start // 8
        # frame ID -> (end of the CRC's coverage, or None: the frame's end; the CRC of
        # bytes 1.. of a counter in byte 1, or None: the general e2e_crc)
        self._crc_plan: dict[int, tuple[int | None, Any]] = {
            frame_id: (self._payload_len.get(frame_id), self._crc.get(frame_id))
            for frame_id in self._protected}
        self._tx: dict[int, _TxPlan] = {}
        for frame_id, entry in self._by_id.items():
            packing = self._packing.get(frame_id)
            protected = frame_id in self._protected
            self._tx[frame_id] = _TxPlan(
                packing.pack if packing is not None else self._cantools_encoder(frame_id),
                protected, frame_id in self._crc_in_byte0, frame_id in self._payload_len)
            self._by_id[frame_id] = entry._replace(
                unpack=(packing.unpack if packing is not None
                        else self._cantools_decoder(entry.message, entry.short)),
                protected=protected)
        self._signers: dict[str, SecocSender] | None = None
        self._float_states = scenario.state_coding == "float32"
        # CAN FD frames (the DBC marks them so; the scenario says whether BRS is set)
        self._fd = any(m.is_fd for m in db.messages)
        self._brs = scenario.brs
        # the frame decode() saw last, its bytes then and what they decoded to
        self._last_msg: can.Message | None = None
        self._last_id = -1
        self._last_data = b""
        self._last_decoded: Decoded | None = None

    def _crc_of(self, frame_id: int, data: bytes, counter: int) -> int:
        # over the payload after the CRC byte (an authenticator after it is not covered:
        # it is computed over the payload, CRC included)
        end, fast = self._crc_plan[frame_id]
        body = data[1:end]
        if fast is not None:
            return int(fast(body))
        return e2e_crc(frame_id, body, counter)

    def _cantools_encoder(self, frame_id: int) -> Callable[[dict[str, Any]], bytes]:
        """Encode through cantools: a layout :class:`SignalPacking` does not pack."""
        m = self._by_id[frame_id].message
        full = self._full[frame_id]

        def encode(values: dict[str, Any]) -> bytes:
            return bytes(m.encode({full[k]: v for k, v in values.items()}, scaling=False,
                                  padding=False, strict=False))

        return encode

    @staticmethod
    def _cantools_decoder(
        m: Message, short: dict[str, str]
    ) -> Callable[[bytes], dict[str, Any] | None]:
        """Decode through cantools (None: bytes the DBC cannot read)."""

        def unpack(data: bytes) -> dict[str, Any] | None:
            try:
                # Not a container message and no choices or scaling: raw numbers by name.
                raw = cast(
                    "dict[str, int | float]", m.decode(data, decode_choices=False, scaling=False)
                )
            except Exception:  # a frame off the bus that the DBC cannot read
                return None
            return {short[name]: value for name, value in raw.items()}

        return unpack

    # -- SecOC ---------------------------------------------------------------
    @property
    def secured(self) -> bool:
        """Whether the DBC's frames carry a SecOC authenticator (FV and MAC signals)."""
        return bool(self._payload_len)

    def sign_with(self, keys: Mapping[str, bytes], mac_bits: int, freshness_bits: int,
                  counter_bits: int = 4) -> None:
        """Authenticate the frames of every sender in ``keys`` (node name -> AES-128 key);
        frames of other senders get a zero authenticator (as an attacker's would fail)."""
        from canconsensus.network.secoc import SecocConfig, SecocSender

        config = SecocConfig(mac_bits=mac_bits, freshness_bits=freshness_bits,
                             counter_bits=counter_bits)
        self._signers = {node: SecocSender(config, key, node) for node, key in keys.items()}

    def payload_length(self, frame_id: int) -> int | None:
        """Bytes before a secured frame's authenticator (None: the frame has none)."""
        return self._payload_len.get(frame_id)

    def authenticator(self, frame_id: int, data: bytes,
                      values: Mapping[str, Any]) -> tuple[str, bytes, int, int] | None:
        """(sender, payload, truncated freshness, truncated MAC) of a secured frame of ours,
        as a receiver verifies it; None for a frame without an authenticator."""
        length = self._payload_len.get(frame_id)
        sender = sender_of(frame_id)
        if length is None or sender is None:
            return None
        return sender, data[:length], int(values["FV"]), int(values["MAC"])

    def _authenticate(self, frame_id: int, data: bytes, step: int) -> bytes:
        """``data`` with its sender's freshness value and MAC written after the payload."""
        length = self._payload_len[frame_id]
        sender = sender_of(frame_id)
        signer = None if self._signers is None or sender is None else self._signers.get(sender)
        if signer is None:
            return data
        fv, mac = signer.authenticate(frame_id, data[:length], step)
        fb = signer.config.freshness_bits
        trailer = (fv | (mac << fb)).to_bytes(-(-(fb + signer.config.mac_bits) // 8), "little")
        return data[:length] + trailer + data[length + len(trailer):]

    def _frame(self, frame_id: int, values: dict[str, Any], timestamp: float,
               step: int = 0) -> can.Message:
        """A frame of raw values by short signal name (the CRC, if any, is filled in, and
        the SecOC authenticator of ``step``'s next frame of its sender)."""
        encode, protected, crc_in_byte0, secured = self._tx[frame_id]
        if secured:
            values["FV"] = values["MAC"] = 0
        if protected:
            values["CRC"] = 0
            data = encode(values)
            crc = self._crc_of(frame_id, data, values["CNT"])
            if crc_in_byte0:
                # The DBC puts the CRC in byte 0 (bits 0-7, little endian): writing the
                # byte is what a second encode would do, at half the cost.
                data = bytes((crc,)) + data[1:]
            else:
                values["CRC"] = crc
                data = encode(values)
        else:
            data = encode(values)
        if secured and self._signers is not None:
            data = self._authenticate(frame_id, data, step)
        return sent_frame(frame_id, data, timestamp, self._fd, self._fd and self._brs)

    def sync(self, step: int, beta: int, timestamp: float) -> can.Message:
        return self._frame(
            SYNC_ID, {"COUNTER": step % (1 << SYNC_COUNTER_BITS), "BETA": beta}, timestamp,
            step,
        )

    def state(
        self, agent: int, step: int, beta: int, c1: int | float, c2: int | float,
        saturated: bool,
        timestamp: float,
    ) -> can.Message:
        if self._float_states:
            values: dict[str, Any] = {"POS": c1, "VEL": c2}
        else:
            values = {"BETA": beta, "SAT": int(saturated), "CNT": step % COUNTER_MOD,
                      "POS": int(c1), "VEL": int(c2)}
        return self._frame(STATE_BASE + agent, values, timestamp, step)

    def refresh(
        self, agent: int, step: int, raw_position: int, raw_velocity: int, timestamp: float
    ) -> can.Message:
        return self._absolute(REFRESH_BASE + agent, step, raw_position, raw_velocity, timestamp)

    def _absolute(
        self, frame_id: int, step: int, raw_position: int, raw_velocity: int, timestamp: float
    ) -> can.Message:
        """A REFRESH or SENSOR frame: counter and absolute position and velocity (raw)."""
        return self._frame(
            frame_id, {"CNT": step % COUNTER_MOD, "POS": raw_position, "VEL": raw_velocity},
            timestamp, step,
        )

    def cmd(
        self, agent: int, step: int, beta: int, index: int, saturated: bool, timestamp: float
    ) -> can.Message:
        return self._frame(
            CMD_BASE + agent,
            {"BETA": beta, "SAT": int(saturated), "CNT": step % COUNTER_MOD, "Q": index},
            timestamp, step,
        )

    def sensor(
        self, agent: int, step: int, raw_position: int, raw_velocity: int, timestamp: float
    ) -> can.Message:
        return self._absolute(SENSOR_BASE + agent, step, raw_position, raw_velocity, timestamp)

    def decode(self, msg: can.Message) -> Decoded | None:
        """Raw values of a known frame by short signal name; None for unknown or malformed.

        Every receiver of a frame decodes the same bytes, so results are kept
        for the most recent frames (the values are shared: read them, do not
        change them).
        """
        if (msg is self._last_msg and msg.data == self._last_data
                and msg.arbitration_id == self._last_id):
            # the same frame again (the timed bus hands every receiver one shared copy)
            return self._last_decoded
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        data = bytes(msg.data)
        decoded = self.decode_data(msg.arbitration_id, data)
        self._last_msg, self._last_id, self._last_data = msg, msg.arbitration_id, data
        self._last_decoded = decoded
        return decoded

    def decode_data(self, arbitration_id: int, data: bytes) -> Decoded | None:
        """:meth:`decode` of a standard data frame given by its ID and bytes."""
        entry = self._by_id.get(arbitration_id)
        if entry is None:
            return None
        # A cache per message, keyed by the bytes alone: no (ID, bytes) tuple to build and
        # hash for every frame, and small tables, cleared whole when full.
        recent = entry.recent
        cached = recent.get(data)
        if cached is not None:
            return cached
        decoded = self._decode(entry, arbitration_id, data)
        if decoded is not None:
            if len(recent) >= _RECENT_PER_MESSAGE:
                recent.clear()
            recent[data] = decoded
        return decoded

    def _decode(
        self, entry: _MessageEntry, arbitration_id: int, data: bytes
    ) -> Decoded | None:
        if len(data) < entry.length:
            return None
        values = entry.unpack(data)
        if values is None:
            return None
        crc_ok = None
        if entry.protected:
            crc_ok = self._crc_of(arbitration_id, data, int(values["CNT"])) == values["CRC"]
        # tuple.__new__: a NamedTuple's own __new__ is a Python function (once per frame)
        return _new_decoded(_DECODED, (entry.kind, entry.agent, values, crc_ok))

    def knows(self, arbitration_id: int) -> bool:
        return arbitration_id in self._by_id

    def catalogue(self) -> list[CatalogueEntry]:
        """(ID, kind, agent) of every message the codec reads."""
        return [CatalogueEntry(i, e.kind, e.agent) for i, e in self._by_id.items()]
