"""Exact on-the-wire length of classic CAN 2.0 and CAN FD frames, and bits per time window.

Why this is written by hand
---------------------------
Neither python-can nor cantools computes how many bits a frame really occupies
on the bus: python-can models frames as messages (identifier, DLC, payload) and
cantools as encoded signals, and both stop at the payload.  The wire length,
however, depends on the *bit pattern* of the whole frame, because the CAN
controller inserts a complementary *stuff bit* after every run of five equal
bits from the start-of-frame bit to the end of the CRC sequence, and the CRC
itself depends on identifier and payload.  A nominal "47 + 8n bits" estimate is
therefore off by up to ~20 %.  This module counts exactly, as can-utils
``canbusload -e`` ("exact") does: it computes the frame's CRC and stuff bits on
whole integers from tables (see "The frame length" below).

Frame layout (dominant = 0, recessive = 1)
------------------------------------------
Standard (11-bit identifier)::

    SOF(1) ID(11) RTR(1) IDE(1)=0 r0(1)=0 DLC(4) DATA(8n) CRC(15)

Extended (29-bit identifier)::

    SOF(1) BASE-ID(11) SRR(1)=1 IDE(1)=1 EXT-ID(18) RTR(1) r1(1)=0 r0(1)=0
    DLC(4) DATA(8n) CRC(15)

``RTR`` is 0 for data frames and 1 for remote frames.  The CRC-15 (generator
polynomial ``0x4599``, i.e. x^15+x^14+x^10+x^8+x^7+x^4+x^3+1, register initialised
to 0) is computed over SOF through the last data bit.  Bit stuffing applies to
SOF through the last CRC bit; a stuff bit counts as the first bit of the next
run (so it can itself start a run that triggers another stuff bit), and a stuff
bit is also inserted after the CRC when its last five bits are equal.  After
the stuffed region come the fixed-form, never-stuffed fields: CRC delimiter (1),
ACK slot (1), ACK delimiter (1), end of frame (7) and the 3-bit interframe
space, i.e. 13 bits.

Without stuffing a standard frame is therefore ``47 + 8n`` bits and an
extended frame ``67 + 8n`` bits (interframe space included).

CAN FD frames (ISO 11898-1:2015, ISO CRC)
-----------------------------------------
:func:`fd_frame_bits` and :func:`message_frame_bits` count CAN FD data frames
(FD has no remote frames).  Standard and extended layouts::

    SOF(1) ID(11) RRS(1)=0 IDE(1)=0 FDF(1)=1 res(1)=0 BRS(1) ESI(1) DLC(4) DATA(8n)
    SOF(1) BASE-ID(11) SRR(1)=1 IDE(1)=1 EXT-ID(18) RRS(1)=0 FDF(1)=1 res(1)=0
    BRS(1) ESI(1) DLC(4) DATA(8n)

followed by the CRC field and the same 13-bit tail as classic frames.  The data
field holds 0..8, 12, 16, 20, 24, 32, 48 or 64 bytes (DLC codes 0..15); any
other length is padded to the next of these (python-can's ``len2dlc`` /
``dlc2len``, the kernel's ``canfd_sanitize_len``) with 0x00 bytes, which is what
python-can's socketcan interface writes there (``data.ljust(64, b"\x00")``).
A controller padding with another value (0xCC, say) may stuff a few bits
differently.

* Dynamic stuffing, as for classic frames, runs from SOF through the last data
  bit (the last DLC bit when there is no data) and no further.  ISO 11898-1:2015
  10.5 (quoted in the Linux kernel's ``can: length: fix bitstuffing count``):
  there is a fixed stuff bit before the stuff count "even if the last bits of
  the preceding field are a sequence of five consecutive bits of identical
  value, there shall be only the fixed stuff bit, there shall not be two
  consecutive stuff bits" - so the final bit of that region never adds one.
* The CRC field is ``FSB, stuff count (3-bit Gray code of the dynamic stuff-bit
  count modulo 8, then an even-parity bit), CRC`` with a further fixed stuff bit
  (the complement of the bit before it) after every 4 bits of stuff count and
  CRC: CRC-17 (x^17 term included: 0x3685B) for up to 16 data bytes, 4 + 17 bits
  with 6 fixed stuff bits; CRC-21 (0x302899) above, 4 + 21 bits with 7.  The CRC
  is computed over the stuffed stream from SOF (dynamic stuff bits included,
  fixed ones not) and the stuff count, from the ISO initial value 1 << 16 (1 << 20).
* No dynamic stuffing applies inside the CRC field, so its length (27 or 32
  bits up to the last CRC bit) does not depend on the CRC or stuff-count value:
  an FD frame's length is fixed by its header, its data length and its dynamic
  stuff bits alone, and this module therefore counts those and never computes
  the FD CRC itself (the tests build every frame bit by bit, CRC included, and
  compare).  A classic frame's CRC, by contrast, is stuffed and must be computed.

Without stuffing an FD frame is therefore ``62 + 8n`` (standard) or ``81 + 8n``
(extended) bits up to 16 data bytes and 5 bits more above (IFS included),
the Linux kernel's ``can_frame_bits(true, is_eff, false, true, n)``.

Two bit rates (:class:`FrameBits`): with BRS set, the data phase - counted in
``FrameBits.data`` - runs from ESI through the last CRC bit; SOF through BRS and
CRC delimiter through IFS are at the nominal rate.  The rate switches at the
sample point of BRS, so a dynamic stuff bit belongs to the phase in which it is
sent: one triggered by a bit before BRS is nominal, one triggered by BRS or a
later bit is data.  (A stuff bit right after a recessive BRS cannot actually
occur: BRS follows the dominant res bit, with no stuff bit between them, since
res ends a run of at most two dominant bits after the recessive FDF; so a
recessive BRS always starts a new run.)
Without BRS every bit is nominal and ``FrameBits.data`` is 0; classic frames
are ``FrameBits(frame_bits_for_message(msg), 0)``.

Everything here is pure computation: no I/O and no python-can import; any
object with the attributes of a :class:`can.Message` is accepted by
:func:`frame_bits_for_message` and :func:`message_frame_bits`.  numpy is
imported only inside :func:`window_totals` and :func:`windowed_bits`, so the
frame-length functions (all that :mod:`canconsensus.plugins.timedbus`, a python-can
plugin loaded by every ``can.Bus(interface="timed")``, needs) import nothing heavy.
"""

from __future__ import annotations

import sys
from array import array
from collections.abc import Sequence
from functools import lru_cache
from operator import index as _as_index
from struct import Struct
from typing import TYPE_CHECKING, Final, NamedTuple, Protocol

if TYPE_CHECKING:  # numpy is imported where it is used: this module is plugin-light
    import numpy as np

__all__ = [
    "CRC15_POLY",
    "EXTENDED_UNSTUFFED_OVERHEAD",
    "FD_CRC17_FIELD_BITS",
    "FD_CRC21_FIELD_BITS",
    "FD_DATA_LENGTHS",
    "FD_EXTENDED_UNSTUFFED_OVERHEAD",
    "FD_STANDARD_UNSTUFFED_OVERHEAD",
    "STANDARD_UNSTUFFED_OVERHEAD",
    "TAIL_BITS",
    "FrameBits",
    "MessageLike",
    "data_frame_bits",
    "fd_frame_bits",
    "frame_bits",
    "frame_bits_for_message",
    "message_frame_bits",
    "window_totals",
    "windowed_bits",
]

#: CAN CRC-15 generator polynomial without the implicit x^15 term.
CRC15_POLY = 0x4599
#: Never-stuffed tail: CRC delimiter, ACK slot, ACK delimiter, EOF (7), IFS (3).
TAIL_BITS = 1 + 1 + 1 + 7 + 3
#: Unstuffed length of a standard data frame with no payload (IFS included).
STANDARD_UNSTUFFED_OVERHEAD = 34 + TAIL_BITS  # 47
#: Unstuffed length of an extended data frame with no payload (IFS included).
EXTENDED_UNSTUFFED_OVERHEAD = 54 + TAIL_BITS  # 67

_MAX_STANDARD_ID = 0x7FF
_MAX_EXTENDED_ID = 0x1FFF_FFFF


class MessageLike(Protocol):
    """The (read-only) attributes of :class:`can.Message` that determine the wire length."""

    @property
    def arbitration_id(self) -> int: ...
    @property
    def data(self) -> bytes | bytearray: ...
    @property
    def is_extended_id(self) -> bool: ...
    @property
    def is_remote_frame(self) -> bool: ...
    @property
    def dlc(self) -> int: ...


def _normalise_dlc(data: bytes, is_remote: bool, dlc: int | None) -> int:
    if is_remote:
        if data:
            raise ValueError("a remote frame carries no data field")
        code = 0 if dlc is None else dlc
        if not 0 <= code <= 15:
            raise ValueError(f"DLC must be in 0..15, got {code}")
        return code
    n = len(data)
    if n > 8:
        raise ValueError(f"a classic CAN data frame carries at most 8 bytes, got {n}")
    if dlc is None or dlc == n:
        return n
    if n == 8 and 8 <= dlc <= 15:
        return dlc  # DLC codes 9..15 still mean 8 bytes in classic CAN
    raise ValueError(f"DLC {dlc} does not match a {n}-byte data field")


def _check_identifier(arbitration_id: int, is_extended: bool) -> None:
    if is_extended:
        if not 0 <= arbitration_id <= _MAX_EXTENDED_ID:
            raise ValueError(f"extended identifier out of range: {arbitration_id:#x}")
    elif not 0 <= arbitration_id <= _MAX_STANDARD_ID:
        raise ValueError(f"standard identifier out of range: {arbitration_id:#x}")


def frame_bits(
    arbitration_id: int,
    data: bytes | bytearray = b"",
    is_extended: bool = False,
    is_remote: bool = False,
    *,
    dlc: int | None = None,
) -> int:
    """Exact number of bit times a classic CAN frame occupies, interframe space included.

    ``data`` is the data field (empty for remote frames); ``dlc`` defaults to
    ``len(data)`` and only needs to be given for remote frames (the DLC they
    request) or for 8-byte data frames sent with a DLC code of 9..15.

    Raises:
        ValueError: identifier out of range, more than 8 data bytes, data on a
            remote frame, or a DLC that does not match the data.
    """
    arbitration_id, data = int(arbitration_id), bytes(data)
    is_extended, is_remote = bool(is_extended), bool(is_remote)
    code = int(_normalise_dlc(data, is_remote, dlc))
    _check_identifier(arbitration_id, is_extended)
    bits = _fast_frame_bits(arbitration_id, is_extended, is_remote, code, data)
    if bits < 0:  # cannot happen once the checks above passed
        raise ValueError(f"not a classic CAN frame: ID {arbitration_id:#x}, DLC {code}")
    return bits


# --------------------------------------------------------------------------
# The frame length, computed on whole integers, 16 bits at a time, with the
# header's share precomputed once per (ID, IDE, RTR, DLC) (a payload that
# changes every period misses any cache, and rebuilding the frame's bit list
# would cost more than the whole delivery on the timed bus):
# - CRC-15 is linear with a zero start, so CRC(header, data) =
#   CRC(header followed by zeros) ^ CRC(data), and CRC(data) is the XOR of one
#   table look-up per 16-bit word of the data (a table per word position);
# - bit stuffing is an automaton whose state is (last bit, run length 1..4),
#   run over 16-bit chunks; the stuffed region is padded in front with
#   alternating bits (which never stuff) to a whole number of chunks, and the
#   state after the chunks that hold only pad and header bits is cached.
# The tests check it against a bit-by-bit construction of the frame (CRC
# register, explicit stuffing) on random and edge-case frames; any frame
# outside the plain valid cases returns -1 (frame_bits says what is wrong).

_FAST_CACHE_LIMIT: Final = 16384
_WORD: Final = 0xFFFF


def _crc15_table() -> tuple[int, ...]:
    """``table[b]``: the CRC-15 register after feeding the byte ``b`` into a zero register."""
    table = []
    for byte in range(256):
        crc = byte << 7
        for _ in range(8):
            crc = ((crc << 1) ^ CRC15_POLY) if crc & 0x4000 else (crc << 1)
        table.append(crc & 0x7FFF)
    return tuple(table)


def _linear_word_table(basis: Sequence[int]) -> array[int]:
    """``table[w]`` for every 16-bit ``w``: the XOR of ``basis[b]`` over the bits ``b`` set
    in ``w`` (a CRC's contribution is linear in its input bits).

    Built by doubling, ``table[2**b + v] = table[v] ^ basis[b]``, each new half as one XOR
    of two big integers: a loop over the 65,536 words in Python cost some 20 ms per table,
    at every import of this module (every process of a run).
    """
    table = array("H", [0])
    order = sys.byteorder  # array("H") holds native-order words
    for value in basis:
        n = len(table)
        upper = int.from_bytes(table.tobytes(), order) ^ int.from_bytes(
            value.to_bytes(2, order) * n, order)
        table.frombytes(upper.to_bytes(2 * n, order))
    return table


def _crc15_word_tables() -> tuple[array[int], ...]:
    """``tables[j][w]``: CRC-15 contribution of the 16-bit word ``w`` followed by ``16 j`` zeros."""
    byte_table = _crc15_table()
    # CRC of (hi, 0x00) and, by linearity, of (hi, lo) = that ^ CRC of (lo)
    high = [((c << 8) & 0x7FFF) ^ byte_table[(c >> 7) & 0xFF] for c in byte_table]
    basis = [byte_table[1 << b] for b in range(8)] + [high[1 << b] for b in range(8)]
    word = _linear_word_table(basis)
    tables = [word]
    for _ in range(3):  # feeding 16 zero bits into register r = looking up (r << 1)
        basis = [word[value << 1] for value in basis]
        tables.append(_linear_word_table(basis))
    return tuple(tables)


def _stuff_table() -> bytes:
    """``table[state << 16 | chunk]`` = ``new_state << 4 | stuff_bits`` for a 16-bit chunk.

    A state is ``last_bit * 4 + run_length - 1`` (run length 1..4).
    """
    byte_table = bytearray()
    for state in range(8):
        for value in range(256):
            last, run, count = state >> 2, (state & 3) + 1, 0
            for i in range(7, -1, -1):
                bit = (value >> i) & 1
                if bit == last:
                    run += 1
                    if run == 5:  # stuff bit: the complement starts the next run
                        count += 1
                        last, run = 1 - bit, 1
                else:
                    last, run = bit, 1
            byte_table.append(((last * 4 + run - 1) << 4) | count)
    # second byte of a chunk, from the state (and count) the first byte left
    rows = {
        entry: bytes(
            (byte_table[(entry >> 4) * 256 + low] & 0xF0)
            | ((byte_table[(entry >> 4) * 256 + low] & 15) + (entry & 15))
            for low in range(256)
        )
        for entry in set(byte_table)
    }
    return b"".join(rows[entry] for entry in byte_table)


_CRC_WORDS: Final = _crc15_word_tables()
_CRC_W0: Final = _CRC_WORDS[0]
_CRC_W1: Final = _CRC_WORDS[1]
_CRC_W2: Final = _CRC_WORDS[2]
_CRC_W3: Final = _CRC_WORDS[3]
_STUFF16: Final = _stuff_table()
_ALTERNATING: Final = 0x5555  # pad bits, ending in 1

# (arbitration_id, is_extended, is_remote, dlc, n) ->
#   (header CRC share, stuffing state << 16, stuff bits so far, header bits left,
#    their value, fixed bits of the frame)
_headers: Final[dict[tuple[int, bool, bool, int, int], tuple[int, int, int, int, int, int]]] = {}


def _header(
    arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int, n: int
) -> tuple[int, int, int, int, int, int] | None:
    """Precompute the header's share of a frame's length (``None`` if the frame is invalid)."""
    if (
        type(arbitration_id) is not int
        or arbitration_id < 0
        or arbitration_id > (0x1FFFFFFF if is_extended else 0x7FF)
        or type(dlc) is not int
        or not (
            (n == 0 and 0 <= dlc <= 15)
            if is_remote
            else (dlc == n <= 8 or (n == 8 and 8 <= dlc <= 15))
        )
    ):
        return None
    rtr = 64 if is_remote else 0
    if is_extended:
        # SOF base(11) SRR IDE ext(18) RTR r1 r0 DLC(4): 39 bits
        head = (
            ((arbitration_id >> 18) << 27)
            | (3 << 25)
            | ((arbitration_id & 0x3FFFF) << 7)
            | rtr
            | dlc
        )
        width = 39
    else:
        # SOF ID(11) RTR IDE r0 DLC(4): 19 bits
        head = (arbitration_id << 7) | rtr | dlc
        width = 19
    # CRC share: the header followed by 8n zero bits, fed 16 bits at a time
    crc = 0
    shifted = head << (8 * n)
    shift = ((width + 8 * n + 15) & ~15) - 16
    while shift >= 0:
        crc = _CRC_W0[((crc << 1) ^ (shifted >> shift)) & _WORD]
        shift -= 16
    # stuffing over the whole chunks that hold only pad and header bits
    region = width + 8 * n + 15  # SOF .. last CRC bit
    pad = -region & 15
    lead = ((_ALTERNATING & ((1 << pad) - 1)) << width) | head
    lead_width = pad + width
    left = lead_width & 15
    state = 4 << 16  # last bit 1, run 1: after the alternating pad
    stuffed = 0
    shift = lead_width - 16
    while shift >= left:
        entry = _STUFF16[state | ((lead >> shift) & _WORD)]
        state = (entry >> 4) << 16
        stuffed += entry & 15
        shift -= 16
    return crc, state, stuffed, left, lead & ((1 << left) - 1), region + TAIL_BITS


def _fast_frame_bits(
    arbitration_id: int, is_extended: bool, is_remote: bool, dlc: int, data: bytes
) -> int:
    """Exact wire length (bit times, interframe space included), as wire.frame_bits.

    Returns -1 for anything but a valid classic data or remote frame.
    """
    n = len(data)
    key = (arbitration_id, is_extended, is_remote, dlc, n)
    header = _headers.get(key)
    if header is None:
        header = _header(arbitration_id, is_extended, is_remote, dlc, n)
        if header is None:
            return -1
        if len(_headers) >= _FAST_CACHE_LIMIT:
            _headers.clear()
        _headers[key] = header
    crc, state, stuffed, left, value, fixed = header
    if n:
        d = int.from_bytes(data, "big")
        crc ^= _CRC_W0[d & _WORD]
        if n > 2:
            crc ^= _CRC_W1[(d >> 16) & _WORD]
            if n > 4:
                crc ^= _CRC_W2[(d >> 32) & _WORD]
                if n > 6:
                    crc ^= _CRC_W3[d >> 48]
        tail = (((value << (8 * n)) | d) << 15) | crc
    else:
        tail = (value << 15) | crc
    table = _STUFF16
    shift = left + 8 * n - 1  # + 15 - 16
    while shift >= 0:
        entry = table[state | ((tail >> shift) & _WORD)]
        state = (entry >> 4) << 16
        stuffed += entry & 15
        shift -= 16
    return fixed + stuffed


@lru_cache(maxsize=1 << 16)
def data_frame_bits(arbitration_id: int, data: bytes, is_extended: bool = False) -> int:
    """:func:`frame_bits` of a classic data frame with ``dlc == len(data)``, fast path first.

    Memoised: the timed bus sizes every frame it queues, and the logger's meter
    then finds the same frame's length here instead of counting stuff bits again.
    ``data`` must be ``bytes`` (hashable); pass all three arguments, as both do, since
    the memo keys on the arguments as given.
    """
    fast = _fast_frame_bits(arbitration_id, is_extended, False, len(data), data)
    if fast >= 0:
        return fast
    return frame_bits(arbitration_id, data, is_extended)


def frame_bits_for_message(msg: MessageLike) -> int:
    """:func:`frame_bits` for a :class:`can.Message` (or any duck-typed equivalent).

    Remote frames are counted without a data field, with ``msg.dlc`` in their
    DLC field.  CAN FD and error frames are rejected with :class:`ValueError`
    (attributes ``is_fd`` / ``is_error_frame`` are consulted if present).
    """
    if getattr(msg, "is_fd", False):
        raise ValueError("CAN FD frames are not supported (classic CAN 2.0 only)")
    if getattr(msg, "is_error_frame", False):
        raise ValueError("error frames have no data-frame layout")
    if msg.is_remote_frame:
        return frame_bits(msg.arbitration_id, b"", msg.is_extended_id, True, dlc=msg.dlc)
    data = bytes(msg.data)
    fast = _fast_frame_bits(msg.arbitration_id, msg.is_extended_id, False, msg.dlc, data)
    if fast >= 0:
        return fast
    return frame_bits(msg.arbitration_id, data, msg.is_extended_id, False, dlc=msg.dlc)


# --------------------------------------------------------------------------
# CAN FD (ISO 11898-1:2015, ISO CRC): see "CAN FD frames" in the module docstring.
# An FD frame's length is its fixed fields plus its dynamic stuff bits, and only
# those are counted: from the header's stuffing state (found bit by bit once per
# ID, IDE, BRS, ESI and DLC, and cached), the data runs through the classic
# _STUFF16 table a 16-bit word at a time, then, for an even length, one byte
# through _STUFF8, and the final byte through _STUFF8_LAST, where its last bit
# adds no stuff bit.  The tests check it against frames built bit by bit.

#: CAN FD data lengths, indexed by DLC code.
FD_DATA_LENGTHS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
#: DLC code of the shortest CAN FD data field holding ``n`` bytes, for ``n`` in 0..64.
_FD_CODE: Final = tuple(
    next(code for code, size in enumerate(FD_DATA_LENGTHS) if size >= n) for n in range(65)
)
#: CRC field of an FD frame up to its last CRC bit (data phase): fixed stuff bit, stuff
#: count (3 Gray-coded bits and a parity bit), CRC-17 with 5 more fixed stuff bits
#: (up to 16 data bytes) or CRC-21 with 6 more (20 to 64 bytes).
FD_CRC17_FIELD_BITS: Final = 1 + 4 + 17 + 5  # 27
FD_CRC21_FIELD_BITS: Final = 1 + 4 + 21 + 6  # 32
#: Unstuffed length of an FD frame with no data (CRC-17, interframe space included).
FD_STANDARD_UNSTUFFED_OVERHEAD: Final = 22 + FD_CRC17_FIELD_BITS + TAIL_BITS  # 62
FD_EXTENDED_UNSTUFFED_OVERHEAD: Final = 41 + FD_CRC17_FIELD_BITS + TAIL_BITS  # 81


class FrameBits(NamedTuple):
    """Bit times of one frame, split by bit rate.

    ``nominal`` bits are sent at the nominal (arbitration) bit rate, ``data`` bits at the
    data bit rate: the data phase of a CAN FD frame sent with BRS (ESI through the last CRC
    bit).  ``data`` is 0 for classic frames and for FD frames without BRS.
    """

    nominal: int
    data: int

    @property
    def total(self) -> int:
        """All bit times of the frame, interframe space included."""
        return self.nominal + self.data

    def seconds(self, bitrate: float, data_bitrate: float) -> float:
        """Time on the bus: ``nominal / bitrate + data / data_bitrate``.

        ``data_bitrate`` is not used (and may be 0) when ``data`` is 0.
        """
        if not bitrate > 0:
            raise ValueError(f"bitrate must be positive, got {bitrate}")
        if not self.data:
            return self.nominal / bitrate
        if not data_bitrate > 0:
            raise ValueError(f"data_bitrate must be positive, got {data_bitrate}")
        return self.nominal / bitrate + self.data / data_bitrate


def _byte_stuff_tables() -> tuple[bytes, bytes]:
    """Bit stuffing over one byte, per stuffing state (see :func:`_stuff_table`).

    ``step[state << 8 | byte]`` = ``new_state << 4 | stuff_bits`` for a whole byte;
    ``last[state << 8 | byte]`` = the stuff bits of a frame's *final* byte before its CRC
    field, whose last bit never triggers a stuff bit (the fixed stuff bit takes its place).
    """
    step, last = bytearray(), bytearray()
    for state in range(8):
        for value in range(256):
            bit_last, run, count = state >> 2, (state & 3) + 1, 0
            for i in range(7, -1, -1):
                bit = (value >> i) & 1
                if bit == bit_last:
                    run += 1
                    if run == 5:
                        if i == 0:  # the final bit: no dynamic stuff bit (for ``last``)
                            last.append(count)
                        count += 1
                        bit_last, run = 1 - bit, 1
                        continue
                else:
                    bit_last, run = bit, 1
                if i == 0:
                    last.append(count)
            step.append(((bit_last * 4 + run - 1) << 4) | count)
    return bytes(step), bytes(last)


_STUFF8, _STUFF8_LAST = _byte_stuff_tables()
_FD_HEADER_CACHE_LIMIT: Final = 16384
_WORDS: Final = tuple(Struct(f">{k}H") for k in range(32))

# (arbitration_id, is_extended, bitrate_switch, error_state_indicator, code) ->
#   (stuffing state after the header, its stuff bits, all fixed bits of the frame,
#    nominal-rate bits (-1 without BRS: all of them), data length)
_fd_headers: Final[dict[tuple[int, bool, bool, bool, int], tuple[int, int, int, int, int]]] = {}


def _fd_header(
    arbitration_id: int, is_extended: bool, brs: bool, esi: bool, code: int
) -> tuple[int, int, int, int, int]:
    """Precompute the header's share of an FD frame's length, bit by bit."""
    if is_extended:
        if not 0 <= arbitration_id <= _MAX_EXTENDED_ID:
            raise ValueError(f"extended identifier out of range: {arbitration_id:#x}")
        # SOF base(11) SRR=1 IDE=1 ext(18) RRS=0 FDF=1 res=0 BRS ESI DLC(4): 41 bits
        head = (
            ((arbitration_id >> 18) << 29)
            | (3 << 27)
            | ((arbitration_id & 0x3FFFF) << 9)
            | (1 << 7)
            | (brs << 5)
            | (esi << 4)
            | code
        )
        width, brs_at = 41, 35
    else:
        if not 0 <= arbitration_id <= _MAX_STANDARD_ID:
            raise ValueError(f"standard identifier out of range: {arbitration_id:#x}")
        # SOF ID(11) RRS=0 IDE=0 FDF=1 res=0 BRS ESI DLC(4): 22 bits
        head = (arbitration_id << 10) | (1 << 7) | (brs << 5) | (esi << 4) | code
        width, brs_at = 22, 16
    n = FD_DATA_LENGTHS[code]
    # With no data field the last DLC bit ends the dynamically stuffed region: it never
    # triggers a stuff bit (the fixed stuff bit follows it), so it is left out here.
    last_index = width - 1 if n == 0 else width
    bit_last, run, stuffed, nominal_stuffed = 1, 0, 0, 0  # bus idle (recessive) before SOF
    for index in range(last_index):
        bit = (head >> (width - 1 - index)) & 1
        if bit == bit_last:
            run += 1
            if run == 5:
                stuffed += 1
                if index < brs_at:  # triggered before BRS: sent before the rate switch
                    nominal_stuffed += 1
                bit_last, run = 1 - bit, 1
        else:
            bit_last, run = bit, 1
    state = bit_last * 4 + run - 1
    crc_field = FD_CRC17_FIELD_BITS if n <= 16 else FD_CRC21_FIELD_BITS
    fixed = width + 8 * n + crc_field + TAIL_BITS
    # nominal: SOF through BRS, its stuff bits, then CRC delimiter through IFS
    nominal = brs_at + 1 + nominal_stuffed + TAIL_BITS if brs else -1
    return state, stuffed, fixed, nominal, n


def fd_frame_bits(
    arbitration_id: int,
    data: bytes | bytearray,
    is_extended: bool = False,
    bitrate_switch: bool = True,
    error_state_indicator: bool = False,
) -> FrameBits:
    """Exact bit times of a CAN FD data frame (ISO CRC), split by bit rate, IFS included.

    ``data`` of a length that is no CAN FD data length (9..11, 13..15, 17..19, 21..23,
    25..31, 33..47, 49..63 bytes) is padded with 0x00 bytes to the next one (12, 16, 20,
    24, 32, 48 or 64), as python-can's socketcan interface sends it.
    With ``bitrate_switch`` the data phase (ESI through the last CRC bit) is counted in
    :attr:`FrameBits.data`; without it every bit is nominal.

    Raises:
        ValueError: identifier out of range or more than 64 data bytes.
    """
    if type(data) is not bytes and type(data) is not bytearray:
        data = bytes(data)
    n = len(data)
    if n > 64:
        raise ValueError(f"a CAN FD data frame carries at most 64 bytes, got {n}")
    code = _FD_CODE[n]
    if type(arbitration_id) is not int:
        arbitration_id = _as_index(arbitration_id)
    key = (arbitration_id, is_extended, bitrate_switch, error_state_indicator, code)
    header = _fd_headers.get(key)
    if header is None:
        header = _fd_header(
            arbitration_id,
            bool(is_extended),
            bool(bitrate_switch),
            bool(error_state_indicator),
            code,
        )
        if len(_fd_headers) >= _FD_HEADER_CACHE_LIMIT:
            _fd_headers.clear()
        _fd_headers[key] = header
    state, stuffed, fixed, nominal, size = header
    if size:
        if size != n:
            data = bytes(data) + bytes(size - n)
        # whole 16-bit words, then (for an even length) one more byte, then the final
        # byte, whose last bit triggers no stuff bit
        words = (size - 1) >> 1
        if words:
            table = _STUFF16
            shifted = state << 16
            for word in _WORDS[words].unpack_from(data):
                entry = table[shifted | word]
                shifted = (entry >> 4) << 16
                stuffed += entry & 15
            state = shifted >> 16
        if not size & 1:
            entry = _STUFF8[(state << 8) | data[size - 2]]
            state = entry >> 4
            stuffed += entry & 15
        stuffed += _STUFF8_LAST[(state << 8) | data[size - 1]]
    total = fixed + stuffed
    if nominal < 0:
        return FrameBits(total, 0)
    return FrameBits(nominal, total - nominal)


def message_frame_bits(msg: MessageLike) -> FrameBits:
    """Bit times of a :class:`can.Message` (or duck-typed equivalent), classic or CAN FD.

    A classic frame gives ``FrameBits(frame_bits_for_message(msg), 0)``.  A CAN FD frame
    (``msg.is_fd``) gives :func:`fd_frame_bits` with ``msg.bitrate_switch`` and
    ``msg.error_state_indicator``; its length comes from ``msg.data`` (python-can keeps
    an FD frame's byte count, not its DLC code, in ``msg.dlc``).  ``is_fd``,
    ``bitrate_switch`` and ``error_state_indicator`` default to False when absent.

    Raises:
        ValueError: as :func:`frame_bits_for_message` and :func:`fd_frame_bits`; also
            for an FD remote frame (CAN FD has none) and error frames.
    """
    if not getattr(msg, "is_fd", False):
        return FrameBits(frame_bits_for_message(msg), 0)
    if getattr(msg, "is_error_frame", False):
        raise ValueError("error frames have no data-frame layout")
    if msg.is_remote_frame:
        raise ValueError("CAN FD has no remote frames")
    return fd_frame_bits(
        msg.arbitration_id,
        msg.data,
        bool(msg.is_extended_id),
        bool(getattr(msg, "bitrate_switch", False)),
        bool(getattr(msg, "error_state_indicator", False)),
    )


#: How far below a window edge a timestamp may fall and still count in the next window.
EDGE_TOLERANCE_S = 1e-6


def window_totals(
    times: Sequence[float] | np.ndarray,
    bits: Sequence[int] | np.ndarray,
    window_s: float,
    start: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The windows of :func:`windowed_bits` that hold a frame: (window numbers, ascending;
    their total bits), both int64 arrays.

    A peak needs only these, and they cost memory per frame rather than per window: a log
    with two frames a week apart holds two windows here, not six million.
    """
    import numpy as np

    if window_s <= 0:
        raise ValueError("window_s must be positive")
    t = np.asarray(times, dtype=float)
    b = np.asarray(bits, dtype=np.int64)
    if t.shape != b.shape or t.ndim != 1:
        raise ValueError("times and bits must be 1-D sequences of equal length")
    keep = t >= start
    t, b = t[keep], b[keep]
    if t.size == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    # A timestamp within a microsecond below a window edge belongs to the next window:
    # frames stamped n*h in floating point (n*0.01 is a hair under k*0.1 for some n), or
    # read back from a log that rounds them (BLF keeps nanoseconds from a start of its
    # own: 0.0999999990 for 0.1), would otherwise alias a whole step's frames into the
    # window before. A microsecond is one bit at 1 Mbit/s, below what a CAN timestamp means.
    index = np.floor((t - start + EDGE_TOLERANCE_S) / window_s).astype(np.int64)
    windows, slot = np.unique(index, return_inverse=True)
    totals = np.zeros(windows.size, dtype=np.int64)
    np.add.at(totals, slot, b)
    return windows, totals


def windowed_bits(
    times: Sequence[float] | np.ndarray,
    bits: Sequence[int] | np.ndarray,
    window_s: float,
    start: float = 0.0,
) -> list[int]:
    """Total bits per consecutive window ``[start + k*window_s, start + (k+1)*window_s)``.

    Each frame's bits are attributed wholly to the window containing its
    timestamp; frames stamped before ``start`` are ignored.  The list runs from
    window 0 up to the window holding the latest timestamp (empty if there is
    none).  Divide by ``window_s`` for bits per second, or by
    ``bitrate * window_s`` for bus load.  It holds every window, empty or not:
    for a peak over a long span, :func:`window_totals` holds only those with frames.
    """
    import numpy as np

    windows, totals = window_totals(times, bits, window_s, start)
    if not windows.size:
        return []
    dense = np.zeros(int(windows[-1]) + 1, dtype=np.int64)
    dense[windows] = totals
    return [int(x) for x in dense]
