"""Tests for the zoom schedule (consensus.zoom) and the GWCF plant (consensus.hanging_point)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.consensus.hanging_point import HangingPoint, zoh_step
from canconsensus.consensus.zoom import HOLD, ZOOM_IN, ZOOM_OUT, ZoomSchedule
from canconsensus.errors import ParameterError

PROPS = settings(max_examples=200, deadline=None)

# --------------------------------------------------------------------------- zoom schedule


def test_phase_constants() -> None:
    assert (HOLD, ZOOM_IN, ZOOM_OUT) == (0, 1, -1)


def test_zoom_in_every_psi_seconds() -> None:
    # period 0.25 s, psi 1 s (exact in binary): zoom-in at steps 4, 8, 12, ...
    z = ZoomSchedule(k0=2.0, pi=0.5, psi=1.0, period=0.25)
    assert z.beta == 0
    assert z.phase == HOLD
    assert z.k() == 2.0
    betas, phases = [], []
    for step in range(1, 17):
        betas.append(z.advance(step, False))
        phases.append(z.phase)
    assert betas == [0, 0, 0, 1, 1, 1, 1, 2, 2, 2, 2, 3, 3, 3, 3, 4]
    assert [s for s, p in zip(range(1, 17), phases, strict=True) if p == ZOOM_IN] == [4, 8, 12, 16]
    assert all(p in (HOLD, ZOOM_IN) for p in phases)
    for beta in range(5):
        assert z.k(beta) == 2.0 * 0.5**beta
    assert z.k() == 2.0 * 0.5**4


def test_zoom_out_while_saturated_then_zoom_in_resumes_psi_after() -> None:
    z = ZoomSchedule(k0=1.0, pi=0.5, psi=1.0, period=0.25)
    for step in range(1, 9):
        z.advance(step, False)
    assert z.beta == 2
    # Steps 9 and 10 follow saturated steps: zoom out twice.
    assert z.advance(9, True) == 1
    assert z.phase == ZOOM_OUT
    assert z.advance(10, True) == 0
    assert z.phase == ZOOM_OUT
    assert z.k() == 1.0
    # The zoom-in clock restarts at the last zoom-out (t = 2.5 s): next zoom-in at 3.5 s = step 14.
    for step in (11, 12, 13):
        assert z.advance(step, False) == 0
        assert z.phase == HOLD
    assert z.advance(14, False) == 1
    assert z.phase == ZOOM_IN
    for step in (15, 16, 17):
        assert z.advance(step, False) == 1
    assert z.advance(18, False) == 2


def test_zoom_out_grows_k_by_inverse_pi() -> None:
    z = ZoomSchedule(k0=1.0, pi=0.75, psi=10.0, period=0.5)
    z.advance(1, True)
    assert z.beta == -1
    assert z.k() == pytest.approx(1 / 0.75)
    z.advance(2, True)
    assert z.k() == pytest.approx(1 / 0.75**2)


def test_zoom_out_steps() -> None:
    z = ZoomSchedule(k0=1.0, pi=0.5, psi=1.0, period=0.25, zoom_out_steps=3)
    assert z.advance(1, True) == -3
    assert z.phase == ZOOM_OUT


def test_beta_limits() -> None:
    z = ZoomSchedule(k0=1.0, pi=0.5, psi=0.25, period=0.25, beta_min=-2, beta_max=3)
    for step in range(1, 10):
        z.advance(step, False)
    assert z.beta == 3
    assert z.phase == HOLD  # held at the top, no further zoom-in reported
    for step in range(10, 20):
        z.advance(step, True)
    assert z.beta == -2
    assert z.phase == HOLD  # at the bottom no zoom-out is reported


def test_default_beta_range_is_a_signed_byte() -> None:
    z = ZoomSchedule(k0=1.0, pi=0.99, psi=0.25, period=0.25)
    for step in range(1, 300):
        z.advance(step, False)
    assert z.beta == 127
    for step in range(300, 600):
        z.advance(step, True)
    assert z.beta == -128


def test_disabled_schedule_holds_beta_zero() -> None:
    z = ZoomSchedule(k0=1.5, pi=0.5, psi=1.0, period=0.25, enabled=False)
    for step in range(1, 50):
        assert z.advance(step, step % 3 == 0) == 0
        assert z.phase == HOLD
    assert z.k() == 1.5


def test_disabled_schedule_accepts_any_pi_and_psi() -> None:
    z = ZoomSchedule(k0=1.0, pi=2.0, psi=0.0, period=0.01, enabled=False)
    assert z.advance(1, False) == 0


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"k0": 0.0}, "k0"),
        ({"k0": -1.0}, "k0"),
        ({"pi": 1.0}, "pi"),
        ({"pi": 0.0}, "pi"),
        ({"pi": 1.5}, "pi"),
        ({"psi": 0.0}, "psi"),
        ({"psi": -2.0}, "psi"),
    ],
)
def test_bad_schedule_parameters(kwargs: dict[str, float], name: str) -> None:
    params = {"k0": 1.0, "pi": 0.5, "psi": 1.0, "period": 0.01, **kwargs}
    with pytest.raises(ParameterError) as info:
        ZoomSchedule(**params)
    assert str(info.value).startswith(name)


@PROPS
@given(
    psi_steps=st.integers(min_value=1, max_value=12),
    zoom_out=st.integers(min_value=1, max_value=4),
    saturated=st.lists(st.booleans(), min_size=1, max_size=200),
)
def test_schedule_matches_step_model(psi_steps: int, zoom_out: int, saturated: list[bool]) -> None:
    # period 1/4 and psi = psi_steps/4 are exact, so the model can count whole steps.
    period = 0.25
    z = ZoomSchedule(
        k0=3.0,
        pi=0.8,
        psi=psi_steps * period,
        period=period,
        zoom_out_steps=zoom_out,
        beta_min=-20,
        beta_max=20,
    )
    beta, next_in = 0, psi_steps
    for step, sat in enumerate(saturated, start=1):
        phase = HOLD
        if sat:
            if beta > -20:
                beta = max(-20, beta - zoom_out)
                phase = ZOOM_OUT
            next_in = step + psi_steps
        elif step >= next_in:
            next_in += psi_steps
            if beta < 20:
                beta += 1
                phase = ZOOM_IN
        assert z.advance(step, sat) == beta
        assert z.phase == phase
        assert z.k() == 3.0 * 0.8**beta


# --------------------------------------------------------------------------- plant

DEFAULT = HangingPoint()
M_KG, MU, N_N, G, F_MAX = 3000.0, 0.15, 2000.0, 9.81, 75_000.0


def test_defaults() -> None:
    assert (DEFAULT.mass, DEFAULT.friction, DEFAULT.normal_force, DEFAULT.g, DEFAULT.force_max) == (
        M_KG,
        MU,
        N_N,
        G,
        F_MAX,
    )
    assert DEFAULT.hold_force == pytest.approx(M_KG * G + MU * N_N)


@pytest.mark.parametrize("command", [0.0, 1.0, -1.0, 0.42, -9.0, 10.0])
def test_force_formula(command: float) -> None:
    expected = M_KG * (command + G) + MU * N_N
    assert DEFAULT.force(command) == pytest.approx(expected, rel=1e-15)
    a, f, limited = DEFAULT.acceleration(command)
    assert not limited
    assert a == command  # exact inside the limits
    assert f == pytest.approx(expected, rel=1e-15)
    # Eq. 8: F - mu N - m g = m a.
    assert f - MU * N_N - M_KG * G == pytest.approx(M_KG * a, abs=1e-8)


def test_force_limit_high() -> None:
    command = 50.0  # needs 3000 * 59.81 + 300 N > 75 kN
    a, f, limited = DEFAULT.acceleration(command)
    assert limited
    assert f == F_MAX
    assert a == pytest.approx((F_MAX - MU * N_N - M_KG * G) / M_KG)
    assert a < command


def test_force_limit_low() -> None:
    # A hoist pulls, it cannot push: below -(g + mu N / m) the force clamps to 0.
    command = -20.0
    a, f, limited = DEFAULT.acceleration(command)
    assert limited
    assert f == 0.0
    assert a == pytest.approx(-(MU * N_N + M_KG * G) / M_KG)


@PROPS
@given(command=st.floats(min_value=-100.0, max_value=100.0))
def test_force_limit_property(command: float) -> None:
    raw = DEFAULT.force(command)
    a, f, limited = DEFAULT.acceleration(command)
    assert 0.0 <= f <= F_MAX
    assert limited == (not 0.0 <= raw <= F_MAX)
    if limited:
        assert f == min(max(raw, 0.0), F_MAX)
        assert a == pytest.approx((f - MU * N_N - M_KG * G) / M_KG)
    else:
        assert a == command
        assert f == raw


def test_custom_point() -> None:
    p = HangingPoint(mass=10.0, friction=0.5, normal_force=4.0, g=10.0, force_max=200.0)
    assert p.hold_force == pytest.approx(102.0)
    assert p.force(1.0) == pytest.approx(10.0 * 11.0 + 2.0)
    a, f, limited = p.acceleration(100.0)
    assert limited
    assert f == 200.0
    assert a == pytest.approx((200.0 - 2.0 - 100.0) / 10.0)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"mass": 0.0}, "mass"),
        ({"mass": -3.0}, "mass"),
        ({"mass": math.nan}, "mass"),
        ({"friction": -0.1}, "friction"),
        ({"friction": math.nan}, "friction"),
        ({"friction": math.inf}, "friction"),
        ({"normal_force": 0.0}, "normal_force"),
        ({"g": -9.81}, "g"),
        ({"force_max": 0.0}, "force_max"),
        ({"force_max": math.inf}, "force_max"),
        ({"force_max": 20_000.0}, "force_max"),  # cannot even hold the point
    ],
)
def test_bad_plant_parameters(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ParameterError) as info:
        HangingPoint(**kwargs)
    assert str(info.value).startswith(name)


def test_zero_friction_allowed() -> None:
    p = HangingPoint(friction=0.0)
    assert p.hold_force == pytest.approx(M_KG * G)


def test_zoh_step_closed_form() -> None:
    assert zoh_step(1.0, 2.0, 3.0, 0.5) == (1.0 + 0.5 * 2.0 + 0.5 * 0.25 * 3.0, 2.0 + 1.5)
    assert zoh_step(0.0, 1.0, 0.0, 0.01) == (0.01, 1.0)


finite = st.floats(min_value=-100.0, max_value=100.0)


@PROPS
@given(x1=finite, x2=finite, a=st.floats(-30.0, 30.0), h=st.floats(1e-4, 1.0))
def test_zoh_step_matches_matrix_exponential(x1: float, x2: float, a: float, h: float) -> None:
    # The double integrator with held input: d/dt [x1, x2, a] = A [x1, x2, a].
    phi = scipy.linalg.expm(np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]]) * h)
    expected = phi @ np.array([x1, x2, a])
    got = zoh_step(x1, x2, a, h)
    np.testing.assert_allclose(got, expected[:2], rtol=1e-12, atol=1e-12)


@PROPS
@given(x1=finite, x2=finite, a=st.floats(-30.0, 30.0), n=st.integers(1, 500))
def test_zoh_steps_compose_to_closed_form(x1: float, x2: float, a: float, n: int) -> None:
    # Constant acceleration over n steps of h equals the closed form at t = n h.
    h = 0.01
    y1, y2 = x1, x2
    for _ in range(n):
        y1, y2 = zoh_step(y1, y2, a, h)
    t = n * h
    scale = abs(x1) + abs(x2) * t + abs(a) * t * t + 1.0
    assert y1 == pytest.approx(x1 + x2 * t + 0.5 * a * t * t, abs=1e-11 * scale * n)
    assert y2 == pytest.approx(x2 + a * t, abs=1e-11 * scale * n)


@PROPS
@given(
    x1=finite,
    x2=finite,
    accels=st.lists(st.floats(-20.0, 20.0), min_size=1, max_size=50),
)
def test_zoh_piecewise_constant_exact(x1: float, x2: float, accels: list[float]) -> None:
    # The ZOH of a piecewise-constant input is exact: equal to integrating each piece
    # in closed form (here with exact rationals).
    h = 0.125  # exact binary step
    y1, y2 = x1, x2
    e1, e2 = Fraction(x1), Fraction(x2)
    for acc in accels:
        y1, y2 = zoh_step(y1, y2, acc, h)
        fa, fh = Fraction(acc), Fraction(h)
        e1, e2 = e1 + fh * e2 + fh * fh * fa / 2, e2 + fh * fa
    assert y1 == pytest.approx(float(e1), abs=1e-10)
    assert y2 == pytest.approx(float(e2), abs=1e-10)
