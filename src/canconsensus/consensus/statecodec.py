"""Finite-bit coding of agent states for the wire. Pure math.

Positions grow without bound as the frame rises, so a fixed-range codeword
cannot carry them. :class:`DifferentialCodec` is dynamic coding after
Carli, Bullo and Zampieri (the paper's ref. [18]): sender and receivers keep
the same estimate ``(x1h, x2h)``; each period both predict
``x1h += h x2h`` and the sender transmits the innovation ``state - prediction``
quantized uniformly with step ``k * step`` (zoomed with the input quantizer's
k) in a signed codeword; both add the decoded innovation to the prediction.
Identical arithmetic on both sides keeps the estimates equal bit for bit.

:class:`Float32Codec` is the naive baseline: plain IEEE single floats.

:func:`sensor_raw` / :func:`sensor_value` give the plant's measurement
resolution (SENSOR frames), also applied identically in the reference loop.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from canconsensus.errors import ParameterError

__all__ = [
    "DifferentialCodec",
    "DifferentialCoding",
    "Float32Codec",
    "clamp_signed",
    "float32",
    "sensor_raw",
    "sensor_value",
]

_F32 = struct.Struct("<f")

# REFRESH frames (absolute state): 28-bit position at 10 um (+-1342 m), 24-bit
# velocity at 1 um/s (+-8.4 m/s); with the E2E header they fill 8 bytes.
REFRESH_POSITION_BITS = 28
REFRESH_POSITION_RESOLUTION = 1e-5
REFRESH_VELOCITY_BITS = 24
REFRESH_VELOCITY_RESOLUTION = 1e-6


def float32(value: float) -> float:
    """Round to the nearest IEEE single, as a float32 CAN signal carries it."""
    try:
        return float(_F32.unpack(_F32.pack(value))[0])
    except OverflowError:
        return math.copysign(math.inf, value)


def clamp_signed(value: int, bits: int) -> tuple[int, bool]:
    """Clamp to the symmetric signed range of ``bits`` bits; (value, clamped)."""
    limit = (1 << (bits - 1)) - 1
    if value > limit:
        return limit, True
    if value < -limit:
        return -limit, True
    return value, False


def _round(x: float) -> int:
    # Half away from zero: odd-symmetric, unlike Python's round-half-even.
    return math.floor(x + 0.5) if x >= 0 else -math.floor(-x + 0.5)


def sensor_raw(value: float, resolution: float, bits: int) -> tuple[int, bool]:
    """Raw integer of a SENSOR signal; (raw, clamped)."""
    if not math.isfinite(value):
        return clamp_signed(1 << bits if value > 0 else -(1 << bits), bits)
    return clamp_signed(_round(value / resolution), bits)


def sensor_value(raw: int, resolution: float) -> float:
    """Physical value of a SENSOR raw integer (what the DBC's scale means)."""
    return raw * resolution


@dataclass(frozen=True)
class DifferentialCoding:
    """Parameters of the differential codec (from the scenario)."""

    position_bits: int
    velocity_bits: int
    position_step: float
    velocity_step: float

    def __post_init__(self) -> None:
        for name in ("position_bits", "velocity_bits"):
            bits = getattr(self, name)
            if not isinstance(bits, int) or not 2 <= bits <= 32:
                raise ParameterError(f"{name}: must be an integer in 2..32, got {bits!r}")
        for name in ("position_step", "velocity_step"):
            step = getattr(self, name)
            if not (isinstance(step, int | float) and math.isfinite(step) and step > 0):
                raise ParameterError(f"{name}: must be a finite number > 0, got {step!r}")


@dataclass
class DifferentialCodec:
    """One side (sender or receiver) of one agent's differential state link."""

    coding: DifferentialCoding
    period: float
    x1: float = 0.0
    x2: float = 0.0
    primed: bool = field(default=False)

    def prediction(self) -> tuple[float, float]:
        return self.x1 + self.period * self.x2, self.x2

    def encode(self, x1: float, x2: float, k: float) -> tuple[int, int, bool]:
        """Codewords of the innovation; (position, velocity, saturated). No state change."""
        p1, p2 = self.prediction()
        c = self.coding
        cp, sp = clamp_signed(_round((x1 - p1) / (k * c.position_step)), c.position_bits)
        cv, sv = clamp_signed(_round((x2 - p2) / (k * c.velocity_step)), c.velocity_bits)
        return cp, cv, sp or sv

    def reset(self, x1: float, x2: float) -> None:
        """Set the estimate to an absolute state (a REFRESH frame)."""
        self.x1, self.x2 = x1, x2
        self.primed = True

    def apply(self, cp: int, cv: int, k: float) -> tuple[float, float]:
        """Add a decoded innovation to the prediction; returns the new estimate."""
        p1, p2 = self.prediction()
        c = self.coding
        self.x1 = p1 + cp * (k * c.position_step)
        self.x2 = p2 + cv * (k * c.velocity_step)
        self.primed = True
        return self.x1, self.x2


@dataclass
class Float32Codec:
    """The baseline: states as plain 32-bit floats (no memory, no zoom)."""

    x1: float = 0.0
    x2: float = 0.0
    primed: bool = field(default=False)

    def encode(self, x1: float, x2: float, k: float = 1.0) -> tuple[float, float, bool]:
        f1, f2 = float32(x1), float32(x2)
        return f1, f2, math.isinf(f1) or math.isinf(f2)

    def apply(self, c1: float, c2: float, k: float = 1.0) -> tuple[float, float]:
        self.x1, self.x2 = c1, c2
        self.primed = True
        return self.x1, self.x2
