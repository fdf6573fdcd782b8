"""Quantizers of the paper (section 2.2) with finite codebooks.

Pure math: no I/O, no python-can. Every quantizer maps a real input to a
*level index* (a signed integer that fits in ``bits`` bits, two's
complement, sign included) and back. The index is what crosses the bus; the
receiver decodes it with the same zoom variable ``k``. By construction
``quantize(u, k) == decode(encode(u, k), k)`` holds exactly, because
``quantize`` *is* that composition and ``decode`` is a table lookup times k.

Conventions (our reading of the paper, see docs/paper.md):

* Interval ends that the paper leaves open are closed on the lower side:
  the logarithmic level ``u_i`` owns ``[u_i/(1+delta), u_i/(1-delta))``.
* Eq. 4 as printed is not odd-symmetric at half steps; we apply it to
  ``|u|`` and restore the sign, which equals eq. 4 for ``u >= 0``.
* The uniform part of the adaptive quantizer (eq. 6) rounds to the nearest
  point of the grid ``q_l(u_th) + j*omega``. That is eq. 6 with the offset
  ``K`` chosen so that eq. 7's bound ``omega/2`` holds; eq. 6 as printed
  (``K = 1/2`` when ``q_l(u_th) < u_th``) would allow errors up to
  ``omega/2 + |q_l(u_th) - u_th|``.
* Static quantizers (logarithmic, hysteresis, uniform) ignore ``k``.
* Inputs beyond the range saturate to the outermost level and are flagged.
* The adaptive quantizer's first uniform cell starts at u_th; when its grid
  point lies below u_th its level is u_th itself, so that every level lies
  in its own cell.
"""

from __future__ import annotations

import bisect
import inspect
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any, ClassVar

from canconsensus.errors import ParameterError

__all__ = [
    "MAX_INPUT_BITS",
    "MAX_LEVELS",
    "QUANTIZER_NAMES",
    "AdaptiveQuantizer",
    "DynamicUniformQuantizer",
    "HysteresisQuantizer",
    "LogarithmicQuantizer",
    "Quantizer",
    "UniformQuantizer",
    "derived_omega",
    "make_quantizer",
    "omega_for_bits",
    "signed_bits",
]


#: Levels a codebook may have on each side. Every node holds its codebook as a list, so
#: this bounds memory (about 32 MB); a 21-bit input codeword (MAX_INPUT_BITS) is the widest.
MAX_LEVELS = 1 << 20


def signed_bits(max_index: int) -> int:
    """Width of a two's-complement field holding every index in ``[-max_index, max_index]``."""
    return max(1, max_index.bit_length() + 1)


#: The widest input codeword a codebook of at most MAX_LEVELS levels a side needs.
MAX_INPUT_BITS = signed_bits(MAX_LEVELS - 1)


def _require(condition: bool, name: str, message: str) -> None:
    if not condition:
        raise ParameterError(f"{name}: {message}")


def _finite_positive(name: str, value: float) -> float:
    _require(
        isinstance(value, int | float) and math.isfinite(value) and value > 0,
        name,
        f"must be a finite number > 0, got {value!r}",
    )
    return float(value)


class Quantizer(ABC):
    """A quantizer with a finite signed codebook of level indices."""

    name: ClassVar[str] = ""
    #: True when the quantizer scales with the zoom variable k.
    dynamic: ClassVar[bool] = False

    def __init__(self, magnitudes: list[float]) -> None:
        # magnitudes[m] is the output magnitude of index +m (m = 0 gives 0).
        self._magnitudes = tuple(magnitudes)
        self.max_index = len(magnitudes) - 1
        self.bits = signed_bits(self.max_index)

    # -- codebook -------------------------------------------------------
    @abstractmethod
    def _magnitude_index(self, v: float) -> tuple[int, bool]:
        """Index for magnitude ``v >= 0`` (already divided by k); (index, saturated)."""

    def scale(self, k: float) -> float:
        return k if self.dynamic else 1.0

    def encode_flagged(self, u: float, k: float = 1.0) -> tuple[int, bool]:
        """Level index of ``u`` and whether ``u`` lay beyond the range (saturated)."""
        if not math.isfinite(u):
            raise ParameterError(f"{self.name}: input must be finite, got {u!r}")
        s = self.scale(k)
        m, saturated = self._magnitude_index(abs(u) / s)
        return (-m if u < 0 else m), saturated

    def encode(self, u: float, k: float = 1.0) -> int:
        return self.encode_flagged(u, k)[0]

    def decode(self, index: int, k: float = 1.0) -> float:
        m = -index if index < 0 else index
        if m > self.max_index:
            raise ParameterError(
                f"{self.name}: index {index} outside the codebook (|index| <= {self.max_index})"
            )
        value = self.scale(k) * self._magnitudes[m]
        return -value if index < 0 else value

    def quantize(self, u: float, k: float = 1.0) -> float:
        return self.decode(self.encode(u, k), k)

    def range(self, k: float = 1.0) -> float:
        """Largest input magnitude that does not saturate."""
        return self.scale(k) * self._range

    _range: float = math.inf

    def levels(self, k: float = 1.0) -> list[float]:
        """Every non-negative output level (index 0 .. max_index)."""
        s = self.scale(k)
        return [s * m for m in self._magnitudes]

    def reset(self) -> None:  # noqa: B027 - a no-op hook by design, not abstract
        """Forget any internal state (only the hysteresis quantizer has one)."""


@dataclass(frozen=True)
class _LogTable:
    """Levels ``u_i = rho**(1-i) * d`` and the lower ends of their cells."""

    d: float
    delta: float
    levels: tuple[float, ...]  # levels[0] = 0, levels[i] = u_i
    lowers: tuple[float, ...]  # lowers[i] = u_i/(1+delta), i >= 1 (lowers[0] = 0)

    @classmethod
    def build(cls, d: float, delta: float, upto: float) -> _LogTable:
        rho = (1.0 - delta) / (1.0 + delta)
        levels = [0.0]
        lowers = [0.0]
        i = 1
        while True:
            level = d * rho ** (1 - i)
            levels.append(level)
            lowers.append(level / (1.0 + delta))
            if level / (1.0 - delta) > upto:
                break
            i += 1
            if i > 100_000:  # pragma: no cover - guarded by validation
                raise ParameterError("logarithmic: too many levels; check d, delta and range")
        return cls(d, delta, tuple(levels), tuple(lowers))

    def index(self, v: float) -> int:
        # The largest i with lowers[i] <= v: a search over the same table the
        # decoder reads, so thresholds and levels can never disagree.
        return bisect.bisect_right(self.lowers, v) - 1

    def upper(self, i: int) -> float:
        return self.levels[i] / (1.0 - self.delta)


def _validate_log(d: float, delta: float | None, rho: float | None) -> tuple[float, float]:
    d = _finite_positive("d", d)
    if rho is not None and delta is not None:
        raise ParameterError("delta/rho: give one of them, not both")
    if rho is not None:
        _require(
            isinstance(rho, int | float) and 0.0 < rho < 1.0,
            "rho",
            f"must lie in (0, 1), got {rho!r}",
        )
        delta = (1.0 - rho) / (1.0 + rho)
    if delta is None:
        raise ParameterError("delta: missing (or give rho)")
    _require(
        isinstance(delta, int | float) and 0.0 < delta < 1.0,
        "delta",
        f"must lie in (0, 1), got {delta!r}",
    )
    return d, float(delta)


class LogarithmicQuantizer(Quantizer):
    """Eq. 1: ``q_l(u) = u_i`` on ``[u_i/(1+delta), u_i/(1-delta))``, 0 below ``d/(1+delta)``."""

    name: ClassVar[str] = "logarithmic"

    def __init__(
        self, d: float, delta: float | None = None, M: float = 1600.0, rho: float | None = None
    ) -> None:
        self.d, self.delta = _validate_log(d, delta, rho)
        self.rho = (1.0 - self.delta) / (1.0 + self.delta)
        self.M = _finite_positive("M", M)
        self._table = _LogTable.build(self.d, self.delta, self.M)
        self._range = self.M
        super().__init__(list(self._table.levels))

    def _magnitude_index(self, v: float) -> tuple[int, bool]:
        if v > self._range:
            return self.max_index, True
        return self._table.index(v), False

    def error_bound(self, u: float, k: float = 1.0) -> float:
        """Eq. 2: ``delta*|u| + (1-delta)*d``."""
        return self.delta * abs(u) + (1.0 - self.delta) * self.d


class HysteresisQuantizer(Quantizer):
    """Eq. 3: two interleaved logarithmic quantizers chosen by the direction of |u|.

    Stateful: the output depends on whether ``|u|`` rose or fell since the
    previous call, and holds the previous output when it did not change.
    Codebook: index ``2i-1`` is ``u_i``, index ``2i`` is ``u_i*(1+delta)``.
    """

    name: ClassVar[str] = "hysteresis"

    def __init__(
        self, d: float, delta: float | None = None, M: float = 1600.0, rho: float | None = None
    ) -> None:
        self.d, self.delta = _validate_log(d, delta, rho)
        self.rho = (1.0 - self.delta) / (1.0 + self.delta)
        self.M = _finite_positive("M", M)
        table = _LogTable.build(self.d, self.delta, self.M)
        mags = [0.0]
        for level in table.levels[1:]:
            mags.extend((level, level * (1.0 + self.delta)))
        super().__init__(mags)
        n = len(table.levels) - 1
        self._range = self.M
        # Rising |u|: 0 up to d; u_i on (u_i, u_i/(1-delta)]; u_i(1+delta) up to u_{i+1}.
        self._rise_uppers = [self.d]
        for i in range(1, n + 1):
            u_i = table.levels[i]
            self._rise_uppers.extend(
                (u_i / (1.0 - self.delta), u_i * (1 + self.delta) / (1 - self.delta))
            )
        # Falling |u|: 0 below d/(1+delta); u_i on [u_i/(1+delta), u_i);
        # u_i(1+delta) on [u_i, u_i/(1-delta)).
        self._fall_lowers = [0.0]
        for i in range(1, n + 1):
            u_i = table.levels[i]
            self._fall_lowers.extend((u_i / (1.0 + self.delta), u_i))
        self.reset()

    def reset(self) -> None:
        self._previous_magnitude: float | None = None
        self._previous_index = 0

    def rising_index(self, v: float) -> int:
        """Index on the rising branch for magnitude ``v`` (stateless)."""
        return min(bisect.bisect_left(self._rise_uppers, v), self.max_index)

    def falling_index(self, v: float) -> int:
        """Index on the falling branch for magnitude ``v`` (stateless)."""
        return bisect.bisect_right(self._fall_lowers, v) - 1

    def _magnitude_index(self, v: float) -> tuple[int, bool]:
        saturated = v > self._range
        prev = self._previous_magnitude
        if saturated:
            m = self.max_index
        elif prev is None or v > prev:
            m = self.rising_index(v)
        elif v < prev:
            m = self.falling_index(v)
        else:
            m = self._previous_index
        self._previous_magnitude = v
        self._previous_index = m
        return m, saturated

    def error_bound(self, u: float, k: float = 1.0) -> float:
        """The sector bound of eq. 2, which both branches satisfy."""
        return self.delta * abs(u) + (1.0 - self.delta) * self.d


class UniformQuantizer(Quantizer):
    """Eq. 4 applied to |u|: ``sgn(u) * floor(|u|/omega + 1/2) * omega``, range ``M``."""

    name: ClassVar[str] = "uniform"

    def __init__(self, omega: float, M: float = 1600.0) -> None:
        self.omega = _finite_positive("omega", omega)
        self.M = _finite_positive("M", M)
        _require(self.omega / 2 <= self.M, "M", f"must be at least omega/2 = {self.omega / 2}")
        n = math.floor(self.M / self.omega + 0.5)
        _require(n <= MAX_LEVELS, "omega", "gives more than 2**20 levels over the range M")
        super().__init__([j * self.omega for j in range(n + 1)])
        self._range = self.M

    def _magnitude_index(self, v: float) -> tuple[int, bool]:
        if v > self._range:
            return self.max_index, True
        return min(math.floor(v / self.omega + 0.5), self.max_index), False

    def error_bound(self, u: float, k: float = 1.0) -> float:
        """Eq. 5: ``omega/2`` (times k when dynamic)."""
        return self.scale(k) * self.omega / 2


class DynamicUniformQuantizer(UniformQuantizer):
    """Ref. [25]: ``k * q_u(u/k)``, range ``k*M``."""

    name: ClassVar[str] = "dynamic-uniform"
    dynamic: ClassVar[bool] = True


def derived_omega(d: float, delta: float, u_th: float) -> float:
    """The paper's definition ``omega/2 = |q_l(u_th) - u_th|`` (about 1.73 for u_th = 14)."""
    q = LogarithmicQuantizer(d, delta, M=max(u_th, d) * 2).quantize(u_th)
    return 2.0 * abs(q - u_th)


class AdaptiveQuantizer(Quantizer):
    """Eq. 6: ``k*q_chi(u/k)``, logarithmic below ``k*u_th``, uniform step ``k*omega``
    up to ``k*M``.

    Codebook (magnitudes): index 0 is 0, indices 1..L the logarithmic levels
    that inputs below u_th can reach, then the uniform grid
    ``q_l(u_th) + j*omega`` for ``j = j0 .. j_max``.
    """

    name: ClassVar[str] = "adaptive"
    dynamic: ClassVar[bool] = True

    def __init__(
        self,
        d: float,
        delta: float | None = None,
        u_th: float = 14.0,
        omega: float | str = 0.84,
        M: float = 1600.0,
        rho: float | None = None,
    ) -> None:
        self.d, self.delta = _validate_log(d, delta, rho)
        self.rho = (1.0 - self.delta) / (1.0 + self.delta)
        self.u_th = _finite_positive("u_th", u_th)
        self.M = _finite_positive("M", M)
        _require(self.u_th <= self.M, "u_th", f"must not exceed M ({self.u_th} > {self.M})")
        _require(
            self.u_th > self.d / (1 + self.delta),
            "u_th",
            "must lie above the dead zone d/(1+delta)",
        )
        if omega == "derived":
            omega = derived_omega(self.d, self.delta, self.u_th)
        if isinstance(omega, str):
            raise ParameterError(f"omega: must be a number > 0 or 'derived', got {omega!r}")
        self.omega = _finite_positive("omega", omega)
        self._table = _LogTable.build(self.d, self.delta, self.u_th)
        self.q_th = self._table.levels[self._table.index(self.u_th)]
        # Logarithmic indices reachable for v < u_th.
        n_log = self._table.index(math.nextafter(self.u_th, 0.0))
        self._n_log = n_log
        self._j0 = self._grid_index(self.u_th)
        self._j_max = self._grid_index(self.M)
        _require(
            self._j_max - self._j0 <= MAX_LEVELS, "omega", "gives more than 2**20 levels up to M"
        )
        mags = list(self._table.levels[: n_log + 1])
        mags.extend(self.q_th + j * self.omega for j in range(self._j0, self._j_max + 1))
        # If the first uniform cell starts at u_th, past its grid point, its level is
        # u_th itself, so every level lies in its own cell (encode(decode(i)) == i)
        # and the error there stays below omega/2.
        mags[n_log + 1] = max(mags[n_log + 1], self.u_th)
        super().__init__(mags)
        self._range = self.M

    def _grid_index(self, v: float) -> int:
        # Nearest grid point, never below the threshold level (keeps monotonicity).
        return max(0, math.floor((v - self.q_th) / self.omega + 0.5))

    def _magnitude_index(self, v: float) -> tuple[int, bool]:
        if v > self._range:
            return self.max_index, True
        if v < self.u_th:
            return self._table.index(v), False
        return self._n_log + 1 + (self._grid_index(v) - self._j0), False

    def error_bound(self, u: float, k: float = 1.0) -> float:
        """Eq. 7, ``k*(delta*|u|/k + (1-delta)*d)`` below ``k*u_th``, else ``k*omega/2``.

        In the uniform part the bound is ``k*max(omega/2, q_l(u_th) - u_th)``:
        the two agree whenever ``q_l(u_th) - u_th <= omega/2`` (the paper's
        parameters and the derived omega both satisfy it).
        """
        if abs(u) / k < self.u_th:  # the very test the quantizer makes
            return k * (self.delta * abs(u) / k + (1.0 - self.delta) * self.d)
        return k * max(self.omega / 2, self.q_th - self.u_th)


QUANTIZER_NAMES = ("logarithmic", "hysteresis", "uniform", "dynamic-uniform", "adaptive")

_FACTORY: dict[str, type[Quantizer]] = {
    "logarithmic": LogarithmicQuantizer,
    "hysteresis": HysteresisQuantizer,
    "uniform": UniformQuantizer,
    "dynamic-uniform": DynamicUniformQuantizer,
    "adaptive": AdaptiveQuantizer,
}

_PARAMETERS: dict[str, tuple[str, ...]] = {
    "logarithmic": ("d", "delta", "rho", "M"),
    "hysteresis": ("d", "delta", "rho", "M"),
    "uniform": ("omega", "M"),
    "dynamic-uniform": ("omega", "M"),
    "adaptive": ("d", "delta", "rho", "u_th", "omega", "M"),
}


def omega_for_bits(name: str, bits: int, **params: Any) -> float:
    """The finest uniform step omega whose codebook fits a ``bits``-bit input codeword.

    For the quantizers with a uniform part (uniform, dynamic-uniform,
    adaptive), the CMD codeword's width (:attr:`Quantizer.bits`) falls as
    omega grows; this bisects omega (on a log scale) for the smallest one
    that fits, then rounds it up to three significant digits (a step that
    reads well in a table and still fits). ``params`` are the other
    parameters, as for :func:`make_quantizer` (omega among them is ignored).
    """
    if name not in ("uniform", "dynamic-uniform", "adaptive"):
        raise ParameterError(
            f"input_bits: the {name} quantizer has no uniform step omega to set its codeword "
            "width; use uniform, dynamic-uniform or adaptive"
        )
    if bits > MAX_INPUT_BITS:
        raise ParameterError(
            f"input_bits: at most {MAX_INPUT_BITS} bits (codebooks of up to 2**20 levels "
            f"a side), got {bits}"
        )
    others = {key: value for key, value in params.items() if key != "omega"}

    def width(omega: float) -> int:
        try:
            return make_quantizer(name, omega=omega, **others).bits
        except ParameterError:  # more levels than MAX_LEVELS: wider than any codeword asked
            return MAX_INPUT_BITS + 1

    m_range = others.get("M")
    if m_range is None:  # the class's own default range, not a copy of it
        m_range = inspect.signature(_FACTORY[name]).parameters["M"].default
    m_range = float(m_range)
    coarsest = 2.0 * m_range  # one level up to M: the narrowest codebook this kind has
    narrowest = width(coarsest)
    if narrowest > bits:
        raise ParameterError(
            f"input_bits: {bits} bits cannot hold the {name} codebook; it needs at least "
            f"{narrowest} (its levels below the uniform part alone)"
        )
    # Bracket the answer on a log scale: 2**(bits + 1) steps over M are more levels than
    # the bits hold (widened until they are, e.g. for a logarithmic part reaching near M).
    lo, hi = math.log(m_range / 2.0 ** (bits + 1)), math.log(coarsest)
    while width(math.exp(lo)) <= bits:
        lo -= math.log(4.0)
    for _ in range(40):  # to a relative 1e-6 or better: far below the 3-digit rounding
        mid = 0.5 * (lo + hi)
        if width(math.exp(mid)) <= bits:
            hi = mid
        else:
            lo = mid
    omega = math.exp(hi)
    digits = 2 - math.floor(math.log10(omega))
    rounded = math.ceil(omega * 10.0**digits) / 10.0**digits
    return rounded if width(rounded) <= bits else omega


def make_quantizer(name: str, **params: Any) -> Quantizer:
    """Build a quantizer by name, taking the parameters it uses from ``params``.

    Parameters a quantizer does not use are ignored, so one parameter set
    (the scenario's) serves every kind; an unknown name raises.
    """
    try:
        cls = _FACTORY[name]
    except KeyError:
        raise ParameterError(
            f"quantizer: unknown name {name!r}; choose one of {', '.join(QUANTIZER_NAMES)}"
        ) from None
    used = {key: params[key] for key in _PARAMETERS[name] if params.get(key) is not None}
    if name in ("uniform", "dynamic-uniform") and used.get("omega") == "derived":
        # The definition needs the logarithmic part the scenario describes (d, delta or
        # rho, u_th), which these quantizers do not use themselves.
        missing = [key for key in ("d", "u_th") if params.get(key) is None]
        if missing:
            raise ParameterError(f"omega: 'derived' needs {' and '.join(missing)} "
                                 "(the definition is omega/2 = |q_l(u_th) - u_th|)")
        d, delta = _validate_log(params["d"], params.get("delta"), params.get("rho"))
        used["omega"] = derived_omega(d, delta, _finite_positive("u_th", params["u_th"]))
    return cls(**used)
