"""Tests for canconsensus.network.wire: exact CAN 2.0 frame lengths and windowed bits."""

from __future__ import annotations

from types import SimpleNamespace

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.network.wire import (
    EXTENDED_UNSTUFFED_OVERHEAD,
    STANDARD_UNSTUFFED_OVERHEAD,
    TAIL_BITS,
    _fast_frame_bits,
    frame_bits,
    frame_bits_for_message,
    window_totals,
    windowed_bits,
)

FAST = settings(max_examples=60, deadline=None)

standard_ids = st.integers(min_value=0, max_value=0x7FF)
extended_ids = st.integers(min_value=0, max_value=0x1FFF_FFFF)
payloads = st.binary(min_size=0, max_size=8)
bit_lists = st.lists(st.integers(min_value=0, max_value=1), min_size=0, max_size=120)


# --------------------------------------------------------------------------- references
# The frame built bit by bit, as ISO 11898-1 describes it (shift-register CRC,
# explicit stuffing): what wire's table-driven frame length must agree with.


def bits_msb_first(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def crc15(bits: list[int] | tuple[int, ...]) -> int:
    """CAN CRC-15 (shift register, initial value 0): for each bit ``nxt = bit XOR
    crc[14]``, shift the register left by one and, if ``nxt`` is set, XOR in 0x4599."""
    crc = 0
    for bit in bits:
        nxt = (bit & 1) ^ ((crc >> 14) & 1)
        crc = (crc << 1) & 0x7FFF
        if nxt:
            crc ^= 0x4599
    return crc


def frame_bit_sequence(
    arbitration_id: int,
    data: bytes = b"",
    is_extended: bool = False,
    is_remote: bool = False,
    *,
    dlc: int | None = None,
) -> tuple[int, ...]:
    """The unstuffed bits from SOF through the last CRC bit, in transmission order."""
    code = dlc if dlc is not None else (0 if is_remote else len(data))
    rtr = 1 if is_remote else 0
    if is_extended:
        bits = [0, *bits_msb_first(arbitration_id >> 18, 11), 1, 1,  # SOF, base ID, SRR, IDE
                *bits_msb_first(arbitration_id & 0x3FFFF, 18), rtr, 0, 0]  # ext ID, RTR, r1, r0
    else:
        bits = [0, *bits_msb_first(arbitration_id, 11), rtr, 0, 0]  # SOF, ID, RTR, IDE, r0
    bits += bits_msb_first(code, 4)
    for byte in data:
        bits += bits_msb_first(byte, 8)
    bits += bits_msb_first(crc15(bits), 15)
    return tuple(bits)


def stuff_bits(
    arbitration_id: int,
    data: bytes = b"",
    is_extended: bool = False,
    is_remote: bool = False,
    *,
    dlc: int | None = None,
) -> int:
    """Stuff bits of the frame, by inserting them one by one (:func:`stuff`)."""
    bits = list(frame_bit_sequence(arbitration_id, data, is_extended, is_remote, dlc=dlc))
    return len(stuff(bits)) - len(bits)


def reference_frame_bits(
    arbitration_id: int,
    data: bytes = b"",
    is_extended: bool = False,
    is_remote: bool = False,
    *,
    dlc: int | None = None,
) -> int:
    bits = list(frame_bit_sequence(arbitration_id, data, is_extended, is_remote, dlc=dlc))
    return len(stuff(bits)) + TAIL_BITS


def reference_crc15(bits: list[int]) -> int:
    """CRC-15 as the remainder of polynomial long division, on one big int.

    The message polynomial M(x) is multiplied by x^15 and divided by the full
    generator G(x) = x^15 + 0x4599 over GF(2); the remainder is the CRC.  No
    shift register, no table: a different formulation from :func:`crc15`.
    """
    generator = (1 << 15) | 0x4599
    dividend = 0
    for bit in bits:
        dividend = (dividend << 1) | bit
    dividend <<= 15
    while dividend.bit_length() > 15:
        dividend ^= generator << (dividend.bit_length() - 16)
    return dividend


def stuff(bits: list[int]) -> list[int]:
    """Insert stuff bits explicitly, producing the transmitted stream."""
    out: list[int] = []
    for bit in bits:
        out.append(bit)
        if len(out) >= 5 and len(set(out[-5:])) == 1:
            out.append(1 - bit)
    return out


def destuff(stream: list[int]) -> list[int]:
    out: list[int] = []
    run_value, run = -1, 0
    skip = False
    for bit in stream:
        if skip:
            assert bit != run_value, "stuff bit must be the complement"
            run_value, run, skip = bit, 1, False
            continue
        out.append(bit)
        run = run + 1 if bit == run_value else 1
        run_value = bit
        if run == 5:
            skip = True
    return out


def bits_to_int(bits: tuple[int, ...] | list[int]) -> int:
    return int("".join(map(str, bits)), 2) if bits else 0


# --------------------------------------------------------------------------- hand-checked facts


def test_id_0x100_eight_zero_bytes() -> None:
    assert stuff_bits(0x100, bytes(8)) == 15
    assert frame_bits(0x100, bytes(8)) == 126


def test_id_0x100_no_data() -> None:
    assert frame_bits(0x100, b"") == 51
    assert stuff_bits(0x100, b"") == 4


def test_overhead_constants() -> None:
    assert TAIL_BITS == 13
    assert STANDARD_UNSTUFFED_OVERHEAD == 47
    assert EXTENDED_UNSTUFFED_OVERHEAD == 67


def test_known_worst_case_pattern() -> None:
    # ID 0x000 with payload 01 e1 e1 .. e1 gives 22 stuff bits.  An offline
    # branch-and-bound search over every standard 8-byte frame (CRC computed
    # exactly) found no frame with 23, so 133 is the true maximum.
    data = bytes.fromhex("01e1e1e1e1e1e1e1")
    assert stuff_bits(0x000, data) == 22
    assert frame_bits(0x000, data) == 133
    assert frame_bits(0x000, data) > 125


# --------------------------------------------------------------------------- layout


@FAST
@given(arbitration_id=standard_ids, data=payloads)
def test_standard_unstuffed_length(arbitration_id: int, data: bytes) -> None:
    n = len(data)
    assert len(frame_bit_sequence(arbitration_id, data)) == 34 + 8 * n
    unstuffed = frame_bits(arbitration_id, data) - stuff_bits(arbitration_id, data)
    assert unstuffed == 47 + 8 * n


@FAST
@given(arbitration_id=extended_ids, data=payloads)
def test_extended_unstuffed_length(arbitration_id: int, data: bytes) -> None:
    n = len(data)
    assert len(frame_bit_sequence(arbitration_id, data, True)) == 54 + 8 * n
    unstuffed = frame_bits(arbitration_id, data, True) - stuff_bits(arbitration_id, data, True)
    assert unstuffed == 67 + 8 * n


@FAST
@given(arbitration_id=standard_ids, data=payloads)
def test_standard_field_positions(arbitration_id: int, data: bytes) -> None:
    bits = frame_bit_sequence(arbitration_id, data)
    n = len(data)
    assert bits[0] == 0  # SOF
    assert bits_to_int(bits[1:12]) == arbitration_id
    assert bits[12:15] == (0, 0, 0)  # RTR, IDE, r0
    assert bits_to_int(bits[15:19]) == n
    assert bits_to_int(bits[19 : 19 + 8 * n]) == int.from_bytes(data, "big")


@FAST
@given(arbitration_id=extended_ids, data=payloads)
def test_extended_field_positions(arbitration_id: int, data: bytes) -> None:
    bits = frame_bit_sequence(arbitration_id, data, True)
    n = len(data)
    assert bits[0] == 0
    assert bits_to_int(bits[1:12]) == arbitration_id >> 18
    assert bits[12:14] == (1, 1)  # SRR, IDE
    assert bits_to_int(bits[14:32]) == arbitration_id & 0x3FFFF
    assert bits[32:35] == (0, 0, 0)  # RTR, r1, r0
    assert bits_to_int(bits[35:39]) == n
    assert bits_to_int(bits[39 : 39 + 8 * n]) == int.from_bytes(data, "big")


@pytest.mark.parametrize("is_extended", [False, True])
def test_remote_frame_has_dlc_but_no_data(is_extended: bool) -> None:
    remote = frame_bit_sequence(0x123, b"", is_extended, True, dlc=8)
    rtr = 32 if is_extended else 12
    dlc_at = rtr + 3  # RTR, IDE/r1, r0, then DLC
    assert remote[rtr] == 1
    assert bits_to_int(remote[dlc_at : dlc_at + 4]) == 8
    assert len(remote) == (54 if is_extended else 34)
    overhead = EXTENDED_UNSTUFFED_OVERHEAD if is_extended else STANDARD_UNSTUFFED_OVERHEAD
    bits = frame_bits(0x123, b"", is_extended, True, dlc=8)
    assert bits - stuff_bits(0x123, b"", is_extended, True, dlc=8) == overhead


def test_dlc_codes_above_eight_for_full_frames() -> None:
    bits = frame_bit_sequence(0x100, bytes(8), dlc=15)
    assert bits_to_int(bits[15:19]) == 15
    assert len(bits) == 34 + 64


# --------------------------------------------------------------------------- CRC and stuffing


@FAST
@given(bits=bit_lists)
def test_crc15_matches_long_division(bits: list[int]) -> None:
    assert crc15(bits) == reference_crc15(bits)


@FAST
@given(arbitration_id=extended_ids, data=payloads, is_extended=st.booleans())
def test_frame_crc_field(arbitration_id: int, data: bytes, is_extended: bool) -> None:
    if not is_extended:
        arbitration_id &= 0x7FF
    bits = list(frame_bit_sequence(arbitration_id, data, is_extended))
    assert bits_to_int(bits[-15:]) == reference_crc15(bits[:-15])
    # A codeword (message followed by its CRC) leaves remainder zero.
    assert reference_crc15(bits) == 0


def test_crc15_known_single_bit() -> None:
    # x^15 mod G(x) is the generator's low part itself.
    assert crc15([1]) == 0x4599
    assert reference_crc15([1]) == 0x4599


@FAST
@given(arbitration_id=extended_ids, data=payloads, is_extended=st.booleans())
def test_stuff_count_against_explicit_stuffing(
    arbitration_id: int, data: bytes, is_extended: bool
) -> None:
    if not is_extended:
        arbitration_id &= 0x7FF
    bits = list(frame_bit_sequence(arbitration_id, data, is_extended))
    stream = stuff(bits)
    assert len(stream) + TAIL_BITS == frame_bits(arbitration_id, data, is_extended)
    assert destuff(stream) == bits
    assert all(len(set(stream[i : i + 6])) == 2 for i in range(len(stream) - 5))


def test_stuff_bit_starts_next_run() -> None:
    # 10 zeros: stuff 1 after five, then the 1 + next zeros: 0 0 0 0 0 [1] 0 0 0 0 0 [1]
    assert stuff([0] * 10) == [0] * 5 + [1] + [0] * 5 + [1]
    # Stuff bit joins a following run of ones: 00000 [1] 1111 -> another stuff bit.
    assert stuff([0] * 5 + [1] * 4) == [0] * 5 + [1] + [1] * 4 + [0]


@settings(max_examples=150, deadline=None)
@given(arbitration_id=standard_ids, data=st.binary(min_size=8, max_size=8))
def test_standard_eight_byte_never_exceeds_133(arbitration_id: int, data: bytes) -> None:
    assert 111 <= frame_bits(arbitration_id, data) <= 133


# --------------------------------------------------------------------------- messages


def test_frame_bits_for_python_can_message() -> None:
    msg = can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False)
    assert frame_bits_for_message(msg) == 126
    ext = can.Message(arbitration_id=0x18FF1234, data=b"\x01\x02", is_extended_id=True)
    assert frame_bits_for_message(ext) == frame_bits(0x18FF1234, b"\x01\x02", True)


def test_frame_bits_for_remote_message() -> None:
    msg = can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=4, is_extended_id=False)
    assert frame_bits_for_message(msg) == frame_bits(0x100, b"", False, True, dlc=4)
    assert frame_bit_sequence(0x100, b"", False, True, dlc=4) != frame_bit_sequence(
        0x100, b"", False, True, dlc=0
    )


def test_frame_bits_for_duck_typed_message() -> None:
    msg = SimpleNamespace(
        arbitration_id=0x100,
        data=bytearray(8),
        is_extended_id=False,
        is_remote_frame=False,
        dlc=8,
    )
    assert frame_bits_for_message(msg) == 126


def test_rejects_fd_and_error_frames() -> None:
    fd = can.Message(arbitration_id=1, data=bytes(12), is_fd=True, is_extended_id=False)
    with pytest.raises(ValueError, match="FD"):
        frame_bits_for_message(fd)
    err = can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False)
    with pytest.raises(ValueError, match="error frame"):
        frame_bits_for_message(err)


def test_accepts_bytearray_and_caches() -> None:
    assert frame_bits(0x100, bytearray(8)) == frame_bits(0x100, bytes(8)) == 126


@pytest.mark.parametrize(
    ("args", "kwargs"),
    [
        ((0x800, b""), {}),
        ((-1, b""), {}),
        ((0x2000_0000, b"", True), {}),
        ((0x100, bytes(9)), {}),
        ((0x100, b"\x00", False, True), {}),
        ((0x100, b"", False, True), {"dlc": 16}),
        ((0x100, b"\x00\x00"), {"dlc": 3}),
        ((0x100, bytes(7)), {"dlc": 9}),
    ],
)
def test_invalid_frames(args: tuple[object, ...], kwargs: dict[str, int]) -> None:
    with pytest.raises(ValueError):  # noqa: PT011 - several distinct messages
        frame_bits(*args, **kwargs)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- windowed bits


def test_windowed_bits_basic() -> None:
    times = [0.0, 0.25, 0.5, 0.75, 1.0]
    bits = [100, 110, 120, 130, 140]
    assert windowed_bits(times, bits, 0.5) == [210, 250, 140]
    assert windowed_bits(times, bits, 0.5, start=0.25) == [230, 270]
    assert windowed_bits([], [], 0.5) == []
    assert windowed_bits([1.0], [50], 0.25) == [0, 0, 0, 0, 50]


def test_window_totals_are_the_windows_with_frames() -> None:
    times = [0.0, 0.25, 0.5, 0.75, 1.0, 1e6]
    bits = [100, 110, 120, 130, 140, 7]
    windows, totals = window_totals(times, bits, 0.5)
    assert windows.tolist() == [0, 1, 2, 2_000_000]
    assert totals.tolist() == [210, 250, 140, 7]
    dense = windowed_bits(times[:5], bits[:5], 0.5)
    assert [dense[w] for w in windows[:3]] == totals[:3].tolist()
    empty_windows, empty_totals = window_totals([], [], 0.5)
    assert empty_windows.size == empty_totals.size == 0
    assert window_totals([1.0, 2.0], [5, 6], 0.5, start=1.5)[0].tolist() == [1]


def test_windowed_bits_takes_a_rounded_edge_timestamp_to_its_window() -> None:
    """Ten steps of 0.01 s per 0.1 s window, stamped as a log hands them back: n * 0.01 in
    floating point, or a nanosecond early (BLF keeps nanoseconds from a start of its own).
    Either way each window holds its own ten steps, not nine or eleven."""
    steps = range(30)
    exact = [n * 0.01 for n in steps]
    # 1.00000008e-9 s early: what python-can's BLF reader gave back for frames at 0.1 s
    # steps of a 5 s run (a 1 ns tolerance put each window edge's step in the window before)
    early = [n * 0.01 - (1.00000008e-9 if n % 10 == 0 and n else 0.0) for n in steps]
    for times in (exact, early):
        assert windowed_bits(times, [100] * len(times), 0.1) == [1000, 1000, 1000]
    # A frame that truly ends before the edge (here 2 us, two bits at 1 Mbit/s) stays put.
    assert windowed_bits([0.0, 0.1 - 2e-6], [100, 100], 0.1) == [200]


@FAST
@given(
    frames=st.lists(st.tuples(st.floats(0.0, 10.0), st.integers(0, 160)), min_size=1, max_size=50),
    window=st.sampled_from([0.01, 0.1, 0.5, 1.0]),
)
def test_windowed_bits_conserves_total(frames: list[tuple[float, int]], window: float) -> None:
    times = [t for t, _ in frames]
    bits = [b for _, b in frames]
    assert sum(windowed_bits(times, bits, window, start=min(times))) == sum(bits)


@settings(max_examples=300, deadline=None)
@given(
    ident=st.integers(min_value=0, max_value=(1 << 29) - 1),
    data=st.binary(max_size=8),
    extended=st.booleans(),
)
def test_frame_bits_equals_bitwise_definition(ident: int, data: bytes, extended: bool) -> None:
    """The table CRC and table stuffing equal the bit-by-bit definitions."""
    if not extended:
        ident &= 0x7FF
    assert frame_bits(ident, data, extended) == reference_frame_bits(ident, data, extended)


@settings(max_examples=400, deadline=None)
@given(
    is_extended=st.booleans(),
    is_remote=st.booleans(),
    raw_id=st.integers(min_value=0, max_value=0x1FFF_FFFF),
    data=st.one_of(
        st.binary(max_size=8),
        st.lists(st.sampled_from([0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0, 0x3E, 0x7C]), max_size=8).map(
            bytes
        ),
    ),
    dlc_code=st.integers(min_value=0, max_value=15),
)
def test_fast_frame_length_matches_bitwise_definition(
    is_extended: bool, is_remote: bool, raw_id: int, data: bytes, dlc_code: int
) -> None:
    """Remote frames and DLC codes 9..15 included (the timed bus sizes every frame so)."""
    arbitration_id = raw_id if is_extended else raw_id & 0x7FF
    if is_remote:
        data, dlc = b"", dlc_code
    else:
        dlc = dlc_code if len(data) == 8 and dlc_code >= 8 else len(data)
    expected = reference_frame_bits(arbitration_id, data, is_extended, is_remote, dlc=dlc)
    assert _fast_frame_bits(arbitration_id, is_extended, is_remote, dlc, data) == expected
    assert frame_bits(arbitration_id, data, is_extended, is_remote, dlc=dlc) == expected


def test_crc15_word_tables_equal_the_tables_built_word_by_word() -> None:
    """The fast path's CRC-15 tables (built by doubling, from 16 basis values each) are the
    tables that looking up every word one by one gives."""
    from canconsensus.network import wire

    byte_table = wire._crc15_table()
    high = [((c << 8) & 0x7FFF) ^ byte_table[(c >> 7) & 0xFF] for c in byte_table]
    word = [h ^ low for h in high for low in byte_table]
    expected = [word]
    for _ in range(3):
        expected.append([word[c << 1] for c in expected[-1]])
    got = wire._crc15_word_tables()
    assert [list(table) for table in got] == expected
    assert [list(table) for table in (wire._CRC_W0, wire._CRC_W1, wire._CRC_W2,
                                      wire._CRC_W3)] == expected
