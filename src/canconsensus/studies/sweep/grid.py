"""The grid of a sweep: its axes, its points, and the scenario each point runs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import product
from typing import Any

from canconsensus.consensus.quantizers import QUANTIZER_NAMES, omega_for_bits
from canconsensus.errors import CanConsensusError
from canconsensus.scenario.model import Scenario, with_followers

FLOAT32 = "float32"
#: The sweep's kinds: every input quantizer, then the float32 state baseline.
SWEEP_KINDS = (
    "adaptive", "dynamic-uniform", "logarithmic", "uniform", "hysteresis", FLOAT32,
)
assert set(SWEEP_KINDS) - {FLOAT32} == set(QUANTIZER_NAMES)


@dataclass(frozen=True)
class SweepGrid:
    """The axes of a sweep; the points are their Cartesian product (see module doc)."""

    quantizers: tuple[str, ...]
    state_bits: tuple[int | None, ...]  # None: the scenario's own codewords
    periods: tuple[float, ...]
    seeds: tuple[int, ...] = (0,)
    omegas: tuple[float | None, ...] = (None,)  # None: the scenario's own omega
    input_bits: tuple[int | None, ...] = (None,)  # None: the width omega gives
    followers: tuple[int | None, ...] = (None,)  # None: the scenario's own graph
    event_triggered: tuple[bool | None, ...] = (None,)  # None: the scenario's own setting
    loss: tuple[float | None, ...] = (None,)  # None: the scenario's own faults
    duration_s: float | None = None  # None: the scenario's own duration

    def __post_init__(self) -> None:
        for name in ("quantizers", "state_bits", "periods", "seeds", "omegas", "input_bits",
                     "followers", "event_triggered", "loss"):
            if not getattr(self, name):
                raise CanConsensusError(f"sweep: {name}: needs at least one value")
        if any(o is not None for o in self.omegas) and any(
            b is not None for b in self.input_bits
        ):
            raise CanConsensusError(
                "sweep: omegas and input_bits both set the input quantizer's step; "
                "sweep one of them"
            )
        for kind in self.quantizers:
            if kind not in SWEEP_KINDS:
                raise CanConsensusError(
                    f"sweep: quantizers: unknown kind {kind!r}; "
                    f"choose from {', '.join(SWEEP_KINDS)}"
                )

    def points(self) -> list[SweepPoint]:
        out: list[SweepPoint] = []
        for kind, bits, event, period, omega, in_bits, followers, loss, seed in product(
            self.quantizers, self.state_bits, self.event_triggered, self.periods, self.omegas,
            self.input_bits, self.followers, self.loss, self.seeds,
        ):
            f32 = kind == FLOAT32
            out.append(SweepPoint(
                quantizer=kind, state_bits=None if f32 else bits,
                event_triggered=None if f32 else event, control_period_s=period, seed=seed,
                omega=omega, input_bits=in_bits, followers=followers,
                duration_s=self.duration_s, loss=loss,
            ))
        return list(dict.fromkeys(out))  # float32 ignores bits and events: drop its repeats

    def as_dict(self) -> dict[str, Any]:
        return {
            "quantizers": list(self.quantizers), "state_bits": list(self.state_bits),
            "periods": list(self.periods), "seeds": list(self.seeds),
            "omegas": list(self.omegas), "input_bits": list(self.input_bits),
            "followers": list(self.followers),
            "event_triggered": list(self.event_triggered), "loss": list(self.loss),
            "duration_s": self.duration_s,
        }


@dataclass(frozen=True)
class SweepPoint:
    """One point of a grid, before it is resolved against the base scenario."""

    quantizer: str
    state_bits: int | None
    control_period_s: float
    seed: int = 0
    omega: float | None = None
    followers: int | None = None
    duration_s: float | None = None
    event_triggered: bool | None = None
    loss: float | None = None
    input_bits: int | None = None

    def label(self) -> str:
        if self.quantizer == FLOAT32:
            bits = "f32"
        elif self.state_bits is None:
            bits = "own-bits"  # the scenario's own state codewords
        else:
            bits = f"{self.state_bits}b"
        parts = [self.quantizer, bits, f"h={self.control_period_s:g}"]
        if self.event_triggered is not None:
            parts.append("event-triggered" if self.event_triggered else "periodic")
        if self.omega is not None:
            parts.append(f"omega={self.omega:g}")
        if self.input_bits is not None:
            parts.append(f"input={self.input_bits}b")
        if self.followers is not None:
            parts.append(f"N={self.followers}")
        if self.loss is not None:
            parts.append(f"loss={self.loss:g}")
        parts.append(f"seed={self.seed}")
        return " ".join(parts)


def default_grid(scenario: Scenario) -> SweepGrid:
    """The grid of ``canconsensus sweep SCENARIO`` without axis flags (14 points).

    The adaptive quantizer at 4, 8 and 12-bit state codewords (3, 4 and
    5-byte STATE frames), periodic and event-triggered, and the float32
    baseline (with the scenario's input quantizer), each at the scenario's
    control period h and at 2h: 3 x 2 x 2 + 2 = 14 points.
    Other quantizers: ``--quantizers adaptive,dynamic-uniform,float32``.
    """
    h = scenario.control_period_s
    return SweepGrid(
        quantizers=("adaptive", FLOAT32),
        state_bits=(4, 8, 12),
        periods=(h, 2 * h),
        seeds=(scenario.seed,),
        event_triggered=(False, True),
    )


def _scaled_step(step: float, own_bits: int, bits: int) -> float:
    return float(step) * 2.0 ** (own_bits - bits)


def point_scenario(base: Scenario, point: SweepPoint) -> Scenario:
    """The scenario a point runs: the base with the point's overrides (validated)."""
    # Like for like: no E2E header on any point, since float32 STATE frames have no
    # room for one (the finite-bit points keep their REFRESH recovery).
    extra: dict[str, Any] = {"control_period_s": point.control_period_s, "seed": point.seed,
                             "protection": {"e2e": False}}
    coding: str | None = None
    kind: str | None = point.quantizer
    if kind == FLOAT32:
        coding, kind = FLOAT32, None  # the scenario's own input quantizer
    elif base.state_coding != "differential":
        coding = "differential"  # a quantizer kind means finite-bit codeword states
    if point.state_bits is not None:
        states = base.data["states"]
        extra["states"] = {
            "position_bits": point.state_bits,
            "velocity_bits": point.state_bits,
            "position_step": _scaled_step(
                states["position_step"], states["position_bits"], point.state_bits),
            "velocity_step": _scaled_step(
                states["velocity_step"], states["velocity_bits"], point.state_bits),
        }
    if point.quantizer == FLOAT32:
        if getattr(base, "event_triggered", False):
            extra.setdefault("states", {})["event_triggered"] = False  # float32 cannot
    elif point.event_triggered is not None:
        extra.setdefault("states", {})["event_triggered"] = point.event_triggered
    if point.omega is not None:
        extra["quantizer"] = {"omega": point.omega}
    if point.input_bits is not None:
        input_kind = base.quantizer_kind if kind is None else kind
        try:
            omega = omega_for_bits(input_kind, point.input_bits, **base.quantizer_params)
        except CanConsensusError as exc:
            raise type(exc)(f"sweep point {point.label()}: {exc}") from None
        extra["quantizer"] = {"omega": omega}
    if point.loss is not None:
        extra["faults"] = {"loss_state": point.loss}
    try:
        scenario = base.with_overrides(
            quantizer=kind, duration_s=point.duration_s, state_coding=coding, extra=extra
        )
        if point.followers is not None and point.followers != scenario.n_followers:
            scenario = with_followers(scenario, point.followers)
    except CanConsensusError as exc:
        raise type(exc)(f"sweep point {point.label()}: {exc}") from None
    return scenario


def scenario_grid(scenario: Scenario) -> SweepGrid:
    """The one-point grid of the scenario as it is (every axis at its own value).

    The state bits stay None: the scenario's own position *and* velocity
    codewords (which may differ in width), not both at the position width.
    """
    kind = FLOAT32 if scenario.state_coding == FLOAT32 else scenario.quantizer_kind
    return SweepGrid(
        quantizers=(kind,),
        state_bits=(None,),
        periods=(scenario.control_period_s,),
        seeds=(scenario.seed,),
    )


def build_grid(
    scenario: Scenario, axes: Mapping[str, Any] | None = None
) -> SweepGrid:
    """The grid of a sweep from the axes given (CLI flags, a study file).

    No axis given (``duration_s`` is not an axis): :func:`default_grid`.
    Otherwise each axis given is swept and every other axis keeps the
    scenario's own value (:func:`scenario_grid`): ``--state-bits 4,8``
    alone runs the scenario's quantizer at 4 and 8 bits.
    """
    fields = SweepGrid.__dataclass_fields__
    chosen = {k: v for k, v in (axes or {}).items() if k in fields and v is not None}
    swept = {k for k in chosen if k != "duration_s"}
    base = scenario_grid(scenario) if swept else default_grid(scenario)
    return SweepGrid(**{**{k: getattr(base, k) for k in fields}, **chosen})
