"""What every node shares: its buses, its frame codec and step bookkeeping.

A node sees only frames. It owns one python-can bus (two when the plant I/O
runs on its own channel), decodes every frame through the DBC and files it
under the control step its counter names, whatever order the bus delivers
frames in. ``handle()`` reacts to one frame; ``on_deadline()`` is called
when the frames a node waits for have not come (virtual time: nothing left
in flight; real time: the deadline passed).
"""

from __future__ import annotations

import gc
from collections import Counter
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar, Final

import can
from mypy_extensions import mypyc_attr

from canconsensus.consensus.roles import node_name
from canconsensus.network.codec import Decoded, FrameCodec
from canconsensus.network.e2e import E2EStatus, StepStampedReceiver
from canconsensus.network.faults import FaultInjector
from canconsensus.network.ids import (
    BACKBONE_CLASSES,
    COUNTER_MOD,
    SYNC_COUNTER_BITS,
    MessageClass,
    message_class,
)
from canconsensus.scenario.model import Scenario

if TYPE_CHECKING:
    from can.typechecking import CanFilter

    # cryptography only where frames are verified
    from canconsensus.network.secoc import SecocReceiver

__all__ = ["BACKBONE", "PLANT_BUS", "SLOT_BITS", "Node", "Waker", "bus_for_class", "slot_of"]

BACKBONE = "backbone"
PLANT_BUS = "plant"
# Per frame: module constants rather than the enums' attributes, Final so that compiled
# they are C statics rather than look-ups in the module dict.
_REPEATED: Final = E2EStatus.REPEATED
# the counters' moduli and half cycles, folded once (per frame in handle())
_SYNC_MOD: Final = 1 << SYNC_COUNTER_BITS
_SYNC_HALF: Final = _SYNC_MOD // 2
_COUNTER_MOD: Final = COUNTER_MOD
_COUNTER_HALF: Final = COUNTER_MOD // 2

#: A filed frame's key in a node's pending table is one integer, ``step << SLOT_BITS | slot``,
#: where the slot (:func:`slot_of`) names its class and agent: built, hashed and compared as
#: one machine word, several times a frame, where a ``(class, agent, step)`` tuple cost an
#: allocation and three hashes each time.
SLOT_BITS: Final = 11
_AGENT_BITS: Final = 8  # agents 0..255 (SENSOR_BASE + 0xFF is the last SENSOR ID)
_SLOT_MASK: Final = (1 << SLOT_BITS) - 1
_CLASS_CODE: Final[dict[str, int]] = {
    MessageClass.SYNC: 1, MessageClass.STATE: 2, MessageClass.REFRESH: 3, MessageClass.CMD: 4,
    MessageClass.SENSOR: 5}
_SYNC_SLOT: Final = 1 << _AGENT_BITS  # slot_of(SYNC, 0)


def slot_of(kind: str, agent: int) -> int:
    """The low bits of a pending-table key: the frame's class and agent."""
    if not 0 <= agent < 1 << _AGENT_BITS:
        raise ValueError(f"agent {agent} is out of range 0..{(1 << _AGENT_BITS) - 1}")
    return (_CLASS_CODE[kind] << _AGENT_BITS) | agent


def bus_for_class(kind: str) -> str:
    """SYNC and STATE cross the backbone; SENSOR and CMD are plant I/O."""
    return BACKBONE if kind in BACKBONE_CLASSES else PLANT_BUS


@mypyc_attr(allow_interpreted_subclasses=True)
class Waker:
    """Anything a timed driver wakes at a virtual time of its own choosing: the nodes, their
    delayed frames and the bus's own faults (one base, so that the driver's calls of
    :meth:`next_wakeup`, once for every frame a node takes, are direct in compiled code)."""

    def next_wakeup(self) -> float | None:
        """The virtual time at which this acts on its own (None: never)."""
        return None

    def wakeup(self, t: float) -> None:
        """Virtual time reached :meth:`next_wakeup`."""


@mypyc_attr(allow_interpreted_subclasses=True)  # compiled (mypyc), still open to subclasses
class Node(Waker):
    """Base of the plant, leader, follower and logger nodes."""

    role: ClassVar[str] = "node"
    #: Nodes of lower rank get their deadline first (controllers before the plant).
    deadline_rank: ClassVar[int] = 0

    def __init__(
        self,
        scenario: Scenario,
        codec: FrameCodec,
        buses: Mapping[str, can.BusABC],
        *,
        realtime: bool = False,
        clocked: bool = False,
    ) -> None:
        self.scenario = scenario
        self.codec = codec
        self.buses = dict(buses)
        if PLANT_BUS not in self.buses:
            self.buses[PLANT_BUS] = self.buses[BACKBONE]
        self.realtime = realtime
        #: On the timed bus nodes act at virtual times the driver hands them.
        self.clocked = clocked
        self.done = False
        self.step = 0  # the step this node is assembling
        self.last_step = scenario.n_steps
        self.period = scenario.control_period_s
        #: the values of filed frames by ``step << SLOT_BITS | slot`` (see SLOT_BITS)
        self._pending: dict[int, dict[str, Any]] = {}
        plan = scenario.faults
        self.faults = FaultInjector(plan, scenario.seed, self.name) if plan.active else None
        self.crc_rejected: list[tuple[int, float]] = []
        self._crc_errors = 0
        self._slots: dict[int, int] | None = None  # wanted frame ID -> its slot
        self._e2e: dict[int, StepStampedReceiver] = {}
        self.frames_sent = 0
        self.frames_bus_off = 0
        self.outbox: list[tuple[float, can.Message]] = []
        self._bus_of: dict[int, can.BusABC] = {}  # the bus each frame ID goes out on
        self._now = 0.0  # virtual time, as the timed-bus driver last told it
        self.frames_late = 0
        self.frames_missing = 0
        self.frames_unknown = 0
        #: a second frame of one source for one step (the first one filed wins)
        self.frames_repeated = 0
        #: SecOC: the verifier of received frames (verify_with), and its rejections
        self.secoc: SecocReceiver | None = None
        self.secoc_rejected: Counter[str] = Counter()
        #: under attack: (ID, data, step) of every frame this node filed, so that the run
        #: can tell which forged frames were acted on (None: not recorded)
        self.applied: list[tuple[int, bytes, int]] | None = (
            [] if scenario.attacks.active else None)

    def verify_with(self, keys: Mapping[str, bytes]) -> None:
        """Check every received frame's SecOC authenticator against its sender's key."""
        from canconsensus.network.secoc import SecocConfig, SecocReceiver, SecocStatus

        self._accepted = SecocStatus.ACCEPTED
        params = self.scenario.secoc
        if params is None:
            raise ValueError("the scenario has no [protection] secoc")
        self.secoc = SecocReceiver(
            SecocConfig(mac_bits=params.mac_bits, freshness_bits=params.freshness_bits,
                        counter_bits=params.counter_bits), keys)

    # -- bus side ---------------------------------------------------------
    def unique_buses(self) -> list[can.BusABC]:
        seen: list[can.BusABC] = []
        for bus in self.buses.values():
            if all(bus is not b for b in seen):
                seen.append(bus)
        return seen

    def send(self, msg: can.Message) -> None:
        if self.faults is not None:
            kind = message_class(msg.arbitration_id)
            data = self.faults.transmit(self.step * self.period, kind, msg.arbitration_id,
                                        bytes(msg.data))
            if data is None:
                return
            msg.data = bytearray(data)
            if self.clocked and self.role in ("leader", "follower"):
                latency = self.faults.latency()
                if latency > 0:  # the driver puts it on the bus when its time comes
                    self.outbox.append((self._now + latency, msg))
                    return
        self._transmit(msg)

    def outbox_wakeup(self) -> float | None:
        """Timed bus: when the next delayed frame reaches the bus."""
        return min((t for t, _ in self.outbox), default=None)

    def release(self, t: float) -> None:
        """Timed bus: put every delayed frame due by ``t`` on the bus."""
        due = [m for when, m in self.outbox if when <= t]
        self.outbox = [(when, m) for when, m in self.outbox if when > t]
        for msg in due:
            self._transmit(msg)

    def _transmit(self, msg: can.Message) -> None:
        bus = self._bus_of.get(msg.arbitration_id)
        if bus is None:
            bus = self._bus_of[msg.arbitration_id] = self.buses[
                bus_for_class(message_class(msg.arbitration_id))
            ]
        try:
            bus.send(msg)
        except can.CanOperationError:  # bus-off (timed bus): the frame never leaves
            self.frames_bus_off += 1
            return
        self.frames_sent += 1

    def timestamp(self, step: int) -> float:
        """Virtual time of a step; wall time in real-time mode."""
        if self.realtime:
            import time

            return time.time()
        return step * self.period

    # -- frames -----------------------------------------------------------
    @property
    def wanted_ids(self) -> frozenset[int]:
        """IDs this node listens to, so other frames are dropped before decoding."""
        return frozenset(self._wanted_slots())

    def _wanted_slots(self) -> dict[int, int]:
        """The slot (:func:`slot_of`) of every frame ID this node listens to, made once."""
        slots = self._slots
        if slots is None:
            slots = self._slots = {
                i: slot_of(kind, agent) for i, kind, agent in self.codec.catalogue()
                if self.accepts(Decoded(kind, agent, {}))}
        return slots

    def acceptance_filters(self) -> list[CanFilter]:
        """python-can acceptance filters that pass exactly the IDs this node listens to."""
        return [{"can_id": i, "can_mask": 0x7FF, "extended": False}
                for i in sorted(self.wanted_ids)]

    def install_filters(self) -> None:
        """Give the wanted IDs to every bus that filters in hardware or in the kernel.

        python-can buses that do (SocketCAN, our timed bus, ...) implement the
        ``_apply_filters`` hook; frames this node ignores then never reach it.
        Where python-can would filter in Python (virtual), the node's own ID
        check is cheaper, so nothing is installed. (A python-can-remote bus gets
        its filters when it is opened: see :meth:`BusConfig.open
        <canconsensus.sim.buses.BusConfig.open>`.)
        """
        filters = self.acceptance_filters()
        for bus in self.unique_buses():
            if type(bus)._apply_filters is not can.BusABC._apply_filters:
                bus.set_filters(filters)

    @property
    def e2e_status(self) -> Counter[str]:
        """How the E2E checks of this node's receptions came out, by status name."""
        out: Counter[str] = Counter()
        for receiver in self._e2e.values():
            out.update({status.name: n for status, n in receiver.stats.items()})
        if self._crc_errors:
            out["ERROR"] += self._crc_errors
        return out

    def _e2e_max_gap(self, slot: int) -> int:
        """The longest gap in steps between two frames of ``slot`` that is still OK for the
        E2E check: three periods of the message (up to two frames lost in a row)."""
        code = slot >> _AGENT_BITS
        s = self.scenario
        if code == _CLASS_CODE[MessageClass.REFRESH] and s.refresh_steps > 0:
            return 3 * s.refresh_steps
        if code == _CLASS_CODE[MessageClass.STATE] and s.event_triggered:
            return 3 * s.heartbeat_steps  # sent on events, at least every heartbeat
        return 3

    def handle(self, msg: can.Message) -> None:
        """React to one frame: decode it, check it, file it under its step, progress."""
        aid = msg.arbitration_id
        slots = self._slots
        if slots is None:
            slots = self._wanted_slots()
        slot = slots.get(aid)
        if slot is None:  # on a bus without acceptance filters: most frames
            if not self.codec.knows(aid):
                self.frames_unknown += 1
            return
        decoded = self.codec.decode(msg)  # compiled, a direct call (the codec is typed)
        if decoded is None:
            self.frames_unknown += 1
            return
        _, _, values, crc_ok = decoded
        cnt: Any = values.get("CNT")  # E2E and filing both read it
        if self.secoc is not None:
            auth = self.codec.authenticator(aid, bytes(msg.data), values)
            if auth is not None:
                status = self.secoc.verify(auth[0], aid, auth[1], auth[2], auth[3], self.step)
                if status is not self._accepted:  # never act on it: as if it were lost
                    self.secoc_rejected[status.name] += 1
                    return
        if crc_ok is not None and not crc_ok:  # never apply a corrupted value
            self.crc_rejected.append((aid, round(float(msg.timestamp), 9)))
            self._crc_errors += 1
            return
        current = self.step
        pending = self._pending
        step: int | None
        if slot == _SYNC_SLOT:
            delta = (int(values["COUNTER"]) - current) % _SYNC_MOD
            step = current + delta if delta < _SYNC_HALF else None
        elif cnt is not None:
            # Within half the counter's cycle ahead it is a current or coming step;
            # otherwise a past one (late).
            delta = (int(cnt) - current) % _COUNTER_MOD
            if delta >= _COUNTER_HALF:
                delta -= _COUNTER_MOD
            step = current + delta
        else:  # no counter (float32 baseline): the first step this source has not filled
            step = current
            while ((step << SLOT_BITS) | slot) in pending:
                step += 1
        if crc_ok is not None and step is not None:  # E2E: its counter is its step
            receiver = self._e2e.get(aid)
            if receiver is None:
                receiver = self._e2e[aid] = StepStampedReceiver(self._e2e_max_gap(slot))
            if receiver.check(step) is _REPEATED:
                return  # never apply a repeated value
        if step is None or step < current:
            self.frames_late += 1
            self.late(decoded, step)
            return
        key = (step << SLOT_BITS) | slot
        if key in pending:  # the first frame filed for a step wins
            self.frames_repeated += 1
            return
        pending[key] = values
        if self.applied is not None:
            self.applied.append((aid, bytes(msg.data), step))
        self.advance()

    def take(self, kind: str, agent: int, step: int | None = None) -> dict[str, Any] | None:
        """The values of the frame of ``kind`` and ``agent`` filed under ``step`` (default:
        the current one), taken out of the table; None if none came."""
        return self.take_slot(slot_of(kind, agent), self.step if step is None else step)

    def take_slot(self, slot: int, step: int) -> dict[str, Any] | None:
        """:meth:`take` by slot (:func:`slot_of`, computed once by the caller)."""
        return self._pending.pop((step << SLOT_BITS) | slot, None)

    def has(self, kind: str, agent: int, step: int | None = None) -> bool:
        return self.has_slot(slot_of(kind, agent), self.step if step is None else step)

    def has_slot(self, slot: int, step: int) -> bool:
        return ((step << SLOT_BITS) | slot) in self._pending

    def filed_steps(self, slot: int) -> list[int]:
        """The steps under which a frame of ``slot`` is filed."""
        return [key >> SLOT_BITS for key in self._pending if key & _SLOT_MASK == slot]

    def drop_step(self, step: int) -> None:
        """Forget every frame filed under ``step`` or before it."""
        limit = (step + 1) << SLOT_BITS  # the keys of those steps are below it
        for key in [key for key in self._pending if key < limit]:
            del self._pending[key]

    # -- to override --------------------------------------------------------
    def late(self, decoded: Decoded, step: int | None) -> None:
        """A frame of a step already closed (``step`` None: too old to place)."""

    def accepts(self, decoded: Decoded) -> bool:
        """Whether this node listens to a decoded frame."""
        return False

    def start(self) -> None:
        """Send whatever opens the run (only the plant sends anything).

        A paced run first freezes what the process holds (modules, scenario, codec, buses)
        out of the garbage collector's reach until :meth:`shutdown`: a full collection
        would otherwise walk all of it in one pause (some 30 to 70 ms, about once in 30 s),
        and the steps due meanwhile would go late.
        """
        if self.realtime:
            gc.collect()
            gc.freeze()

    def advance(self) -> None:
        """Make every step of progress that the filed frames allow."""

    def waiting(self) -> bool:
        """True when the node waits for frames of its current step."""
        return not self.done

    def on_deadline(self) -> bool:
        """The awaited frames did not come; proceed without them. True if it progressed."""
        return False

    @property
    def name(self) -> str:
        agent = getattr(self, "agent", None)
        return node_name(self.role, agent)

    def result(self) -> dict[str, Any]:
        events = self.faults.events if self.faults is not None else []
        return {
            "role": self.role,
            "fault_events": [
                {"t": e.t, "node": e.node, "kind": e.kind, "id": e.arbitration_id,
                 "detail": e.detail} for e in events
            ],
            "crc_rejected": self.crc_rejected,
            "e2e_status": dict(self.e2e_status),
            "frames_sent": self.frames_sent,
            "frames_bus_off": self.frames_bus_off,
            "frames_late": self.frames_late,
            "frames_missing": self.frames_missing,
            "frames_unknown": self.frames_unknown,
            "frames_repeated": self.frames_repeated,
            "secoc_rejected": dict(self.secoc_rejected),
            "applied": (None if self.applied is None else
                        [(aid, data.hex(), step) for aid, data, step in self.applied]),
        }

    def shutdown(self) -> None:
        if self.realtime:
            gc.unfreeze()
        for bus in self.unique_buses():
            bus.shutdown()
