"""Tests for canconsensus.network.e2e: CRC-8-SAE-J1850, Profile 1 CRC and alive-counter check."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.network.e2e import (
    CRC8_POLY,
    P01_COUNTER_MODULUS,
    E2EReceiver,
    E2EStatus,
    StepStampedReceiver,
    crc8_sae_j1850,
    e2e_crc,
    e2e_crc_for,
)

FAST = settings(max_examples=60, deadline=None)

data_ids = st.integers(min_value=0, max_value=0xFFFF)
p01_counters = st.integers(min_value=0, max_value=14)
frames8 = st.binary(min_size=8, max_size=8)

OK = E2EStatus.OK
REPEATED = E2EStatus.REPEATED
WRONG = E2EStatus.WRONG_SEQUENCE
ERROR = E2EStatus.ERROR


# A Profile 1 sender and receiver around e2e_crc, as the tests drive it (the codec
# writes and checks its frames' CRC itself).


def e2e_protect(data_id: int, frame: bytes | bytearray, counter: int) -> bytes:
    """``frame`` with the counter in byte 1 bits 0..3 and the CRC in byte 0."""
    body = bytearray(frame[1:])
    body[0] = (body[0] & 0xF0) | counter
    return bytes((e2e_crc(data_id, body, counter),)) + bytes(body)


def e2e_verify(data_id: int, frame: bytes | bytearray) -> tuple[int, bool]:
    """``(counter, crc_ok)`` of a received Profile 1 frame."""
    counter = frame[1] & 0x0F
    return counter, frame[0] == e2e_crc(data_id, frame[1:], counter)


def check_frame(receiver: E2EReceiver, data_id: int, frame: bytes | bytearray) -> E2EStatus:
    return receiver.check(*e2e_verify(data_id, frame))


def next_counter(counter: int, modulus: int = P01_COUNTER_MODULUS) -> int:
    return (counter + 1) % modulus


def bitwise_crc8(data: bytes, init: int, xorout: int) -> int:
    """CRC-8 poly 0x1D by polynomial division on one integer (no table, no register)."""
    generator = 0x100 | CRC8_POLY
    value = int.from_bytes(data, "big") if data else 0
    # A non-zero init is equivalent to XOR-ing it into the first message byte
    # (for messages of at least one byte), or to the CRC of the empty message.
    if not data:
        return init ^ xorout
    value ^= init << (8 * (len(data) - 1))
    value <<= 8
    while value.bit_length() > 8:
        value ^= generator << (value.bit_length() - 9)
    return value ^ xorout


# --------------------------------------------------------------------------- CRC-8


def test_check_value() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B
    assert crc8_sae_j1850(b"123456789", init=0xFF, xorout=0xFF) == 0x4B
    assert crc8_sae_j1850(b"") == 0x00


@FAST
@given(data=st.binary(max_size=32), init=st.integers(0, 255), xorout=st.integers(0, 255))
def test_table_matches_division(data: bytes, init: int, xorout: int) -> None:
    assert crc8_sae_j1850(data, init, xorout) == bitwise_crc8(data, init, xorout)


def test_profile1_reference_vectors() -> None:
    # Published vectors of the independent `autosar-e2e` package (Data ID 0x123,
    # DataIDMode BOTH, 8-byte frame, CRC over bytes 1..7).
    assert e2e_protect(0x123, bytes(8), 0) == bytes.fromhex("cc00000000000000")
    assert e2e_protect(0x123, bytes(8), 1) == bytes.fromhex("9101000000000000")


@FAST
@given(data_id=data_ids, body=st.binary(min_size=1, max_size=7), counter=p01_counters)
def test_e2e_crc_coverage(data_id: int, body: bytes, counter: int) -> None:
    covered = bytes([data_id & 0xFF, data_id >> 8, (body[0] & 0xF0) | counter]) + body[1:]
    assert e2e_crc(data_id, body, counter) == crc8_sae_j1850(covered, init=0, xorout=0)


def test_e2e_crc_counter_nibble_is_replaced() -> None:
    assert e2e_crc(0x42, b"\x5f\x01\x02", 3) == e2e_crc(0x42, b"\x53\x01\x02", 3)
    assert e2e_crc(0x42, b"\x53\x01\x02", 3) != e2e_crc(0x42, b"\x53\x01\x02", 4)


def test_e2e_crc_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="data_id"):
        e2e_crc(0x10000, b"\x00", 0)
    with pytest.raises(ValueError, match="counter"):
        e2e_crc(1, b"\x00", 16)
    with pytest.raises(ValueError, match="counter byte"):
        e2e_crc(1, b"", 0)


# --------------------------------------------------------------------------- protect / verify


@FAST
@given(data_id=data_ids, frame=frames8, counter=p01_counters)
def test_protect_verify_roundtrip(data_id: int, frame: bytes, counter: int) -> None:
    protected = e2e_protect(data_id, frame, counter)
    assert len(protected) == 8
    assert protected[2:] == frame[2:]
    assert protected[1] >> 4 == frame[1] >> 4
    assert e2e_verify(data_id, protected) == (counter, True)


@settings(max_examples=100, deadline=None)
@given(data_id=data_ids, frame=frames8, counter=p01_counters)
def test_every_single_bit_flip_is_detected(data_id: int, frame: bytes, counter: int) -> None:
    protected = e2e_protect(data_id, frame, counter)
    for bit in range(64):
        corrupted = bytearray(protected)
        corrupted[bit // 8] ^= 0x80 >> (bit % 8)
        _, crc_ok = e2e_verify(data_id, corrupted)
        assert not crc_ok, f"flip of bit {bit} not detected"
        assert check_frame(E2EReceiver(), data_id, corrupted) is ERROR


@FAST
@given(data_id=data_ids, frame=frames8, counter=p01_counters, bit=st.integers(0, 15))
def test_wrong_data_id_is_detected(data_id: int, frame: bytes, counter: int, bit: int) -> None:
    protected = e2e_protect(data_id, frame, counter)
    assert not e2e_verify(data_id ^ (1 << bit), protected)[1]


# --------------------------------------------------------------------------- counters


def test_profile1_counter_modulus() -> None:
    assert P01_COUNTER_MODULUS == 15  # values 0..14, 15 reserved


@pytest.mark.parametrize(
    ("max_delta", "modulus", "events", "expected", "lost"),
    [
        # first frame OK, consecutive OK, duplicate REPEATED
        (1, 15, [(3, True), (4, True), (4, True), (5, True)], [OK, OK, REPEATED, OK], 0),
        # wrap 14 -> 0 in Profile 1
        (1, 15, [(13, True), (14, True), (0, True)], [OK, OK, OK], 0),
        # any gap is WRONG_SEQUENCE by default; receiver resynchronises
        (1, 15, [(0, True), (2, True), (3, True)], [OK, WRONG, OK], 0),
        # bad CRC is ERROR and leaves state untouched
        (1, 15, [(0, True), (1, False), (1, True)], [OK, ERROR, OK], 0),
        # bad CRC on the first frame: still waiting for the first good one
        (1, 15, [(7, False), (9, True), (10, True)], [ERROR, OK, OK], 0),
        # reserved counter 15 in Profile 1
        (1, 15, [(14, True), (15, True), (0, True)], [OK, ERROR, OK], 0),
        # mod-16 counters: 15 is a normal value
        (1, 16, [(14, True), (15, True), (0, True)], [OK, OK, OK], 0),
        # gaps up to max_delta_counter are OK and counted as lost
        (3, 15, [(0, True), (3, True), (4, True), (8, True)], [OK, OK, OK, WRONG], 2),
        # gap across the wrap: 13 -> 1 is delta 3 in Profile 1
        (3, 15, [(13, True), (1, True)], [OK, OK], 2),
        # one step backwards is a forward jump of 14
        (1, 15, [(0, True), (14, True), (0, True)], [OK, WRONG, OK], 0),
    ],
)
def test_receiver_classification(
    max_delta: int,
    modulus: int,
    events: list[tuple[int, bool]],
    expected: list[E2EStatus],
    lost: int,
) -> None:
    receiver = E2EReceiver(max_delta_counter=max_delta, counter_modulus=modulus)
    assert [receiver.check(c, ok) for c, ok in events] == expected
    assert receiver.lost == lost


def test_receiver_state_details() -> None:
    receiver = E2EReceiver(max_delta_counter=4)
    assert receiver.last_counter is None
    assert receiver.check(10, True) is OK
    assert receiver.check(13, True) is OK
    assert receiver.last_lost == 2
    assert receiver.last_counter == 13
    assert receiver.check(14, True) is OK
    assert receiver.last_lost == 0
    assert receiver.lost == 2
    assert receiver.check(9, True) is WRONG  # delta 10
    assert receiver.last_counter == 9
    assert receiver.check(9, True) is REPEATED
    assert receiver.stats == {OK: 3, WRONG: 1, REPEATED: 1}
    receiver.reset()
    assert receiver.last_counter is None
    assert receiver.lost == 0
    assert not receiver.stats
    assert "max_delta_counter=4" in repr(receiver)


def test_no_new_data_widens_the_accepted_delta() -> None:
    receiver = E2EReceiver()
    assert receiver.check(0, True) is OK
    assert receiver.no_new_data() is E2EStatus.NO_NEW_DATA
    assert receiver.allowed_delta == 2
    assert receiver.check(2, True) is OK
    assert receiver.lost == 1
    assert receiver.allowed_delta == 1
    assert receiver.check(4, True) is WRONG


def test_receiver_check_frame() -> None:
    receiver = E2EReceiver()
    counter = 0
    for _ in range(20):
        frame = e2e_protect(0x0ABC, b"\x00\x00\x10\x20\x30\x40\x50\x60", counter)
        assert check_frame(receiver, 0x0ABC, frame) is OK
        counter = next_counter(counter)
    assert check_frame(receiver, 0x0ABD, frame) is ERROR
    assert receiver.lost == 0


@FAST
@given(start=p01_counters, n=st.integers(1, 40))
def test_consecutive_counters_are_always_ok(start: int, n: int) -> None:
    receiver = E2EReceiver()
    counter = start
    for _ in range(n):
        assert receiver.check(counter, True) is OK
        counter = next_counter(counter)
    assert receiver.lost == 0


@pytest.mark.parametrize(("max_delta", "modulus"), [(0, 15), (15, 15), (16, 16), (1, 14)])
def test_receiver_rejects_bad_configuration(max_delta: int, modulus: int) -> None:
    with pytest.raises(ValueError, match="must be"):
        E2EReceiver(max_delta_counter=max_delta, counter_modulus=modulus)


def test_receiver_rejects_non_nibble_counter() -> None:
    with pytest.raises(ValueError, match="4-bit"):
        E2EReceiver().check(16, True)


@FAST
@given(st.integers(0, 0xFFFF), st.binary(min_size=1, max_size=7))
def test_crc_for_a_data_id_equals_e2e_crc(data_id: int, payload: bytes) -> None:
    assert e2e_crc_for(data_id)(payload) == e2e_crc(data_id, payload, payload[0] & 0x0F)


# --- StepStampedReceiver: the node's check, on the full steps the counters stand for ---


@FAST
@given(st.lists(st.integers(min_value=0, max_value=15), min_size=1, max_size=40))
def test_step_check_agrees_with_the_counter_check_for_gaps_below_16(gaps: list[int]) -> None:
    """A message every step, gaps shorter than the counter's cycle: E2EReceiver(3, 16) on
    the 4-bit counters and the step check on the steps give the same verdicts."""
    by_counter, by_step = E2EReceiver(3, 16), StepStampedReceiver(3)
    step = 100
    for gap in gaps:
        step += gap
        assert by_step.check(step) is by_counter.check(step % 16, True)
    assert by_step.stats == by_counter.stats


@pytest.mark.parametrize("period", [1, 15, 16, 32, 50])
def test_a_message_every_period_is_ok_whatever_the_period(period: int) -> None:
    receiver = StepStampedReceiver(3 * period)
    assert [receiver.check(period * n) for n in range(1, 40)] == [OK] * 39
    assert receiver.check(39 * period) is REPEATED  # the same step again
    assert receiver.check(39 * period + 3 * period) is OK  # two lost in a row
    assert receiver.check(42 * period + 3 * period + 1) is WRONG  # a longer gap


def test_an_earlier_step_is_wrong_sequence_and_leaves_the_state() -> None:
    receiver = StepStampedReceiver()
    assert receiver.check(10) is OK
    assert receiver.check(7) is WRONG
    assert receiver.last_step == 10
    assert receiver.check(11) is OK


def test_step_check_rejects_a_gap_below_one() -> None:
    with pytest.raises(ValueError, match="max_gap_steps"):
        StepStampedReceiver(0)
