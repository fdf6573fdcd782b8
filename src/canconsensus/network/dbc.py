"""A scenario's DBC: built from the scenario (cantools), loaded from a file, and checked.

The DBC is the single source of truth at run time: nodes encode and decode every frame
through the cantools message objects built (or loaded) here; :mod:`.codec` does the
encoding and decoding. The message set is in :mod:`.ids`.

CAN FD (``[can] fd = true``) keeps every message's signals and length: the same
codewords, so the same trajectory, with each frame's data phase at the data bitrate.
The DBC marks the bus and every message as FD the way both cantools and canmatrix read
it: ``BA_ "BusType" "CAN FD"`` and ``VFrameFormat`` ``StandardCAN_FD`` per message, and
``CANFD_BRS`` (default 1, 0 when ``brs = false``). See docs/protocol.md, "CAN FD".
"""

from __future__ import annotations

import math
from collections import OrderedDict
from pathlib import Path
from typing import Any, cast

import cantools
from cantools.database.can import Database, Message, Node, Signal
from cantools.database.can.formats.dbc import (
    DbcAttribute,
    DbcAttributeDefinition,
    DbcSpecifics,
)
from cantools.database.conversion import BaseConversion

from canconsensus.consensus.statecodec import (
    REFRESH_POSITION_BITS,
    REFRESH_POSITION_RESOLUTION,
    REFRESH_VELOCITY_BITS,
    REFRESH_VELOCITY_RESOLUTION,
)
from canconsensus.errors import DbcError, first_line
from canconsensus.network.ids import (
    BETA_BITS,
    CMD_BASE,
    COUNTER_BITS,
    LEADER,
    LOGGER,
    PLANT,
    REFRESH_BASE,
    SENSOR_BASE,
    STATE_BASE,
    SYNC_COUNTER_BITS,
    SYNC_ID,
    agent_node,
)
from canconsensus.scenario.model import Scenario

__all__ = ["FD_LENGTHS", "build_database", "check_database", "dbc_text", "load_database",
           "read_dbc"]

#: The payload lengths a CAN FD frame can have (its DLC codes 0..15).
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def _fd_specifics(brs: bool) -> DbcSpecifics:
    """The database attributes that make cantools write (and cantools and canmatrix read)
    every message as a CAN FD frame: the bus type, and the bit-rate switch default."""
    bus_type = DbcAttributeDefinition("BusType", default_value="CAN", type_name="STRING")
    brs_def = DbcAttributeDefinition("CANFD_BRS", default_value="1" if brs else "0",
                                     kind="BO_", type_name="ENUM", choices=["0", "1"])
    attributes: OrderedDict[str, Any] = OrderedDict(BusType=DbcAttribute("CAN FD", bus_type))
    definitions: OrderedDict[str, Any] = OrderedDict(BusType=bus_type, CANFD_BRS=brs_def)
    return DbcSpecifics(attributes=attributes, attribute_definitions=definitions)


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


def _zoom_header(
    lay: _Layout, prefix: str, receivers: list[str], e2e: bool, beta_comment: str,
    sat_comment: str,
) -> None:
    """A STATE or CMD frame's first signals: the zoom epoch, the saturation flag and the
    step counter (with E2E protection the CRC and counter come first)."""
    if e2e:
        _counter(lay, prefix, receivers, e2e=True)
    lay.add(f"{prefix}_BETA", BETA_BITS, signed=True, receivers=receivers, comment=beta_comment)
    lay.add(f"{prefix}_SAT", 1, signed=False, receivers=receivers, comment=sat_comment)
    if not e2e:
        _counter(lay, prefix, receivers)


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
            _zoom_header(lay, p, rx, s.e2e, "Zoom epoch the codewords were encoded with.",
                         "1 when an innovation saturated its codeword (asks for zoom-out).")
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
        _zoom_header(lay, p, rx, s.e2e, "Zoom epoch the command was quantized with.",
                     "1 when u_i lay beyond the quantizer range k M (asks for zoom-out).")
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
        room = 8 * (FD_LENGTHS[-1] if s.fd else 8)
        if lay.start > room:
            raise DbcError(f"SENSOR_{i}: {lay.start} bits do not fit a "
                           f"{'CAN FD' if s.fd else 'classic CAN'} frame")
        messages.append(Message(SENSOR_BASE + i, p, lay.length, lay.signals, senders=[PLANT],
                                comment=f"Measurement of hanging point {i} (plant I/O)."))

    for m in messages:
        if s.secoc is not None:
            _add_authenticator(m, s.secoc.freshness_bits, s.secoc.mac_bits)
        if s.fd:
            m.is_fd = True
            m.length = next(n for n in FD_LENGTHS if n >= m.length)
        elif m.length > 8:
            raise DbcError(f"{m.name}: needs {m.length} bytes; classic CAN holds 8")
    db = Database(messages=messages, nodes=nodes, version="",
                  dbc_specifics=_fd_specifics(s.brs) if s.fd else None)
    db.refresh()
    return db


def _add_authenticator(m: Message, freshness_bits: int, mac_bits: int) -> None:
    """SecOC: the truncated freshness value and MAC after the payload's last byte (both
    little endian, as every other signal), the message grown to hold them. They are
    signals of the DBC like any other, so every wire figure counts them."""
    start = 8 * m.length
    rx = sorted({r for sig in m.signals for r in sig.receivers})
    m.signals.append(Signal(f"{m.name}_FV", start, freshness_bits, is_signed=False,
                            receivers=rx, comment="SecOC freshness value, its low bits "
                            "(the full value: SYNC step and the sender's frame counter)."))
    m.signals.append(Signal(f"{m.name}_MAC", start + freshness_bits, mac_bits,
                            is_signed=False, receivers=rx, comment="SecOC authenticator: "
                            "AES-128-CMAC over data ID, payload and full freshness, "
                            "truncated."))
    m.length += -(-(freshness_bits + mac_bits) // 8)


def dbc_text(scenario: Scenario) -> str:
    return str(build_database(scenario).as_dbc_string())


def load_database(source: str | Path, scenario: Scenario) -> Database:
    """Load a DBC file and check it against the scenario; one clear error if it does not fit."""
    db = read_dbc(source)
    check_database(db, scenario, str(source))
    return db


def read_dbc(source: str | Path) -> Database:
    """A DBC file, loaded strictly by cantools; one line if it is missing or malformed."""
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
        line = first_line(exc)
        raise DbcError(f"{path}: not a valid DBC file: {line}") from None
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
        if have.is_fd != want.is_fd:
            raise DbcError(
                f"{where}: {have.name} is a {'CAN FD' if have.is_fd else 'classic CAN'} "
                f"frame; the scenario runs {'CAN FD' if want.is_fd else 'classic CAN'} "
                "(can.fd)")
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
