"""The CAN face of a scenario: DBC generation and loading (cantools), frames in and out.

Message set (11-bit IDs; a lower ID wins arbitration):

=========  ===========  ==========================================================
ID         name         content
=========  ===========  ==========================================================
0x080      SYNC         step counter (16 bit) and the zoom epoch beta (CANopen SYNC)
0x100 + i  STATE_i      agent i's state codewords, beta, saturation flag, counter
0x180 + i  REFRESH_i    agent i's absolute state (``refresh_steps`` > 0): resets estimates
0x200 + i  CMD_i        follower i's input codeword k q(u_i/k), beta, flag, counter
0x300 + i  SENSOR_i     hanging point i's measured position and velocity, counter
=========  ===========  ==========================================================

SYNC opens a step and outranks everything. STATE outranks CMD and SENSOR:
it is the consensus traffic of the backbone, while CMD and SENSOR are plant
I/O that a site keeps local (``plant_io = "separate"`` puts them on a
second bus). Every frame of step n carries ``n mod 16`` in a 4-bit counter,
so a receiver files each frame under its step whatever order the bus
delivers them in, and tells a late frame from a current one.

The DBC is the single source of truth at run time: nodes encode and decode
every frame through the cantools message objects built (or loaded) here.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple, cast

import can
import cantools
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.conversion import BaseConversion

from .e2e import e2e_crc, e2e_crc_for
from .errors import DbcError
from .scenario import Scenario
from .statecodec import (
    REFRESH_POSITION_BITS,
    REFRESH_POSITION_RESOLUTION,
    REFRESH_VELOCITY_BITS,
    REFRESH_VELOCITY_RESOLUTION,
)

__all__ = [
    "CMD_BASE",
    "REFRESH_BASE",
    "SENSOR_BASE",
    "STATE_BASE",
    "SYNC_ID",
    "FrameCodec",
    "SignalPacking",
    "build_database",
    "dbc_text",
    "load_database",
    "message_class",
]

SYNC_ID = 0x080
STATE_BASE = 0x100
REFRESH_BASE = 0x180
CMD_BASE = 0x200
SENSOR_BASE = 0x300
COUNTER_BITS = 4
COUNTER_MOD = 1 << COUNTER_BITS
BETA_BITS = 8
SYNC_COUNTER_BITS = 16

PLANT = "PLANT"
LEADER = "LEADER"
LOGGER = "LOGGER"


def agent_node(i: int) -> str:
    return LEADER if i == 0 else f"FOLLOWER_{i}"


def message_class(arbitration_id: int) -> str:
    """SYNC, STATE (REFRESH included), CMD or SENSOR by ID range; OTHER for anything else."""
    if arbitration_id == SYNC_ID:
        return "SYNC"
    for base, name in ((STATE_BASE, "STATE"), (CMD_BASE, "CMD"), (SENSOR_BASE, "SENSOR")):
        if base <= arbitration_id < base + 0x100:
            return name
    return "OTHER"


class _Layout:
    """Little-endian signals packed from bit 0 upwards."""

    def __init__(self) -> None:
        self.start = 0
        self.signals: list[Signal] = []

    def add(
        self,
        name: str,
        length: int,
        *,
        signed: bool,
        comment: str,
        receivers: list[str],
        scale: float = 1.0,
        unit: str | None = None,
        is_float: bool = False,
    ) -> None:
        if signed and not is_float:
            lo, hi = -(1 << (length - 1)), (1 << (length - 1)) - 1
        elif is_float:
            lo, hi = None, None
        else:
            lo, hi = 0, (1 << length) - 1
        minimum = None if lo is None else lo * scale
        maximum = None if hi is None else hi * scale
        self.signals.append(
            Signal(
                name,
                self.start,
                length,
                "little_endian",
                is_signed=signed,
                conversion=BaseConversion.factory(scale=scale, offset=0, is_float=is_float),
                minimum=minimum,
                maximum=maximum,
                unit=unit,
                comment=comment,
                receivers=sorted(receivers),
            )
        )
        self.start += length

    @property
    def length(self) -> int:
        """The smallest DLC that holds every signal."""
        return max(1, math.ceil(self.start / 8))


def _counter(lay: _Layout, prefix: str, receivers: list[str], e2e: bool = False) -> None:
    if e2e:
        lay.add(f"{prefix}_CRC", 8, signed=False, receivers=receivers,
                comment="E2E Profile 1 CRC-8 (SAE J1850, poly 0x1D) over the data ID "
                "(frame ID, low byte first) and bytes 1.. of the frame.")
        lay.add(f"{prefix}_CNT", COUNTER_BITS, signed=False, receivers=receivers,
                comment="E2E alive counter: the SYNC step modulo 16 this frame belongs to.")
        return  # the signals go on in byte 1's high nibble, which the CRC covers
    lay.add(f"{prefix}_CNT", COUNTER_BITS, signed=False, receivers=receivers,
            comment="Step counter modulo 16: the SYNC step this frame belongs to.")


def build_database(scenario: Scenario) -> Database:
    """The DBC of a scenario, built with cantools' database objects."""
    s = scenario
    n_agents = s.graph.n_agents
    followers = [agent_node(i) for i in range(1, n_agents)]
    agents = [agent_node(i) for i in range(n_agents)]
    sensor_consumers = {i: [agent_node(i), LOGGER] for i in range(n_agents)}
    q = s.make_quantizer()
    nodes = [
        Node(PLANT, comment="Plant simulator of every hanging point; SYNC master and zoom "
             "coordinator (it owns virtual time)."),
        Node(LEADER, comment="Controller of hanging point 0, the leader (constant speed)."),
        *[Node(f, comment=f"Distributed controller of hanging point {f.split('_')[1]}.")
          for f in followers],
        Node(LOGGER, comment="Records every frame and measures bits on the wire."),
    ]
    messages: list[Message] = []

    lay = _Layout()
    everyone = [*agents, LOGGER]
    lay.add("SYNC_COUNTER", SYNC_COUNTER_BITS, signed=False, receivers=everyone,
            comment="Control step counter, wraps at 65536. SYNC opens step n at t = n h.")
    lay.add("SYNC_BETA", BETA_BITS, signed=True, receivers=everyone,
            comment="Zoom epoch beta of this step: k = k0 * pi**beta.")
    messages.append(Message(SYNC_ID, "SYNC", lay.length, lay.signals, senders=[PLANT],
                            comment="Opens a control step (highest priority).", cycle_time=None))

    for j in range(n_agents):
        lay = _Layout()
        rx = sorted({agent_node(i) for i in s.graph.out_neighbours(j)} | {LOGGER, PLANT})
        p = f"STATE_{j}"
        if s.state_coding == "float32":
            lay.add(f"{p}_POS", 32, signed=True, is_float=True, unit="m", receivers=rx,
                    comment=f"Position of agent {j}, IEEE single (float32 baseline).")
            lay.add(f"{p}_VEL", 32, signed=True, is_float=True, unit="m/s", receivers=rx,
                    comment=f"Velocity of agent {j}, IEEE single (float32 baseline).")
        else:
            c = s.differential
            if s.e2e:
                _counter(lay, p, rx, e2e=True)
            lay.add(f"{p}_BETA", BETA_BITS, signed=True, receivers=rx,
                    comment="Zoom epoch the codewords were encoded with.")
            lay.add(f"{p}_SAT", 1, signed=False, receivers=rx,
                    comment="1 when an innovation saturated its codeword (asks for zoom-out).")
            if not s.e2e:
                _counter(lay, p, rx)
            lay.add(f"{p}_POS", c.position_bits, signed=True, receivers=rx,
                    comment=f"Position innovation codeword of agent {j}: (x1 - prediction) / "
                    f"(k * {c.position_step!r} m), differential coding.")
            lay.add(f"{p}_VEL", c.velocity_bits, signed=True, receivers=rx,
                    comment=f"Velocity innovation codeword of agent {j}: (x2 - prediction) / "
                    f"(k * {c.velocity_step!r} m/s), differential coding.")
        messages.append(Message(STATE_BASE + j, p, lay.length, lay.signals,
                                senders=[agent_node(j)],
                                comment=f"State of agent {j} for its neighbours."))
        if s.refresh_steps:
            lay = _Layout()
            p = f"REFRESH_{j}"
            _counter(lay, p, rx, e2e=s.e2e)
            lay.add(f"{p}_POS", REFRESH_POSITION_BITS, signed=True,
                    scale=REFRESH_POSITION_RESOLUTION, unit="m", receivers=rx,
                    comment=f"Absolute position of agent {j}: sender and receivers reset "
                    "their estimates to it (recovery after a lost STATE frame).")
            lay.add(f"{p}_VEL", REFRESH_VELOCITY_BITS, signed=True,
                    scale=REFRESH_VELOCITY_RESOLUTION, unit="m/s", receivers=rx,
                    comment=f"Absolute velocity of agent {j}, as above.")
            messages.append(Message(REFRESH_BASE + j, p, lay.length, lay.signals,
                                    senders=[agent_node(j)],
                                    comment=f"Absolute state of agent {j} every "
                                    f"{s.refresh_steps} steps, in place of its STATE frame."))

    for i in range(1, n_agents):
        lay = _Layout()
        rx = [PLANT, LOGGER]
        p = f"CMD_{i}"
        if s.e2e:
            _counter(lay, p, rx, e2e=True)
        lay.add(f"{p}_BETA", BETA_BITS, signed=True, receivers=rx,
                comment="Zoom epoch the command was quantized with.")
        lay.add(f"{p}_SAT", 1, signed=False, receivers=rx,
                comment="1 when u_i lay beyond the quantizer range k M (asks for zoom-out).")
        if not s.e2e:
            _counter(lay, p, rx)
        lay.add(f"{p}_Q", q.bits, signed=True, receivers=rx,
                comment=f"Level index of k q(u_{i}/k), {s.quantizer_kind} quantizer "
                f"({q.max_index} levels each side); the plant decodes it with k.")
        messages.append(Message(CMD_BASE + i, p, lay.length, lay.signals, senders=[agent_node(i)],
                                comment=f"Quantized input (acceleration) of follower {i}."))

    for i in range(n_agents):
        lay = _Layout()
        rx = sensor_consumers[i]
        p = f"SENSOR_{i}"
        _counter(lay, p, rx)
        lay.add(f"{p}_POS", s.sensor_position_bits, signed=True,
                scale=s.sensor_position_resolution, unit="m", receivers=rx,
                comment=f"Measured position of hanging point {i}.")
        lay.add(f"{p}_VEL", s.sensor_velocity_bits, signed=True,
                scale=s.sensor_velocity_resolution, unit="m/s", receivers=rx,
                comment=f"Measured velocity of hanging point {i}.")
        if lay.start > 64:
            raise DbcError(f"SENSOR_{i}: {lay.start} bits do not fit a classic CAN frame")
        messages.append(Message(SENSOR_BASE + i, p, lay.length, lay.signals, senders=[PLANT],
                                comment=f"Measurement of hanging point {i} (plant I/O)."))

    for m in messages:
        if m.length > 8:
            raise DbcError(f"{m.name}: needs {m.length} bytes; classic CAN holds 8")
    db = Database(messages=messages, nodes=nodes, version="")
    db.refresh()
    return db


def dbc_text(scenario: Scenario) -> str:
    return str(build_database(scenario).as_dbc_string())


def load_database(source: str | Path, scenario: Scenario) -> Database:
    """Load a DBC file and check it against the scenario; one clear error if it does not fit."""
    path = Path(source)
    try:
        # database_format="dbc" always gives a CAN database, never a diagnostics one.
        db = cast(
            Database,
            cantools.database.load_file(str(path), database_format="dbc", strict=True),
        )
    except FileNotFoundError:
        raise DbcError(f"{path}: no such DBC file") from None
    except Exception as exc:  # cantools raises many types for malformed files
        line = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise DbcError(f"{path}: not a valid DBC file: {line}") from None
    check_database(db, scenario, str(path))
    return db


def check_database(db: Database, scenario: Scenario, where: str = "DBC") -> None:
    """The DBC must hold every message the scenario needs, each signal wide enough."""
    seen: dict[int, str] = {}
    for message in db.messages:  # cantools keeps the last of two and only warns
        other = seen.setdefault(message.frame_id, message.name)
        if other != message.name:
            raise DbcError(f"{where}: frame ID 0x{message.frame_id:03X} is given to two "
                           f"messages, {other} and {message.name}")
    expected = build_database(scenario)
    for want in expected.messages:
        try:
            have = db.get_message_by_frame_id(want.frame_id)
        except KeyError:
            raise DbcError(
                f"{where}: message {want.name} (0x{want.frame_id:03X}) is missing"
            ) from None
        for sig in want.signals:
            try:
                got = have.get_signal_by_name(sig.name)
            except KeyError:
                raise DbcError(f"{where}: {have.name}: signal {sig.name} is missing") from None
            if got.length < sig.length or got.is_signed != sig.is_signed:
                raise DbcError(
                    f"{where}: {have.name}.{sig.name} is {got.length} bits "
                    f"{'signed' if got.is_signed else 'unsigned'}; the scenario's codebook needs "
                    f"{sig.length} bits {'signed' if sig.is_signed else 'unsigned'}"
                )
            if got.is_float != sig.is_float or got.scale != sig.scale:
                raise DbcError(f"{where}: {have.name}.{sig.name} has a different scale or type")


class Decoded(NamedTuple):
    """One frame read through the DBC (a tuple: cheap to make for every frame received)."""

    kind: str  # SYNC, STATE, REFRESH, CMD, SENSOR
    agent: int  # agent index (0 for SYNC)
    values: dict[str, Any]  # raw signal values by short name (COUNTER, BETA, POS, ...)
    crc_ok: bool | None = None  # E2E check of a protected frame (None: unprotected)


class SignalPacking:
    """Where one message's integer signals sit in its bytes, read off the cantools Message.

    Written by hand because cantools' encode and decode are general (scaling,
    choices, multiplexing, containers, big-endian bit numbering) and cost
    several microseconds a frame, on the path every frame of every node takes.
    Plain little-endian integer signals pack as shifts of one little-endian
    integer; the layout comes from the same cantools Message, so the DBC stays
    the source of truth, and tests hold both byte for byte equal to cantools.
    """

    __slots__ = ("fields", "length")

    def __init__(self, message: Message, short: Mapping[str, str] | None = None) -> None:
        """``short`` maps signal names to the keys of :meth:`pack` and :meth:`unpack`
        (default: the signal names themselves)."""
        short = short if short is not None else {sig.name: sig.name for sig in message.signals}
        self.length: int = message.length
        #: (short name, shift, mask, sign bit or 0, 2 ** length) per signal
        self.fields: tuple[tuple[str, int, int, int, int], ...] = tuple(
            (short[sig.name], sig.start, (1 << sig.length) - 1,
             (1 << (sig.length - 1)) if sig.is_signed else 0, 1 << sig.length)
            for sig in message.signals
        )

    @staticmethod
    def fits(message: Message) -> bool:
        return (
            not message.is_multiplexed()
            and not message.is_container
            and all(sig.byte_order == "little_endian" and not sig.is_float
                    and sig.start + sig.length <= 8 * message.length
                    for sig in message.signals)
        )

    def pack(self, values: dict[str, Any]) -> bytes:
        raw = 0
        for name, shift, mask, _, _ in self.fields:
            raw |= (values[name] & mask) << shift
        return raw.to_bytes(self.length, "little")

    def unpack(self, data: bytes) -> dict[str, int]:
        raw = int.from_bytes(data[: self.length], "little")
        values = {}
        for name, shift, mask, sign, span in self.fields:
            value = (raw >> shift) & mask
            values[name] = value - span if value & sign else value
        return values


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
        self._by_id: dict[int, tuple[Message, str, int, dict[str, str]]] = {}
        self._full: dict[int, dict[str, str]] = {}
        self._packing: dict[int, SignalPacking] = {}
        self._protected: set[int] = set()
        self._crc: dict[int, Any] = {}  # frame ID -> CRC of bytes 1.. (counter in byte 1)
        self._crc_in_byte0: set[int] = set()
        for m in db.messages:
            kind, _, number = m.name.partition("_")
            if kind not in ("SYNC", "STATE", "REFRESH", "CMD", "SENSOR"):
                continue
            agent = int(number) if number.isdigit() else 0
            prefix = f"{m.name}_"
            short = {sig.name: sig.name[len(prefix):] for sig in m.signals}
            self._by_id[m.frame_id] = (m, kind, agent, short)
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
        self._float_states = scenario.state_coding == "float32"
        self._recent: dict[tuple[int, bytes], Decoded] = {}

    def _crc_of(self, frame_id: int, data: bytes, counter: int) -> int:
        fast = self._crc.get(frame_id)
        if fast is not None:
            return int(fast(data[1:]))
        return e2e_crc(frame_id, data[1:], counter)

    def _encode(self, frame_id: int, values: dict[str, Any]) -> bytes:
        packing = self._packing.get(frame_id)
        if packing is not None:
            return packing.pack(values)
        m = self._by_id[frame_id][0]
        full = self._full[frame_id]
        return bytes(m.encode({full[k]: v for k, v in values.items()}, scaling=False,
                              padding=False, strict=False))

    def _frame(self, frame_id: int, values: dict[str, Any], timestamp: float) -> can.Message:
        """A frame of raw values by short signal name (the CRC, if any, is filled in)."""
        if frame_id in self._protected:
            values["CRC"] = 0
            data = self._encode(frame_id, values)
            crc = self._crc_of(frame_id, data, values["CNT"])
            if frame_id in self._crc_in_byte0:
                # The DBC puts the CRC in byte 0 (bits 0-7, little endian): writing the
                # byte is what a second encode would do, at half the cost.
                data = bytes((crc,)) + data[1:]
            else:
                values["CRC"] = crc
                data = self._encode(frame_id, values)
        else:
            data = self._encode(frame_id, values)
        return can.Message(
            arbitration_id=frame_id, data=data, is_extended_id=False, timestamp=timestamp
        )

    def sync(self, step: int, beta: int, timestamp: float) -> can.Message:
        return self._frame(
            SYNC_ID, {"COUNTER": step % (1 << SYNC_COUNTER_BITS), "BETA": beta}, timestamp
        )

    def state(
        self, agent: int, step: int, beta: int, c1: float, c2: float, saturated: bool,
        timestamp: float,
    ) -> can.Message:
        if self._float_states:
            values: dict[str, Any] = {"POS": c1, "VEL": c2}
        else:
            values = {"BETA": beta, "SAT": int(saturated), "CNT": step % COUNTER_MOD,
                      "POS": int(c1), "VEL": int(c2)}
        return self._frame(STATE_BASE + agent, values, timestamp)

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
            timestamp,
        )

    def cmd(
        self, agent: int, step: int, beta: int, index: int, saturated: bool, timestamp: float
    ) -> can.Message:
        return self._frame(
            CMD_BASE + agent,
            {"BETA": beta, "SAT": int(saturated), "CNT": step % COUNTER_MOD, "Q": index},
            timestamp,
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
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            return None
        return self.decode_data(msg.arbitration_id, bytes(msg.data))

    def decode_data(self, arbitration_id: int, data: bytes) -> Decoded | None:
        """:meth:`decode` of a standard data frame given by its ID and bytes."""
        key = (arbitration_id, data)
        cached = self._recent.get(key)
        if cached is not None:
            return cached
        entry = self._by_id.get(arbitration_id)
        if entry is None:
            return None
        decoded = self._decode(entry, arbitration_id, data)
        if decoded is not None:
            if len(self._recent) >= 1024:
                self._recent.clear()
            self._recent[key] = decoded
        return decoded

    def _decode(
        self, entry: tuple[Message, str, int, dict[str, str]], arbitration_id: int, data: bytes
    ) -> Decoded | None:
        m, kind, agent, short = entry
        if len(data) < m.length:
            return None
        packing = self._packing.get(arbitration_id)
        if packing is not None:
            values: dict[str, Any] = packing.unpack(data)
        else:
            try:
                # Not a container message and no choices or scaling: raw numbers by name.
                raw = cast(
                    "dict[str, int | float]", m.decode(data, decode_choices=False, scaling=False)
                )
            except Exception:  # a frame off the bus that the DBC cannot read
                return None
            values = {short[name]: value for name, value in raw.items()}
        crc_ok = None
        if arbitration_id in self._protected:
            crc_ok = self._crc_of(arbitration_id, data, int(values["CNT"])) == values["CRC"]
        return Decoded(kind, agent, values, crc_ok)

    def knows(self, arbitration_id: int) -> bool:
        return arbitration_id in self._by_id

    def catalogue(self) -> list[tuple[int, str, int]]:
        """(ID, kind, agent) of every message the codec reads."""
        return [(i, kind, agent) for i, (_, kind, agent, _) in self._by_id.items()]
