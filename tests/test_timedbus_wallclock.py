"""The timed bus on the wall clock: python-can's usual patterns on a bandwidth-limited bus.

Real buses and real threads, no mocks.  Every timing assertion is a lower bound the
model guarantees (a frame is never received before its wire time has passed) or a
loose sanity bound, so that the tests pass on a loaded 2-core machine; timeouts are
generous and only reached when something is wrong.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from canconsensus.network.wire import frame_bits_for_message
from canconsensus.plugins import timedbus
from canconsensus.plugins.timedbus import ErrorState, Segment, TimedBus, WallSegment

#: Long enough for any wait a test expects to end (a frame, a thread); reached only on failure.
PATIENCE = 5.0

_channels = itertools.count()


def fresh_channel() -> str:
    return f"test-wall-{next(_channels)}"


@pytest.fixture(autouse=True)
def _timed_interface(monkeypatch: pytest.MonkeyPatch) -> None:
    """``can.Bus(interface="timed")``, registered here if the entry point is missing."""
    if "timed" not in can.interfaces.BACKENDS:
        monkeypatch.setitem(
            can.interfaces.BACKENDS, "timed", ("canconsensus.plugins.timedbus", "TimedBus")
        )
    if "timed" not in can.util.VALID_INTERFACES:
        monkeypatch.setattr(can.util, "VALID_INTERFACES", can.util.VALID_INTERFACES | {"timed"})


Opener = Callable[..., can.BusABC]


@pytest.fixture
def open_bus() -> Iterator[Opener]:
    """``open_bus(channel=None, **kwargs)``: ``can.Bus(interface="timed")``, shut down after."""
    made: list[can.BusABC] = []
    default = fresh_channel()

    def factory(channel: str | None = None, **kwargs: Any) -> can.BusABC:
        bus = can.Bus(interface="timed", channel=default if channel is None else channel,
                      **kwargs)
        made.append(bus)
        return bus

    yield factory
    for bus in made:
        bus.shutdown()


def std(arbitration_id: int, data: bytes = bytes(8), **kwargs: Any) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False, **kwargs)


def segment_of(bus: can.BusABC) -> WallSegment:
    assert isinstance(bus, TimedBus)
    segment = bus.segment
    assert isinstance(segment, WallSegment)
    return segment


def wire_time(msg: can.Message, bitrate: int) -> float:
    return frame_bits_for_message(msg) / bitrate


# ------------------------------------------------------------------ send and recv


def test_a_frame_sent_on_one_bus_is_received_on_the_other(open_bus: Opener) -> None:
    a, b = open_bus(bitrate=500_000), open_bus(bitrate=500_000)
    assert segment_of(a) is segment_of(b)
    assert segment_of(a).clock == "wall"
    a.send(std(0x123, b"\x01\x02\x03"))
    got = b.recv(timeout=PATIENCE)
    assert got is not None
    assert (got.arbitration_id, bytes(got.data), got.dlc) == (0x123, b"\x01\x02\x03", 3)
    assert got.is_rx
    assert got.channel == a.channel_id  # type: ignore[attr-defined]
    assert b.recv(timeout=0) is None
    assert a.recv(timeout=0) is None  # no echo without receive_own_messages


def test_a_frame_is_not_received_before_its_wire_time(open_bus: Opener) -> None:
    bitrate = 10_000
    a, b = open_bus(bitrate=bitrate), open_bus(bitrate=bitrate)
    segment = segment_of(a)
    msg = std(0x100)
    wire = wire_time(msg, bitrate)
    assert 0.011 < wire < 0.014  # 8 data bytes at 10 kbit/s
    wall_before = time.time()
    queued_at = segment.now
    started = time.monotonic()
    a.send(msg)
    early = b.recv(timeout=0)
    if time.monotonic() - started < wire:  # (unless this thread was held up that long)
        assert early is None
    got = early or b.recv(timeout=PATIENCE)
    waited = time.monotonic() - started
    assert got is not None
    assert waited >= wire
    # stamped at its end time: on the segment's clock at least the wire time after the
    # send, and on time.time()'s clock too (up to the two clocks' rounding)
    assert got.timestamp - segment.time_origin >= queued_at + wire - 1e-6
    assert got.timestamp >= wall_before + wire - 1e-3
    assert got.timestamp <= time.time() + 1e-3


def test_recv_waits_for_its_timeout_when_nothing_comes(open_bus: Opener) -> None:
    bus = open_bus()
    started = time.monotonic()
    assert bus.recv(timeout=0.05) is None
    assert time.monotonic() - started >= 0.045
    assert bus.recv(timeout=0) is None


def test_a_waiting_recv_wakes_for_a_frame_sent_from_another_thread(open_bus: Opener) -> None:
    a, b = open_bus(), open_bus()
    sender = threading.Timer(0.05, a.send, args=(std(0x321),))
    sender.start()
    try:
        started = time.monotonic()
        got = b.recv(timeout=PATIENCE)  # nothing pending yet: sleeps until the send
        assert got is not None
        assert got.arbitration_id == 0x321
        assert time.monotonic() - started < PATIENCE - 1  # woken, not timed out
    finally:
        sender.join()


def test_timestamps_are_on_time_time_s_clock(open_bus: Opener) -> None:
    a, b = open_bus(), open_bus()
    stamps = []
    for _ in range(3):
        before = time.time()
        a.send(std(0x100))
        got = b.recv(timeout=PATIENCE)
        after = time.time()
        assert got is not None
        assert before - 0.01 <= got.timestamp <= after + 0.01
        stamps.append(got.timestamp)
    assert stamps == sorted(stamps)
    assert abs(segment_of(a).time_origin - time.time()) < 60  # an epoch time, not 0


def test_each_receiver_gets_its_own_copy_and_the_echo_is_not_rx(open_bus: Opener) -> None:
    talker = open_bus(receive_own_messages=True)
    b, c = open_bus(), open_bus()
    talker.send(std(0x100, b"\x07"))
    got_b, got_c = b.recv(timeout=PATIENCE), c.recv(timeout=PATIENCE)
    echo = talker.recv(timeout=PATIENCE)
    assert got_b is not None
    assert got_c is not None
    assert echo is not None
    assert got_b is not got_c
    got_b.data[0] = 0xFF  # python-can's users may mutate what they receive
    assert got_c.data[0] == 0x07
    assert (got_c.is_rx, echo.is_rx) == (True, False)
    assert got_b.timestamp == got_c.timestamp == echo.timestamp


def test_frames_queued_together_arrive_in_arbitration_order(open_bus: Opener) -> None:
    bitrate = 1_000  # slow, so that every frame is queued while the first is on the wire
    blocker_bus, listener = open_bus(bitrate=bitrate), open_bus(bitrate=bitrate)
    senders = [open_bus(bitrate=bitrate) for _ in range(4)]
    blocker = std(0x7FF)
    ids = [0x300, 0x080, 0x200, 0x100]  # sent in this order, lowest ID wins
    frames = [std(i, b"") for i in ids]
    started = time.monotonic()
    blocker_bus.send(blocker)  # the bus is idle: on the wire at once, whatever its ID
    for bus, msg in zip(senders, frames, strict=True):
        bus.send(msg)
    if time.monotonic() - started >= wire_time(blocker, bitrate):
        pytest.skip("the machine was too slow to queue the frames during the first one")
    got = [listener.recv(timeout=PATIENCE) for _ in range(5)]
    assert all(m is not None for m in got)
    assert [m.arbitration_id for m in got if m] == [0x7FF, 0x080, 0x100, 0x200, 0x300]
    # back to back on a busy bus: each ends exactly its own wire time after the one before
    for before, after in itertools.pairwise(m for m in got if m):
        assert after.timestamp - before.timestamp == pytest.approx(
            wire_time(after, bitrate), abs=1e-6)
    stats = segment_of(listener).stats()
    assert stats["frames"] == 5
    assert stats["queue_delay_max"] > 0


# --------------------------------------------------------------- python-can's tools


def test_send_periodic_delivers_about_the_expected_count(open_bus: Opener) -> None:
    a, b = open_bus(), open_bus()
    period, duration = 0.01, 0.3
    task = a.send_periodic(std(0x0AA, b"\x01"), period, duration)
    try:
        got = []
        while (msg := b.recv(timeout=period + 0.2)) is not None:
            got.append(msg)
    finally:
        task.stop()
    assert 15 <= len(got) <= 40  # about 30
    assert all(m.arbitration_id == 0x0AA for m in got)
    stamps = [m.timestamp for m in got]
    assert stamps == sorted(stamps)
    assert stamps[-1] - stamps[0] < duration + 0.25


def test_a_notifier_feeds_a_buffered_reader_and_a_logger(
    open_bus: Opener, tmp_path: Path
) -> None:
    tx, rx = open_bus(bitrate=250_000), open_bus(bitrate=250_000)
    path = tmp_path / "frames.log"
    reader = can.BufferedReader()
    logger = can.Logger(str(path))
    notifier = can.Notifier(rx, [reader, logger], timeout=0.1)
    try:
        sent = [std(0x100 + i, bytes([i] * i)) for i in range(5)]
        for msg in sent:
            tx.send(msg)
        got = [reader.get_message(timeout=PATIENCE) for _ in sent]
    finally:
        notifier.stop()
        logger.stop()
    assert all(m is not None for m in got)
    assert [(m.arbitration_id, bytes(m.data)) for m in got if m] == [
        (m.arbitration_id, bytes(m.data)) for m in sent]
    with can.LogReader(str(path)) as log:
        logged = list(log)
    assert [m.arbitration_id for m in logged] == [m.arbitration_id for m in got if m]
    for written, received in zip(logged, got, strict=True):
        assert received is not None
        assert written.timestamp == pytest.approx(received.timestamp, abs=2e-6)  # %f


def test_iterating_over_a_wall_clock_bus_waits_for_frames(open_bus: Opener) -> None:
    a, b = open_bus(), open_bus()
    sender = threading.Timer(0.02, lambda: [a.send(std(0x10 + i)) for i in range(3)])
    sender.start()
    try:
        got = []
        for msg in b:  # blocks between frames, as on any python-can bus
            got.append(msg.arbitration_id)
            if len(got) == 3:
                break
    finally:
        sender.join()
    assert got == [0x10, 0x11, 0x12]


def test_acceptance_filters_apply_on_delivery(open_bus: Opener) -> None:
    a, everything = open_bus(), open_bus()
    b = open_bus(can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    for arbitration_id in (0x100, 0x200, 0x10F, 0x300):
        a.send(std(arbitration_id))
    seen = {m.arbitration_id for m in (everything.recv(PATIENCE) for _ in range(4)) if m}
    assert seen == {0x100, 0x200, 0x10F, 0x300}
    # all four have been delivered by now: the filtered bus holds only what passed
    assert b.pending_rx() == 2  # type: ignore[attr-defined]
    assert [b.recv(0).arbitration_id, b.recv(0).arbitration_id] == [0x100, 0x10F]  # type: ignore[union-attr]
    assert b.recv(0) is None
    b.set_filters([{"can_id": 0x300, "can_mask": 0x7FF}])
    a.send(std(0x100))
    a.send(std(0x300))
    got = b.recv(timeout=PATIENCE)
    assert got is not None
    assert got.arbitration_id == 0x300


def test_can_fd_with_a_data_bitrate(open_bus: Opener) -> None:
    a = open_bus(fd=True, bitrate=500_000, data_bitrate=2_000_000)
    b = open_bus(fd=True)
    segment = segment_of(a)
    assert segment.data_bitrate == 2_000_000
    assert b.protocol is can.CanProtocol.CAN_FD
    msg = can.Message(arbitration_id=0x10, data=bytes(range(64)), is_fd=True,
                      bitrate_switch=True, is_extended_id=False)
    queued_at = segment.now
    a.send(msg)
    got = b.recv(timeout=PATIENCE)
    assert got is not None
    assert (got.is_fd, got.bitrate_switch, bytes(got.data)) == (True, True, bytes(range(64)))
    assert got.timestamp - segment.time_origin >= queued_at + segment.transmission_time(msg) - 1e-6
    classic = open_bus(fd=False)
    with pytest.raises(ValueError, match="without fd=True"):
        classic.send(msg)


# ------------------------------------------------------------------------ clocks


def test_a_channel_has_one_clock() -> None:
    channel = fresh_channel()
    with can.Bus(interface="timed", channel=channel) as first:  # a new channel: wall clock
        assert isinstance(first.segment, WallSegment)  # type: ignore[attr-defined]
        with pytest.raises(ValueError, match="runs on the wall clock"):
            TimedBus(channel=channel, clock="virtual")
        with can.Bus(interface="timed", channel=channel, clock="wall") as second, \
                can.Bus(interface="timed", channel=channel, clock=None) as third:
            assert second.segment is third.segment is first.segment  # type: ignore[attr-defined]
        assert first.segment.buses == (first,)  # type: ignore[attr-defined]  # refused: not joined
    assert channel not in timedbus._segments
    with TimedBus(channel=channel, clock="virtual") as driven:  # a fresh segment, virtual
        assert type(driven.segment) is Segment
        assert driven.segment.clock == "virtual"
        with pytest.raises(ValueError, match="runs on the virtual clock"):
            can.Bus(interface="timed", channel=channel, clock="wall")
        with TimedBus(channel=channel) as adopted:  # clock=None adopts
            assert adopted.segment is driven.segment
            assert adopted.recv(timeout=PATIENCE) is None  # virtual time: never waits
    with pytest.raises(ValueError, match="clock must be"):
        TimedBus(channel=fresh_channel(), clock="realtime")


def test_the_wall_clock_cannot_be_driven(open_bus: Opener) -> None:
    segment = segment_of(open_bus())
    for drive in (segment.advance, lambda: segment.advance_until(1.0),
                  lambda: segment.set_time(1.0), lambda: segment.advance_through(1.0)):
        with pytest.raises(RuntimeError, match="wall clock"):
            drive()
    first, second = segment.now, segment.now
    assert 0 <= first <= second  # time runs by itself


# -------------------------------------------------------- faults and lifecycle


def test_bus_off_refuses_sending_and_recovers_on_the_wall_clock(open_bus: Opener) -> None:
    a, b = open_bus(bitrate=500_000), open_bus(bitrate=500_000)
    segment = segment_of(a)
    for _ in range(32):
        a.inject_error()  # type: ignore[attr-defined]
    assert a.error_state is ErrorState.BUS_OFF  # type: ignore[attr-defined]
    recovery = segment.recovery_time(a)  # type: ignore[arg-type]
    assert recovery is not None
    assert recovery - segment.now <= 128 * 11 / 500_000  # 2.8 ms from going bus-off
    with pytest.raises(can.CanOperationError, match="bus-off"):
        a.send(std(0x100))
    time.sleep(128 * 11 / 500_000 + 0.01)
    assert a.error_state is ErrorState.ERROR_ACTIVE  # type: ignore[attr-defined]
    a.send(std(0x100))
    got = b.recv(timeout=PATIENCE)
    assert got is not None
    assert got.timestamp - segment.time_origin > recovery


def test_shutdown_wakes_a_thread_waiting_in_recv() -> None:
    channel = fresh_channel()
    bus = can.Bus(interface="timed", channel=channel)
    result: list[object] = []
    waiter = threading.Thread(target=lambda: result.append(bus.recv(timeout=PATIENCE * 4)))
    waiter.start()
    time.sleep(0.05)
    started = time.monotonic()
    bus.shutdown()
    waiter.join(timeout=PATIENCE)
    assert not waiter.is_alive()
    assert result == [None]
    assert time.monotonic() - started < PATIENCE
    assert channel not in timedbus._segments
    with pytest.raises(can.CanOperationError):
        bus.recv(timeout=0)
    with pytest.raises(can.CanOperationError):
        bus.send(std(0x100))


def test_many_threads_send_and_every_frame_arrives_once(open_bus: Opener) -> None:
    senders = [open_bus(bitrate=1_000_000) for _ in range(4)]
    rx = open_bus(bitrate=1_000_000)
    per_sender = 50

    def burst(index: int) -> None:
        for k in range(per_sender):
            senders[index].send(std(0x100 + index, bytes([k])))

    threads = [threading.Thread(target=burst, args=(i,)) for i in range(len(senders))]
    for thread in threads:
        thread.start()
    got = [rx.recv(timeout=PATIENCE) for _ in range(len(senders) * per_sender)]
    for thread in threads:
        thread.join()
    assert all(m is not None for m in got)
    for index in range(len(senders)):  # each sender's frames in its own order
        mine = [m.data[0] for m in got if m and m.arbitration_id == 0x100 + index]
        assert mine == list(range(per_sender))
    assert rx.recv(timeout=0.05) is None
    stamps = [m.timestamp for m in got if m]
    assert stamps == sorted(stamps)
    assert segment_of(rx).pending() == 0
