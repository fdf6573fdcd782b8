"""A python-can interface that models one CAN segment (classic or CAN FD) in virtual or wall time.

python-can's ``virtual`` interface hands every sent message to every other bus
at once: it has no bitrate, no arbitration and no notion of a busy bus, so it
cannot tell whether a control period's frames fit on the wire.  :class:`TimedBus`
can: every frame occupies its :class:`Segment` for its exact wire length
(:func:`canconsensus.network.wire.frame_bits_for_message`: stuff bits, CRC, EOF and the
3-bit interframe space included) at the segment's bitrate, and frames waiting
for the bus are ordered by CAN arbitration.  (The length is computed by a
table-driven equivalent of ``wire.frame_bits``, about ten times faster on a
payload not seen before; the tests check the two agree, and anything unusual
is handed to ``wire`` itself.)  A segment opened with ``fd=True`` and a
``data_bitrate`` also carries CAN FD frames: each takes its nominal bits (SOF to
BRS, CRC delimiter to IFS) at the bitrate and its data phase (ESI to the CRC's
last bit, when BRS is set) at the data bitrate (:func:`~canconsensus.network.
wire.fd_frame_bits`); classic and FD frames arbitrate alike.

Usage, as any python-can bus (on the wall clock, the default for a new channel)::

    bus_a = can.Bus(interface="timed", channel="seg0", bitrate=500_000)
    bus_b = can.Bus(interface="timed", channel="seg0", bitrate=500_000)  # the same segment
    bus_a.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    bus_b.recv(timeout=1.0)  # the frame, once its 126 bits (252 us) have passed on the
                             # wall clock; timestamp on time.time()'s clock, is_rx True

Usage in virtual time, the segment driven by hand (or by the lockstep driver)::

    bus_a = TimedBus(channel="seg1", bitrate=500_000, clock="virtual")
    bus_b = TimedBus(channel="seg1")   # clock=None (the default) adopts the segment's
    seg = bus_a.segment
    bus_a.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
    seg.advance()            # -> True; seg.now == 252e-6 (126 bits at 500 kbit/s)
    bus_b.recv(0)            # the frame, timestamp 252e-6, is_rx True, channel "seg1"

The entry point ``[project.entry-points."can.interface"] timed =
"canconsensus.plugins.timedbus:TimedBus"`` makes ``can.Bus(interface="timed", ...)``
construct a :class:`TimedBus` with the same keywords.

Clocks
------
Every segment runs on one of two clocks, chosen by the first bus on its channel (the
``clock`` keyword of :class:`TimedBus`: ``"wall"`` or ``"virtual"``; ``None``, the
default, adopts the clock of the channel's segment, and gives a new segment the wall
clock).  A later bus that names the other clock is refused with :class:`ValueError`.
Arbitration, wire times, delivery, filters and fault confinement follow the same rules
(and the same code) on both; only what moves time differs.

``clock="virtual"`` (:class:`Segment`): a driver owns the time.
    Time moves only when someone calls :meth:`Segment.advance`,
    :meth:`~Segment.advance_until`, :meth:`~Segment.set_time` or
    :meth:`~Segment.advance_through`; ``recv`` never waits; timestamps are
    virtual seconds from 0; every receiver shares one copy of a frame.  Nothing
    reads the wall clock and nothing takes a lock: this is the deterministic,
    fast path the project's lockstep co-simulation drives (it opens its buses
    with ``clock="virtual"``).

``clock="wall"`` (:class:`WallSegment`): the segment runs by itself.
    Segment time is ``time.monotonic()`` since the segment was created, in the
    same integer ticks (read with ``time.monotonic_ns()``, so still exact).  The
    segment catches up with the wall clock whenever it is used (``send``,
    ``recv``, ``pending``, ``stats``, the error counters, ...): every frame whose
    end time has passed is delivered then, in arbitration order, each at its own
    end time.  ``send`` queues the frame at the current wall time and returns.
    ``recv(timeout)`` waits (on a condition variable, without polling) until a
    frame reaches this bus's inbox or the timeout expires (``None``: for ever;
    0: no wait), waking by itself when the next transmission ends, so a frame
    is received no earlier than its wire time after it was sent (and, on a busy
    segment, after the frames ahead of it).  A delivered frame's ``timestamp``
    is ``segment.time_origin`` (``time.time()`` when the segment was created)
    plus its end time: on the clock python-can's other interfaces stamp
    (``virtual`` and SocketCAN use ``time.time()``), and exact to the tick
    however late a reader looks.  Each receiver gets its own copy (as from
    python-can's ``virtual`` bus: mutating it is fine).  A re-entrant lock per
    segment guards it, so python-can's threads work on it:
    :meth:`~can.BusABC.send_periodic` (a thread calls ``send``), a
    :class:`can.Notifier` (a thread calls ``recv(timeout)``) with any listener
    (:class:`can.BufferedReader`, :class:`can.Logger`, ...), and iterating over
    a bus, which blocks for the next frame as on any python-can bus.  Acceptance
    filters, ``receive_own_messages``, CAN FD, the error counters, bus-off and
    its recovery work as in virtual time, at wall-clock times.  The driver's
    methods (:meth:`~Segment.advance` and the like) raise :class:`RuntimeError`:
    nobody can move the wall clock.

What the wall clock does not do.
    It does not make the host real-time: a reader sees a frame when its thread
    runs again after the frame's end time (the timestamp is still the exact end
    time).  ``send`` never blocks and its ``timeout`` is ignored: a sender that
    offers more than the bitrate carries builds an unbounded backlog, whose
    frames arrive ever later (the statistics' queue delays show it).  A bus
    that joins a segment receives the frames that end after it joined.  Bus-off
    recovery counts ``128 * 11`` bit times of segment time, busy or idle, as in
    virtual time; the virtual-time lockstep's hint ``last_receivers`` is not
    kept up for readers on other threads.  A segment lives in one process: buses
    in other processes cannot join it.  ``time_origin`` is read once, so
    timestamps follow the monotonic clock if the system clock is stepped later.

Semantics
---------
Segment time.
    Each segment has its own clock, ``segment.now`` (float seconds, starting at
    0 when the segment is created).  Internally the clock is an integer count of *ticks*,
    ``ticks_per_second = lcm(10**9, bitrate[, data_bitrate])`` (1 ns for every bitrate that
    divides 1 GHz, e.g. 1 M, 500 k, 250 k, 125 k, 50 k, 10 k bit/s), so a bit
    time is a whole number of ticks and every start, end and delay is exact and
    deterministic; floats are made only for display (``now``, timestamps,
    statistics).  In virtual time the clock moves only when asked:
    :meth:`Segment.advance`, :meth:`Segment.advance_until` and
    :meth:`Segment.set_time`, and nothing reads the wall clock.  On the wall
    clock it follows ``time.monotonic()`` (see Clocks).

Sending.
    :meth:`TimedBus.send` queues the frame at ``segment.now`` (its *queue
    time*) and returns at once; the frame is copied once (the caller may reuse
    its :class:`can.Message`).

Arbitration.
    Frames are transmitted one at a time.  When the bus becomes idle (at the
    end of the previous frame, interframe space included, or, if it was idle
    already, at the queue time of the earliest pending frame) an arbitration
    round starts at ``start = max(idle time, earliest queue time)`` among *all
    frames queued by then* (queue time <= start).  The winner is the frame
    whose arbitration field is lowest on the wire: lower identifier first; a
    standard frame beats an extended frame with the same 11-bit base ID (SRR
    and IDE are recessive); a data frame beats a remote frame with the same ID;
    ties (the same identifier, which on a real bus is a collision) go to the
    earlier queue time, then to the earlier :meth:`~TimedBus.send` call.  The
    winner occupies the bus from ``start`` to ``end = start + bits *
    bit_time``; a frame queued while it is on the wire waits for the next
    round, so a busy bus delays later frames, however urgent.

Delivery.
    At ``end`` the frame is appended to the inbox of every other bus on the
    segment whose acceptance filters (python-can ``can_filters``) pass it, as
    a CAN controller's hardware filters would (and of the sender too if it has
    ``receive_own_messages``) with ``timestamp = end``, ``is_rx = True`` and
    ``channel`` = the segment's channel.  The sender's own echo is a separate
    copy with ``is_rx = False`` (python-can's convention for echoes).  In
    virtual time all receivers share *the same* :class:`can.Message` object:
    **receivers must not mutate delivered messages** (copy first if needed).
    (On the wall clock each receiver has its own copy, stamped on
    ``time.time()``'s clock: ``segment.time_origin + end``.)

Reactions.
    A frame a node sends after it has received a delivered frame is queued at
    ``now``, i.e. at that delivery time (if the driver stepped with
    :meth:`Segment.advance`), so it competes in the very next arbitration round,
    which starts at that instant because the bus has just gone idle.  To model
    reactions, step with :meth:`~Segment.advance` and let the nodes process
    their inboxes between steps; :meth:`~Segment.advance_until` delivers a batch
    without giving anyone a chance to react in between.

Moving time.
    :meth:`Segment.advance` completes exactly one transmission.
    :meth:`Segment.advance_until` ``(t)`` completes every transmission that
    ends at or before ``t`` and then sets ``now = t`` (``t`` in the past: no
    effect).  :meth:`Segment.set_time` ``(t)`` does the same but refuses to go
    backwards (:class:`ValueError`); use it to step to the start of the next
    control period.  A transmission that is still on the wire at ``t`` goes on:
    frames queued at ``t`` wait for it, and a frame that has not started yet
    competes with them in the next round.  When a period's frames do not fit
    (overload), they stay pending and :meth:`Segment.next_delivery_time` lies
    beyond the period's end; the backlog carries over.

Receiving.
    In virtual time :meth:`TimedBus.recv` never waits: it returns the next
    frame in the inbox, or ``None`` when the inbox is empty, whatever the
    timeout (in a single-threaded lockstep nobody could advance time while it
    waited, so waiting would only stall; ``timeout=None`` does not block
    either).  Iterating over a bus drains its inbox and stops.  For the same
    reason a :class:`can.Notifier` thread would spin on a virtual-time bus, and
    ``send_periodic`` (a thread on the wall clock) cannot work there: use the
    wall clock for those (see Clocks), where ``recv`` waits as on python-can's
    other buses.

Statistics.
    :meth:`Segment.stats` reports frames, bits, busy time, utilisation and,
    per arbitration ID and in total, the queue delay of every delivered frame:
    ``delivery time - queue time - own transmission time`` (the time spent
    waiting for the bus and losing arbitration).

Error confinement (a hook; no error frames are put on the wire).
    Each bus has ISO 11898-1 counters: :meth:`Segment.inject_error` adds 8 to
    the transmit error counter (TEC) or 1 to the receive error counter (REC);
    every successful transmission takes 1 off the sender's TEC and every
    successful reception 1 off a receiver's REC (a REC above 127 drops to 127).
    A bus is *error active* while both are below 128, *error passive* at 128 or
    more, and *bus-off* when TEC exceeds 255.  A bus-off bus neither transmits
    nor receives: :meth:`TimedBus.send` raises :class:`can.CanOperationError`,
    its pending frames wait, and it misses deliveries; it recovers (counters
    reset, error active) ``128 * 11`` bit times after going bus-off, the time
    it takes to see 128 sequences of 11 recessive bits on an idle bus (a busy
    bus would take longer on real hardware).  Error-passive timing details
    (suspend transmission) are not modelled.

Concurrency.
    The segment registry is protected by a lock, as in python-can's
    ``virtual`` interface.  A virtual-time segment and its buses are meant to
    be driven from one thread and are not thread-safe (no lock on that path);
    a wall-clock segment is guarded by a lock of its own (see Clocks).

Registry.
    Buses with the same ``channel`` (any hashable) share one :class:`Segment`;
    the segment is created by the first bus (with that bus's bitrate; all later
    buses must use the same bitrate or pass ``bitrate=None``) and removed from
    the registry when the last bus on it shuts down.  A later bus on that
    channel gets a fresh segment at time 0 (on the clock that bus asks for).
"""

from __future__ import annotations

import heapq
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from enum import Enum
from fractions import Fraction
from math import lcm
from typing import Any, ClassVar, Final, NamedTuple

from can import BusABC, BusState, CanOperationError, Message
from can.bus import CanProtocol
from can.typechecking import AutoDetectedConfig, Channel

from canconsensus.network.wire import (
    _fast_frame_bits,
    data_frame_bits,
    fd_frame_bits,
    frame_bits_for_message,
)

__all__ = [
    "BUS_OFF_RECOVERY_BITS",
    "ErrorState",
    "Segment",
    "TimedBus",
    "WallSegment",
    "get_segment",
]

#: Bit times a bus-off node waits before it recovers (128 sequences of 11 recessive bits).
BUS_OFF_RECOVERY_BITS: Final = 128 * 11
_PASSIVE_LIMIT: Final = 128
_BUS_OFF_LIMIT: Final = 255
_TEC_STEP: Final = 8
_NOT_OFF: Final = -1
_CACHE_LIMIT: Final = 16384
#: The data-phase bitrate of an FD bus opened without one (as python-can's own default
#: bit timings for CAN FD adapters commonly use).
DEFAULT_DATA_BITRATE: Final = 2_000_000
#: The clocks a segment can run on (see the module docstring, "Clocks").
CLOCKS: Final = ("wall", "virtual")

_heappush = heapq.heappush
_heappop = heapq.heappop
_new_message = Message.__new__
_new_tuple = tuple.__new__  # a NamedTuple from a tuple, without its Python-level __new__

#: Segments by channel; guarded by ``_segments_lock``.
_segments: Final[dict[Any, Segment]] = {}
_segments_lock: Final = threading.RLock()


class ErrorState(Enum):
    """Fault-confinement state of a CAN node (ISO 11898-1)."""

    ERROR_ACTIVE = "error_active"
    ERROR_PASSIVE = "error_passive"
    BUS_OFF = "bus_off"


def _priority(arbitration_id: int, is_extended: bool, is_remote: bool) -> int:
    """The arbitration field as a 32-bit number: smaller wins on the wire.

    Layout: base ID (11) | RTR or SRR (1) | IDE (1) | ID extension (18) | RTR (1).
    """
    rtr = 1 if is_remote else 0
    if is_extended:
        return (
            ((arbitration_id >> 18) << 21)
            | (1 << 20)
            | (1 << 19)
            | ((arbitration_id & 0x3FFFF) << 1)
            | rtr
        )
    return (arbitration_id << 21) | (rtr << 20)


def _check_bitrate(bitrate: object) -> int:
    if isinstance(bitrate, bool) or not isinstance(bitrate, int | float):
        raise TypeError(f"bitrate must be a number of bits per second, got {bitrate!r}")
    if bitrate != int(bitrate) or bitrate <= 0:
        raise ValueError(f"bitrate must be a positive whole number of bit/s, got {bitrate!r}")
    return int(bitrate)


class _Entry(NamedTuple):
    """A queued frame. As a tuple it orders itself for arbitration (``seq`` is unique, so
    the comparison never reaches the bus or the message)."""

    priority: int  # the arbitration field (:func:`_priority`): lower wins
    queued: int  # queue time, ticks
    seq: int  # order of the send() calls
    bits: int  # wire length, interframe space included
    ticks: int  # time on the wire, ticks (CAN FD: the data phase at the data bitrate)
    bus: TimedBus  # the sender
    msg: Message  # the private copy every receiver shares


class _Arrival(NamedTuple):
    """A frame that cannot join the next arbitration round before ``ready`` (ticks)."""

    ready: int
    seq: int
    entry: _Entry


class _Route(NamedTuple):
    """Where one sender's frames of one ID go."""

    appends: tuple[Callable[[Message], None], ...]  # the receivers' inbox appends
    receivers: tuple[TimedBus, ...]


class _FrameInfo(NamedTuple):
    bits: int
    priority: int


class Segment:
    """One CAN segment in virtual time, shared by the :class:`TimedBus` on a channel.

    Normally created by the first :class:`TimedBus` on a channel and reached as
    ``bus.segment`` or :func:`get_segment`.  See the module docstring for the
    timing, arbitration and delivery semantics; :class:`WallSegment` is the same
    segment on the wall clock.
    """

    #: The clock this segment runs on: "virtual" (a driver moves it) or "wall".
    clock: ClassVar[str] = "virtual"
    #: A delivered frame's timestamp is ``time_origin`` + its end time (seconds).
    time_origin: float = 0.0

    _stats_since: int
    _n_frames: int
    _n_bits: int
    _n_ticks: int
    _delay_total: int
    _delay_max: int
    _per_id: dict[int, list[int]]

    def __init__(self, channel: Channel, bitrate: int, data_bitrate: int | None = None) -> None:
        self.channel: Final = channel
        self.bitrate: Final[int] = _check_bitrate(bitrate)
        #: CAN FD data-phase bitrate; None: a classic CAN segment, which carries no FD frame.
        self.data_bitrate: Final[int | None] = (
            None if data_bitrate is None else _check_bitrate(data_bitrate))
        #: Clock resolution: ticks per second (a multiple of 10**9 and of both bitrates).
        self.ticks_per_second: Final[int] = lcm(10**9, self.bitrate, self.data_bitrate or 1)
        #: Ticks per bit time (exact), and per bit of an FD data phase.
        self.ticks_per_bit: Final[int] = self.ticks_per_second // self.bitrate
        self.ticks_per_data_bit: Final[int] = (
            self.ticks_per_second // self.data_bitrate if self.data_bitrate else 0)
        # (arbitration_id, is_extended, brs, esi, data) -> (bits, ticks), FD frames only
        self._fd_cache: dict[tuple[int, bool, bool, bool, bytes], tuple[int, int]] = {}
        self._now = 0
        self._idle = 0  # end of the last transmission
        self._seq = 0
        # Frames admitted to the next arbitration round (a heap of entries) and
        # the earliest time that round can start.
        self._arb: list[_Entry] = []
        self._arb_floor = 0
        # Frames that cannot join that round (queued while a frame is on the
        # wire, or held by bus-off): a heap of arrivals.
        self._arrivals: list[_Arrival] = []
        self._buses: list[TimedBus] = []
        self._off: set[TimedBus] = set()  # buses currently bus-off
        self._rec_nonzero: set[TimedBus] = set()
        #: The buses the last delivered frame reached (a lockstep driver's hint).
        self.last_receivers: tuple[TimedBus, ...] = ()
        # (arbitration_id, is_extended, is_remote, dlc, data) -> (bits, priority)
        self._frame_cache: dict[tuple[int, bool, bool, int, bytes], _FrameInfo] = {}
        self.reset_stats()

    def __repr__(self) -> str:
        return (
            f"Segment(channel={self.channel!r}, bitrate={self.bitrate}, now={self.now!r}, "
            f"buses={len(self._buses)}, pending={self.pending()})"
        )

    # ------------------------------------------------------------------ time

    @property
    def now(self) -> float:
        """Current virtual time in seconds."""
        return self._now / self.ticks_per_second

    @property
    def now_ticks(self) -> int:
        """Current virtual time in ticks (see :attr:`ticks_per_second`)."""
        return self._now

    @property
    def bit_time(self) -> float:
        """Duration of one bit in seconds."""
        return 1.0 / self.bitrate

    @property
    def idle_since(self) -> float:
        """End of the last completed transmission, in seconds."""
        return self._idle / self.ticks_per_second

    def to_ticks(self, t: float) -> int:
        """Seconds to ticks, rounded to the nearest tick (as from the exact value of ``t``)."""
        scaled = t * self.ticks_per_second
        ticks = round(scaled)
        # The float product is within one unit in the last place of the exact
        # one; away from a half tick it rounds the same way, so only close
        # calls (and huge values) need exact arithmetic.
        if -(2**50) < scaled < 2**50 and abs(scaled - ticks) < 0.25:
            return int(ticks)
        return round(Fraction(t) * self.ticks_per_second)

    def from_ticks(self, ticks: int) -> float:
        """Ticks to seconds."""
        return ticks / self.ticks_per_second

    def transmission_time(self, msg: Message) -> float:
        """Seconds ``msg`` occupies this segment (exact wire length / bitrate; a CAN FD
        frame's data phase at the data bitrate)."""
        if msg.is_fd:
            return self._fd_bits_and_ticks(msg, bytes(msg.data))[1] / self.ticks_per_second
        return frame_bits_for_message(msg) / self.bitrate

    # ------------------------------------------------------------ scheduling

    def pending(self) -> int:
        """Number of frames queued and not yet delivered (the one on the wire included)."""
        return len(self._arb) + len(self._arrivals)

    def _select(self) -> tuple[_Entry, int] | None:
        """The next frame to complete and its start time, without removing it from ``_arb``.

        Admits every frame queued by the start of the next arbitration round to
        that round; holds back frames of bus-off buses until their recovery.
        """
        arb = self._arb
        arrivals = self._arrivals
        while True:
            idle = self._idle
            if arb:
                floor = self._arb_floor
                start = floor if floor > idle else idle
            elif arrivals:
                ready = arrivals[0].ready
                start = ready if ready > idle else idle
            else:
                return None
            if arrivals and arrivals[0].ready <= start:
                while arrivals and arrivals[0].ready <= start:
                    _, seq, entry = _heappop(arrivals)
                    off_until = entry.bus._off_until
                    if off_until > start:  # bus-off: wait for recovery
                        _heappush(arrivals, _Arrival(off_until, seq, entry))
                    else:
                        _heappush(arb, entry)
                if not arb:
                    continue
            self._arb_floor = start
            entry = arb[0]
            off_until = entry.bus._off_until
            if off_until > start:  # went bus-off after admission
                _heappop(arb)
                _heappush(arrivals, _Arrival(off_until, entry.seq, entry))
                continue
            return entry, start

    def _deliver(self, entry: _Entry, start: int) -> None:
        _, queued, _, bits, ticks, bus, msg = entry
        end = start + ticks
        self._idle = end
        if end > self._now:  # noqa: PLR1730 (hot path)
            self._now = end
        if self._off:
            self._recover_due(end)
        msg.timestamp = end / self.ticks_per_second
        aid = msg.arbitration_id
        route = bus._routes.get(aid if not msg.is_extended_id else ~aid)
        if route is None:
            route = self._route(bus, msg)
        for append in route.appends:
            append(msg)
        self.last_receivers = route.receivers
        if bus.receive_own_messages:
            echo = _copy_message(msg, msg.data, self.channel)
            echo.timestamp = msg.timestamp
            echo.is_rx = False
            bus.inbox.append(echo)
            self.last_receivers = (*route.receivers, bus)
        # fault confinement: a successful transmission and receptions
        if bus._tec:
            bus._tec -= 1
        if self._rec_nonzero:
            self._successful_receptions(bus)
        # statistics
        delay = start - queued
        row = self._per_id.get(aid)
        if row is None:
            row = self._per_id[aid] = [0, 0, 0, 0]
        row[0] += 1
        row[1] += bits
        row[2] += delay
        if delay > row[3]:  # noqa: PLR1730 (hot path)
            row[3] = delay
        self._n_frames += 1
        self._n_bits += bits
        self._n_ticks += ticks
        self._delay_total += delay
        if delay > self._delay_max:  # noqa: PLR1730 (hot path)
            self._delay_max = delay

    def advance(self) -> bool:
        """Complete the next transmission: move :attr:`now` to its end and deliver it.

        Returns ``False`` (and leaves time alone) if nothing is pending.
        """
        arb = self._arb
        if arb:
            if not self._arrivals and not self._off:  # fast path: one round, no bus-off
                idle = self._idle
                floor = self._arb_floor
                self._deliver(_heappop(arb), floor if floor > idle else idle)
                return True
        elif not self._arrivals:  # nothing pending (what _select would find)
            return False
        selected = self._select()
        if selected is None:
            return False
        _heappop(arb)
        self._deliver(*selected)
        return True

    def _advance_until_ticks(self, limit: int) -> int:
        count = 0
        arb = self._arb
        while True:
            selected = self._select()
            if selected is None:
                break
            entry, start = selected
            if start + entry.ticks > limit:
                break
            _heappop(arb)
            self._deliver(entry, start)
            count += 1
        self._now = max(self._now, limit)
        return count

    def advance_until(self, t: float) -> int:
        """Deliver every transmission that ends at or before ``t``; then move :attr:`now` to ``t``.

        Frames are delivered in order, each at its own end time; only frames
        already queued take part (nobody can react in between: step with
        :meth:`advance` for that).  A ``t`` in the past delivers nothing and
        leaves the clock alone.  Returns the number of frames delivered.
        """
        return self._advance_until_ticks(self.to_ticks(t))

    def set_time(self, t: float) -> int:
        """Move the clock forward to ``t`` seconds (e.g. the start of the next control period).

        Transmissions that end at or before ``t`` are completed first (as by
        :meth:`advance_until`), so no delivery is ever stamped before
        :attr:`now`; a frame still on the wire at ``t`` keeps the bus busy and
        frames queued afterwards wait for it.  Raises :class:`ValueError` if
        ``t`` is earlier than :attr:`now`.  Returns the number of frames delivered.
        """
        limit = self.to_ticks(t)
        if limit < self._now:
            raise ValueError(f"cannot move time backwards: now={self.now!r}, t={t!r}")
        return self._advance_until_ticks(limit)

    def next_delivery_ticks(self) -> int | None:
        """End time, in ticks, of the next transmission, or ``None`` if nothing is pending."""
        selected = self._select()
        if selected is None:
            return None
        entry, start = selected
        return start + entry.ticks

    def advance_through(self, t: float) -> bool:
        """:meth:`advance` if the next transmission ends at or before ``t`` seconds.

        Returns whether a frame was delivered (the lockstep driver's step).
        """
        selected = self._select()
        if selected is None:
            return False
        entry, start = selected
        if (start + entry.ticks) / self.ticks_per_second > t:
            return False
        _heappop(self._arb)
        self._deliver(entry, start)
        return True

    def next_delivery_time(self) -> float | None:
        """End time, in seconds, of the next transmission, or ``None`` if nothing is pending.

        For frames already queued; a frame queued later with a lower ID could
        still win the round if it is queued before that round starts.
        """
        ticks = self.next_delivery_ticks()
        return None if ticks is None else ticks / self.ticks_per_second

    def _frame_info(self, msg: Message, data: bytes) -> _FrameInfo:
        """(wire bits, arbitration priority) of a remote or unusual frame (memoised)."""
        key = (msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, data)
        cache = self._frame_cache
        info = cache.get(key)
        if info is None:
            bits = _fast_frame_bits(
                msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.dlc, data
            )
            if bits < 0:  # not a plain valid frame: the reference decides (or raises)
                bits = frame_bits_for_message(msg)
            info = _FrameInfo(
                bits, _priority(msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame)
            )
            if len(cache) >= _CACHE_LIMIT:
                cache.clear()
            cache[key] = info
        return info

    def _fd_bits_and_ticks(self, msg: Message, data: bytes) -> tuple[int, int]:
        """(wire bits, ticks on the wire) of a CAN FD frame (memoised)."""
        if self.data_bitrate is None:
            raise ValueError(f"segment {self.channel!r} is classic CAN: a CAN FD frame "
                             "needs a bus opened with fd=True (and data_bitrate)")
        brs, esi = bool(msg.bitrate_switch), bool(msg.error_state_indicator)
        key = (msg.arbitration_id, bool(msg.is_extended_id), brs, esi, data)
        found = self._fd_cache.get(key)
        if found is None:
            phases = fd_frame_bits(key[0], data, key[1], brs, esi)
            found = (phases.total, phases.nominal * self.ticks_per_bit
                     + phases.data * self.ticks_per_data_bit)
            if len(self._fd_cache) >= _CACHE_LIMIT:
                self._fd_cache.clear()
            self._fd_cache[key] = found
        return found

    def _enqueue(self, bus: TimedBus, msg: Message) -> None:
        if msg.is_error_frame:
            raise ValueError("the timed bus carries data and remote frames only")
        data = bytes(msg.data)
        if msg.is_fd:
            if not bus._fd:
                raise ValueError(f"{bus!r} was opened without fd=True: it cannot send a "
                                 "CAN FD frame")
            if msg.is_remote_frame:
                raise ValueError("CAN FD has no remote frames")
            bits, ticks = self._fd_bits_and_ticks(msg, data)
            aid, ext = msg.arbitration_id, msg.is_extended_id
            # the arbitration field is a classic data frame's (RRS is dominant, as RTR)
            priority = _priority(aid, True, False) if ext else aid << 21
        elif not msg.is_remote_frame and msg.dlc == len(data):
            # A plain data frame: its length from wire's memo, where the logger's meter
            # finds it too (wire checks the identifier and the length).
            aid, ext = msg.arbitration_id, msg.is_extended_id
            bits = data_frame_bits(aid, data, ext)
            ticks = bits * self.ticks_per_bit
            priority = _priority(aid, True, False) if ext else aid << 21  # as _priority
        else:
            bits, priority = self._frame_info(msg, data)
            ticks = bits * self.ticks_per_bit
        seq = self._seq
        self._seq = seq + 1
        now = self._now
        # one private copy per frame, shared by all receivers
        copy = _copy_message(msg, data, self.channel)
        entry: _Entry = _new_tuple(_Entry, (priority, now, seq, bits, ticks, bus, copy))
        arb = self._arb
        if arb:
            floor = self._arb_floor
            if floor > now:  # a round peeked for later (bus-off hold): the bus is idle now
                self._reopen_round()
            elif not self._arrivals and max(floor, self._idle) == now:
                _heappush(arb, entry)  # joins the round that starts now
                return
        elif not self._arrivals:
            _heappush(arb, entry)  # the bus is idle: a round starts now
            self._arb_floor = now
            return
        _heappush(self._arrivals, _Arrival(now, seq, entry))

    def _reopen_round(self) -> None:
        """Send the frames admitted to a round back to the arrivals (the round is undecided)."""
        arrivals = self._arrivals
        for entry in self._arb:
            off_until = entry.bus._off_until
            _heappush(arrivals, _Arrival(max(entry.queued, off_until), entry.seq, entry))
        self._arb.clear()

    def _filter_inbox(self, bus: TimedBus) -> None:
        """``bus``'s acceptance filters changed: apply them to its inbox and to routes."""
        bus._keep_matching()
        self._forget_routes()

    def _flush_tx(self, bus: TimedBus) -> None:
        """:meth:`TimedBus.flush_tx_buffer`: drop ``bus``'s frames not on the wire yet."""
        selected = self._select()
        keep = None
        if selected is not None:
            entry, start = selected
            if start < self._now:
                keep = entry
        self._drop(lambda entry: entry.bus is bus and entry is not keep)

    # ------------------------------------------------------------ membership

    def _attach(self, bus: TimedBus) -> None:
        self._buses.append(bus)
        self._forget_routes()

    def _detach(self, bus: TimedBus) -> None:
        self._buses.remove(bus)
        self._off.discard(bus)
        self._rec_nonzero.discard(bus)
        self._drop(lambda entry: entry.bus is bus)

    def _drop(self, condition: Callable[[_Entry], bool]) -> None:
        self._arrivals = [e for e in self._arrivals if not condition(e.entry)]
        heapq.heapify(self._arrivals)
        self._arb = [e for e in self._arb if not condition(e)]
        heapq.heapify(self._arb)
        self._forget_routes()

    def _forget_routes(self) -> None:
        """Forget the delivery routes (membership, bus-off or acceptance filters changed)."""
        for bus in self._buses:
            bus._routes = {}

    def _route(
        self, sender: TimedBus, msg: Message
    ) -> _Route:
        """The buses a frame of ``msg``'s ID reaches (and their inboxes' appends): every
        other listening bus whose acceptance filters let it in (a CAN controller
        filters in hardware, so a rejected frame never reaches its receive queue)."""
        aid = msg.arbitration_id
        receivers = tuple(
            b for b in self._buses
            if b is not sender and b not in self._off and b._matches_filters(msg)
        )
        route = _Route(tuple(b.inbox.append for b in receivers), receivers)
        sender._routes[aid if not msg.is_extended_id else ~aid] = route
        return route

    @property
    def buses(self) -> tuple[TimedBus, ...]:
        """The open buses on this segment, in the order they joined."""
        return tuple(self._buses)

    # ---------------------------------------------------- fault confinement

    def _check_member(self, bus: TimedBus) -> None:
        if bus.segment is not self or bus not in self._buses:
            raise ValueError(f"{bus!r} is not an open bus on segment {self.channel!r}")

    def _recover_due(self, t: int) -> None:
        recovered = [b for b in self._off if b._off_until <= t]
        if recovered:
            for bus in recovered:
                self._off.discard(bus)
                bus._off_until = _NOT_OFF
                bus._tec = 0
                bus._rec = 0
                self._rec_nonzero.discard(bus)
            self._forget_routes()

    def _successful_receptions(self, sender: TimedBus) -> None:
        for bus in list(self._rec_nonzero):
            if bus is sender or bus in self._off:
                continue
            rec = bus._rec
            rec = _PASSIVE_LIMIT - 1 if rec >= _PASSIVE_LIMIT else rec - 1
            bus._rec = rec
            if rec == 0:
                self._rec_nonzero.discard(bus)

    def error_state(self, bus: TimedBus) -> ErrorState:
        """Fault-confinement state of ``bus`` at :attr:`now`."""
        self._check_member(bus)
        if self._off:
            self._recover_due(self._now)
        if bus._off_until != _NOT_OFF:
            return ErrorState.BUS_OFF
        if bus._tec >= _PASSIVE_LIMIT or bus._rec >= _PASSIVE_LIMIT:
            return ErrorState.ERROR_PASSIVE
        return ErrorState.ERROR_ACTIVE

    def inject_error(self, bus: TimedBus, transmit: bool = True) -> ErrorState:
        """Count one error detected by ``bus`` at :attr:`now`: TEC += 8 (transmit) or REC += 1.

        TEC above 255 puts the bus bus-off until ``now + 128 * 11`` bit times.
        A bus that is already bus-off is left unchanged.  Only the counters
        change: no error frame is put on the wire and no frame is retransmitted.
        Returns the resulting :class:`ErrorState`.
        """
        state = self.error_state(bus)
        if state is ErrorState.BUS_OFF:
            return state
        if transmit:
            bus._tec += _TEC_STEP
            if bus._tec > _BUS_OFF_LIMIT:
                bus._off_until = self._now + BUS_OFF_RECOVERY_BITS * self.ticks_per_bit
                self._off.add(bus)
                self._forget_routes()
        else:
            bus._rec += 1
            self._rec_nonzero.add(bus)
        return self.error_state(bus)

    def recovery_time(self, bus: TimedBus) -> float | None:
        """When a bus-off ``bus`` recovers (seconds), or ``None`` if it is not bus-off."""
        if self.error_state(bus) is not ErrorState.BUS_OFF:
            return None
        return bus._off_until / self.ticks_per_second

    # ------------------------------------------------------------ statistics

    def reset_stats(self) -> None:
        """Forget the statistics gathered so far (the clock and queued frames are kept)."""
        self._stats_since = self._now
        self._n_frames = 0
        self._n_bits = 0
        self._n_ticks = 0
        self._delay_total = 0
        self._delay_max = 0
        # arbitration_id -> [frames, bits, total delay ticks, max delay ticks]
        self._per_id = {}

    def stats(self) -> dict[str, Any]:
        """Traffic statistics since creation or :meth:`reset_stats`; times in seconds.

        Keys: ``channel``, ``bitrate``, ``now``, ``elapsed``, ``frames``
        (delivered), ``bits`` (on the wire, interframe space included),
        ``busy_time`` (``bits`` / bitrate), ``utilisation`` (``busy_time`` /
        ``elapsed``, 0 when no time has passed), ``pending``,
        ``queue_delay_total``, ``queue_delay_mean``, ``queue_delay_max`` and
        ``per_id``: ``{arbitration_id: {"frames", "bits", "queue_delay_total",
        "queue_delay_mean", "queue_delay_max"}}`` sorted by ID.  The queue
        delay of a frame is its delivery time minus its queue time minus its
        own transmission time.
        """
        tps = self.ticks_per_second
        elapsed = self._now - self._stats_since
        busy = self._n_ticks
        n = self._n_frames
        per_id = {
            aid: {
                "frames": row[0],
                "bits": row[1],
                "queue_delay_total": row[2] / tps,
                "queue_delay_mean": row[2] / row[0] / tps,
                "queue_delay_max": row[3] / tps,
            }
            for aid, row in sorted(self._per_id.items())
        }
        return {
            "channel": self.channel,
            "bitrate": self.bitrate,
            "data_bitrate": self.data_bitrate,
            "now": self._now / tps,
            "elapsed": elapsed / tps,
            "frames": n,
            "bits": self._n_bits,
            "busy_time": busy / tps,
            "utilisation": busy / elapsed if elapsed > 0 else 0.0,
            "pending": self.pending(),
            "queue_delay_total": self._delay_total / tps,
            "queue_delay_mean": self._delay_total / n / tps if n else 0.0,
            "queue_delay_max": self._delay_max / tps,
            "per_id": per_id,
        }


def _copy_message(msg: Message, data: bytes | bytearray, channel: Channel) -> Message:
    """A cheap copy of a CAN message (no constructor checks), marked as received."""
    copy = _new_message(Message)
    copy.timestamp = msg.timestamp
    copy.arbitration_id = msg.arbitration_id
    copy.is_extended_id = msg.is_extended_id
    copy.is_remote_frame = msg.is_remote_frame
    copy.is_error_frame = False
    copy.channel = channel
    copy.dlc = msg.dlc
    copy.data = bytearray(data)
    copy.is_fd = msg.is_fd
    copy.is_rx = True
    copy.bitrate_switch = msg.bitrate_switch
    copy.error_state_indicator = msg.error_state_indicator
    return copy


def _refuse_driving(segment: Segment) -> RuntimeError:
    return RuntimeError(
        f"segment {segment.channel!r} runs on the wall clock and advances by itself; "
        "open its first bus with clock='virtual' to drive its time")


class WallSegment(Segment):
    """A :class:`Segment` on the wall clock: it advances by itself (``time.monotonic``).

    Created by the first :class:`TimedBus` on a channel opened with ``clock="wall"``
    (or ``clock=None``, the default).  Every public method first delivers the frames
    whose end time has passed; all of them hold the segment's lock, so buses on it
    can be used from several threads.  The driver's methods (:meth:`advance`,
    :meth:`advance_until`, :meth:`set_time`, :meth:`advance_through`) raise
    :class:`RuntimeError`.  See the module docstring ("Clocks").
    """

    clock: ClassVar[str] = "wall"

    def __init__(self, channel: Channel, bitrate: int, data_bitrate: int | None = None) -> None:
        #: Guards everything below; receivers wait on it for deliveries.
        self._cond = threading.Condition(threading.RLock())
        self._stamp = 0.0  # the timestamp of the frame being delivered
        origin_ns = time.time_ns()
        self._mono0 = time.monotonic_ns()
        self._ticks_per_ns = 0  # the clock reads 0 until Segment.__init__ sets the tick rate
        super().__init__(channel, bitrate, data_bitrate)
        self._ticks_per_ns = self.ticks_per_second // 10**9
        #: ``time.time()`` at tick 0: a delivered frame's timestamp is this plus its end.
        self.time_origin = origin_ns / 10**9
        self._epoch_ticks: Final = origin_ns * self._ticks_per_ns

    def __repr__(self) -> str:
        return super().__repr__()[:-1] + ", clock='wall')"

    # ------------------------------------------------------------ the clock

    def _wall_ticks(self) -> int:
        return (time.monotonic_ns() - self._mono0) * self._ticks_per_ns

    def _sync(self) -> None:
        """Catch up with the wall clock: deliver every frame that has ended by now.

        The caller holds the lock."""
        if self._advance_until_ticks(self._wall_ticks()):
            self._cond.notify_all()

    def _deliver(self, entry: _Entry, start: int) -> None:
        stamp = (start + entry.ticks + self._epoch_ticks) / self.ticks_per_second
        self._stamp = stamp  # read by the receivers' copying appends (see _route)
        super()._deliver(entry, start)
        entry.msg.timestamp = stamp
        bus = entry.bus
        if bus.receive_own_messages:
            bus.inbox[-1].timestamp = stamp  # the echo, appended last

    def _route(self, sender: TimedBus, msg: Message) -> _Route:
        """As :meth:`Segment._route`, but each receiver gets a private copy."""
        route = super()._route(sender, msg)
        route = _Route(tuple(self._copying_append(b) for b in route.receivers),
                       route.receivers)
        aid = msg.arbitration_id
        sender._routes[aid if not msg.is_extended_id else ~aid] = route
        return route

    def _copying_append(self, bus: TimedBus) -> Callable[[Message], None]:
        append = bus.inbox.append
        channel = self.channel

        def deliver(msg: Message) -> None:
            copy = _copy_message(msg, msg.data, channel)
            copy.timestamp = self._stamp
            append(copy)

        return deliver

    # ------------------------------------------------------ what buses call

    def _send(self, bus: TimedBus, msg: Message) -> None:
        """:meth:`TimedBus.send` on the wall clock: queue ``msg`` now, wake the receivers."""
        with self._cond:
            if not bus._open:
                raise CanOperationError("Cannot operate on a closed bus")
            self._sync()
            if bus._off_until != _NOT_OFF and (
                    Segment.error_state(self, bus) is ErrorState.BUS_OFF):
                raise CanOperationError(f"{bus!r} is bus-off")
            self._enqueue(bus, msg)
            self._cond.notify_all()  # a waiting receiver must look at the new next end

    def _receive(self, bus: TimedBus, timeout: float | None) -> Message | None:
        """:meth:`TimedBus.recv` on the wall clock: wait up to ``timeout`` for a frame."""
        cond = self._cond
        with cond:
            if not bus._open:
                raise CanOperationError("Cannot operate on a closed bus")
            inbox = bus.inbox
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                self._sync()
                if inbox:
                    return inbox.popleft()
                if not bus._open:  # shut down while this thread waited
                    return None
                wait = None
                if deadline is not None:
                    wait = deadline - time.monotonic()
                    if wait <= 0:
                        return None
                end = Segment.next_delivery_ticks(self)
                if end is not None:  # wake when the next transmission ends
                    until = max(end - self._wall_ticks(), 0) / self.ticks_per_second
                    if wait is None or until < wait:
                        wait = until
                cond.wait(wait)

    def _filter_inbox(self, bus: TimedBus) -> None:
        with self._cond:
            super()._filter_inbox(bus)

    def _flush_tx(self, bus: TimedBus) -> None:
        with self._cond:
            self._sync()
            super()._flush_tx(bus)

    def _attach(self, bus: TimedBus) -> None:
        with self._cond:
            self._sync()  # the frames that ended before it joined are not for it
            super()._attach(bus)

    def _detach(self, bus: TimedBus) -> None:
        with self._cond:
            self._sync()
            super()._detach(bus)
            bus.inbox.clear()
            self._cond.notify_all()  # a thread waiting in its recv returns

    # ------------------------------------------- the public API, under the lock

    @property
    def now(self) -> float:
        """Current segment time in seconds: ``time.monotonic()`` since the segment's creation."""
        with self._cond:
            self._sync()
            return self._now / self.ticks_per_second

    @property
    def now_ticks(self) -> int:
        """Current segment time in ticks."""
        with self._cond:
            self._sync()
            return self._now

    @property
    def idle_since(self) -> float:
        """End of the last completed transmission, in seconds."""
        with self._cond:
            self._sync()
            return self._idle / self.ticks_per_second

    @property
    def buses(self) -> tuple[TimedBus, ...]:
        """The open buses on this segment, in the order they joined."""
        with self._cond:
            return tuple(self._buses)

    def pending(self) -> int:
        """Number of frames queued and not yet delivered (the one on the wire included)."""
        with self._cond:
            self._sync()
            return super().pending()

    def next_delivery_ticks(self) -> int | None:
        """End time, in ticks, of the next transmission, or ``None`` if nothing is pending."""
        with self._cond:
            self._sync()
            return super().next_delivery_ticks()

    def error_state(self, bus: TimedBus) -> ErrorState:
        """Fault-confinement state of ``bus`` now."""
        with self._cond:
            self._sync()
            return super().error_state(bus)

    def inject_error(self, bus: TimedBus, transmit: bool = True) -> ErrorState:
        """As :meth:`Segment.inject_error`, now; held frames wait for the recovery."""
        with self._cond:
            self._sync()
            state = super().inject_error(bus, transmit)
            self._cond.notify_all()  # the next delivery may have moved
            return state

    def recovery_time(self, bus: TimedBus) -> float | None:
        """When a bus-off ``bus`` recovers (segment seconds), or ``None`` if it is not bus-off."""
        with self._cond:
            self._sync()
            return super().recovery_time(bus)

    def reset_stats(self) -> None:
        """Forget the statistics gathered so far (the clock and queued frames are kept)."""
        with self._cond:
            self._sync()
            super().reset_stats()

    def stats(self) -> dict[str, Any]:
        """As :meth:`Segment.stats`, up to now (``now`` and ``elapsed`` in segment seconds)."""
        with self._cond:
            self._sync()
            return super().stats()

    def advance(self) -> bool:
        """Refused: the wall clock advances by itself (:class:`RuntimeError`)."""
        raise _refuse_driving(self)

    def advance_until(self, t: float) -> int:
        """Refused: the wall clock advances by itself (:class:`RuntimeError`)."""
        raise _refuse_driving(self)

    def set_time(self, t: float) -> int:
        """Refused: the wall clock advances by itself (:class:`RuntimeError`)."""
        raise _refuse_driving(self)

    def advance_through(self, t: float) -> bool:
        """Refused: the wall clock advances by itself (:class:`RuntimeError`)."""
        raise _refuse_driving(self)


def get_segment(channel: Channel) -> Segment:
    """The segment currently shared by the open buses on ``channel`` (KeyError if none)."""
    with _segments_lock:
        return _segments[channel]


class TimedBus(BusABC):
    """A python-can bus on a :class:`Segment`: bitrate, arbitration and busy time.

    :param channel: any hashable; buses with the same channel share a segment.
    :param bitrate: bit/s.  The first bus on a channel sets the segment's
        bitrate; a later bus with a different one raises :class:`ValueError`;
        ``None`` adopts the segment's bitrate (500 kbit/s for a new segment).
    :param receive_own_messages: also deliver this bus's frames to itself
        (as a separate copy with ``is_rx = False``).
    :param can_filters: as for :class:`can.BusABC`.
    :param kwargs: accepted and ignored, as other python-can interfaces do
        (``timing`` and the like).
    :param fd: CAN FD: this bus may send FD frames. The first bus on a channel sets
        whether the segment carries them; an FD frame on a classic segment, or sent
        by a bus opened without ``fd=True``, raises :class:`ValueError`.
    :param data_bitrate: the FD data phase's bit/s (needs ``fd=True``; default
        2 Mbit/s for a new segment, the segment's for a later bus).
    :param clock: ``"wall"``: the segment runs on the wall clock by itself
        (:class:`WallSegment`), and the bus behaves as python-can's other buses
        (``recv(timeout)`` waits, ``send_periodic``, :class:`can.Notifier`).
        ``"virtual"``: a driver moves the segment's time (:class:`Segment`).
        The first bus on a channel sets the segment's clock; a later bus naming
        the other one raises :class:`ValueError`; ``None`` (the default) adopts
        the segment's clock, and gives a new segment the wall clock.

    ``send`` queues the frame at ``segment.now``; ``recv`` waits on the wall
    clock and never waits in virtual time.  See the module docstring for the
    full semantics.
    """

    def __init__(
        self,
        channel: Channel = "seg0",
        bitrate: int | None = 500_000,
        receive_own_messages: bool = False,
        can_filters: Any = None,
        fd: bool = False,
        data_bitrate: int | None = None,
        clock: str | None = None,
        **kwargs: Any,
    ) -> None:
        if clock is not None and clock not in CLOCKS:
            raise ValueError(f"clock must be 'wall' or 'virtual' (or None), got {clock!r}")
        if bitrate is not None:
            bitrate = _check_bitrate(bitrate)
        self._fd = bool(fd)
        if data_bitrate is not None:
            if not self._fd:
                raise ValueError("data_bitrate is the CAN FD data phase's: give fd=True too")
            data_bitrate = _check_bitrate(data_bitrate)
        self._open = False
        # open and in virtual time: send and recv take the fast path (one test, as
        # the check for a closed bus it replaces)
        self._fast = False
        #: The wall-clock segment this bus is on, or None in virtual time.
        self._wall: WallSegment | None = None
        #: Frames delivered to this bus and not yet received, oldest first. A lockstep
        #: driver may look at it to see who has frames; take them with :meth:`recv`.
        self.inbox: deque[Message] = deque()
        # delivery routes of this bus's frames: arbitration ID (~ID if extended) ->
        # (the receivers' inbox appends, the receivers)
        self._routes: dict[int, _Route] = {}
        self._tec = 0
        self._rec = 0
        self._off_until = _NOT_OFF
        self._can_protocol = CanProtocol.CAN_FD if self._fd else CanProtocol.CAN_20
        self.channel_id = channel
        self.receive_own_messages = bool(receive_own_messages)
        with _segments_lock:
            segment = _segments.get(channel)
            if segment is None:
                if self._fd and data_bitrate is None:
                    data_bitrate = DEFAULT_DATA_BITRATE
                kind = Segment if clock == "virtual" else WallSegment
                segment = kind(channel, 500_000 if bitrate is None else bitrate, data_bitrate)
                _segments[channel] = segment
            elif clock is not None and clock != segment.clock:
                raise ValueError(
                    f"segment {channel!r} runs on the {segment.clock} clock; cannot join it "
                    f"with clock={clock!r} (the first bus on a channel sets its clock; "
                    "clock=None adopts it)")
            elif bitrate is not None and bitrate != segment.bitrate:
                raise ValueError(
                    f"segment {channel!r} runs at {segment.bitrate} bit/s; "
                    f"cannot join it at {bitrate} bit/s"
                )
            elif self._fd and segment.data_bitrate is None:
                raise ValueError(f"segment {channel!r} is classic CAN: cannot join it with "
                                 "fd=True (the first bus on a channel sets its mode)")
            elif self._fd and data_bitrate not in (None, segment.data_bitrate):
                raise ValueError(
                    f"segment {channel!r} has its data phase at {segment.data_bitrate} "
                    f"bit/s; cannot join it at {data_bitrate} bit/s")
            self.segment: Segment = segment
            if isinstance(segment, WallSegment):
                self._wall = segment
            segment._attach(self)
            self._open = True
            self._fast = self._wall is None
        self.channel_info = f"Timed CAN segment {channel!r} at {segment.bitrate} bit/s" + (
            f", CAN FD data phase at {segment.data_bitrate} bit/s" if segment.data_bitrate
            else "")
        try:
            super().__init__(channel=channel, can_filters=can_filters, **kwargs)
        except BaseException:
            self._leave()
            raise

    def __repr__(self) -> str:
        return f"TimedBus(channel={self.channel_id!r}, bitrate={self.segment.bitrate})"

    def _check_if_open(self) -> None:
        if not self._open:
            raise CanOperationError("Cannot operate on a closed bus")

    def _wall_segment(self) -> WallSegment:
        """The wall-clock segment of a bus off the fast path (raises if the bus is closed)."""
        wall = self._wall
        if not self._open or wall is None:
            raise CanOperationError("Cannot operate on a closed bus")
        return wall

    def send(self, msg: Message, timeout: float | None = None) -> None:
        """Queue ``msg`` (copied) at ``segment.now``; it is delivered when the segment advances
        (on the wall clock: by itself, once its wire time has passed).

        Raises :class:`can.CanOperationError` if the bus is closed or bus-off,
        :class:`ValueError` for CAN FD, error frames, or an invalid ID/DLC/payload.
        ``timeout`` is ignored: the transmit queue is unbounded.
        """
        if not self._fast:  # closed, or on the wall clock
            self._wall_segment()._send(self, msg)
            return
        if self._off_until != _NOT_OFF and self.error_state is ErrorState.BUS_OFF:
            raise CanOperationError(f"{self!r} is bus-off")
        self.segment._enqueue(self, msg)

    def recv(self, timeout: float | None = None) -> Message | None:
        """The next delivered frame, or ``None``.

        In virtual time it never waits.  On the wall clock it waits up to
        ``timeout`` seconds (``None``: for ever) for a frame to be delivered.
        Acceptance filters (``can_filters``, :meth:`set_filters`) act on
        delivery, as a CAN controller's hardware filters do, so the inbox holds
        only frames that pass them. In virtual time the returned message is
        shared with the other receivers: do not mutate it.
        """
        if not self._fast:  # closed, or on the wall clock
            return self._wall_segment()._receive(self, timeout)
        inbox = self.inbox
        return inbox.popleft() if inbox else None

    def _apply_filters(self, filters: Any) -> None:
        """Filters in "hardware": applied when the segment delivers (and to the inbox now)."""
        if self._open:
            self.segment._filter_inbox(self)
        else:
            self._keep_matching()

    def _keep_matching(self) -> None:
        """Drop the frames in the inbox that the acceptance filters do not pass."""
        if self._filters is not None and self.inbox:
            kept = [m for m in self.inbox if self._matches_filters(m)]
            self.inbox.clear()
            self.inbox.extend(kept)

    def _recv_internal(self, timeout: float | None) -> tuple[Message | None, bool]:
        if not self._fast:
            return self._wall_segment()._receive(self, timeout), True
        return (self.inbox.popleft() if self.inbox else None), True  # filtered on delivery

    def __iter__(self) -> Iterator[Message]:
        """Virtual time: drain the inbox (frames passing the filters), then stop.

        On the wall clock: yield frames as they arrive, for ever (as python-can's
        buses do).
        """
        if self._wall is not None:
            yield from super().__iter__()
            return
        while True:
            msg = self.recv(0)
            if msg is None:
                return
            yield msg

    def pending_rx(self) -> int:
        """Frames waiting in this bus's inbox (they passed the acceptance filters).

        On the wall clock the segment first delivers the frames that have ended by now."""
        wall = self._wall
        if wall is not None and self._open:
            with wall._cond:
                wall._sync()
                return len(self.inbox)
        return len(self.inbox)

    def flush_tx_buffer(self) -> None:
        """Discard this bus's frames that are queued but not yet on the wire.

        A frame whose transmission started before ``segment.now`` stays.
        """
        self._check_if_open()
        self.segment._flush_tx(self)

    # ------------------------------------------------------ fault confinement

    @property
    def error_state(self) -> ErrorState:
        """ISO 11898-1 fault-confinement state at ``segment.now``."""
        self._check_if_open()
        return self.segment.error_state(self)

    @property
    def state(self) -> BusState:
        """python-can view of :attr:`error_state` (bus-off is ``BusState.ERROR``)."""
        return {
            ErrorState.ERROR_ACTIVE: BusState.ACTIVE,
            ErrorState.ERROR_PASSIVE: BusState.PASSIVE,
            ErrorState.BUS_OFF: BusState.ERROR,
        }[self.error_state]

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("the timed bus derives its state from its error counters")

    @property
    def tec(self) -> int:
        """Transmit error counter."""
        self._check_if_open()
        self.segment.error_state(self)  # applies a recovery that is due
        return self._tec

    @property
    def rec(self) -> int:
        """Receive error counter."""
        self._check_if_open()
        self.segment.error_state(self)  # applies a recovery that is due
        return self._rec

    def inject_error(self, transmit: bool = True) -> ErrorState:
        """Shorthand for ``self.segment.inject_error(self, transmit)``."""
        self._check_if_open()
        return self.segment.inject_error(self, transmit)

    # --------------------------------------------------------------- closing

    def _leave(self) -> None:
        if not self._open:
            return
        self._open = False
        self._fast = False
        segment = self.segment
        with _segments_lock:
            segment._detach(self)
            if not segment._buses and _segments.get(self.channel_id) is segment:
                del _segments[self.channel_id]
        self.inbox.clear()

    def shutdown(self) -> None:
        """Leave the segment (dropping this bus's pending frames); the last bus removes it."""
        super().shutdown()
        self._leave()

    @staticmethod
    def _detect_available_configs() -> list[AutoDetectedConfig]:
        with _segments_lock:
            channels = list(_segments)
        return [{"interface": "timed", "channel": channel} for channel in channels]
