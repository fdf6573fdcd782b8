"""AUTOSAR SecOC style authenticated frames: AES-128-CMAC, truncated freshness, replay window.

The pure building blocks; which frames are secured, their Data IDs and where the keys
come from (:mod:`canconsensus.network.keys`) is the integration's business.

Secured frame
-------------
As AUTOSAR's Secured I-PDU (and ``cantools.autosar.apply_authenticator``)::

    payload (n bytes) | freshness, low F bits | MAC, high M bits | zero bits to a byte

``F = SecocConfig.freshness_bits`` (default 8) and ``M = SecocConfig.mac_bits``
(default 24) are packed MSB first right after the payload; the trailer takes
``ceil((F + M) / 8)`` bytes (4 by default) and pads with zero bits, which a receiver
checks like cantools' ``verify_authenticator`` does (non-zero padding is BAD_MAC).

Data to authenticate
--------------------
Exactly AUTOSAR SecOC's ``DataID | AuthenticPDU | CompleteFreshnessValue``, as
``cantools.autosar.secoc.compute_authenticator`` builds it
(``bitstruct.pack("u16 r{8n} u{L}", data_id, payload, freshness)``)::

    data ID, 16 bit big-endian | payload bytes | full freshness value, L bits big-endian

with ``L = SecocConfig.freshness_length`` (default 64, so 8 bytes); for an ``L`` that is
not a multiple of 8 the bit string is padded with zero bits to a whole byte, as bitstruct
does. The MAC is AES-128-CMAC (RFC 4493, from ``cryptography``) of these bytes, truncated
to its ``M`` most significant bits, as SecOC truncates.

Freshness value
---------------
Every node knows the SYNC step counter, a global time base. A sender's full freshness
value for a frame is::

    full = (step << counter_bits) | counter

where ``counter`` (``counter_bits`` bits, default 4) numbers the frames that sender has
sent in that step, 0, 1, 2, ... (all of the sender's Data IDs share it). Full values of
one sender thus strictly increase, frame after frame; only their low ``F`` bits travel.

A receiver at step ``s`` expects ``E = s << counter_bits``, the value of a sender's first
frame in step ``s``. It rebuilds the full value from the ``F`` received bits as the one
candidate nearest to ``E``, a tie going to the one behind: the value congruent to the
received bits modulo ``2**F`` in ``[E - 2**(F-1), E + 2**(F-1))`` (never below 0). The
acceptance window is the steps ``s - window_steps .. s + future_steps``::

    lo = (s - window_steps) << counter_bits
    hi = ((s + future_steps + 1) << counter_bits) - 1

and :class:`SecocConfig` checks that it lies inside the reconstruction range, so every
frame of the window is rebuilt exactly. Of a frame whose MAC matches, a value below
``lo`` is STALE, above ``hi`` FUTURE, and one already accepted from that sender REPLAYED
(a bit mask per sender covers the whole window, so frames the bus delivers out of order
are still accepted once each). An authentic frame from outside the reconstruction range
(e.g. one replayed 9 steps later with 8-bit freshness and 4 counter bits) is rebuilt to
a wrong full value and, being indistinguishable from a forgery, reports BAD_MAC.

The MAC is checked first: a result other than ACCEPTED and BAD_MAC says the frame is
authentic but not fresh (delayed or replayed). MACs are compared as integers, not in
constant time: timing side channels are outside what this co-simulation models.
"""

from __future__ import annotations

import enum
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from cryptography.hazmat.primitives.ciphers import algorithms
from cryptography.hazmat.primitives.cmac import CMAC

from canconsensus.errors import ParameterError

__all__ = [
    "CMAC_BITS",
    "KEY_BYTES",
    "FreshnessManager",
    "FreshnessVerifier",
    "MacKey",
    "SecocConfig",
    "SecocReceiver",
    "SecocSender",
    "SecocStatus",
    "cmac_aes128",
    "data_to_authenticate",
    "truncate_mac",
]

#: Bits of a full AES-CMAC tag.
CMAC_BITS = 128
#: Bytes of an AES-128 key.
KEY_BYTES = 16

# cantools.autosar.secoc (compute_authenticator, apply_authenticator,
# verify_authenticator) is not used at run time, though it builds the same bytes: it
# takes a cantools Message carrying AUTOSAR SecOC properties (which only ARXML
# databases have, not our DBC), a fixed payload length per message, and the *full*
# freshness value; it has no freshness manager (no reconstruction from the truncated
# value, no window, no replay check), verify returns a bool, and each call bit-packs
# with bitstruct and calls the authenticator through a callback. tests/test_secoc.py
# runs it as the reference for the data to authenticate and the secured frame layout.


class SecocStatus(enum.Enum):
    """The verdict on one received secured frame."""

    #: MAC good, freshness inside the window and not seen before from this sender.
    ACCEPTED = "accepted"
    #: MAC does not match (forged, corrupted, or rebuilt to a wrong freshness value).
    BAD_MAC = "bad_mac"
    #: MAC good, but from more than ``window_steps`` steps before the receiver's step.
    STALE = "stale"
    #: MAC good, but from more than ``future_steps`` steps after the receiver's step.
    FUTURE = "future"
    #: MAC good, but this sender's freshness value was accepted before.
    REPLAYED = "replayed"


# Enum attribute lookups are slow (~0.2 us each): the hot paths use these names.
_ACCEPTED = SecocStatus.ACCEPTED
_BAD_MAC = SecocStatus.BAD_MAC
_STALE = SecocStatus.STALE
_FUTURE = SecocStatus.FUTURE
_REPLAYED = SecocStatus.REPLAYED
_STATUS_ORDER = tuple(SecocStatus)
_AT_ACCEPTED, _AT_BAD_MAC, _AT_STALE, _AT_FUTURE, _AT_REPLAYED = range(len(_STATUS_ORDER))


def _check_int(key: str, value: object, low: int, high: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ParameterError(f"secoc.{key}: must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        span = f"{low}..{high}" if high is not None else f">= {low}"
        raise ParameterError(f"secoc.{key}: must be in {span}, got {value}")
    return value


@dataclass(frozen=True, slots=True)
class SecocConfig:
    """How frames are secured; the same on every node of a network.

    Attributes:
        mac_bits: bits of the CMAC sent (its most significant), 1..128.
        freshness_bits: low bits of the full freshness value sent, 0..freshness_length.
        counter_bits: bits of the per-sender frame counter within a step (at most
            ``2**counter_bits`` frames per sender and step), 0..freshness_length - 1.
        freshness_length: bits of the full freshness value (AUTOSAR
            FreshnessValueLength), 1..64; the step gets ``freshness_length - counter_bits``.
        window_steps: how many steps behind the receiver's a frame may be.
        future_steps: how many steps ahead of the receiver's a frame may be.

    The window must lie inside the reconstruction range of ``freshness_bits``:
    ``window_steps << counter_bits <= 2**(freshness_bits-1)`` and
    ``(future_steps + 1) << counter_bits <= 2**(freshness_bits-1)`` (for 0 freshness
    bits: no counter, no window, the receiver's own step only). Errors are
    :class:`ParameterError` naming the key (``secoc.mac_bits: ...``).
    """

    mac_bits: int = 24
    freshness_bits: int = 8
    counter_bits: int = 4
    freshness_length: int = 64
    window_steps: int = 2
    future_steps: int = 1

    def __post_init__(self) -> None:
        _check_int("mac_bits", self.mac_bits, 1, CMAC_BITS)
        length = _check_int("freshness_length", self.freshness_length, 1, 64)
        fresh = _check_int("freshness_bits", self.freshness_bits, 0, length)
        counter = _check_int("counter_bits", self.counter_bits, 0, length - 1)
        window = _check_int("window_steps", self.window_steps, 0)
        future = _check_int("future_steps", self.future_steps, 0)
        behind, ahead = self.reconstruction_span
        if counter > 0 and (1 << counter) > ahead:
            raise ParameterError(
                f"secoc.counter_bits: {counter} counter bits need at least {counter + 1} "
                f"freshness bits to be rebuilt, got freshness_bits = {fresh}")
        if window << counter > behind:
            raise ParameterError(
                f"secoc.window_steps: {window} steps behind do not fit {fresh} freshness "
                f"bits with {counter} counter bits (at most {behind >> counter})")
        if (future + 1) << counter > ahead:
            raise ParameterError(
                f"secoc.future_steps: {future} steps ahead do not fit {fresh} freshness "
                f"bits with {counter} counter bits (at most {(ahead >> counter) - 1})")

    @property
    def reconstruction_span(self) -> tuple[int, int]:
        """``(behind, ahead)``: a receiver expecting ``E`` rebuilds a full freshness value
        in ``[E - behind, E + ahead)``; ``behind + ahead == 2**freshness_bits``."""
        size = 1 << self.freshness_bits
        return size >> 1, size - (size >> 1)

    @property
    def trailer_bits(self) -> int:
        """Bits after the payload: truncated freshness and truncated MAC."""
        return self.freshness_bits + self.mac_bits

    @property
    def trailer_bytes(self) -> int:
        """Bytes after the payload (the trailer padded with zero bits to a byte)."""
        return (self.trailer_bits + 7) // 8

    @property
    def max_step(self) -> int:
        """The last step whose full freshness values fit ``freshness_length`` bits."""
        return (1 << (self.freshness_length - self.counter_bits)) - 1

    def max_payload(self, frame_bytes: int = 8) -> int:
        """Payload bytes left in a ``frame_bytes`` frame (8 for classic CAN, up to 64 for
        CAN FD) once the trailer is in; ParameterError if the trailer does not fit."""
        room = frame_bytes - self.trailer_bytes
        if room < 0:
            raise ParameterError(
                f"secoc.mac_bits: a {self.trailer_bits}-bit trailer ({self.freshness_bits} "
                f"freshness + {self.mac_bits} MAC bits) does not fit a {frame_bytes}-byte frame")
        return room

    def truncate_freshness(self, full: int) -> int:
        """The low ``freshness_bits`` of a full freshness value: what travels."""
        return full & ((1 << self.freshness_bits) - 1)


def data_to_authenticate(data_id: int, payload: bytes | bytearray, freshness: int,
                         freshness_length: int = 64) -> bytes:
    """``data ID (16 bit BE) | payload | full freshness (freshness_length bits BE)``, zero
    bits padding the whole to a byte: the bytes cantools' ``compute_authenticator`` hands
    to its authenticator function."""
    if not 0 <= data_id <= 0xFFFF:
        raise ValueError(f"data_id must be a 16-bit value, got {data_id}")
    if not 0 <= freshness < 1 << freshness_length:
        raise ValueError(f"freshness must be a {freshness_length}-bit value, got {freshness}")
    if freshness_length % 8 == 0:
        return (data_id.to_bytes(2, "big") + bytes(payload)
                + freshness.to_bytes(freshness_length >> 3, "big"))
    head = data_id.to_bytes(2, "big") + bytes(payload)
    bits = len(head) * 8 + freshness_length
    pad = -bits % 8
    value = ((int.from_bytes(head, "big") << freshness_length) | freshness) << pad
    return value.to_bytes((bits + pad) >> 3, "big")


def truncate_mac(tag: bytes, bits: int) -> int:
    """The ``bits`` most significant bits of a MAC tag, as an integer (SecOC truncation)."""
    if not 1 <= bits <= len(tag) * 8:
        raise ValueError(f"bits must be in 1..{len(tag) * 8}, got {bits}")
    return int.from_bytes(tag, "big") >> (len(tag) * 8 - bits)


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, bytes | bytearray) or len(key) != KEY_BYTES:
        size = len(key) if isinstance(key, bytes | bytearray) else type(key).__name__
        raise ValueError(f"an AES-128 key must be {KEY_BYTES} bytes, got {size}")
    return bytes(key)


def cmac_aes128(key: bytes, data: bytes | bytearray) -> bytes:
    """AES-128-CMAC (RFC 4493) of ``data``, the full 16-byte tag; one-shot."""
    cmac = CMAC(algorithms.AES(_check_key(key)))
    cmac.update(bytes(data))
    return cmac.finalize()


class MacKey:
    """One AES-128 key, its CMAC context prepared once; each tag starts from a copy.

    About three times faster per tag than building ``CMAC(AES(key))`` per frame. The key
    is kept only inside the ``cryptography`` context: neither repr nor pickle reveal it
    (a MacKey does not pickle; make one in each process).
    """

    __slots__ = ("_cmac",)

    def __init__(self, key: bytes):
        self._cmac = CMAC(algorithms.AES(_check_key(key)))

    def tag(self, data: bytes) -> bytes:
        """The full 16-byte AES-CMAC tag of ``data``."""
        cmac = self._cmac.copy()
        cmac.update(data)
        return cmac.finalize()

    def truncated(self, data: bytes, bits: int) -> int:
        """The ``bits`` most significant bits of the tag of ``data``, as an integer."""
        cmac = self._cmac.copy()
        cmac.update(data)
        return int.from_bytes(cmac.finalize(), "big") >> (CMAC_BITS - bits)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(AES-128-CMAC, key hidden)"

    def __reduce__(self) -> str | tuple[object, ...]:
        raise TypeError(f"a {type(self).__name__} does not pickle: make one in each process")


class FreshnessManager:
    """Sender side: the full freshness value of each frame a node sends.

    ``next_freshness(step)`` returns ``(step << counter_bits) | counter`` where counter is
    0 for the node's first frame in ``step`` and counts up by one per frame. Steps may
    skip (a silent node) but not go back (ValueError); more than ``2**counter_bits``
    frames in one step, or a step past :attr:`SecocConfig.max_step`, is a
    ParameterError naming the key to widen.
    """

    __slots__ = ("_counter", "_counter_bits", "_counter_max", "_max_step", "_step", "node")

    def __init__(self, config: SecocConfig, node: str = "sender"):
        self.node = node
        self._counter_bits = config.counter_bits
        self._counter_max = (1 << config.counter_bits) - 1
        self._max_step = config.max_step
        self._step = -1
        self._counter = 0

    @property
    def step(self) -> int | None:
        """The step of the last value handed out (None before the first)."""
        return None if self._step < 0 else self._step

    @property
    def last(self) -> int | None:
        """The full value handed out last (None before the first)."""
        return None if self._step < 0 else (self._step << self._counter_bits) | self._counter

    def next_freshness(self, step: int) -> int:
        """The full freshness value of the node's next frame in ``step``."""
        if step == self._step and step >= 0:
            counter = self._counter + 1
            if counter > self._counter_max:
                raise ParameterError(
                    f"secoc.counter_bits: {self._counter_bits} counter bits count "
                    f"{self._counter_max + 1} frames per step, {self.node} sent more in "
                    f"step {step}")
            self._counter = counter
            return (step << self._counter_bits) | counter
        if step < self._step:
            raise ValueError(f"{self.node}: step {step} comes after step {self._step}")
        if step > self._max_step:
            raise ParameterError(
                f"secoc.freshness_length: step {step} does not fit the freshness value "
                f"(the last step is {self._max_step})")
        if step < 0:
            raise ValueError(f"{self.node}: step must be >= 0, got {step}")
        self._step = step
        self._counter = 0
        return step << self._counter_bits

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(node={self.node!r}, step={self.step}, "
                f"counter={self._counter if self._step >= 0 else None})")


class _ReplayWindow:
    """One sender's accepted freshness values: the highest, and below it a bit mask
    (bit k: ``latest - k`` was accepted) as wide as the acceptance window."""

    __slots__ = ("latest", "mask")

    def __init__(self) -> None:
        self.latest = -1
        self.mask = 0


class FreshnessVerifier:
    """Receiver side: rebuilds full freshness values and holds one replay window per sender.

    Args:
        config: the network's SecOC configuration.
        senders: the names of the nodes whose frames this receiver checks.

    Per sender the state is two integers. :meth:`accept` classifies a full value and,
    if it is ACCEPTED, records it; :meth:`check` classifies without recording.
    """

    __slots__ = ("_behind", "_counter_bits", "_future", "_mask_all", "_size_mask",
                 "_width", "_window", "_windows", "config")

    def __init__(self, config: SecocConfig, senders: Iterable[str]):
        self.config = config
        self._counter_bits = config.counter_bits
        self._behind = config.reconstruction_span[0]
        self._size_mask = (1 << config.freshness_bits) - 1
        self._window = config.window_steps
        self._future = config.future_steps
        self._width = (config.window_steps + config.future_steps + 1) << config.counter_bits
        self._mask_all = (1 << self._width) - 1
        self._windows: dict[str, _ReplayWindow] = {name: _ReplayWindow() for name in senders}

    @property
    def senders(self) -> tuple[str, ...]:
        return tuple(self._windows)

    def reconstruct(self, truncated: int, step: int) -> int:
        """The full freshness value whose low bits are ``truncated`` nearest to the first
        value of ``step`` (ties behind), never negative."""
        base = (step << self._counter_bits) - self._behind
        base = max(base, 0)
        return base + ((truncated - base) & self._size_mask)

    def latest(self, sender: str) -> int | None:
        """The highest full value accepted from ``sender`` (None: none yet)."""
        value = self._state(sender).latest
        return None if value < 0 else value

    def _state(self, sender: str) -> _ReplayWindow:
        try:
            return self._windows[sender]
        except KeyError:
            raise ValueError(f"secoc: {sender!r} is not a sender this receiver checks "
                             f"({', '.join(self._windows) or 'none'})") from None

    def _classify(self, state: _ReplayWindow, full: int, step: int,
                  record: bool) -> SecocStatus:
        cb = self._counter_bits
        if full < (step - self._window) << cb:
            return _STALE
        if full >= (step + self._future + 1) << cb:
            return _FUTURE
        behind = state.latest - full
        if behind < 0:
            if record:
                shift = -behind
                state.mask = ((state.mask << shift) | 1) & self._mask_all \
                    if shift < self._width else 1
                state.latest = full
            return _ACCEPTED
        if behind >= self._width:  # only if the receiver's step went back
            return _STALE
        bit = 1 << behind
        if state.mask & bit:
            return _REPLAYED
        if record:
            state.mask |= bit
        return _ACCEPTED

    def check(self, sender: str, full: int, step: int) -> SecocStatus:
        """ACCEPTED, STALE, FUTURE or REPLAYED for ``full`` from ``sender`` at the
        receiver's ``step``; records nothing."""
        return self._classify(self._state(sender), full, step, record=False)

    def accept(self, sender: str, full: int, step: int) -> SecocStatus:
        """As :meth:`check`, and an ACCEPTED value is recorded (a second time: REPLAYED)."""
        return self._classify(self._state(sender), full, step, record=True)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(senders={list(self._windows)!r})"


def _as_mac_key(key: bytes | MacKey) -> MacKey:
    return key if isinstance(key, MacKey) else MacKey(key)


class SecocSender:
    """One sending node: its key and its :class:`FreshnessManager`.

    ``secure(data_id, payload, step)`` gives the secured frame bytes;
    ``authenticate`` the truncated freshness and MAC as integers, for a DBC that carries
    them as signals. One instance per node: every frame it sends, whatever the Data ID,
    takes the next freshness value.
    """

    __slots__ = ("_fresh_bytes", "_fresh_len", "_fresh_mask", "_mac_bits", "_pad",
                 "_trailer_bytes", "config", "freshness", "key", "node")

    def __init__(self, config: SecocConfig, key: bytes | MacKey, node: str = "sender"):
        self.config = config
        self.node = node
        self.key = _as_mac_key(key)
        self.freshness = FreshnessManager(config, node)
        self._fresh_len = config.freshness_length
        self._fresh_bytes = 0 if config.freshness_length % 8 else config.freshness_length >> 3
        self._fresh_mask = (1 << config.freshness_bits) - 1
        self._mac_bits = config.mac_bits
        self._trailer_bytes = config.trailer_bytes
        self._pad = config.trailer_bytes * 8 - config.trailer_bits

    def authenticate(self, data_id: int, payload: bytes | bytearray,
                     step: int) -> tuple[int, int]:
        """``(truncated freshness, truncated MAC)`` of the node's next frame in ``step``."""
        full = self.freshness.next_freshness(step)
        if self._fresh_bytes and 0 <= data_id <= 0xFFFF:  # data_to_authenticate, inlined
            data = data_id.to_bytes(2, "big") + payload + full.to_bytes(self._fresh_bytes, "big")
        else:
            data = data_to_authenticate(data_id, payload, full, self._fresh_len)
        return full & self._fresh_mask, self.key.truncated(data, self._mac_bits)

    def secure(self, data_id: int, payload: bytes | bytearray, step: int) -> bytes:
        """``payload | truncated freshness | truncated MAC | zero padding``."""
        fresh, mac = self.authenticate(data_id, payload, step)
        trailer = ((fresh << self._mac_bits) | mac) << self._pad
        return bytes(payload) + trailer.to_bytes(self._trailer_bytes, "big")

    def __repr__(self) -> str:
        return f"{type(self).__name__}(node={self.node!r}, {self.config!r})"


class SecocReceiver:
    """One receiving node: the keys of the senders it checks and a :class:`FreshnessVerifier`.

    Args:
        config: the network's SecOC configuration.
        keys: each sender's name to its key (16 bytes) or :class:`MacKey`.

    ``verify`` takes the fields of a frame (payload, truncated freshness, truncated MAC)
    and the receiver's current step; ``verify_frame`` splits a secured frame first.
    The MAC is checked before freshness (see the module docstring).
    """

    __slots__ = ("_counts", "_fresh_bytes", "_fresh_len", "_mac_bits", "_mac_shift", "_pad",
                 "_peers", "_trailer_bytes", "config", "freshness")

    def __init__(self, config: SecocConfig, keys: Mapping[str, bytes | MacKey]):
        self.config = config
        self.freshness = FreshnessVerifier(config, keys)
        windows = self.freshness._windows
        self._peers = {name: (_as_mac_key(key), windows[name]) for name, key in keys.items()}
        self._fresh_len = config.freshness_length
        # bytes of the full freshness value if whole bytes (the fast path), else 0
        self._fresh_bytes = 0 if config.freshness_length % 8 else config.freshness_length >> 3
        self._mac_bits = config.mac_bits
        self._mac_shift = CMAC_BITS - config.mac_bits
        self._trailer_bytes = config.trailer_bytes
        self._pad = config.trailer_bytes * 8 - config.trailer_bits
        self._counts = [0] * len(_STATUS_ORDER)

    @property
    def senders(self) -> tuple[str, ...]:
        return tuple(self._peers)

    @property
    def stats(self) -> Counter[SecocStatus]:
        """How many times each status was returned."""
        return Counter({status: n for status, n in zip(_STATUS_ORDER, self._counts, strict=True)
                        if n})

    def _peer(self, sender: str) -> tuple[MacKey, _ReplayWindow]:
        try:
            return self._peers[sender]
        except KeyError:
            raise ValueError(f"secoc: {sender!r} is not a sender this receiver checks "
                             f"({', '.join(self._peers) or 'none'})") from None

    def _verify(self, peer: tuple[MacKey, _ReplayWindow], data_id: int,
                payload: bytes | bytearray, freshness: int, mac: int,
                step: int) -> SecocStatus:
        # Once per received frame, so FreshnessVerifier.reconstruct, data_to_authenticate,
        # MacKey.truncated and the common case of FreshnessVerifier.accept (a new highest
        # value inside the window) are inlined; anything else goes to _classify.
        key, state = peer
        verifier = self.freshness
        cb = verifier._counter_bits
        base = max((step << cb) - verifier._behind, 0)
        full = base + ((freshness - base) & verifier._size_mask)
        fresh_bytes = self._fresh_bytes
        if fresh_bytes and 0 <= data_id <= 0xFFFF:
            data = data_id.to_bytes(2, "big") + payload + full.to_bytes(fresh_bytes, "big")
        else:
            data = data_to_authenticate(data_id, payload, full, self._fresh_len)
        cmac = key._cmac.copy()
        cmac.update(data)
        if int.from_bytes(cmac.finalize(), "big") >> self._mac_shift != mac:
            self._counts[_AT_BAD_MAC] += 1
            return _BAD_MAC
        shift = full - state.latest
        if 0 < shift < verifier._width and (step - verifier._window) << cb <= full \
                < (step + verifier._future + 1) << cb:
            state.mask = ((state.mask << shift) | 1) & verifier._mask_all
            state.latest = full
            self._counts[_AT_ACCEPTED] += 1
            return _ACCEPTED
        status = verifier._classify(state, full, step, record=True)
        self._counts[_STATUS_ORDER.index(status)] += 1
        return status

    def verify(self, sender: str, data_id: int, payload: bytes | bytearray, freshness: int,
               mac: int, step: int) -> SecocStatus:
        """The verdict on a frame from ``sender`` whose trailer held ``freshness`` (the
        truncated value) and ``mac`` (the truncated MAC), received at the receiver's
        ``step``. A sender without a key here is a ValueError."""
        return self._verify(self._peer(sender), data_id, payload, freshness, mac, step)

    def split(self, frame: bytes | bytearray) -> tuple[bytes, int, int] | None:
        """``(payload, truncated freshness, truncated MAC)`` of a secured frame, or None if
        it is shorter than the trailer or its padding bits are not zero."""
        n = len(frame) - self._trailer_bytes
        if n < 0:
            return None
        raw = int.from_bytes(frame[n:], "big")
        pad = self._pad
        if pad:
            if raw & ((1 << pad) - 1):
                return None
            raw >>= pad
        mac_bits = self._mac_bits
        return bytes(frame[:n]), raw >> mac_bits, raw & ((1 << mac_bits) - 1)

    def verify_frame(self, sender: str, data_id: int, frame: bytes | bytearray,
                     step: int) -> tuple[SecocStatus, bytes]:
        """``(verdict, payload)`` of a secured frame (as :meth:`SecocSender.secure` builds
        it); a frame too short for the trailer or with non-zero padding is BAD_MAC."""
        peer = self._peers.get(sender) or self._peer(sender)
        parts = self.split(frame)
        if parts is None:
            self._counts[_AT_BAD_MAC] += 1
            return _BAD_MAC, bytes(frame[:max(len(frame) - self._trailer_bytes, 0)])
        payload, freshness, mac = parts
        return self._verify(peer, data_id, payload, freshness, mac, step), payload

    def __repr__(self) -> str:
        return f"{type(self).__name__}(senders={list(self._peers)!r}, {self.config!r})"
