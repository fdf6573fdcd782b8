"""The grid of a sweep: its axes, its points, and the scenario each point runs."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from itertools import product
from typing import Any

from canconsensus.consensus.quantizers import QUANTIZER_NAMES, omega_for_bits
from canconsensus.errors import CanConsensusError
from canconsensus.scenario.attacks import SecocParams
from canconsensus.scenario.model import MAX_DATA_BITRATE, Scenario, with_followers

FLOAT32 = "float32"
#: The ``can`` axis: classic CAN, or CAN FD (``[can] fd = true``) at the data bitrates of
#: the ``data_bitrate`` axis.
CAN_MODES = ("classic", "fd")
#: What a scenario accepts as ``can.data_bitrate`` (bit/s).
DATA_BITRATE_RANGE = (1000, MAX_DATA_BITRATE)
#: The ``secoc`` axis's "on" on a scenario without SecOC of its own: ``run --secoc``'s
#: 24-bit MAC and 8-bit freshness (32 bits after every payload).
SECOC_DEFAULT = {"mac_bits": SecocParams().mac_bits,
                 "freshness_bits": SecocParams().freshness_bits}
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
    can: tuple[str | None, ...] = (None,)  # None: the scenario's own (classic or FD)
    data_bitrate: tuple[int | None, ...] = (None,)  # None: the scenario's own; FD points only
    secoc: tuple[bool | None, ...] = (None,)  # None: the scenario's own; on forces FD
    duration_s: float | None = None  # None: the scenario's own duration

    def __post_init__(self) -> None:
        for name in ("quantizers", "state_bits", "periods", "seeds", "omegas", "input_bits",
                     "followers", "event_triggered", "loss", "can", "data_bitrate",
                     "secoc"):
            if not getattr(self, name):
                raise CanConsensusError(f"sweep: {name}: needs at least one value")
        for mode in self.can:
            if mode is not None and mode not in CAN_MODES:
                raise CanConsensusError(
                    f"sweep: can: unknown mode {mode!r}; choose from {', '.join(CAN_MODES)}"
                )
        for on in self.secoc:
            if on is not None and not isinstance(on, bool):
                raise CanConsensusError(f"sweep: secoc: must hold true or false, got {on!r}")
        if True in self.secoc and set(self.can) == {"classic"}:
            raise CanConsensusError(
                "sweep: secoc: SecOC points run CAN FD (the MAC and freshness value do not "
                "fit beside a classic 8-byte frame's fields), but can holds classic only: "
                "add fd"
            )
        lo, hi = DATA_BITRATE_RANGE
        for rate in self.data_bitrate:
            if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int)
                                     or not lo <= rate <= hi):
                raise CanConsensusError(
                    f"sweep: data_bitrate: must hold integers in {lo}..{hi} (bit/s), "
                    f"got {rate!r}"
                )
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
        # classic CAN has no data phase: one classic setup, however many data bitrates
        can_setups = list(dict.fromkeys((mode, None if mode == "classic" else rate)
                                        for mode in self.can for rate in self.data_bitrate))
        # SecOC needs FD: no classic point with SecOC on (classic-off, fd-off, fd-on)
        setups = [(mode, rate, on) for mode, rate in can_setups for on in self.secoc
                  if not (on and mode == "classic")]
        head = product(self.quantizers, self.state_bits, self.event_triggered, self.periods,
                       self.omegas, self.input_bits)
        tail = list(product(self.followers, self.loss, setups, self.seeds))
        for (kind, bits, event, period, omega, in_bits), (followers, loss, (mode, rate, on),
                                                          seed) in product(head, tail):
            f32 = kind == FLOAT32
            out.append(SweepPoint(
                quantizer=kind, state_bits=None if f32 else bits,
                event_triggered=None if f32 else event, control_period_s=period, seed=seed,
                omega=omega, input_bits=in_bits, followers=followers,
                duration_s=self.duration_s, loss=loss, can=mode, data_bitrate=rate,
                secoc=on,
            ))
        # float32 ignores bits and events: drop its repeats
        return list(dict.fromkeys(out))

    def as_dict(self) -> dict[str, Any]:
        return {
            "quantizers": list(self.quantizers), "state_bits": list(self.state_bits),
            "periods": list(self.periods), "seeds": list(self.seeds),
            "omegas": list(self.omegas), "input_bits": list(self.input_bits),
            "followers": list(self.followers),
            "event_triggered": list(self.event_triggered), "loss": list(self.loss),
            "can": list(self.can), "data_bitrate": list(self.data_bitrate),
            "secoc": list(self.secoc), "duration_s": self.duration_s,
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
    can: str | None = None  # "classic", "fd"; None: the scenario's own
    data_bitrate: int | None = None  # FD's data phase (bit/s); None: the scenario's own
    secoc: bool | None = None  # SecOC on (and so FD) or off; None: the scenario's own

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
        if self.can is not None:
            parts.append(self.can)
        if self.data_bitrate is not None:
            parts.append(f"data={rate_text(self.data_bitrate)}bit/s")
        if self.secoc is not None:
            parts.append("secoc" if self.secoc else "no-secoc")
        parts.append(f"seed={self.seed}")
        return " ".join(parts)


def rate_text(bitrate: float, space: str = "") -> str:
    """A bitrate, short: 2M, 2.5M, 500k (bit/s); ``space`` goes before the prefix
    (``rate_text(2e6, " ") + "bit/s"``: 2 Mbit/s)."""
    if bitrate >= 1e6:
        return f"{bitrate / 1e6:g}{space}M"
    if bitrate >= 1e3:
        return f"{bitrate / 1e3:g}{space}k"
    return f"{bitrate:g}{space}"


def point_is_fd(base: Scenario, point: SweepPoint) -> bool:
    """Whether a point runs CAN FD: SecOC on, else its ``can`` value, else the base
    scenario's own."""
    if point.secoc:
        return True
    return point.can == "fd" if point.can is not None else bool(base.fd)


def secoc_params(base: Scenario) -> dict[str, int]:
    """What a SecOC "on" point sets ``protection.secoc`` to: the base scenario's own MAC
    and freshness widths if it has SecOC, else :data:`SECOC_DEFAULT` (24 and 8 bits)."""
    own = getattr(base, "secoc", None)
    if own is None:
        return dict(SECOC_DEFAULT)
    return {"mac_bits": own.mac_bits, "freshness_bits": own.freshness_bits}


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
    can: dict[str, Any] = {}
    if point.can is not None:
        can["fd"] = point.can == "fd"
    if point.secoc is not None:
        if point.secoc and point.can == "classic":
            raise CanConsensusError(f"sweep point {point.label()}: SecOC needs CAN FD, "
                                    "not classic CAN")
        extra["protection"]["secoc"] = secoc_params(base) if point.secoc else False
        if point.secoc:
            can["fd"] = True  # the authenticator does not fit a classic frame
    if point.data_bitrate is not None and point_is_fd(base, point) and base.brs:
        # classic CAN has no data phase, FD without BRS sends it at can.bitrate: ignored
        can["data_bitrate"] = point.data_bitrate
    if can:
        extra["can"] = can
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

    A data bitrate needs FD points with a bit-rate switch: ``data_bitrate`` with ``can``
    classic alone, without ``can`` (or SecOC on) on a classic scenario, or on a scenario
    with ``can.brs = false`` is an error (it would change nothing).

    SecOC on needs CAN FD, so a ``secoc`` point that is on always runs FD: with ``can``
    classic and fd, ``secoc`` off and on gives classic-off, fd-off and fd-on (no
    classic-on); with ``can`` classic alone it is an error. Without a ``can`` axis on a
    classic scenario, ``secoc`` with on runs every point on FD (``can`` = fd), the off
    points too, so that each on point has its like-for-like off point (the cost of
    authentication, not of FD's frame format); give ``can`` classic,fd to keep classic
    points as well.
    """
    fields = SweepGrid.__dataclass_fields__
    chosen = {k: v for k, v in (axes or {}).items() if k in fields and v is not None}
    swept = {k for k in chosen if k != "duration_s"}
    base = scenario_grid(scenario) if swept else default_grid(scenario)
    if True in chosen.get("secoc", ()) and "can" not in chosen and not scenario.fd:
        chosen["can"] = ("fd",)  # like for like: the off points on FD too
    grid = SweepGrid(**{**{k: getattr(base, k) for k in fields}, **chosen})
    if any(rate is not None for rate in grid.data_bitrate):
        if not any(mode == "fd" or (mode is None and scenario.fd) for mode in grid.can):
            raise CanConsensusError(
                "sweep: data_bitrate: needs CAN FD points (--can fd or can = [\"fd\"], "
                "or can.fd = true in the scenario)"
            )
        if not scenario.brs:
            raise CanConsensusError(
                "sweep: data_bitrate: the scenario has can.brs = false, so FD data phases "
                "run at can.bitrate and a data bitrate changes nothing"
            )
    return grid
