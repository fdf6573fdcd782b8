"""The timed bus's CAN segment model: exact wire times, arbitration, fault confinement.

:class:`Segment` (virtual time) and :class:`WallSegment` (the wall clock) are what every
:class:`~canconsensus.plugins.timedbus.TimedBus` on a channel shares; their timing,
arbitration and delivery rules are in :mod:`canconsensus.plugins.timedbus`'s docstring.
They are a module of their own, apart from the python-can bus class, so that mypyc can
compile them (:mod:`canconsensus.compiled`): a compiled class cannot extend ``can.BusABC``.
"""

from __future__ import annotations

import heapq
import threading
import time
from collections.abc import Callable
from enum import Enum
from fractions import Fraction
from math import lcm
from typing import TYPE_CHECKING, Any, ClassVar, Final, NamedTuple

from can import CanOperationError, Message
from can.typechecking import Channel

from canconsensus.network.wire import (
    _fast_frame_bits,
    data_frame_bits,
    fd_frame_bits,
    frame_bits_for_message,
)

if TYPE_CHECKING:  # the buses on a segment (their module imports this one)
    from canconsensus.plugins.timedbus import TimedBus

__all__ = [
    "BUS_OFF_RECOVERY_BITS",
    "CLOCKS",
    "DEFAULT_DATA_BITRATE",
    "ErrorState",
    "Segment",
    "WallSegment",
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

# Final: compiled, C statics rather than look-ups in the module dict (once per frame)
_heappush: Final = heapq.heappush
_heappop: Final = heapq.heappop
_new_message: Final = Message.__new__
_MESSAGE: Final = Message
_new_tuple: Final = tuple.__new__  # a NamedTuple from a tuple, without its Python-level __new__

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
    # the sender, a TimedBus (Any: compiled, a NamedTuple's field types are looked up at
    # import, and the bus module imports this one)
    bus: Any
    msg: Message  # the private copy every receiver shares


class _Arrival(NamedTuple):
    """A frame that cannot join the next arbitration round before ``ready`` (ticks)."""

    ready: int
    seq: int
    entry: _Entry


# the classes as C statics too (compiled), for the tuple.__new__ calls once per frame
_ENTRY: Final = _Entry
_ARRIVAL: Final = _Arrival


class _Route(NamedTuple):
    """Where one sender's frames of one ID go."""

    appends: tuple[Callable[[Message], None], ...]  # the receivers' inbox appends
    receivers: tuple[Any, ...]  # TimedBus (see _Entry.bus)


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
        arb = self._arb
        if arb and not self._arrivals and not self._off:
            # what _select() finds in one round without bus-off (once for every frame of a
            # timed run), as advance()'s fast path
            idle = self._idle
            floor = self._arb_floor
            start = floor if floor > idle else idle
            self._arb_floor = start
            entry = arb[0]
            if (start + entry.ticks) / self.ticks_per_second > t:
                return False
            _heappop(arb)
            self._deliver(entry, start)
            return True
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
        entry: _Entry = _new_tuple(_ENTRY, (priority, now, seq, bits, ticks, bus, copy))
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
        _heappush(self._arrivals, _new_tuple(_ARRIVAL, (now, seq, entry)))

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
    copy = _new_message(_MESSAGE)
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
