"""Tests for canconsensus.plugins.timedbus: one classic CAN segment in virtual time.

No timed assertions here.  Speed, measured by hand: a lockstep loop of 1500
periods in which each of N buses sends one 8-byte frame per period, the
segment delivers them (``while segment.advance()``), every bus drains its
inbox and ``set_time`` moves to the next period; against the same loop on
python-can's ``virtual`` bus (which needs no advancing).  CPU time per
delivered frame (one frame reaching one receiver), best of 5, on the shared
2-core test machine (loaded by parallel jobs), python-can 4.6.1, CPython 3.11:

    ==========================  =====  =====  =====  =====  =====
    buses N                       2      3      4      5      8
    ==========================  =====  =====  =====  =====  =====
    virtual, us                 12.4    9.4    9.1    8.8    9.2
    timed, repeated payload, us  3.0    1.2    0.84   0.65   0.39
    ratio                        4.1    7.6   10.8   13.5   23.4
    virtual, us                 11.2    9.5    9.2    9.9   10.7
    timed, new payload each, us  6.3    2.9    2.2    1.6    1.2
    ratio                        1.8    3.3    4.3    6.2    8.7
    ==========================  =====  =====  =====  =====  =====

``virtual`` deep-copies each frame once per receiver (about 5-7 us each
here), the timed bus copies it once per frame and appends the same object to
every inbox, so its cost is mostly per frame: about 3 us with a cached frame
length, plus about 3 us to compute the exact length of a payload not seen
before (``wire._fast_frame_bits``, which ``wire.frame_bits`` uses too; the
bit-by-bit construction it replaced took about 25 us).
"""

from __future__ import annotations

import itertools
import random
from collections.abc import Callable, Iterator
from fractions import Fraction

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.network.wire import fd_frame_bits, frame_bits, frame_bits_for_message
from canconsensus.plugins import segment, timedbus
from canconsensus.plugins.timedbus import (
    BUS_OFF_RECOVERY_BITS,
    ErrorState,
    Segment,
    TimedBus,
    get_segment,
)

FAST = settings(max_examples=60, deadline=None)

_channels = itertools.count()


def fresh_channel() -> str:
    return f"test-timed-{next(_channels)}"


BusFactory = Callable[..., TimedBus]


@pytest.fixture
def make_bus() -> Iterator[BusFactory]:
    """``make_bus(channel=None, **kwargs)``: a TimedBus, shut down after the test."""
    made: list[TimedBus] = []
    default = fresh_channel()

    def factory(channel: str | None = None, **kwargs: object) -> TimedBus:
        bus = TimedBus(channel=default if channel is None else channel, clock="virtual", **kwargs)
        made.append(bus)
        return bus

    yield factory
    for bus in made:
        bus.shutdown()


def std(arbitration_id: int, data: bytes = bytes(8), **kwargs: object) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kwargs)


def ext(arbitration_id: int, data: bytes = bytes(8), **kwargs: object) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=True, **kwargs)


def drain(bus: TimedBus) -> list[can.Message]:
    return list(bus)


def run_all(segment: Segment) -> int:
    count = 0
    while segment.advance():
        count += 1
    return count


# --------------------------------------------------------------------------- timing


def test_one_frame_is_delivered_after_its_exact_wire_length(make_bus: BusFactory) -> None:
    a, b = make_bus(bitrate=500_000), make_bus(bitrate=500_000)
    segment = a.segment
    assert segment is b.segment
    assert segment.now == 0.0
    msg = std(0x100)
    assert frame_bits_for_message(msg) == 126

    a.send(msg)
    assert segment.pending() == 1
    assert segment.next_delivery_time() == 126 / 500_000 == 252e-6
    assert b.recv(0) is None  # nothing moves until time is advanced
    assert segment.advance() is True
    assert segment.now == 252e-6
    assert segment.pending() == 0
    assert segment.advance() is False
    assert segment.now == 252e-6

    got = b.recv(0)
    assert got is not None
    assert got.timestamp == 252e-6
    assert got.is_rx
    assert got.channel == a.channel_id
    assert got.arbitration_id == 0x100
    assert not got.is_extended_id
    assert bytes(got.data) == bytes(8)
    assert got.dlc == 8
    assert b.recv(0) is None
    assert a.recv(0) is None  # no echo without receive_own_messages


def test_delivery_times_are_exact_sums_of_frame_lengths(make_bus: BusFactory) -> None:
    a, b = make_bus(bitrate=125_000), make_bus(bitrate=125_000)
    frames = [std(0x10 + i, bytes([i] * (i % 9))) for i in range(20)]
    for msg in frames:
        a.send(msg)
    assert run_all(a.segment) == 20
    got = drain(b)
    end = 0
    for msg, rx in zip(frames, got, strict=True):
        end += frame_bits_for_message(msg)
        assert rx.arbitration_id == msg.arbitration_id
        assert rx.timestamp == end / 125_000


def test_bitrate_that_does_not_divide_a_gigahertz_stays_exact(make_bus: BusFactory) -> None:
    a, b = make_bus(bitrate=83_333), make_bus(bitrate=83_333)
    segment = a.segment
    assert segment.ticks_per_second % 83_333 == 0
    assert segment.ticks_per_second % 10**9 == 0
    for _ in range(3):
        a.send(std(0x100))
    run_all(segment)
    assert [m.timestamp for m in drain(b)] == [k * 126 / 83_333 for k in (1, 2, 3)]
    assert segment.now_ticks == 3 * 126 * segment.ticks_per_bit


def test_transmission_time(make_bus: BusFactory) -> None:
    segment = make_bus(bitrate=250_000).segment
    assert segment.transmission_time(std(0x100)) == 126 / 250_000
    assert segment.bit_time == 1 / 250_000


# ---------------------------------------------------------------------- arbitration


ARBITRATION_CASES = [
    std(0x7FF),
    std(0x100, b"\x01"),
    std(0x100, is_remote_frame=True, data=b"", dlc=2),  # data beats remote, same ID
    ext(0x100 << 18),  # same base ID as 0x100: the standard frames win
    ext((0x0FF << 18) | 0x3FFFF),  # lower base ID: beats standard 0x100
    std(0x0FF),  # same base ID as the extended one above: wins
    std(0x000),
    ext(0x1FFFFFFF),
]
#: Wire order of ARBITRATION_CASES (indices), worked out by hand from the bit layout.
ARBITRATION_ORDER = [6, 5, 4, 1, 2, 3, 0, 7]


@FAST
@given(st.permutations(range(len(ARBITRATION_CASES))))
def test_arbitration_order_does_not_depend_on_send_order(send_order: list[int]) -> None:
    channel = fresh_channel()
    buses = [TimedBus(channel=channel, bitrate=500_000, clock="virtual")
             for _ in range(len(ARBITRATION_CASES))]
    listener = TimedBus(channel=channel)
    try:
        for index in send_order:  # every frame from its own node, all at time 0
            buses[index].send(ARBITRATION_CASES[index])
        run_all(listener.segment)
        got = drain(listener)
        expected = [ARBITRATION_CASES[i] for i in ARBITRATION_ORDER]
        assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in got] == [
            (m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in expected
        ]
        ends = list(itertools.accumulate(frame_bits_for_message(m) for m in expected))
        assert [m.timestamp for m in got] == [e / 500_000 for e in ends]
    finally:
        for bus in [*buses, listener]:
            bus.shutdown()


def test_same_id_ties_go_to_the_earlier_send(make_bus: BusFactory) -> None:
    a, b, listener = make_bus(), make_bus(), make_bus()
    b.send(std(0x123, b"B"))
    a.send(std(0x123, b"A"))
    b.send(std(0x123, b"C"))
    run_all(listener.segment)
    assert [bytes(m.data) for m in drain(listener)] == [b"B", b"A", b"C"]


def test_priority_key_matches_the_wire() -> None:
    key = segment._priority
    assert key(0x100, False, False) < key(0x100, False, True)  # RTR recessive
    assert key(0x100, False, True) < key(0x100 << 18, True, False)  # IDE recessive
    assert key(0x0FF << 18 | 0x3FFFF, True, True) < key(0x100, False, False)
    assert key(5, True, False) < key(5, True, True)
    assert key(5, True, False) < key(6, True, False)


def test_a_busy_bus_delays_a_later_urgent_frame(make_bus: BusFactory) -> None:
    a, b, listener = make_bus(bitrate=500_000), make_bus(bitrate=500_000), make_bus()
    segment = a.segment
    a.send(std(0x700))  # 126 bits: on the wire from 0 to 252 us
    segment.set_time(100e-6)
    assert segment.pending() == 1  # still on the wire
    b.send(std(0x001))  # would win arbitration, but the bus is busy
    assert segment.next_delivery_time() == 252e-6
    run_all(segment)
    low, high = drain(listener)
    assert (low.arbitration_id, low.timestamp) == (0x700, 252e-6)
    urgent_bits = frame_bits_for_message(std(0x001))
    assert (high.arbitration_id, high.timestamp) == (0x001, 252e-6 + urgent_bits / 500_000)
    stats = segment.stats()
    assert stats["per_id"][0x001]["queue_delay_max"] == pytest.approx(152e-6, abs=1e-15)
    assert stats["per_id"][0x700]["queue_delay_max"] == 0.0


def test_frames_queued_while_idle_start_at_their_queue_time(make_bus: BusFactory) -> None:
    a, listener = make_bus(bitrate=500_000), make_bus()
    segment = a.segment
    segment.set_time(1e-3)
    a.send(std(0x100))
    segment.advance()
    (msg,) = drain(listener)
    assert msg.timestamp == pytest.approx(1e-3 + 252e-6, abs=1e-15)
    assert segment.now_ticks == 1_000_000 + 252_000  # ns at 500 kbit/s
    assert segment.stats()["queue_delay_total"] == 0.0


def test_reaction_frames_compete_in_the_next_round(make_bus: BusFactory) -> None:
    requester, responder, other, listener = (make_bus(bitrate=500_000) for _ in range(4))
    segment = listener.segment
    requester.send(std(0x200))
    other.send(std(0x400))  # queued at 0, loses to 0x200
    assert segment.advance()
    first_end = segment.now
    (request,) = drain(responder)
    assert request.timestamp == first_end
    responder.send(std(0x300))  # a reaction, queued at first_end: beats the older 0x400
    run_all(segment)
    got = drain(listener)
    assert [m.arbitration_id for m in got] == [0x200, 0x300, 0x400]
    ends = list(itertools.accumulate(frame_bits_for_message(m) for m in got))
    assert [m.timestamp for m in got] == [end / 500_000 for end in ends]
    per_id = segment.stats()["per_id"]
    assert per_id[0x300]["queue_delay_total"] == 0.0
    assert per_id[0x400]["queue_delay_total"] == ends[1] / 500_000


def test_frames_queued_before_the_round_starts_join_it_after_a_peek(
    make_bus: BusFactory,
) -> None:
    a, b, listener = make_bus(), make_bus(), make_bus()
    segment = a.segment
    a.send(std(0x200))
    assert segment.next_delivery_time() == 252e-6  # a look does not close the round
    b.send(std(0x100))  # same instant: still competes, and wins
    run_all(segment)
    assert [m.arbitration_id for m in drain(listener)] == [0x100, 0x200]


# ------------------------------------------------------------------ time control


def test_advance_until_delivers_what_ends_by_then_and_moves_the_clock(
    make_bus: BusFactory,
) -> None:
    a, listener = make_bus(bitrate=500_000), make_bus()
    segment = a.segment
    for _ in range(3):
        a.send(std(0x100))
    assert segment.advance_until(504e-6) == 2  # ends at 252 and 504 us exactly
    assert segment.now == 504e-6
    assert segment.advance_until(600e-6) == 0
    assert segment.now == 600e-6
    assert segment.advance_until(100e-6) == 0  # the past: nothing happens
    assert segment.now == 600e-6
    assert segment.next_delivery_time() == 756e-6
    assert len(drain(listener)) == 2


def test_set_time_never_goes_backwards_and_completes_transmissions(
    make_bus: BusFactory,
) -> None:
    a, listener = make_bus(bitrate=500_000), make_bus()
    segment = a.segment
    a.send(std(0x100))
    a.send(std(0x101))
    assert segment.set_time(300e-6) == 1
    assert segment.now == 300e-6
    assert [m.timestamp for m in drain(listener)] == [252e-6]
    segment.set_time(300e-6)  # the same time is fine
    with pytest.raises(ValueError, match="backwards"):
        segment.set_time(299e-6)
    assert segment.next_delivery_time() == pytest.approx(252e-6 + 252e-6, abs=1e-15)


def test_to_ticks_rounds_like_the_exact_value(make_bus: BusFactory) -> None:
    segment = make_bus(bitrate=500_000).segment
    assert segment.to_ticks(0.01) == 10_000_000
    assert segment.to_ticks(3 * 0.01) == 30_000_000
    assert segment.to_ticks(0.1 + 0.2) == 300_000_000
    for close_call in (1.5e-9, 2.5e-9, 0.5e-9, 1e-3 + 0.5e-9, 12345.0000000005):
        exact = Fraction(close_call) * segment.ticks_per_second
        assert segment.to_ticks(close_call) == round(exact)
    assert segment.to_ticks(1e6) == 10**15
    assert segment.from_ticks(252_000) == 252e-6


def test_overload_frames_of_a_period_do_not_fit(make_bus: BusFactory) -> None:
    period = 0.01
    nodes = [make_bus(bitrate=50_000) for _ in range(4)]
    segment = nodes[0].segment
    frames = [std(0x100 + i) for i in range(4)] + [std(0x200 + i) for i in range(4)]
    for index, node in enumerate(nodes):  # 8 frames of 122..127 bits: over 19 ms at 50 kbit/s
        node.send(frames[index])
        node.send(frames[4 + index])
    ends = list(itertools.accumulate(frame_bits_for_message(m) for m in frames))
    assert ends[-1] / 50_000 > 2 * period * 0.95
    delivered = segment.advance_until(period)
    assert delivered == 3  # about 2.5 ms each: 3 fit into 10 ms
    assert segment.pending() == 5
    next_time = segment.next_delivery_time()
    assert next_time is not None
    assert next_time > period
    assert next_time == ends[3] / 50_000
    stats = segment.stats()
    assert stats["utilisation"] == pytest.approx(ends[2] / 50_000 / period)
    # the backlog delays the next period's most urgent frame
    segment.set_time(period)
    nodes[0].send(std(0x000))
    segment.advance_until(2 * period)
    urgent = [m for m in drain(nodes[1]) if m.arbitration_id == 0x000]
    assert urgent[0].timestamp == (ends[3] + frame_bits_for_message(std(0x000))) / 50_000


def test_the_same_load_fits_at_a_higher_bitrate(make_bus: BusFactory) -> None:
    nodes = [make_bus(bitrate=500_000) for _ in range(4)]
    segment = nodes[0].segment
    frames = [std(0x100 + i) for i in range(4)] + [std(0x200 + i) for i in range(4)]
    for index, node in enumerate(nodes):
        node.send(frames[index])
        node.send(frames[4 + index])
    assert segment.advance_until(0.01) == 8
    assert segment.next_delivery_time() is None
    bits = sum(frame_bits_for_message(m) for m in frames)
    assert segment.stats()["bits"] == bits
    assert segment.stats()["utilisation"] == pytest.approx(bits / 500_000 / 0.01)


# ---------------------------------------------------------------------- delivery


def test_receive_own_messages(make_bus: BusFactory) -> None:
    talker = make_bus(receive_own_messages=True)
    quiet, listener = make_bus(), make_bus()
    talker.send(std(0x100))
    quiet.send(std(0x101))
    run_all(talker.segment)
    own = drain(talker)
    assert [(m.arbitration_id, m.is_rx) for m in own] == [(0x100, False), (0x101, True)]
    assert own[0].timestamp == 252e-6
    assert [m.arbitration_id for m in drain(quiet)] == [0x100]
    others = drain(listener)
    assert [(m.arbitration_id, m.is_rx) for m in others] == [(0x100, True), (0x101, True)]
    assert others[0] is not own[0]


def test_one_shared_copy_per_frame(make_bus: BusFactory) -> None:
    a, b, c = make_bus(), make_bus(), make_bus()
    msg = std(0x100, b"\x01\x02")
    a.send(msg)
    msg.data[0] = 0xFF  # the sender may reuse its message at once
    msg.arbitration_id = 0x555
    run_all(a.segment)
    got_b, got_c = b.recv(0), c.recv(0)
    assert got_b is got_c  # the same object for every receiver: do not mutate
    assert got_b is not msg
    assert got_b is not None
    assert (got_b.arbitration_id, bytes(got_b.data)) == (0x100, b"\x01\x02")
    assert isinstance(got_b.data, bytearray)


def test_recv_never_waits(make_bus: BusFactory) -> None:
    bus = make_bus()
    assert bus.recv(0) is None
    assert bus.recv(0.5) is None
    assert bus.recv(None) is None
    assert list(bus) == []


def test_filters_apply(make_bus: BusFactory) -> None:
    a = make_bus()
    b = make_bus(can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    for arbitration_id in (0x100, 0x200, 0x10F, 0x300):
        a.send(std(arbitration_id))
    run_all(a.segment)
    # acceptance filters act on delivery, as a controller's hardware filters do
    assert b.pending_rx() == 2
    assert [m.arbitration_id for m in drain(b)] == [0x100, 0x10F]


def test_filters_set_later_apply_to_later_deliveries_and_the_inbox(make_bus: BusFactory) -> None:
    a, b, c = make_bus(), make_bus(), make_bus()
    a.send(std(0x200))
    run_all(a.segment)
    b.set_filters([{"can_id": 0x100, "can_mask": 0x7FF}])
    assert b.pending_rx() == 0  # the frame already received does not pass: dropped
    for arbitration_id in (0x100, 0x200):
        a.send(std(arbitration_id))
    run_all(a.segment)
    assert [m.arbitration_id for m in drain(b)] == [0x100]
    assert [m.arbitration_id for m in drain(c)] == [0x200, 0x100, 0x200]
    b.set_filters(None)
    a.send(std(0x300))
    run_all(a.segment)
    assert [m.arbitration_id for m in drain(b)] == [0x300]


def test_invalid_frames_are_rejected(make_bus: BusFactory) -> None:
    a = make_bus()
    with pytest.raises(ValueError, match="without fd=True"):
        a.send(can.Message(arbitration_id=0x100, data=bytes(12), is_fd=True))
    with pytest.raises(ValueError, match="data and remote frames only"):
        a.send(can.Message(arbitration_id=0x100, is_error_frame=True))
    with pytest.raises(ValueError, match="identifier"):
        a.send(can.Message(arbitration_id=0x800, is_extended_id=False))
    bad_dlc = std(0x100, b"\x00\x00")
    bad_dlc.dlc = 5
    with pytest.raises(ValueError, match="DLC"):
        a.send(bad_dlc)
    assert a.segment.pending() == 0
    with pytest.raises(ValueError, match="is classic CAN: cannot join it with fd=True"):
        make_bus(fd=True)


# --------------------------------------------------------------------------- CAN FD


def test_fd_frame_takes_its_two_rate_time_and_keeps_its_flags(make_bus: BusFactory) -> None:
    """An FD frame occupies the segment for its nominal bits at the bitrate plus its data
    phase at the data bitrate (wire.fd_frame_bits), and arrives as the FD frame it was."""
    a = make_bus(bitrate=500_000, fd=True, data_bitrate=2_000_000)
    b = make_bus(fd=True)  # adopts the segment's two bitrates
    assert b.segment.data_bitrate == 2_000_000
    assert b.protocol is can.CanProtocol.CAN_FD
    msg = std(0x123, bytes(range(12)), is_fd=True, bitrate_switch=True)
    a.send(msg)
    assert run_all(a.segment) == 1
    phases = fd_frame_bits(0x123, bytes(range(12)), False, True)
    assert phases.data > 0
    # 500 kbit/s: 2000 ns a bit; 2 Mbit/s: 500 ns a bit (exact integer ticks)
    assert a.segment.now_ticks == phases.nominal * 2000 + phases.data * 500
    assert a.segment.transmission_time(msg) == pytest.approx(phases.seconds(500_000, 2_000_000))
    (got,) = drain(b)
    assert (got.is_fd, got.bitrate_switch, bytes(got.data)) == (True, True, bytes(range(12)))
    stats = a.segment.stats()
    assert stats["bits"] == phases.total
    assert stats["busy_time"] == pytest.approx(phases.seconds(500_000, 2_000_000))
    # without BRS the whole frame goes at the nominal rate
    a.send(std(0x123, bytes(range(12)), is_fd=True, bitrate_switch=False))
    start = a.segment.now_ticks
    run_all(a.segment)
    slow = fd_frame_bits(0x123, bytes(range(12)), False, False)
    assert (slow.data, a.segment.now_ticks - start) == (0, slow.nominal * 2000)


def test_classic_and_fd_frames_share_a_segment_in_arbitration_order(
    make_bus: BusFactory,
) -> None:
    fd = make_bus(fd=True, data_bitrate=4_000_000)
    classic = make_bus()  # a classic controller on the FD segment
    rx = make_bus(fd=True)
    fd.send(std(0x200, bytes(16), is_fd=True, bitrate_switch=True))
    classic.send(std(0x100))
    fd.send(std(0x080, bytes(8), is_fd=True, bitrate_switch=True))
    run_all(fd.segment)
    # queued at one time: one arbitration round, the lowest ID first, classic or FD alike
    assert [(m.arbitration_id, m.is_fd) for m in drain(rx)] == [
        (0x080, True), (0x100, False), (0x200, True)]


def test_fd_frames_need_an_fd_bus_and_segment(make_bus: BusFactory) -> None:
    classic = make_bus()
    with pytest.raises(ValueError, match="without fd=True"):
        classic.send(std(0x100, bytes(12), is_fd=True))
    fd = make_bus(channel=fresh_channel(), fd=True, data_bitrate=2_000_000)
    with pytest.raises(ValueError, match="no remote frames"):
        fd.send(can.Message(arbitration_id=0x100, is_remote_frame=True, is_fd=True, dlc=4))
    with pytest.raises(ValueError, match="data phase at 2000000"):
        make_bus(channel=fd.channel_id, fd=True, data_bitrate=5_000_000)
    with pytest.raises(ValueError, match="give fd=True"):
        make_bus(channel=fresh_channel(), data_bitrate=2_000_000)


def test_can_bus_opens_an_fd_timed_bus_as_python_can_users_expect() -> None:
    channel = fresh_channel()
    with can.Bus(interface="timed", channel=channel, fd=True, bitrate=500_000,
                 data_bitrate=2_000_000, clock="virtual") as a, \
            can.Bus(interface="timed", channel=channel, fd=True) as b:
        a.send(can.Message(arbitration_id=0x10, data=bytes(64), is_fd=True,
                           is_extended_id=False))
        a.segment.advance()
        got = b.recv(0)
        assert got is not None
        assert got.is_fd
        assert len(got.data) == 64


def test_closed_bus_refuses_to_work(make_bus: BusFactory) -> None:
    a, _b = make_bus(), make_bus()
    a.shutdown()
    a.shutdown()  # twice is fine
    with pytest.raises(can.CanOperationError):
        a.send(std(0x100))
    with pytest.raises(can.CanOperationError):
        a.recv(0)


def test_flush_tx_buffer_keeps_the_frame_on_the_wire(make_bus: BusFactory) -> None:
    a, b, listener = make_bus(), make_bus(), make_bus()
    segment = a.segment
    for arbitration_id in (0x100, 0x101, 0x102):
        a.send(std(arbitration_id))
    b.send(std(0x200))
    segment.set_time(100e-6)  # 0x100 is on the wire
    a.flush_tx_buffer()
    run_all(segment)
    assert [m.arbitration_id for m in drain(listener)] == [0x100, 0x200]


# ---------------------------------------------------------------------- registry


def test_segment_registry_is_shared_and_cleaned_up() -> None:
    channel = fresh_channel()
    a = TimedBus(channel=channel, bitrate=250_000, clock="virtual")
    b = TimedBus(channel=channel, bitrate=None)  # adopts the segment's bitrate
    segment = get_segment(channel)
    assert a.segment is b.segment is segment
    assert segment.bitrate == 250_000
    assert segment.buses == (a, b)
    a.send(std(0x100))
    b.send(std(0x101))
    a.shutdown()
    assert get_segment(channel) is segment
    assert segment.buses == (b,)
    assert segment.pending() == 1  # a's frame left with a
    assert {"interface": "timed", "channel": channel} in TimedBus._detect_available_configs()
    b.shutdown()
    with pytest.raises(KeyError):
        get_segment(channel)
    assert channel not in timedbus._segments
    c = TimedBus(channel=channel, clock="virtual")
    try:
        assert c.segment is not segment
        assert c.segment.now == 0.0
        assert c.segment.bitrate == 500_000
    finally:
        c.shutdown()
    assert channel not in timedbus._segments


def test_bitrate_mismatch_is_an_error(make_bus: BusFactory) -> None:
    a = make_bus(bitrate=500_000)
    with pytest.raises(ValueError, match="500000"):
        make_bus(bitrate=250_000)
    assert a.segment.buses == (a,)  # the refused bus never joined
    with pytest.raises(ValueError, match="positive"):
        make_bus(channel=fresh_channel(), bitrate=0)
    with pytest.raises(TypeError):
        make_bus(channel=fresh_channel(), bitrate="fast")


def test_can_bus_factory_creates_a_timed_bus(monkeypatch: pytest.MonkeyPatch) -> None:
    """``can.Bus(interface="timed")``: registered here at runtime if the entry point is missing."""
    if "timed" not in can.interfaces.BACKENDS:
        monkeypatch.setitem(
            can.interfaces.BACKENDS, "timed", ("canconsensus.plugins.timedbus", "TimedBus")
        )
    if "timed" not in can.util.VALID_INTERFACES:  # a frozenset computed at import
        monkeypatch.setattr(can.util, "VALID_INTERFACES", can.util.VALID_INTERFACES | {"timed"})
    channel = fresh_channel()
    with (
        can.Bus(interface="timed", channel=channel, bitrate=250_000, clock="virtual") as a,
        can.Bus(interface="timed", channel=channel, bitrate=250_000) as b,
    ):
        assert isinstance(a, TimedBus)
        assert a.segment is b.segment
        assert a.segment.bitrate == 250_000
        a.send(std(0x100))
        a.segment.advance()
        msg = b.recv(0)
        assert msg is not None
        assert msg.timestamp == 126 / 250_000
    assert channel not in timedbus._segments


# ------------------------------------------------------------------- determinism


def scripted_run(seed: int) -> list[tuple[int, int, bytes, float, bool]]:
    """A random but seeded mix of periodic sends and reactions; returns every reception."""
    rng = random.Random(seed)
    channel = fresh_channel()
    buses = [TimedBus(channel=channel, bitrate=125_000, clock="virtual") for _ in range(5)]
    segment = buses[0].segment
    log: list[tuple[int, int, bytes, float, bool]] = []
    try:
        for period in range(20):
            segment.set_time(period * 0.005)
            for node, bus in enumerate(buses):
                if rng.random() < 0.7:
                    data = rng.randbytes(rng.randint(0, 8))
                    bus.send(
                        can.Message(
                            arbitration_id=0x100 + node,
                            data=data,
                            is_extended_id=rng.random() < 0.2,
                        )
                    )
            while segment.advance():
                for node, bus in enumerate(buses):
                    for msg in bus:
                        log.append(
                            (
                                node,
                                msg.arbitration_id,
                                bytes(msg.data),
                                msg.timestamp,
                                msg.is_extended_id,
                            )
                        )
                        if msg.arbitration_id == 0x101 and node == 3:
                            bus.send(std(0x050, bytes(msg.data)))  # a reaction
        return log
    finally:
        for bus in buses:
            bus.shutdown()


def test_same_sends_give_the_same_deliveries() -> None:
    first, second = scripted_run(7), scripted_run(7)
    assert first == second
    assert len(first) > 100
    assert any(entry[1] == 0x050 for entry in first)  # reactions happened
    times = [entry[3] for entry in first]
    assert times == sorted(times)


def reference_schedule(
    sends: list[tuple[int, int, can.Message]], bitrate: int
) -> list[tuple[int, int, Fraction]]:
    """Offline schedule of ``(queue tick, sender, msg)``: (seq, sender, end time) in order.

    Written from the rule alone: each round starts when the bus is idle and
    some frame is queued, among the frames queued by then; lowest wire
    priority, then queue time, then send order wins.
    """
    pending = [(tick, seq, node, msg) for seq, (tick, node, msg) in enumerate(sends)]
    idle = Fraction(0)
    out = []
    while pending:
        start = max(idle, Fraction(min(p[0] for p in pending), 10**9))
        ready = [p for p in pending if Fraction(p[0], 10**9) <= start]
        winner = min(
            ready,
            key=lambda p: (
                segment._priority(p[3].arbitration_id, p[3].is_extended_id, p[3].is_remote_frame),
                p[0],
                p[1],
            ),
        )
        pending.remove(winner)
        idle = start + Fraction(frame_bits_for_message(winner[3]), bitrate)
        out.append((winner[1], winner[2], idle))
    return out


frame_strategy = st.builds(
    lambda arbitration_id, extended, data: can.Message(
        arbitration_id=arbitration_id if extended else arbitration_id & 0x7FF,
        is_extended_id=extended,
        data=data,
    ),
    st.sampled_from([0x000, 0x0FF, 0x100, 0x101, 0x3FFFF, 0x100 << 18, 0x7FF, 0x1FFFFFFF]),
    st.booleans(),
    st.binary(max_size=8),
)


@settings(max_examples=150, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(min_value=0, max_value=600),  # gap to the previous send, in us
            st.integers(min_value=0, max_value=3),  # sender
            frame_strategy,
            st.booleans(),  # peek at next_delivery_time after this send
        ),
        min_size=1,
        max_size=25,
    )
)
def test_segment_matches_an_offline_reference_schedule(
    script: list[tuple[int, int, can.Message, bool]],
) -> None:
    bitrate = 500_000
    channel = fresh_channel()
    buses = [TimedBus(channel=channel, bitrate=bitrate, clock="virtual") for _ in range(4)]
    listener = TimedBus(channel=channel)
    segment = listener.segment
    try:
        sends = []
        tick = 0
        for gap_us, node, msg, peek in script:
            tick += gap_us * 1000
            segment.set_time(tick / 10**9)
            assert segment.now_ticks == tick
            buses[node].send(msg)
            sends.append((tick, node, msg))
            if peek:
                segment.next_delivery_time()
        run_all(segment)
        expected = reference_schedule(sends, bitrate)
        got = drain(listener)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (sends[seq][2].arbitration_id, bytes(sends[seq][2].data)) for seq, _, _ in expected
        ]
        assert [m.timestamp for m in got] == [float(end) for _, _, end in expected]
        delays = [
            end
            - Fraction(frame_bits_for_message(sends[seq][2]), bitrate)
            - Fraction(sends[seq][0], 10**9)
            for seq, _, end in expected
        ]
        assert segment.stats()["queue_delay_total"] == pytest.approx(float(sum(delays)))
    finally:
        for bus in [*buses, listener]:
            bus.shutdown()


# ------------------------------------------------------------------- statistics


def test_stats(make_bus: BusFactory) -> None:
    a, b = make_bus(bitrate=500_000), make_bus()
    segment = a.segment
    assert segment.stats()["frames"] == 0
    assert segment.stats()["utilisation"] == 0.0
    a.send(std(0x200))
    b.send(std(0x100))
    a.send(std(0x200))
    run_all(segment)
    segment.set_time(1e-3)
    stats = segment.stats()
    assert stats["frames"] == 3
    assert stats["bits"] == 3 * 126
    assert stats["busy_time"] == pytest.approx(756e-6)
    assert stats["utilisation"] == pytest.approx(0.756)
    assert stats["now"] == stats["elapsed"] == 1e-3
    assert stats["pending"] == 0
    # 0x100 first (no wait), then 0x200 (waited 252 us), then 0x200 (504 us)
    assert stats["queue_delay_total"] == pytest.approx(756e-6)
    assert stats["queue_delay_max"] == pytest.approx(504e-6)
    assert stats["queue_delay_mean"] == pytest.approx(252e-6)
    assert list(stats["per_id"]) == [0x100, 0x200]
    assert stats["per_id"][0x200] == {
        "frames": 2,
        "bits": 252,
        "queue_delay_total": pytest.approx(756e-6),
        "queue_delay_mean": pytest.approx(378e-6),
        "queue_delay_max": pytest.approx(504e-6),
    }
    segment.reset_stats()
    assert segment.stats()["frames"] == 0
    assert segment.stats()["elapsed"] == 0.0


# ------------------------------------------------------------ fault confinement


def test_error_counters_and_states(make_bus: BusFactory) -> None:
    a, b = make_bus(bitrate=500_000), make_bus()
    segment = a.segment
    assert a.error_state is ErrorState.ERROR_ACTIVE
    assert a.state is can.BusState.ACTIVE
    for _ in range(15):
        segment.inject_error(a, transmit=True)
    assert (a.tec, a.error_state) == (120, ErrorState.ERROR_ACTIVE)
    assert a.inject_error() is ErrorState.ERROR_PASSIVE  # TEC 128
    assert a.state is can.BusState.PASSIVE
    a.send(std(0x100))
    run_all(segment)  # a successful transmission: TEC - 1
    assert (a.tec, a.error_state) == (127, ErrorState.ERROR_ACTIVE)
    # receive errors
    for _ in range(128):
        b.inject_error(transmit=False)
    assert (b.rec, b.error_state) == (128, ErrorState.ERROR_PASSIVE)
    a.send(std(0x100))
    run_all(segment)  # a successful reception: REC above 127 drops to 127
    assert (b.rec, b.error_state) == (127, ErrorState.ERROR_ACTIVE)
    a.send(std(0x100))
    run_all(segment)
    assert b.rec == 126
    with pytest.raises(ValueError, match="not an open bus"):
        segment.inject_error(make_bus(channel=fresh_channel()))


def test_bus_off_blocks_sending_and_recovers(make_bus: BusFactory) -> None:
    a, b, listener = make_bus(bitrate=500_000), make_bus(), make_bus()
    segment = a.segment
    a.send(std(0x100))  # queued before a goes bus-off: held until recovery
    for _ in range(32):
        a.inject_error()
    assert (a.tec, a.error_state) == (256, ErrorState.BUS_OFF)
    assert a.state is can.BusState.ERROR
    off_at = segment.now
    recovery = segment.recovery_time(a)
    assert recovery == off_at + BUS_OFF_RECOVERY_BITS / 500_000
    assert segment.inject_error(a) is ErrorState.BUS_OFF  # counters frozen
    assert a.tec == 256
    with pytest.raises(can.CanOperationError, match="bus-off"):
        a.send(std(0x101))
    b.send(std(0x200))
    assert segment.advance()
    assert listener.recv(0).arbitration_id == 0x200  # type: ignore[union-attr]
    assert a.recv(0) is None  # a bus-off node receives nothing
    assert segment.pending() == 1
    assert segment.next_delivery_time() == pytest.approx(recovery + 252e-6)
    # a frame queued while the held one waits goes first: the bus is idle now
    b.send(std(0x300))
    assert segment.advance()
    assert listener.recv(0).arbitration_id == 0x300  # type: ignore[union-attr]
    assert segment.advance()
    held = listener.recv(0)
    assert held is not None
    assert held.arbitration_id == 0x100
    assert held.timestamp == pytest.approx(recovery + 252e-6)
    assert (a.error_state, a.tec, a.rec) == (ErrorState.ERROR_ACTIVE, 0, 0)
    assert segment.recovery_time(a) is None
    a.send(std(0x101))  # allowed again
    run_all(segment)
    assert [m.arbitration_id for m in drain(b)] == [0x100, 0x101]  # b sent 0x200, 0x300


def test_bus_off_recovery_by_the_clock_alone(make_bus: BusFactory) -> None:
    a, b = make_bus(bitrate=500_000), make_bus()
    for _ in range(33):
        a.inject_error()
    assert a.error_state is ErrorState.BUS_OFF
    a.segment.set_time(BUS_OFF_RECOVERY_BITS / 500_000 - 1e-6)
    assert a.error_state is ErrorState.BUS_OFF
    a.segment.set_time(BUS_OFF_RECOVERY_BITS / 500_000)
    assert a.error_state is ErrorState.ERROR_ACTIVE
    a.send(std(0x100))
    run_all(a.segment)
    assert b.recv(0) is not None


# ----------------------------------------------------- fast frame length vs wire
# (tests/test_wire.py holds the fast length equal to the bit-by-bit definition)


def test_fast_frame_length_hands_odd_frames_to_wire() -> None:
    fast = segment._fast_frame_bits
    assert fast(0x800, False, False, 0, b"") == -1  # standard ID out of range
    assert fast(-1, True, False, 0, b"") == -1
    assert fast(0x100, False, False, 3, b"\x00") == -1  # DLC does not match
    assert fast(0x100, False, True, 0, b"\x00") == -1  # data on a remote frame
    assert fast(0x100, False, False, 9, bytes(7)) == -1
    assert fast(0x100, False, False, 9, bytes(8)) == frame_bits(0x100, bytes(8), dlc=9)


def test_advance_through_delivers_only_what_ends_by_then(make_bus: BusFactory) -> None:
    a = make_bus(bitrate=500_000)
    b = make_bus()
    c = make_bus(can_filters=[{"can_id": 0x200, "can_mask": 0x7FF}])
    seg = a.segment
    frame = std(0x100)
    a.send(frame)
    end = frame_bits_for_message(frame) / 500_000
    assert not seg.advance_through(end * 0.999)
    assert seg.pending() == 1
    assert not b.inbox
    assert seg.advance_through(end)
    assert seg.now == pytest.approx(end)
    assert seg.last_receivers == (b,)  # c's acceptance filter keeps 0x100 out
    assert [m.arbitration_id for m in b.inbox] == [0x100]
    assert not c.inbox
    assert not seg.advance_through(float("inf"))  # nothing left
    a.send(std(0x200))
    assert seg.advance_through(float("inf"))
    assert set(seg.last_receivers) == {b, c}
