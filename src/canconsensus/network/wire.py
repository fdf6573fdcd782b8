"""Exact on-the-wire length of classic CAN 2.0 frames, and bits per time window.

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

Everything here is pure computation: no I/O and no python-can import; any
object with the attributes of a :class:`can.Message` is accepted by
:func:`frame_bits_for_message`.  numpy is imported only inside
:func:`windowed_bits`, so the frame-length functions (all
that :mod:`canconsensus.plugins.timedbus`, a python-can plugin loaded by every
``can.Bus(interface="timed")``, needs) import nothing heavy.
"""

from __future__ import annotations

from array import array
from collections.abc import Sequence
from functools import lru_cache
from typing import TYPE_CHECKING, Final, Protocol

if TYPE_CHECKING:  # numpy is imported where it is used: this module is plugin-light
    import numpy as np

__all__ = [
    "CRC15_POLY",
    "EXTENDED_UNSTUFFED_OVERHEAD",
    "STANDARD_UNSTUFFED_OVERHEAD",
    "TAIL_BITS",
    "MessageLike",
    "data_frame_bits",
    "frame_bits",
    "frame_bits_for_message",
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


def _crc15_word_tables() -> tuple[array[int], ...]:
    """``tables[j][w]``: CRC-15 contribution of the 16-bit word ``w`` followed by ``16 j`` zeros."""
    byte_table = _crc15_table()
    # CRC of (hi, 0x00) and, by linearity, of (hi, lo) = that ^ CRC of (lo)
    high = [((c << 8) & 0x7FFF) ^ byte_table[(c >> 7) & 0xFF] for c in byte_table]
    word = array("H", [h ^ low for h in high for low in byte_table])
    tables = [word]
    for _ in range(3):  # feeding 16 zero bits into register r = looking up (r << 1)
        tables.append(array("H", [word[c << 1] for c in tables[-1]]))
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


#: How far below a window edge a timestamp may fall and still count in the next window.
EDGE_TOLERANCE_S = 1e-6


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
    ``bitrate * window_s`` for bus load.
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
        return []
    # A timestamp within a microsecond below a window edge belongs to the next window:
    # frames stamped n*h in floating point (n*0.01 is a hair under k*0.1 for some n), or
    # read back from a log that rounds them (BLF keeps nanoseconds from a start of its
    # own: 0.0999999990 for 0.1), would otherwise alias a whole step's frames into the
    # window before. A microsecond is one bit at 1 Mbit/s, below what a CAN timestamp means.
    index = np.floor((t - start + EDGE_TOLERANCE_S) / window_s).astype(np.int64)
    totals = np.zeros(int(index.max()) + 1, dtype=np.int64)
    np.add.at(totals, index, b)
    return [int(x) for x in totals]
