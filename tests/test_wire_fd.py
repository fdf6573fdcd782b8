"""Tests for the CAN FD frame lengths of canconsensus.network.wire (ISO 11898-1:2015, ISO CRC).

The fast path in wire counts dynamic stuff bits from tables and never computes the FD CRC
(the CRC field has fixed stuff bits only, so its length does not depend on its value).
Here every frame is built bit by bit instead - fields, dynamic stuffing, stuff count, CRC
register over the stuffed stream, CRC field with its fixed stuff bits, tail - and counted,
per bit rate; the two must agree on every frame.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from types import SimpleNamespace

import can
import pytest
from can.util import dlc2len, len2dlc
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.network import wire
from canconsensus.network.wire import (
    FD_CRC17_FIELD_BITS,
    FD_CRC21_FIELD_BITS,
    FD_DATA_LENGTHS,
    FD_EXTENDED_UNSTUFFED_OVERHEAD,
    FD_STANDARD_UNSTUFFED_OVERHEAD,
    FrameBits,
    fd_frame_bits,
    frame_bits_for_message,
    message_frame_bits,
)

# --------------------------------------------------------------------------- reference
# The frame built bit by bit, as ISO 11898-1:2015 describes it.

#: CRC generator polynomials, x^17 / x^21 term included (ISO 11898-1:2015 10.4.2.6).
CRC17_POLY = 0x3685B
CRC21_POLY = 0x302899
#: Valid CAN FD data lengths (DLC codes 0..15), written out independently of wire.
VALID_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)

NOMINAL, DATA = "N", "D"


def b(fields: str) -> str:
    """A bit string written field by field: ``b("0 0010 1")`` is ``"000101"``."""
    return fields.replace(" ", "")


def bits_msb_first(value: int, width: int) -> list[int]:
    return [(value >> i) & 1 for i in range(width - 1, -1, -1)]


def crc_register(bits: list[int], width: int, poly: int, init: int) -> int:
    """Shift-register CRC: per bit ``nxt = bit XOR crc[width-1]``, shift left, XOR poly if nxt."""
    mask = (1 << width) - 1
    crc = init
    for bit in bits:
        nxt = bit ^ ((crc >> (width - 1)) & 1)
        crc = (crc << 1) & mask
        if nxt:
            crc ^= poly & mask
    return crc


def crc_long_division(bits: list[int], width: int, poly: int, init: int) -> int:
    """The same CRC as a polynomial remainder on one big int (no shift register).

    The register multiplies its contents by x per bit, so a preset ``init`` contributes
    ``init(x) * x^len(M)``: the CRC is ``(init(x) * x^len(M) + M(x) * x^width) mod G(x)``.
    """
    message = 0
    for bit in bits:
        message = (message << 1) | bit
    dividend = (init << len(bits)) ^ (message << width)
    while dividend.bit_length() > width:
        dividend ^= poly << (dividend.bit_length() - width - 1)
    return dividend


def stuff_count_bits(count: int) -> list[int]:
    """Stuff count field: (count mod 8) as a 3-bit Gray code, then an even-parity bit."""
    gray = (count % 8) ^ ((count % 8) >> 1)
    bits = bits_msb_first(gray, 3)
    return [*bits, sum(bits) % 2]


@dataclass
class Bit:
    value: int
    field: str  # "SOF", "ID", ..., "DATA", "stuff" (dynamic), "FSB" (fixed), "SC", "CRC", ...
    phase: str  # NOMINAL or DATA


@dataclass
class RefFrame:
    bits: list[Bit]
    stuff_count: int
    crc: int
    crc_width: int
    data_length: int

    @property
    def nominal(self) -> int:
        return sum(b.phase == NOMINAL for b in self.bits)

    @property
    def data(self) -> int:
        return sum(b.phase == DATA for b in self.bits)

    def frame_bits(self) -> FrameBits:
        return FrameBits(self.nominal, self.data)

    def string(self) -> str:
        return "".join(str(b.value) for b in self.bits)

    def fields(self) -> list[str]:
        return [b.field for b in self.bits]


def reference_fd_frame(
    arbitration_id: int,
    data: bytes,
    is_extended: bool = False,
    brs: bool = True,
    esi: bool = False,
) -> RefFrame:
    """Every transmitted bit of a CAN FD data frame, SOF through the interframe space."""
    size = min(length for length in VALID_LENGTHS if length >= len(data))
    data = data + bytes(size - len(data))  # padding bytes are 0x00
    code = VALID_LENGTHS.index(size)
    fields: list[tuple[str, list[int]]] = [("SOF", [0])]
    if is_extended:
        fields += [
            ("BASE-ID", bits_msb_first(arbitration_id >> 18, 11)),
            ("SRR", [1]),
            ("IDE", [1]),
            ("EXT-ID", bits_msb_first(arbitration_id & 0x3FFFF, 18)),
            ("RRS", [0]),
        ]
    else:
        fields += [("ID", bits_msb_first(arbitration_id, 11)), ("RRS", [0]), ("IDE", [0])]
    fields += [
        ("FDF", [1]),
        ("res", [0]),
        ("BRS", [int(brs)]),
        ("ESI", [int(esi)]),
        ("DLC", bits_msb_first(code, 4)),
        ("DATA", [bit for byte in data for bit in bits_msb_first(byte, 8)]),
    ]
    flat = [(bit, name) for name, bits in fields for bit in bits]

    # Dynamic stuffing, SOF through the last data bit (last DLC bit without data).  The
    # rate switches at BRS's sample point: what is sent after BRS is data phase.
    out: list[Bit] = []
    switched = False
    for i, (bit, name) in enumerate(flat):
        out.append(Bit(bit, name, DATA if switched else NOMINAL))
        if name == "BRS" and brs:
            switched = True
        if i == len(flat) - 1:
            break  # the fixed stuff bit follows, never a dynamic stuff bit as well
        if len(out) >= 5 and len({b.value for b in out[-5:]}) == 1:
            out.append(Bit(1 - bit, "stuff", DATA if switched else NOMINAL))
    stuffed = sum(b.field == "stuff" for b in out)

    # CRC over the stuffed stream (dynamic stuff bits included) and the stuff count.
    count_bits = stuff_count_bits(stuffed)
    width, poly = (17, CRC17_POLY) if size <= 16 else (21, CRC21_POLY)
    crc_input = [b.value for b in out] + count_bits
    crc = crc_register(crc_input, width, poly, 1 << (width - 1))

    # CRC field: a fixed stuff bit, then one after every 4 bits of stuff count and CRC.
    phase = DATA if brs else NOMINAL
    out.append(Bit(1 - out[-1].value, "FSB", phase))
    field = [(b, "SC") for b in count_bits] + [(b, "CRC") for b in bits_msb_first(crc, width)]
    for k, (bit, name) in enumerate(field, start=1):
        out.append(Bit(bit, name, phase))
        if k % 4 == 0 and k < len(field):
            out.append(Bit(1 - bit, "FSB", phase))

    # Tail, nominal rate: CRC delimiter, ACK slot (recessive as sent), ACK delimiter,
    # EOF (7), intermission (3).
    for name, count in (("CRC-del", 1), ("ACK", 1), ("ACK-del", 1), ("EOF", 7), ("IFS", 3)):
        out += [Bit(1, name, NOMINAL) for _ in range(count)]
    return RefFrame(out, stuffed, crc, width, size)


# --------------------------------------------------------------------------- the reference itself


def test_crc_engines_against_catalogue_check_values() -> None:
    """CRC-17/CAN-FD and CRC-21/CAN-FD of ASCII "123456789" (zero init, as catalogued by
    Greg Cook's CRC RevEng catalogue): 0x04F03 and 0x0ED841.  The ISO frame CRC differs
    only in its preset (1 << 16, 1 << 20)."""
    message = [bit for byte in b"123456789" for bit in bits_msb_first(byte, 8)]
    assert crc_register(message, 17, CRC17_POLY, 0) == 0x04F03
    assert crc_register(message, 21, CRC21_POLY, 0) == 0x0ED841
    assert crc_long_division(message, 17, CRC17_POLY, 0) == 0x04F03
    assert crc_long_division(message, 21, CRC21_POLY, 0) == 0x0ED841


@settings(max_examples=100, deadline=None)
@given(
    bits=st.lists(st.integers(0, 1), max_size=200),
    wide=st.booleans(),
    init=st.integers(0, (1 << 21) - 1),
)
def test_crc_register_equals_long_division(bits: list[int], wide: bool, init: int) -> None:
    width, poly = (21, CRC21_POLY) if wide else (17, CRC17_POLY)
    init &= (1 << width) - 1
    assert crc_register(bits, width, poly, init) == crc_long_division(bits, width, poly, init)


def test_stuff_count_gray_code_with_even_parity() -> None:
    codes = ["".join(map(str, stuff_count_bits(n))) for n in range(8)]
    assert codes == ["0000", "0011", "0110", "0101", "1100", "1111", "1010", "1001"]
    assert stuff_count_bits(13) == stuff_count_bits(5)  # modulo 8
    assert all(sum(stuff_count_bits(n)) % 2 == 0 for n in range(8))


# --------------------------------------------------------------------------- hand-derived frames

# Field lengths of the FD frames below (standard ID):
#   nominal: SOF(1) ID(11) RRS IDE FDF res BRS = 17, + stuff bits triggered before BRS,
#            + CRC-del ACK ACK-del EOF(7) IFS(3) = 13
#   data:    ESI DLC(4) = 5, + DATA(8n), + stuff bits triggered from BRS on,
#            + CRC field FSB SC(4) CRC(17) FSB(5) = 27 (CRC-17: n <= 16)


def test_id_0x123_no_data() -> None:
    """ID 0x123, no data, BRS, ESI dominant.

    ======  =====  =============  ===========================================
    field   bits   values         run / stuffing
    ======  =====  =============  ===========================================
    SOF     1      0              0-run 1
    ID      11     00100100011    0-run 3 (SOF 00), 1, 00, 1, 000, 11
    RRS IDE 2      00             0-run 2
    FDF res 2      10
    BRS     1      1              (the rate switches here)
    ESI     1      0              data phase from here
    DLC     4      0000           ESI + DLC = five 0s, but the DLC's last bit
                                  ends the dynamic region: no stuff bit, only
                                  the fixed stuff bit (ISO 11898-1:2015 10.5)
    ======  =====  =============  ===========================================

    Dynamic stuff bits: 0, stuff count 0 -> Gray 000, parity 0: ``0000``.
    CRC-17, register preset 1 << 16, over the 22 header bits and ``0000`` (26 bits):
    0x1ED12 = 1 1110 1101 0001 0010 (the register is checked against the CRC catalogue
    and against long division above).
    CRC field: FSB 1 (complement of the last DLC 0), then stuff count + CRC =
    0000 1111 0110 1000 1001 0 with a fixed stuff bit, the complement of the bit before
    it, after every 4: 0000 [1] 1111 [0] 0110 [1] 1000 [1] 1001 [0] 0 - 4 + 17 + 6 = 27
    bits; then CRC delimiter, ACK, ACK delimiter, EOF, IFS (13 recessive bits).
    Nominal 17 + 13 = 30, data 5 + 27 = 32, total 62 (= the unstuffed 62 + 8 * 0).
    """
    ref = reference_fd_frame(0x123, b"")
    assert ref.stuff_count == 0
    assert ref.crc == 0x1ED12
    expected = (
        b("0 00100100011 00 10 1")  # SOF ID RRS IDE FDF res BRS: nominal
        + b("0 0000")  # ESI DLC: data phase
        + b("1 0000 1 1111 0 0110 1 1000 1 1001 0 0")  # CRC field: FSB, SC, CRC, FSBs
        + b("1 1 1 1111111 111")  # CRC-del ACK ACK-del EOF IFS
    )
    assert ref.string() == expected
    assert len(expected) == 62
    assert ref.frame_bits() == FrameBits(30, 32)
    assert fd_frame_bits(0x123, b"") == FrameBits(30, 32)
    assert fd_frame_bits(0x123, b"").total == FD_STANDARD_UNSTUFFED_OVERHEAD == 62


def test_id_0x123_one_zero_byte() -> None:
    """ID 0x123, data 0x00, BRS, ESI dominant.

    Header as above but DLC 0001: ESI + DLC = 0 000 1 (a run of four 0s, then a 1).
    DATA 00000000: the first five zeros trigger a stuff bit 1 (data phase), which
    starts a new run; the last three zeros end the dynamic region:
    ``1 | 00000 [1] 000``.  One stuff bit -> stuff count Gray 001, parity 1: ``0011``.
    Nominal 17 + 13 = 30, data 5 + 8 + 1 + 27 = 41, total 71.
    """
    ref = reference_fd_frame(0x123, b"\x00")
    assert ref.stuff_count == 1
    stuffed_region = ref.string()[:31]
    assert stuffed_region == b("0 00100100011 00 10 1 0 0001 00000 1 000")
    assert ref.fields()[27] == "stuff"
    assert ref.string()[31:36] == b("1 0011")  # FSB (complement of the last data 0), count 1
    assert ref.frame_bits() == FrameBits(30, 41)
    assert fd_frame_bits(0x123, b"\x00") == FrameBits(30, 41)
    assert fd_frame_bits(0x123, bytes([0x00])).total == 62 + 8 + 1


def test_final_data_bit_adds_no_stuff_bit() -> None:
    """ID 0x123, data 0xF0: DLC 0001, then DATA 1111 0000.

    The DLC's last 1 and the data's 1111 make five 1s: stuff bit 0, which with the data's
    0000 makes five 0s again - ending at the last data bit, so only the fixed stuff bit
    (1) follows, not a second dynamic one: 1 stuff bit, not 2.  Total 62 + 8 + 1 = 71.
    """
    ref = reference_fd_frame(0x123, b"\xf0")
    assert ref.stuff_count == 1
    assert ref.string()[22:36] == b("1111 0 0000 1 0011")  # data, stuff, FSB, count
    assert ref.fields()[26] == "stuff"
    assert ref.fields()[31] == "FSB"
    assert fd_frame_bits(0x123, b"\xf0") == ref.frame_bits() == FrameBits(30, 41)


def test_id_0x000_stuff_bits_before_and_after_the_switch() -> None:
    """ID 0x000, no data.

    SOF + ID + RRS + IDE are 14 zeros: stuff bits 1 after the 5th and the 10th (both
    before BRS: nominal), then 4 zeros, FDF 1.  res 0, BRS, ESI 0, DLC 0000:

    * with BRS (1): BRS starts a run; ESI + DLC = five 0s ending the region: no stuff.
      2 stuff bits, both nominal: nominal 17 + 2 + 13 = 32, data 5 + 27 = 32 (64).
    * without BRS (0): res BRS ESI DLC = seven 0s: a stuff bit after the fifth, then
      two more 0s: 3 stuff bits, all nominal: 62 + 3 = 65 bits, data 0.
    """
    with_brs = reference_fd_frame(0x000, b"", brs=True)
    assert with_brs.string()[:24] == b("00000 1 00000 1 0000 1 0 1 0 0000")
    assert with_brs.stuff_count == 2
    assert fd_frame_bits(0x000, b"") == with_brs.frame_bits() == FrameBits(32, 32)
    without = reference_fd_frame(0x000, b"", brs=False)
    assert without.string()[:25] == b("00000 1 00000 1 0000 1 00000 1 00")
    assert without.stuff_count == 3
    assert fd_frame_bits(0x000, b"", bitrate_switch=False) == FrameBits(65, 0)
    assert without.frame_bits() == FrameBits(65, 0)


def test_extended_all_ones_64_bytes() -> None:
    """ID 0x1FFFFFFF extended, 64 bytes 0xFF, BRS, ESI dominant: CRC-21.

    * SOF 0, then base ID(11) SRR IDE ext ID(18) = 31 ones: a stuff bit 0 after every
      five (each stuff bit is a run of its own, so five more ones make the next):
      after the 5th, 10th, ..., 30th one: 6 stuff bits, all before BRS (nominal).
    * RRS 0, FDF 1, res 0, BRS 1, ESI 0: no runs.
    * DLC 1111 + 512 data ones = 516 ones: a stuff bit after every five: 103 (the 516th
      one is the last bit and triggers nothing anyway).  Data phase.
    * 109 stuff bits -> 109 mod 8 = 5 -> Gray 111, parity 1: ``1111``.

    Nominal: SOF..BRS 36 + 6 + 13 = 55.  Data: ESI DLC 5 + 512 + 103
    + CRC field FSB SC(4) CRC(21) FSB(6) = 32: 652.  Total 707 bits, within the kernel's
    598 (no stuffing) .. 736 (worst case) for an extended 64-byte FD frame.
    """
    ref = reference_fd_frame(0x1FFF_FFFF, b"\xff" * 64, is_extended=True)
    assert ref.stuff_count == 109
    assert ref.crc_width == 21
    assert [b.phase for b in ref.bits if b.field == "stuff"] == [NOMINAL] * 6 + [DATA] * 103
    assert stuff_count_bits(ref.stuff_count) == [1, 1, 1, 1]
    fast = fd_frame_bits(0x1FFF_FFFF, b"\xff" * 64, True)
    assert fast == ref.frame_bits() == FrameBits(55, 652)
    assert kernel_fd_frame_bits(True, False, True, 64) <= fast.total == 707
    assert fast.total <= kernel_fd_frame_bits(True, True, True, 64)


def test_crc17_and_crc21_field_lengths() -> None:
    assert FD_CRC17_FIELD_BITS == 27
    assert FD_CRC21_FIELD_BITS == 32
    assert FD_STANDARD_UNSTUFFED_OVERHEAD == 62
    assert FD_EXTENDED_UNSTUFFED_OVERHEAD == 81
    assert FD_DATA_LENGTHS == VALID_LENGTHS
    for size, width in ((16, 17), (20, 21)):
        ref = reference_fd_frame(0x555, b"\x55" * size)
        assert ref.crc_width == width
        crc_field = [b for b in ref.bits if b.field in {"FSB", "SC", "CRC"}]
        fixed = sum(b.field == "FSB" for b in crc_field)
        assert (len(crc_field), fixed) == ((27, 6) if width == 17 else (32, 7))


# --------------------------------------------------------------------------- fast vs reference


def pattern_data(rng: random.Random, size: int) -> bytes:
    """Data that stuffs often as well as plain random data."""
    kind = rng.randrange(5)
    if kind == 0:
        return rng.randbytes(size)
    if kind == 1:
        return bytes([rng.choice([0x00, 0xFF])]) * size
    if kind == 2:  # runs of four: the worst case for stuffing
        return bytes(rng.choice([0x0F, 0xF0, 0x87, 0x78, 0xE1, 0x1E]) for _ in range(size))
    if kind == 3:
        return bytes(
            rng.choice([0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0, 0x3E, 0x7C]) for _ in range(size)
        )
    return bytes(rng.choice([0x00, 0xFF, rng.randrange(256)]) for _ in range(size))


def check_against_reference(
    arbitration_id: int, data: bytes, is_extended: bool, brs: bool, esi: bool
) -> RefFrame:
    ref = reference_fd_frame(arbitration_id, data, is_extended, brs, esi)
    fast = fd_frame_bits(arbitration_id, data, is_extended, brs, esi)
    assert fast == ref.frame_bits(), (hex(arbitration_id), data.hex(), is_extended, brs, esi)
    # structural facts of the reference stream
    region = [
        b.value for b in ref.bits if b.field not in {"CRC-del", "ACK", "ACK-del", "EOF", "IFS"}
    ]
    assert all(len(set(region[i : i + 6])) == 2 for i in range(len(region) - 5))
    brs_at = ref.fields().index("BRS")
    assert ref.fields()[brs_at + 1] != "stuff" or not brs  # see wire's docstring
    assert fast.data == 0 or brs
    return ref


@pytest.mark.slow
def test_seeded_random_frames_all_dlcs() -> None:
    rng = random.Random(20240611)
    lengths = list(range(65))
    for i in range(4000):
        is_extended = bool(i & 1)
        size = VALID_LENGTHS[i % 16] if i % 3 else rng.choice(lengths)
        arbitration_id = rng.randrange(1 << 29) if is_extended else rng.randrange(1 << 11)
        if rng.random() < 0.1:
            arbitration_id = (
                rng.choice([0, 0x7FF, 0x555, 0x2AA])
                if not is_extended
                else (rng.choice([0, 0x1FFF_FFFF, 0x1555_5555, 0x0AAA_AAAA]))
            )
        data = pattern_data(rng, size)
        check_against_reference(
            arbitration_id, data, is_extended, rng.random() < 0.7, rng.random() < 0.2
        )


@settings(max_examples=300, deadline=None)
@given(
    is_extended=st.booleans(),
    raw_id=st.integers(min_value=0, max_value=0x1FFF_FFFF),
    data=st.one_of(
        st.binary(max_size=64),
        st.lists(
            st.sampled_from([0x00, 0xFF, 0x0F, 0xF0, 0x1F, 0xE0, 0x3E, 0x7C]), max_size=64
        ).map(bytes),
    ),
    brs=st.booleans(),
    esi=st.booleans(),
)
def test_fast_equals_reference(
    is_extended: bool, raw_id: int, data: bytes, brs: bool, esi: bool
) -> None:
    arbitration_id = raw_id if is_extended else raw_id & 0x7FF
    check_against_reference(arbitration_id, data, is_extended, brs, esi)


def test_header_cache_gives_the_same_answer() -> None:
    wire._fd_headers.clear()
    first = [fd_frame_bits(0x123, bytes([b]) * 8) for b in range(256)]
    second = [fd_frame_bits(0x123, bytes([b]) * 8) for b in range(256)]
    assert first == second
    assert len(wire._fd_headers) == 1


# --------------------------------------------------------------------------- Linux kernel bounds
# include/linux/can/length.h (Linux 6.5+, "can: length: refactor frame lengths definition
# to add size in bits", V. Mailhol 2023):
#
#   CANFD_FRAME_HEADER_SFF_BITS 22     CANFD_FRAME_HEADER_EFF_BITS 41
#   CANFD_FRAME_CRC17_FIELD_BITS 28    (stuff count 4 + CRC 17 + CRC delimiter 1 + FSB 6)
#   CANFD_FRAME_CRC21_FIELD_BITS 33    (stuff count 4 + CRC 21 + CRC delimiter 1 + FSB 7)
#   CAN_FRAME_FOOTER_BITS 9            (ACK slot, ACK delimiter, EOF 7)
#   CAN_INTERMISSION_BITS 3
#   can_bitstuffing_len(l) = l + (l - 1) / 4          (worst case: a stuff bit every 4 bits)
#   __can_fd_frame_bits(is_eff, bitstuffing, intermission, data_len) =
#       __can_bitstuffing_len(bitstuffing, header + data_len * 8)
#       + (data_len <= 16 ? CRC17_FIELD : CRC21_FIELD) + FOOTER + (intermission ? 3 : 0)
#
# wire counts the 3-bit intermission (IFS) in every frame, so it is compared with
# intermission = true (the kernel's can_frame_bytes() and CANFD_FRAME_LEN_MAX use that too).


def kernel_can_bitstuffing_len(destuffed_len: int) -> int:
    return destuffed_len + (destuffed_len - 1) // 4


def kernel_fd_frame_bits(is_eff: bool, bitstuffing: bool, intermission: bool, data_len: int) -> int:
    header = 41 if is_eff else 22
    stuffed = header + data_len * 8
    if bitstuffing:
        stuffed = kernel_can_bitstuffing_len(stuffed)
    crc_field = 28 if data_len <= 16 else 33
    return stuffed + crc_field + 9 + (3 if intermission else 0)


def test_kernel_formula_figures() -> None:
    """The maxima quoted in the kernel commit message (64 bytes, intermission included)."""
    assert kernel_fd_frame_bits(False, False, True, 64) == 579
    assert kernel_fd_frame_bits(True, False, True, 64) == 598
    assert kernel_fd_frame_bits(False, True, True, 64) == 712
    assert kernel_fd_frame_bits(True, True, True, 64) == 736


@pytest.mark.parametrize("is_extended", [False, True])
@pytest.mark.parametrize("size", VALID_LENGTHS)
def test_within_kernel_bounds_on_every_dlc(is_extended: bool, size: int) -> None:
    low = kernel_fd_frame_bits(is_extended, False, True, size)
    high = kernel_fd_frame_bits(is_extended, True, True, size)
    # An alternating pattern needs no stuff bit: exactly the kernel's unstuffed length.
    ident = 0x1555_5555 if is_extended else 0x555
    assert fd_frame_bits(ident, b"\x55" * size, is_extended).total == low
    overhead = FD_EXTENDED_UNSTUFFED_OVERHEAD if is_extended else FD_STANDARD_UNSTUFFED_OVERHEAD
    # CRC-21 above 16 bytes: 4 CRC bits and 1 fixed stuff bit more than CRC-17
    assert low == overhead + 8 * size + (5 if size > 16 else 0)
    rng = random.Random(size * 2 + is_extended)
    seen = []
    for _ in range(150):
        ident = rng.randrange(1 << 29) if is_extended else rng.randrange(1 << 11)
        bits = fd_frame_bits(ident, pattern_data(rng, size), is_extended, rng.random() < 0.5)
        assert low <= bits.total <= high
        seen.append(bits.total)
    # the stuffing patterns do reach above the unstuffed length
    assert max(seen) > low or size == 0


# --------------------------------------------------------------------------- padding


def test_padding_matches_python_can_and_zero_bytes() -> None:
    """Lengths with no DLC code are padded with 0x00 to python-can's dlc2len(len2dlc(n))."""
    rng = random.Random(7)
    for n in range(65):
        assert reference_fd_frame(0x123, bytes(n)).data_length == dlc2len(len2dlc(n))
        data = rng.randbytes(n)
        padded = data + bytes(dlc2len(len2dlc(n)) - n)
        for is_extended in (False, True):
            assert fd_frame_bits(0x1AB, data, is_extended) == fd_frame_bits(
                0x1AB, padded, is_extended
            )
            assert (
                fd_frame_bits(0x1AB, data, is_extended)
                == reference_fd_frame(0x1AB, padded, is_extended).frame_bits()
            )


# --------------------------------------------------------------------------- FrameBits


def test_frame_bits_total_and_seconds() -> None:
    bits = FrameBits(30, 41)
    assert bits.total == 71
    assert bits.seconds(500_000, 2_000_000) == pytest.approx(30 / 500e3 + 41 / 2e6)
    assert FrameBits(126, 0).seconds(500_000, 0) == pytest.approx(126 / 500e3)
    assert tuple(bits) == (30, 41)
    with pytest.raises(ValueError, match="bitrate"):
        bits.seconds(0, 2_000_000)
    with pytest.raises(ValueError, match="data_bitrate"):
        bits.seconds(500_000, 0)


def test_without_brs_everything_is_nominal() -> None:
    rng = random.Random(3)
    for size in VALID_LENGTHS:
        data = rng.randbytes(size)
        with_brs = fd_frame_bits(0x321, data, bitrate_switch=True)
        without = fd_frame_bits(0x321, data, bitrate_switch=False)
        assert without.data == 0
        assert without == reference_fd_frame(0x321, data, brs=False).frame_bits()
        assert with_brs.data > 0
        # with BRS: SOF..BRS (17) + CRC delimiter..IFS (13) + stuff bits before BRS
        assert with_brs.nominal == 30 + sum(
            b.field == "stuff" and b.phase == NOMINAL
            for b in reference_fd_frame(0x321, data, brs=True).bits
        )


# --------------------------------------------------------------------------- messages

classic_messages = st.builds(
    lambda ext, raw, data, remote, dlc: can.Message(
        arbitration_id=raw if ext else raw & 0x7FF,
        is_extended_id=ext,
        is_remote_frame=remote,
        data=None if remote else data,
        dlc=dlc if remote else (dlc if len(data) == 8 and dlc >= 8 else None),
        check=True,
    ),
    st.booleans(),
    st.integers(0, 0x1FFF_FFFF),
    st.binary(max_size=8),
    st.booleans(),
    st.integers(0, 8),
)


@settings(max_examples=200, deadline=None)
@given(msg=classic_messages)
def test_classic_messages_unchanged(msg: can.Message) -> None:
    assert message_frame_bits(msg) == FrameBits(frame_bits_for_message(msg), 0)


def test_classic_duck_typed_message_without_fd_attributes() -> None:
    msg = SimpleNamespace(
        arbitration_id=0x100, data=bytearray(8), is_extended_id=False, is_remote_frame=False, dlc=8
    )
    assert message_frame_bits(msg) == FrameBits(126, 0)
    remote = SimpleNamespace(
        arbitration_id=0x100, data=b"", is_extended_id=False, is_remote_frame=True, dlc=4
    )
    assert message_frame_bits(remote) == FrameBits(frame_bits_for_message(remote), 0)


@pytest.mark.parametrize("brs", [False, True])
@pytest.mark.parametrize("esi", [False, True])
@pytest.mark.parametrize("is_extended", [False, True])
@pytest.mark.parametrize("size", [0, 1, 8, 10, 12, 16, 20, 33, 64])
def test_python_can_fd_message(brs: bool, esi: bool, is_extended: bool, size: int) -> None:
    data = bytes(range(size))
    msg = can.Message(
        arbitration_id=0x18DA_F110 if is_extended else 0x7E8,
        is_extended_id=is_extended,
        is_fd=True,
        bitrate_switch=brs,
        error_state_indicator=esi,
        data=data,
        check=True,
    )
    bits = message_frame_bits(msg)
    assert bits == fd_frame_bits(msg.arbitration_id, data, is_extended, brs, esi)
    assert bits == reference_fd_frame(msg.arbitration_id, data, is_extended, brs, esi).frame_bits()
    assert (bits.data > 0) == brs
    with pytest.raises(ValueError, match="FD"):
        frame_bits_for_message(msg)  # the classic function still refuses FD frames


def test_fd_message_defaults_when_flags_are_missing() -> None:
    msg = SimpleNamespace(
        arbitration_id=0x123,
        data=b"\x00",
        is_extended_id=False,
        is_remote_frame=False,
        dlc=1,
        is_fd=True,
    )
    # no bitrate_switch attribute: no BRS, everything nominal
    assert message_frame_bits(msg) == fd_frame_bits(0x123, b"\x00", bitrate_switch=False)
    assert message_frame_bits(msg).data == 0


def test_fd_remote_and_error_frames_rejected() -> None:
    remote = SimpleNamespace(
        arbitration_id=0x123,
        data=b"",
        is_extended_id=False,
        is_remote_frame=True,
        dlc=0,
        is_fd=True,
    )
    with pytest.raises(ValueError, match="remote"):
        message_frame_bits(remote)
    error = can.Message(is_fd=True, is_error_frame=True, is_extended_id=False)
    with pytest.raises(ValueError, match="error frame"):
        message_frame_bits(error)


# --------------------------------------------------------------------------- validation


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((0x800, b""), "standard identifier out of range"),
        ((-1, b""), "standard identifier out of range"),
        ((0x2000_0000, b"", True), "extended identifier out of range"),
        ((-1, b"", True), "extended identifier out of range"),
        ((0x100, bytes(65)), "at most 64 bytes"),
    ],
)
def test_invalid_fd_frames(args: tuple[object, ...], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        fd_frame_bits(*args)  # type: ignore[arg-type]


def test_identifier_must_be_an_integer() -> None:
    with pytest.raises(TypeError):
        fd_frame_bits(0x123 + 0.0, b"")  # type: ignore[arg-type]
    assert fd_frame_bits(True, b"") == fd_frame_bits(1, b"")  # bool is an int


def test_accepts_bytearray_memoryview_and_lists() -> None:
    expected = fd_frame_bits(0x123, bytes(range(20)))
    assert fd_frame_bits(0x123, bytearray(range(20))) == expected
    assert fd_frame_bits(0x123, memoryview(bytes(range(20)))) == expected  # type: ignore[arg-type]
    assert fd_frame_bits(0x123, list(range(20))) == expected  # type: ignore[arg-type]


def test_near_worst_case_frame() -> None:
    """ID 0x78, BRS, ESI recessive, 64 bytes 0xF0: ESI + DLC 1111 are five 1s, whose stuff
    bit 0 starts the data's 0000 as a run of five, and so on: a stuff bit after every 4
    data bits (the kernel's worst-case pattern).  131 stuff bits, 710 bits in all, 2 below
    the kernel's bound 712: its formula ignores that the last data bit adds no stuff bit
    and that the fixed header bits (RRS IDE FDF res BRS = 00 1 0 1) break the 4-runs."""
    ref = check_against_reference(0x78, b"\xf0" * 64, False, True, True)
    assert ref.stuff_count == 131
    assert ref.frame_bits() == FrameBits(33, 677)
    assert ref.frame_bits().total == 710
    assert kernel_fd_frame_bits(False, True, True, 64) - 710 == 2
