"""Tests for canconsensus.consensus.quantizers: the paper's quantizers (2.2), their codebooks."""

from __future__ import annotations

import math
from fractions import Fraction

import pytest
from hypothesis import assume, example, given, settings
from hypothesis import strategies as st

from canconsensus.consensus.quantizers import (
    QUANTIZER_NAMES,
    AdaptiveQuantizer,
    DynamicUniformQuantizer,
    HysteresisQuantizer,
    LogarithmicQuantizer,
    Quantizer,
    UniformQuantizer,
    derived_omega,
    make_quantizer,
    signed_bits,
)
from canconsensus.errors import ParameterError

# The paper's parameters (section 5).
D = 0.02
DELTA = 0.2
RHO = (1 - DELTA) / (1 + DELTA)
U_TH = 14.0
OMEGA = 0.84
M = 1600.0
PAPER = {"d": D, "delta": DELTA, "u_th": U_TH, "omega": OMEGA, "M": M}

PROPS = settings(max_examples=200, deadline=None)
FEW = settings(max_examples=60, deadline=None)

ks = st.floats(min_value=1e-3, max_value=10.0, allow_nan=False, allow_infinity=False)
# Magnitudes within the range at k = 1 (scaled by k for the dynamic quantizers).
magnitudes = st.floats(min_value=0.0, max_value=M, allow_nan=False, allow_infinity=False)
signs = st.sampled_from([-1.0, 1.0])


def tol(u: float) -> float:
    """Round-off allowance for a bound at input magnitude |u|."""
    return 1e-9 * max(1.0, abs(u))


def stateless() -> list[Quantizer]:
    return [
        LogarithmicQuantizer(D, DELTA, M=M),
        UniformQuantizer(OMEGA, M=M),
        DynamicUniformQuantizer(OMEGA, M=M),
        AdaptiveQuantizer(D, DELTA, U_TH, OMEGA, M),
        AdaptiveQuantizer(D, DELTA, U_TH, "derived", M),
    ]


STATELESS = stateless()
STATELESS_IDS = ["logarithmic", "uniform", "dynamic-uniform", "adaptive", "adaptive-derived"]
LOG = LogarithmicQuantizer(D, DELTA, M=M)
ADAPTIVE = AdaptiveQuantizer(D, DELTA, U_TH, OMEGA, M)
ADAPTIVE_DERIVED = AdaptiveQuantizer(D, DELTA, U_TH, "derived", M)
DYN_UNIFORM = DynamicUniformQuantizer(OMEGA, M=M)
UNIFORM = UniformQuantizer(OMEGA, M=M)


def input_for(q: Quantizer, v: float, sign: float, k: float) -> float:
    """The input of magnitude v (in units of k for a dynamic quantizer)."""
    return sign * v * q.scale(k)


def eq2(u: float) -> float:
    return DELTA * abs(u) + (1 - DELTA) * D


def eq7(q: AdaptiveQuantizer, u: float, k: float) -> float:
    """Eq. 7 with the branch chosen exactly (no round-off in k*u_th)."""
    if Fraction(abs(u)) < Fraction(k) * Fraction(q.u_th):
        return k * (q.delta * abs(u) / k + (1 - q.delta) * q.d)
    return k * q.omega / 2


# --------------------------------------------------------------------------- error bounds


@PROPS
@given(v=magnitudes, sign=signs)
def test_logarithmic_error_bound_eq2(v: float, sign: float) -> None:
    u = sign * v
    q = LOG.quantize(u)
    assert abs(q - u) <= eq2(u) + tol(u)
    assert abs(q - u) <= LOG.error_bound(u) + tol(u)


@PROPS
@given(values=st.lists(st.tuples(magnitudes, signs), min_size=1, max_size=30))
def test_hysteresis_error_bound_eq2_on_any_sequence(values: list[tuple[float, float]]) -> None:
    h = HysteresisQuantizer(D, DELTA, M=M)
    for v, sign in values:
        u = sign * v
        q = h.quantize(u)
        assert abs(q - u) <= eq2(u) + tol(u), (u, q)


@PROPS
@given(v=magnitudes)
def test_hysteresis_error_bound_eq2_on_both_branches(v: float) -> None:
    h = HysteresisQuantizer(D, DELTA, M=M)
    for index in (h.rising_index(v), h.falling_index(v)):
        q = h.decode(index)
        assert abs(q - v) <= eq2(v) + tol(v), (v, index, q)


@PROPS
@given(v=magnitudes, sign=signs)
def test_uniform_error_bound_eq5(v: float, sign: float) -> None:
    u = sign * v
    assert abs(UNIFORM.quantize(u) - u) <= OMEGA / 2 + tol(u)
    assert UNIFORM.error_bound(u) == pytest.approx(OMEGA / 2)


@PROPS
@given(v=magnitudes, sign=signs, k=ks)
def test_dynamic_uniform_error_bound_eq5_times_k(v: float, sign: float, k: float) -> None:
    u = sign * v * k
    assert abs(DYN_UNIFORM.quantize(u, k) - u) <= k * OMEGA / 2 + tol(u)
    assert DYN_UNIFORM.error_bound(u, k) == pytest.approx(k * OMEGA / 2)


@PROPS
@given(v=magnitudes, sign=signs, k=ks)
def test_adaptive_error_bound_eq7(v: float, sign: float, k: float) -> None:
    u = sign * v * k
    assume(abs(u) <= ADAPTIVE.range(k))
    q = ADAPTIVE.quantize(u, k)
    assert abs(q - u) <= eq7(ADAPTIVE, u, k) + tol(u), (u, k, q)


@PROPS
@given(v=st.floats(min_value=0.0, max_value=2 * U_TH), sign=signs, k=ks)
def test_adaptive_error_bound_eq7_near_threshold(v: float, sign: float, k: float) -> None:
    u = sign * v * k
    q = ADAPTIVE.quantize(u, k)
    assert abs(q - u) <= eq7(ADAPTIVE, u, k) + tol(u), (u, k, q)


@PROPS
@given(v=magnitudes, sign=signs, k=ks)
def test_adaptive_derived_omega_error_bound_eq7(v: float, sign: float, k: float) -> None:
    q = ADAPTIVE_DERIVED
    u = sign * v * k
    assume(abs(u) <= q.range(k))
    assert abs(q.quantize(u, k) - u) <= eq7(q, u, k) + tol(u)


@PROPS
@given(v=magnitudes, sign=signs, k=ks)
@example(v=14.0, sign=-1.0, k=9.615908766138455)
def test_adaptive_error_bound_method_covers_actual_error(v: float, sign: float, k: float) -> None:
    u = sign * v * k
    assume(abs(u) <= ADAPTIVE.range(k))
    assert abs(ADAPTIVE.quantize(u, k) - u) <= ADAPTIVE.error_bound(u, k) + tol(u)


@pytest.mark.parametrize("k", [9.223904558468272, 0.1, 0.3, 0.7, 3.0, 7.0])
def test_adaptive_error_bound_method_at_threshold_agrees_with_quantizer(k: float) -> None:
    # u = fl(k * u_th): the quantizer sees u/k, which may round just below u_th and
    # pick the logarithmic branch; error_bound must then report the logarithmic bound.
    u = k * U_TH
    err = abs(ADAPTIVE.quantize(u, k) - u)
    assert err <= eq7(ADAPTIVE, u, k) + tol(u)
    assert err <= ADAPTIVE.error_bound(u, k) + tol(u)


def test_adaptive_error_bound_values() -> None:
    k = 2.0
    assert ADAPTIVE.error_bound(k * 5.0, k) == pytest.approx(k * (DELTA * 5.0 + (1 - DELTA) * D))
    assert ADAPTIVE.error_bound(k * 100.0, k) == pytest.approx(k * OMEGA / 2)
    assert ADAPTIVE.error_bound(-k * 100.0, k) == pytest.approx(k * OMEGA / 2)


# --------------------------------------------------------------------------- symmetry, monotonicity


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
@PROPS
@given(v=st.floats(min_value=0.0, max_value=1.2 * M), k=ks)
def test_odd_symmetry(q: Quantizer, v: float, k: float) -> None:
    u = input_for(q, v, 1.0, k)
    assert q.quantize(-u, k) == -q.quantize(u, k)
    assert q.encode(-u, k) == -q.encode(u, k)


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
@PROPS
@given(
    a=st.floats(min_value=-1.2 * M, max_value=1.2 * M),
    b=st.floats(min_value=-1.2 * M, max_value=1.2 * M),
    k=ks,
)
def test_monotone(q: Quantizer, a: float, b: float, k: float) -> None:
    lo, hi = sorted((input_for(q, a, 1.0, k), input_for(q, b, 1.0, k)))
    assert q.quantize(lo, k) <= q.quantize(hi, k)
    assert q.encode(lo, k) <= q.encode(hi, k)


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
def test_monotone_on_dense_grid(q: Quantizer) -> None:
    # Sweep through every cell boundary region including the adaptive threshold.
    k = 1.0
    prev = -math.inf
    n = 20000
    for j in range(n + 1):
        u = q.range(k) * (-1.0 + 2.0 * j / n)
        value = q.quantize(u, k)
        assert value >= prev, (u, value, prev)
        prev = value


@PROPS
@given(a=st.floats(min_value=0.0, max_value=1.2 * M), b=st.floats(min_value=0.0, max_value=1.2 * M))
def test_hysteresis_branch_maps_monotone(a: float, b: float) -> None:
    h = HysteresisQuantizer(D, DELTA, M=M)
    lo, hi = sorted((a, b))
    assert h.rising_index(lo) <= h.rising_index(hi)
    assert h.falling_index(lo) <= h.falling_index(hi)
    # Falling never gives less than rising at the same magnitude (the hysteresis band).
    assert h.falling_index(lo) >= h.rising_index(lo)


@PROPS
@given(v=st.floats(min_value=0.0, max_value=M), sign=signs)
def test_hysteresis_odd_symmetry(v: float, sign: float) -> None:
    # The direction is taken on |u|: the same magnitude sequence with flipped sign
    # gives the mirrored output.
    h1 = HysteresisQuantizer(D, DELTA, M=M)
    h2 = HysteresisQuantizer(D, DELTA, M=M)
    seq = [v / 2, v, v / 3]
    for x in seq:
        assert h1.quantize(sign * x) == -h2.quantize(-sign * x)


# --------------------------------------------------------------------------- hysteresis, eq. 3


def paper_levels(n: int) -> list[float]:
    return [D * RHO ** (1 - i) for i in range(1, n + 1)]


LEVELS = paper_levels(25)  # u_1 .. u_25, all below M


def fresh_h() -> HysteresisQuantizer:
    return HysteresisQuantizer(D, DELTA, M=M)


@pytest.mark.parametrize("i", [1, 2, 5, 12, 25])
def test_hysteresis_rising_just_above_level(i: int) -> None:
    u_i = LEVELS[i - 1]
    h = fresh_h()
    h.quantize(u_i / (1 + DELTA) * 0.9)  # start below
    assert h.quantize(u_i * (1 + 1e-9)) == pytest.approx(u_i, rel=1e-12)
    # Up to and including u_i/(1-delta): still u_i.
    assert h.quantize(u_i / (1 - DELTA)) == pytest.approx(u_i, rel=1e-12)
    # Beyond it (rising): u_i(1+delta), up to u_i(1+delta)/(1-delta) = u_{i+1}.
    assert h.quantize(u_i / (1 - DELTA) * (1 + 1e-9)) == pytest.approx(u_i * (1 + DELTA), rel=1e-12)
    assert h.quantize(u_i * (1 + DELTA) / (1 - DELTA) * (1 - 1e-9)) == pytest.approx(
        u_i * (1 + DELTA), rel=1e-12
    )


@pytest.mark.parametrize("i", [1, 2, 5, 12, 25])
def test_hysteresis_falling(i: int) -> None:
    u_i = LEVELS[i - 1]
    h = fresh_h()
    h.quantize(u_i * 3)  # start above
    # Falling into (u_i, u_i/(1-delta)]: u_i(1+delta).
    assert h.quantize(u_i / (1 - DELTA) * (1 - 1e-9)) == pytest.approx(u_i * (1 + DELTA), rel=1e-12)
    assert h.quantize(u_i * (1 + 1e-9)) == pytest.approx(u_i * (1 + DELTA), rel=1e-12)
    # Falling into (u_i/(1+delta), u_i): u_i.
    assert h.quantize(u_i * (1 - 1e-9)) == pytest.approx(u_i, rel=1e-12)
    assert h.quantize(u_i / (1 + DELTA) * (1 + 1e-9)) == pytest.approx(u_i, rel=1e-12)


def test_hysteresis_rising_then_falling_through_one_cell() -> None:
    # The same magnitude gives a different output depending on the direction.
    u_3 = LEVELS[2]
    v = u_3 * (1 + DELTA / 2)  # inside (u_3, u_3/(1-delta)]
    h = fresh_h()
    h.quantize(u_3 * 0.95)
    up = h.quantize(v)
    h.quantize(u_3 * 2)
    down = h.quantize(v)
    assert up == pytest.approx(u_3, rel=1e-12)
    assert down == pytest.approx(u_3 * (1 + DELTA), rel=1e-12)


def test_hysteresis_dead_zone() -> None:
    h = fresh_h()
    # Rising through [d/(1+delta), d]: 0.
    assert h.quantize(D / (1 + DELTA)) == 0.0
    assert h.quantize(D) == 0.0
    assert h.quantize(D * (1 + 1e-9)) == pytest.approx(D, rel=1e-12)
    # Falling below d/(1+delta): 0.
    assert h.quantize(D / (1 + DELTA) * (1 - 1e-9)) == 0.0
    assert h.quantize(0.0) == 0.0


@PROPS
@given(values=st.lists(st.tuples(magnitudes, signs), min_size=1, max_size=20))
def test_hysteresis_equal_input_repeats_previous_output(values: list[tuple[float, float]]) -> None:
    h = fresh_h()
    for v, sign in values:
        first = h.quantize(sign * v)
        assert h.quantize(sign * v) == first
        assert h.quantize(-sign * v) == -first  # same |u|: held, sign restored


def _eq3_rising(v: float) -> float | None:
    """Eq. 3 on a rising |u|; None near a cell boundary (conventions differ there)."""
    if v <= D:
        return 0.0
    for u_i in LEVELS:
        upper = u_i / (1 - DELTA)
        for lo, hi, out in ((u_i, upper, u_i), (upper, upper * (1 + DELTA), u_i * (1 + DELTA))):
            if lo < v <= hi:
                if min(v - lo, hi - v) <= 1e-9 * v:
                    return None
                return out
    return None


def _eq3_falling(v: float) -> float | None:
    if v < D / (1 + DELTA):
        return 0.0
    for u_i in LEVELS:
        for lo, hi, out in (
            (u_i / (1 + DELTA), u_i, u_i),
            (u_i, u_i / (1 - DELTA), u_i * (1 + DELTA)),
        ):
            if lo <= v < hi:
                if min(v - lo, hi - v) <= 1e-9 * v:
                    return None
                return out
    return None


@PROPS
@given(values=st.lists(st.floats(min_value=0.0, max_value=LEVELS[-1]), min_size=2, max_size=25))
def test_hysteresis_follows_eq3(values: list[float]) -> None:
    h = fresh_h()
    prev_v: float | None = None
    prev_out = 0.0
    for v in values:
        out = h.quantize(v)
        if prev_v is not None and v == prev_v:
            assert out == prev_out
        else:
            rising = prev_v is None or v > prev_v
            expected = _eq3_rising(v) if rising else _eq3_falling(v)
            if expected is not None:
                assert out == pytest.approx(expected, rel=1e-12), (v, rising, out, expected)
        prev_v, prev_out = v, out


def test_hysteresis_reset_forgets_direction() -> None:
    h = fresh_h()
    u_3 = LEVELS[2]
    v = u_3 * (1 + DELTA / 2)
    h.quantize(u_3 * 2)
    assert h.quantize(v) == pytest.approx(u_3 * (1 + DELTA))
    h.reset()
    assert h.quantize(v) == pytest.approx(u_3)  # first call after reset counts as rising


def test_hysteresis_codebook_layout() -> None:
    h = fresh_h()
    levels = h.levels()
    assert levels[0] == 0.0
    for i, u_i in enumerate(LEVELS, start=1):
        assert levels[2 * i - 1] == pytest.approx(u_i, rel=1e-12)
        assert levels[2 * i] == pytest.approx(u_i * (1 + DELTA), rel=1e-12)


# --------------------------------------------------------------------------- codebook round trip


ALL_QUANTIZERS = [*STATELESS, HysteresisQuantizer(D, DELTA, M=M)]
ALL_IDS = [*STATELESS_IDS, "hysteresis"]


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
@pytest.mark.parametrize("k", [1.0, 1e-3, 0.37, 7.5])
def test_codebook_round_trip_every_index(q: Quantizer, k: float) -> None:
    for i in range(-q.max_index, q.max_index + 1):
        value = q.decode(i, k)
        j = q.encode(value, k)
        assert -q.max_index <= j <= q.max_index
        assert q.decode(j, k) == value, (i, j, value)


@pytest.mark.parametrize("q", ALL_QUANTIZERS, ids=ALL_IDS)
def test_every_index_fits_bits_twos_complement(q: Quantizer) -> None:
    lo, hi = -(2 ** (q.bits - 1)), 2 ** (q.bits - 1)
    assert lo <= -q.max_index
    assert q.max_index < hi
    assert q.bits == signed_bits(q.max_index)
    # Minimal width: one bit fewer would not hold max_index.
    assert q.max_index >= 2 ** (q.bits - 2)
    assert len(q.levels()) == q.max_index + 1


@pytest.mark.parametrize("q", ALL_QUANTIZERS, ids=ALL_IDS)
def test_decode_outside_codebook_raises(q: Quantizer) -> None:
    with pytest.raises(ParameterError):
        q.decode(q.max_index + 1)
    with pytest.raises(ParameterError):
        q.decode(-q.max_index - 1)


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
@PROPS
@given(v=st.floats(min_value=0.0, max_value=1.5 * M), sign=signs, k=ks)
def test_quantize_is_decode_of_encode(q: Quantizer, v: float, sign: float, k: float) -> None:
    u = input_for(q, v, sign, k)
    i = q.encode(u, k)
    assert -q.max_index <= i <= q.max_index
    assert -(2 ** (q.bits - 1)) <= i < 2 ** (q.bits - 1)
    assert q.quantize(u, k) == q.decode(i, k)
    assert q.encode_flagged(u, k)[0] == i


@PROPS
@given(values=st.lists(st.tuples(st.floats(min_value=0.0, max_value=1.5 * M), signs), max_size=20))
def test_hysteresis_quantize_is_decode_of_encode(values: list[tuple[float, float]]) -> None:
    a, b = fresh_h(), fresh_h()
    for v, sign in values:
        i = b.encode(sign * v)
        assert -(2 ** (b.bits - 1)) <= i < 2 ** (b.bits - 1)
        assert a.quantize(sign * v) == b.decode(i)


def test_hysteresis_every_in_range_index_is_reachable_on_its_branch() -> None:
    # Odd index 2i-1 (u_i) rises out of (u_i, u_i/(1-delta)], even index 2i
    # (u_i(1+delta)) falls into [u_i, u_i/(1-delta)).
    h = fresh_h()
    for i, u_i in enumerate(LEVELS, start=1):
        assert h.rising_index(u_i * (1 + DELTA / 2)) == 2 * i - 1
        assert h.falling_index(u_i * (1 + DELTA / 2)) == 2 * i


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
def test_levels_are_decode_of_non_negative_indices(q: Quantizer) -> None:
    k = 0.25
    levels = q.levels(k)
    assert levels == [q.decode(i, k) for i in range(q.max_index + 1)]
    assert levels == sorted(levels)
    assert levels[0] == 0.0


def test_static_quantizers_ignore_k() -> None:
    for q in (LOG, UNIFORM):
        assert q.quantize(123.4, 0.01) == q.quantize(123.4, 1.0)
        assert q.range(0.01) == q.range(1.0) == M


def test_dynamic_quantizers_scale_with_k() -> None:
    for q in (DYN_UNIFORM, ADAPTIVE):
        k = 0.125  # a power of two: scaling is exact
        assert q.range(k) == k * M
        for u in (0.3, 5.0, 13.9, 14.0, 100.0, 1599.0):
            assert q.quantize(k * u, k) == k * q.quantize(u, 1.0)


# --------------------------------------------------------------------------- saturation


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
@PROPS
@given(factor=st.floats(min_value=1.0 + 1e-9, max_value=100.0), sign=signs, k=ks)
def test_saturation_beyond_range(q: Quantizer, factor: float, sign: float, k: float) -> None:
    u = sign * q.range(k) * factor
    i, saturated = q.encode_flagged(u, k)
    assert saturated
    assert i == (q.max_index if sign > 0 else -q.max_index)
    outer = q.levels(k)[-1]
    assert q.quantize(u, k) == sign * outer


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
@PROPS
@given(fraction=st.floats(min_value=0.0, max_value=1.0 - 1e-9), sign=signs, k=ks)
def test_no_saturation_inside_range(q: Quantizer, fraction: float, sign: float, k: float) -> None:
    u = sign * q.range(k) * fraction
    _, saturated = q.encode_flagged(u, k)
    assert not saturated


@pytest.mark.parametrize("q", STATELESS, ids=STATELESS_IDS)
def test_range_edge_is_not_saturated(q: Quantizer) -> None:
    assert not q.encode_flagged(q.range(1.0), 1.0)[1]
    assert not q.encode_flagged(-q.range(1.0), 1.0)[1]
    assert q.encode_flagged(math.nextafter(q.range(1.0), math.inf), 1.0)[1]


@PROPS
@given(factor=st.floats(min_value=1.0 + 1e-9, max_value=100.0), sign=signs)
def test_hysteresis_saturation_flags_and_clamps_to_range(factor: float, sign: float) -> None:
    h = fresh_h()
    ref = fresh_h()
    u = sign * M * factor
    i, saturated = h.encode_flagged(u)
    assert saturated
    # Beyond the range the output saturates to the outermost level, like every quantizer.
    assert i == sign * h.max_index
    assert h.decode(i) == sign * max(ref.levels())
    assert not ref.encode_flagged(sign * M * 0.5)[1]


def test_non_finite_input_raises() -> None:
    for q in ALL_QUANTIZERS:
        for bad in (math.nan, math.inf, -math.inf):
            with pytest.raises(ParameterError):
                q.encode(bad, 1.0)


# --------------------------------------------------------------------------- parameters


def _raises_naming(param: str, factory, **kwargs) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ParameterError) as info:
        factory(**kwargs)
    assert str(info.value).startswith(param), str(info.value)


@pytest.mark.parametrize("rho", [1.5, 1.0, 0.0, -0.3])
@pytest.mark.parametrize("cls", [LogarithmicQuantizer, HysteresisQuantizer, AdaptiveQuantizer])
def test_bad_rho(cls: type, rho: float) -> None:
    _raises_naming("rho", cls, d=D, rho=rho)


@pytest.mark.parametrize("delta", [1.5, 1.0, 0.0, -0.1, math.nan])
@pytest.mark.parametrize("cls", [LogarithmicQuantizer, HysteresisQuantizer, AdaptiveQuantizer])
def test_bad_delta(cls: type, delta: float) -> None:
    _raises_naming("delta", cls, d=D, delta=delta)


@pytest.mark.parametrize("omega", [0.0, -0.84, math.nan, math.inf])
def test_bad_omega(omega: float) -> None:
    _raises_naming("omega", UniformQuantizer, omega=omega)
    _raises_naming("omega", DynamicUniformQuantizer, omega=omega)
    _raises_naming("omega", AdaptiveQuantizer, d=D, delta=DELTA, omega=omega)


def test_bad_omega_string() -> None:
    _raises_naming("omega", AdaptiveQuantizer, d=D, delta=DELTA, omega="huge")


def test_u_th_above_m() -> None:
    _raises_naming("u_th", AdaptiveQuantizer, d=D, delta=DELTA, u_th=2000.0, M=1600.0)
    _raises_naming("u_th", make_quantizer, name="adaptive", **{**PAPER, "u_th": 1601.0})


@pytest.mark.parametrize("d", [0.0, -0.02, math.nan])
@pytest.mark.parametrize("cls", [LogarithmicQuantizer, HysteresisQuantizer, AdaptiveQuantizer])
def test_bad_d(cls: type, d: float) -> None:
    _raises_naming("d", cls, d=d, delta=DELTA)


@pytest.mark.parametrize("m_range", [0.0, -5.0])
def test_bad_m(m_range: float) -> None:
    _raises_naming("M", LogarithmicQuantizer, d=D, delta=DELTA, M=m_range)
    _raises_naming("M", UniformQuantizer, omega=OMEGA, M=m_range)


def test_delta_and_rho_both_given() -> None:
    with pytest.raises(ParameterError, match="delta"):
        LogarithmicQuantizer(D, delta=DELTA, rho=RHO)


def test_unknown_quantizer_name() -> None:
    with pytest.raises(ParameterError) as info:
        make_quantizer("cubic", **PAPER)
    assert str(info.value).startswith("quantizer")
    assert "cubic" in str(info.value)


def test_make_quantizer_rejects_bad_parameter_by_name() -> None:
    _raises_naming("rho", make_quantizer, name="logarithmic", d=D, rho=1.5)
    _raises_naming("delta", make_quantizer, name="adaptive", **{**PAPER, "delta": 1.5})
    _raises_naming("omega", make_quantizer, name="uniform", omega=-1.0, M=M)


def test_parameter_error_is_value_error() -> None:
    assert issubclass(ParameterError, ValueError)


# --------------------------------------------------------------------------- factory


@pytest.mark.parametrize(
    ("name", "cls"),
    [
        ("logarithmic", LogarithmicQuantizer),
        ("hysteresis", HysteresisQuantizer),
        ("uniform", UniformQuantizer),
        ("dynamic-uniform", DynamicUniformQuantizer),
        ("adaptive", AdaptiveQuantizer),
    ],
)
def test_make_quantizer_builds_each_kind_from_one_parameter_set(name: str, cls: type) -> None:
    q = make_quantizer(name, **PAPER)
    assert type(q) is cls
    assert q.name == name
    assert name in QUANTIZER_NAMES


def test_make_quantizer_derived_omega_for_uniform() -> None:
    q = make_quantizer("dynamic-uniform", **{**PAPER, "omega": "derived"})
    assert q.omega == pytest.approx(derived_omega(D, DELTA, U_TH))  # type: ignore[attr-defined]


@pytest.mark.parametrize("name", ["uniform", "dynamic-uniform"])
def test_derived_omega_for_uniform_takes_rho_and_names_what_is_missing(name: str) -> None:
    by_rho = {k: v for k, v in PAPER.items() if k != "delta"} | {"rho": RHO, "omega": "derived"}
    q = make_quantizer(name, **by_rho)
    assert q.omega == pytest.approx(derived_omega(D, DELTA, U_TH))  # type: ignore[attr-defined]
    with pytest.raises(ParameterError, match="omega: 'derived' needs d and u_th"):
        make_quantizer(name, omega="derived", M=M)
    with pytest.raises(ParameterError, match="delta: missing"):
        make_quantizer(name, d=D, u_th=U_TH, omega="derived", M=M)


def test_rho_and_delta_give_the_same_quantizer() -> None:
    a = LogarithmicQuantizer(D, delta=DELTA, M=M)
    b = LogarithmicQuantizer(D, rho=RHO, M=M)
    assert b.delta == pytest.approx(DELTA)
    assert a.levels() == pytest.approx(b.levels(), rel=1e-12)


# --------------------------------------------------------------------------- paper facts


def test_adaptive_paper_parameters_need_12_bits() -> None:
    q = make_quantizer("adaptive", **PAPER)
    assert q.bits == 12


def test_derived_omega_paper_value() -> None:
    assert derived_omega(D, DELTA, U_TH) == pytest.approx(1.73, abs=0.01)
    # By definition omega/2 = |q_l(u_th) - u_th|.
    assert derived_omega(D, DELTA, U_TH) / 2 == pytest.approx(abs(LOG.quantize(U_TH) - U_TH))


def test_logarithmic_levels_formula() -> None:
    levels = LOG.levels()
    assert levels[0] == 0.0
    for i in range(1, len(levels)):
        assert levels[i] == pytest.approx(RHO ** (1 - i) * D, rel=1e-12)
    assert pytest.approx(2 / 3) == RHO
    # The top level's cell covers M.
    assert levels[-1] / (1 - DELTA) > M
    assert levels[-2] / (1 - DELTA) <= M


def test_logarithmic_dead_zone_and_cells() -> None:
    assert LOG.quantize(D / (1 + DELTA) * (1 - 1e-12)) == 0.0
    assert LOG.quantize(D / (1 + DELTA)) == pytest.approx(D)  # lower end closed
    u_4 = D * RHO ** (1 - 4)
    assert LOG.quantize(u_4 / (1 + DELTA) * (1 + 1e-9)) == pytest.approx(u_4)
    assert LOG.quantize(u_4 / (1 - DELTA) * (1 - 1e-9)) == pytest.approx(u_4)
    assert LOG.quantize(u_4 / (1 - DELTA) * (1 + 1e-9)) == pytest.approx(u_4 / RHO)


def test_adaptive_uniform_part_grid() -> None:
    # Above k*u_th the outputs lie on q_l(u_th) + j*omega, step omega, except the first
    # cell, whose grid point lies below u_th: its level is u_th itself.
    q_th = LOG.quantize(U_TH)
    assert ADAPTIVE.quantize(14.0) == 14.0
    assert ADAPTIVE.quantize(14.3) == 14.0
    for u in (14.5, 20.0, 100.0, 777.7, 1599.9):
        j = (ADAPTIVE.quantize(u) - q_th) / OMEGA
        assert j == pytest.approx(round(j), abs=1e-9)
    # Below u_th it is the logarithmic quantizer.
    for u in (0.001, 0.5, 3.0, 13.9):
        assert ADAPTIVE.quantize(u) == LOG.quantize(u)


@pytest.mark.parametrize(
    ("max_index", "bits"), [(0, 1), (1, 2), (2, 3), (3, 3), (4, 4), (2047, 12), (2048, 13)]
)
def test_signed_bits(max_index: int, bits: int) -> None:
    assert signed_bits(max_index) == bits


@FEW
@given(st.integers(min_value=0, max_value=2**40))
def test_signed_bits_property(max_index: int) -> None:
    b = signed_bits(max_index)
    assert -(2 ** (b - 1)) <= -max_index
    assert max_index < 2 ** (b - 1)
    if b > 1:
        assert max_index >= 2 ** (b - 2)
