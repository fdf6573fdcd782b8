"""AUTOSAR E2E Profile 1 style end-to-end protection: CRC-8, alive counter, receiver check.

Frame layout (Profile 1 default, ``CRCOffset = 0``, ``CounterOffset = 8``)::

    byte 0      : CRC-8
    byte 1      : bits 0..3 alive counter, bits 4..7 application data
    bytes 2..n-1: application data

CRC
---
:func:`crc8_sae_j1850` is CRC-8-SAE-J1850: polynomial ``0x1D``, no reflection,
by default initial value and final XOR ``0xFF`` (check value ``0x4B`` for
``b"123456789"``).

Profile 1 chains ``Crc_CalculateCRC8`` calls with ``IsFirstCall = FALSE`` and
XORs the result with ``0xFF`` at the end, which amounts to the same polynomial
with initial value ``0x00`` and *no* final XOR.  :func:`e2e_crc` therefore
computes ``crc8_sae_j1850(covered, init=0x00, xorout=0x00)`` where ``covered``
is, in this order (DataIDMode "BOTH"):

1. ``data_id & 0xFF`` (low byte of the 16-bit Data ID),
2. ``data_id >> 8`` (high byte),
3. every payload byte except the CRC byte, i.e. ``payload_without_crc``, whose
   first byte (frame byte 1) has its low nibble replaced by ``counter``.

The Data ID is never transmitted; it only enters the CRC, so a frame
received under the wrong Data ID (masquerading) fails the CRC check.

Alive counter
-------------
Profile 1 uses counter values 0..14 and wraps 14 -> 0; 15 is reserved and a
received 15 is treated as an error.  That is the default here
(``counter_modulus=15``); ``counter_modulus=16`` gives a plain 4-bit counter
0..15 with 15 -> 0 for senders that wrap mod 16.

Receiver semantics (:class:`E2EReceiver`) follow the ``MaxDeltaCounter``
definition of the AUTOSAR E2E protocol (Profiles 4 and later): with
``delta = (received - last) mod counter_modulus``, ``delta == 0`` is
REPEATED, ``1 <= delta <= max_delta_counter`` is OK (``delta - 1`` frames were
lost) and a larger delta is WRONG_SEQUENCE.  The default
``max_delta_counter=1`` therefore accepts only the next counter value and
flags any gap.  (Profile 1's ``MaxDeltaCounterInit = k`` corresponds to
``max_delta_counter = k + 1``, because Profile 1 increments the allowed delta
once per check call; :meth:`E2EReceiver.no_new_data` reproduces that
widening for cycles in which nothing was received.)
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Callable
from typing import Final

__all__ = [
    "CRC8_POLY",
    "P01_COUNTER_MODULUS",
    "E2EReceiver",
    "E2EStatus",
    "StepStampedReceiver",
    "crc8_sae_j1850",
    "e2e_crc",
    "e2e_crc_for",
]

#: CRC-8-SAE-J1850 generator polynomial (x^8 + x^4 + x^3 + x^2 + 1, top bit implicit).
CRC8_POLY = 0x1D
#: Number of alive-counter values in Profile 1 (0..14; 15 is reserved).
P01_COUNTER_MODULUS = 15

_CRC_BYTE = 0
_COUNTER_BYTE = 1


def _make_table(poly: int) -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ poly) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE: tuple[int, ...] = _make_table(CRC8_POLY)


def crc8_sae_j1850(data: bytes | bytearray, init: int = 0xFF, xorout: int = 0xFF) -> int:
    """CRC-8-SAE-J1850 (poly 0x1D, MSB first, table-driven) of ``data``.

    ``crc8_sae_j1850(b"123456789") == 0x4B``.
    """
    crc = init & 0xFF
    table = _CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ (xorout & 0xFF)


def _check_counter_value(counter: int) -> None:
    if not 0 <= counter <= 0x0F:
        raise ValueError(f"alive counter must be a 4-bit value, got {counter}")


def e2e_crc(data_id: int, payload_without_crc: bytes | bytearray, counter: int) -> int:
    """Profile 1 CRC of one frame (see the module docstring for exactly what is covered).

    Args:
        data_id: 16-bit Data ID, included low byte first, then high byte.
        payload_without_crc: the frame bytes after the CRC byte (frame bytes
            1..n-1); at least one byte, since byte 1 holds the counter.
        counter: alive counter 0..15; it replaces the low nibble of
            ``payload_without_crc[0]`` before the CRC is computed, so the
            counter is always covered whatever that nibble held.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data_id must be a 16-bit value, got {data_id}")
    _check_counter_value(counter)
    if not payload_without_crc:
        raise ValueError("payload_without_crc must hold at least the counter byte")
    first = (payload_without_crc[0] & 0xF0) | counter
    covered = bytes((data_id & 0xFF, data_id >> 8, first)) + bytes(payload_without_crc[1:])
    return crc8_sae_j1850(covered, init=0x00, xorout=0x00)


def e2e_crc_for(data_id: int) -> Callable[[bytes | bytearray], int]:
    """:func:`e2e_crc` of one Data ID, with the Data ID's two bytes folded in once.

    ``crc_for(data_id)(payload) == e2e_crc(data_id, payload, payload[0] & 0x0F)``:
    for frames whose counter already sits in the low nibble of byte 1 (as
    Profile 1 puts it), the hot path of every transmitter and receiver.
    """
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data_id must be a 16-bit value, got {data_id}")
    table = _CRC8_TABLE
    start = table[table[data_id & 0xFF] ^ (data_id >> 8)]

    def crc(payload_without_crc: bytes | bytearray) -> int:
        value = start
        for byte in payload_without_crc:
            value = table[value ^ byte]
        return value

    return crc


class E2EStatus(enum.Enum):
    """Result of checking one reception (AUTOSAR ``E2E_PCheckStatusType`` subset)."""

    #: CRC good and counter is the first seen or within ``max_delta_counter`` of the last.
    OK = "ok"
    #: CRC good, counter equal to the last accepted one (stale or duplicated frame).
    REPEATED = "repeated"
    #: CRC good, counter jumped by more than ``max_delta_counter`` (receiver resynchronises).
    WRONG_SEQUENCE = "wrong_sequence"
    #: CRC mismatch, or a reserved counter value.
    ERROR = "error"
    #: Nothing was received in this cycle.
    NO_NEW_DATA = "no_new_data"


# (Final: compiled, C statics rather than look-ups in the module dict)
_OK: Final = E2EStatus.OK
_REPEATED: Final = E2EStatus.REPEATED
_WRONG_SEQUENCE: Final = E2EStatus.WRONG_SEQUENCE
_ERROR: Final = E2EStatus.ERROR
_STATUS_ORDER = (_OK, _REPEATED, _WRONG_SEQUENCE, _ERROR, E2EStatus.NO_NEW_DATA)
_AT_OK, _AT_REPEATED, _AT_WRONG_SEQUENCE, _AT_ERROR = range(4)  # their places in it


class E2EReceiver:
    """Receiver-side sequence check for one protected data element.

    Args:
        max_delta_counter: largest accepted ``(received - last) mod
            counter_modulus``; ``delta - 1`` frames count as lost when
            ``1 < delta <= max_delta_counter``.  Must be in
            ``1..counter_modulus - 1``.  Default 1: any gap is WRONG_SEQUENCE.
        counter_modulus: 15 for Profile 1 (counters 0..14, 15 reserved), or
            16 for a plain wrapping 4-bit counter.

    Attributes:
        last_counter: last accepted counter, ``None`` before the first good frame.
        lost: total frames inferred lost from accepted gaps (WRONG_SEQUENCE
            jumps are not counted: the size of such a jump is unknowable).
        last_lost: frames lost just before the most recent check (0 unless it
            returned OK after a gap).
        stats: how many times each status was returned.

    State changes: ERROR and REPEATED leave the state untouched; OK updates
    ``last_counter``; WRONG_SEQUENCE also sets ``last_counter`` to the received
    value, so the next consecutive frame is OK again (as AUTOSAR Profile 4+ do).
    """

    def __init__(self, max_delta_counter: int = 1, counter_modulus: int = P01_COUNTER_MODULUS):
        if counter_modulus not in (15, 16):
            raise ValueError("counter_modulus must be 15 (Profile 1) or 16")
        if not 1 <= max_delta_counter <= counter_modulus - 1:
            raise ValueError(f"max_delta_counter must be in 1..{counter_modulus - 1}")
        self.max_delta_counter = max_delta_counter
        self.counter_modulus = counter_modulus
        self.last_counter: int | None = None
        self.lost = 0
        self.last_lost = 0
        # counts by status, in the order of _STATUS_ORDER (a list: enum members hash slowly)
        self._counts = [0] * len(_STATUS_ORDER)
        self._missed_cycles = 0

    def reset(self) -> None:
        """Forget all history, as if newly constructed (configuration is kept)."""
        self.last_counter = None
        self.lost = 0
        self.last_lost = 0
        self._counts = [0] * len(_STATUS_ORDER)
        self._missed_cycles = 0

    @property
    def stats(self) -> Counter[E2EStatus]:
        """How many times each status was returned."""
        return Counter({status: n for status, n in zip(_STATUS_ORDER, self._counts, strict=True)
                        if n})

    @property
    def allowed_delta(self) -> int:
        """Largest delta the next frame may have and still be OK."""
        return min(self.max_delta_counter + self._missed_cycles, self.counter_modulus - 1)

    def _record(self, status: E2EStatus) -> E2EStatus:
        self._counts[_STATUS_ORDER.index(status)] += 1
        return status

    def check(self, counter: int, crc_ok: bool) -> E2EStatus:
        """Classify one received frame from its alive counter and CRC verdict."""
        # Called for every protected frame every receiver takes: inlined bookkeeping.
        if not 0 <= counter <= 0x0F:
            _check_counter_value(counter)
        self.last_lost = 0
        counts = self._counts
        if not crc_ok or counter >= self.counter_modulus:
            counts[_AT_ERROR] += 1
            return _ERROR
        last = self.last_counter
        self.last_counter = counter
        if last is None:
            self._missed_cycles = 0
            counts[_AT_OK] += 1
            return _OK
        delta = (counter - last) % self.counter_modulus
        if delta == 0:
            counts[_AT_REPEATED] += 1
            return _REPEATED
        allowed = self.max_delta_counter + self._missed_cycles  # allowed_delta, inlined
        if allowed >= self.counter_modulus:
            allowed = self.counter_modulus - 1
        self._missed_cycles = 0
        if delta <= allowed:
            self.last_lost = delta - 1
            self.lost += delta - 1
            counts[_AT_OK] += 1
            return _OK
        counts[_AT_WRONG_SEQUENCE] += 1
        return _WRONG_SEQUENCE

    def no_new_data(self) -> E2EStatus:
        """Report a cycle with no reception; widens the next accepted delta by one."""
        self.last_lost = 0
        self._missed_cycles += 1
        return self._record(E2EStatus.NO_NEW_DATA)

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(max_delta_counter={self.max_delta_counter}, "
            f"counter_modulus={self.counter_modulus}, last_counter={self.last_counter}, "
            f"lost={self.lost})"
        )


class StepStampedReceiver:
    """Receiver-side sequence check for a data element whose alive counter is its sender's
    control step (mod 16), which the receiver has resolved to the full step (it knows its
    own step, and a frame's is within half the counter's cycle of it).

    :class:`E2EReceiver` reads the counter's delta as a count of transmissions: right for a
    message sent every step, wrong for one sent every N steps or on events, whose delta is
    N mod 16. A REFRESH every 16 steps then always looked REPEATED and was dropped, one
    every 15 steps a WRONG_SEQUENCE. On the full steps instead: the step of the last
    accepted frame again is REPEATED; a later one is OK if at most ``max_gap_steps`` after
    it (three periods: up to two frames lost in a row, as ``E2EReceiver(3, 16)`` allows),
    else WRONG_SEQUENCE; an earlier one is WRONG_SEQUENCE and leaves the state as it is
    (the receiver's own filing then finds it late). For a message sent every step, with
    gaps shorter than 16 steps, the verdicts are those of ``E2EReceiver(3, 16)``.
    """

    def __init__(self, max_gap_steps: int = 3) -> None:
        if max_gap_steps < 1:
            raise ValueError("max_gap_steps must be at least 1")
        self.max_gap_steps = max_gap_steps
        #: the step of the last accepted frame, None before the first
        self.last_step: int | None = None
        self._counts = [0] * len(_STATUS_ORDER)

    @property
    def stats(self) -> Counter[E2EStatus]:
        """How many times each status was returned."""
        return Counter({status: n for status, n in zip(_STATUS_ORDER, self._counts, strict=True)
                        if n})

    def check(self, step: int) -> E2EStatus:
        """Classify one frame with a good CRC from the full step its counter stands for."""
        last = self.last_step
        counts = self._counts
        if last is None:
            self.last_step = step
            counts[_AT_OK] += 1
            return _OK
        gap = step - last
        if gap == 0:
            counts[_AT_REPEATED] += 1
            return _REPEATED
        if gap < 0:
            counts[_AT_WRONG_SEQUENCE] += 1
            return _WRONG_SEQUENCE
        self.last_step = step
        if gap <= self.max_gap_steps:
            counts[_AT_OK] += 1
            return _OK
        counts[_AT_WRONG_SEQUENCE] += 1
        return _WRONG_SEQUENCE

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(max_gap_steps={self.max_gap_steps}, "
                f"last_step={self.last_step})")
