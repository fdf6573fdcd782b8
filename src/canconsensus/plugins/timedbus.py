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

import threading
from collections import deque
from collections.abc import Iterator
from typing import Any, Final

from can import BusABC, BusState, CanOperationError, Message
from can.bus import CanProtocol
from can.typechecking import AutoDetectedConfig, Channel

from canconsensus.plugins.segment import (
    _NOT_OFF,
    BUS_OFF_RECOVERY_BITS,
    CLOCKS,
    DEFAULT_DATA_BITRATE,
    ErrorState,
    Segment,
    WallSegment,
    _check_bitrate,
    _Route,
)

__all__ = [
    "BUS_OFF_RECOVERY_BITS",
    "ErrorState",
    "Segment",
    "TimedBus",
    "WallSegment",
    "get_segment",
]

#: Segments by channel; guarded by ``_segments_lock``.
_segments: Final[dict[Any, Segment]] = {}
_segments_lock: Final = threading.RLock()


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
