"""Scenarios: TOML files, validated, with two built in (``paper`` and ``single``).

Every error names the file, the key and what is wrong, e.g.
``paper.toml: quantizer.delta: must lie in (0, 1), got 1.5``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Any

from canconsensus.consensus.design import ZoomDesign, design_zoom
from canconsensus.consensus.graph import CommunicationGraph
from canconsensus.consensus.hanging_point import HangingPoint
from canconsensus.consensus.quantizers import QUANTIZER_NAMES, Quantizer, make_quantizer
from canconsensus.consensus.roles import Role, node_name
from canconsensus.consensus.statecodec import DifferentialCoding
from canconsensus.consensus.zoom import ZoomSchedule
from canconsensus.errors import CanConsensusError, ScenarioError, first_line
from canconsensus.files import loads_toml
from canconsensus.scenario.attacks import (
    SPOOFABLE,
    AttackPlan,
    Masquerade,
    ReplayAttack,
    SecocParams,
    Spoof,
    Strategy,
)
from canconsensus.scenario.faults import BusFault, FaultPlan, SilentInterval
from canconsensus.scenario.sections import KEYS, defaults

__all__ = ["BUILTIN_SCENARIOS", "STATE_CODINGS", "Scenario", "error_key", "load_scenario"]

BUILTIN_SCENARIOS = ("paper", "single")
#: The fastest CAN FD data phase a scenario may ask for (ISO 11898-2 transceivers: 8 Mbit/s
#: and some 12; 15 leaves room without accepting typos such as 20000000).
MAX_DATA_BITRATE = 15_000_000
STATE_CODINGS = ("differential", "float32", "exact")
# The wide codewords of the "exact" coding: one 8-byte STATE frame holds
# beta, flag and counter (13 bits) and two 25-bit innovations at 2**-22
# (times k) resolution: about 2.4e-7 m, with a range of 4 m per period at k = 1.
EXACT_CODING = DifferentialCoding(25, 25, 2.0**-22, 2.0**-22)

# The defaults a scenario is merged onto, and the allowed keys of each section (``""`` is
# the top level): both derived from the sections' dataclasses (see scenario.sections).
_DEFAULTS: dict[str, Any] = defaults()
_SECTIONS: dict[str, tuple[str, ...]] = KEYS


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = copy.deepcopy(base)
    for key, value in over.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


class _Checker:
    """Typed access to a scenario dict with errors naming ``source: key``."""

    def __init__(self, source: str, data: Mapping[str, Any]) -> None:
        self.source = source
        self.data = data

    def fail(self, key: str, message: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key}: {message}")

    def section(self, name: str) -> Mapping[str, Any]:
        value = self.data.get(name, {}) if name else self.data
        if not isinstance(value, Mapping):
            raise self.fail(name, f"must be a table, got {type(value).__name__}")
        for key in value:
            if key not in _SECTIONS[name]:
                where = f"{name}.{key}" if name else key
                allowed = ", ".join(_SECTIONS[name])
                raise self.fail(where, f"unknown key (expected one of: {allowed})")
        return value

    def get(self, section: str, key: str) -> Any:
        table = self.section(section)
        where = f"{section}.{key}" if section else key
        if key not in table:
            raise self.fail(where, "missing")
        return table[key]

    def number(self, section: str, key: str, *, positive: bool = False,
               minimum: float | None = None) -> float:
        where = f"{section}.{key}" if section else key
        return self.check_number(where, self.get(section, key), positive=positive,
                                 minimum=minimum)

    def check_number(self, where: str, value: Any, *, positive: bool = False,
                     minimum: float | None = None) -> float:
        """A finite number (not a boolean), > 0 or >= ``minimum`` if asked; ``where`` names it."""
        if (
            isinstance(value, bool)
            or not isinstance(value, int | float)
            or not math.isfinite(value)
        ):
            raise self.fail(where, f"must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise self.fail(where, f"must be > 0, got {value!r}")
        if minimum is not None and value < minimum:
            raise self.fail(where, f"must be >= {minimum}, got {value!r}")
        return float(value)

    def integer(self, section: str, key: str, lo: int, hi: int) -> int:
        value = self.get(section, key)
        where = f"{section}.{key}" if section else key
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise self.fail(where, f"must be an integer in {lo}..{hi}, got {value!r}")
        return value

    def boolean(self, section: str, key: str) -> bool:
        value = self.get(section, key)
        if not isinstance(value, bool):
            raise self.fail(f"{section}.{key}", f"must be true or false, got {value!r}")
        return value

    def choice(self, section: str, key: str, choices: tuple[str, ...]) -> str:
        value = self.get(section, key)
        if value not in choices:
            raise self.fail(
                f"{section}.{key}", f"must be one of {', '.join(choices)}; got {value!r}"
            )
        return str(value)

    def numbers(self, section: str, key: str, length: int) -> tuple[float, ...]:
        value = self.get(section, key)
        where = f"{section}.{key}"
        if not isinstance(value, list) or len(value) != length:
            raise self.fail(where, f"must be a list of {length} numbers, got {value!r}")
        for x in value:
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise self.fail(where, f"must hold finite numbers, got {x!r}")
        return tuple(float(x) for x in value)


def error_key(exc: ScenarioError, source: str) -> tuple[str, str] | None:
    """(key, what is wrong) of an error about one key of scenario ``source``, as
    :meth:`_Checker.fail` words it (``SOURCE: KEY: WHY``); None for any other error. For
    callers that reword it: an override flag names itself rather than the key it set."""
    prefix = f"{source}: "
    text = str(exc)
    if not text.startswith(prefix):
        return None
    key, _, why = text[len(prefix):].partition(":")
    return key, why


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Build with :func:`load_scenario` or :meth:`from_dict`."""

    data: dict[str, Any]  # the merged, validated dict (what to_toml writes)
    source: str
    name: str
    duration_s: float
    control_period_s: float
    seed: int
    graph: CommunicationGraph
    leader_position: float
    leader_velocity: float
    positions: tuple[float, ...]
    velocities: tuple[float, ...]
    quantizer_kind: str
    quantizer_params: dict[str, Any]
    zoom_enabled: bool
    k0: float
    eps: float
    theta: float
    zoom_out_steps: int
    psi_override: float | None
    pi_override: float | None
    state_coding: str
    event_triggered: bool
    heartbeat_steps: int
    differential: DifferentialCoding
    sensor_position_resolution: float
    sensor_velocity_resolution: float
    sensor_position_bits: int
    sensor_velocity_bits: int
    points: tuple[HangingPoint, ...]
    bitrate: int
    plant_io: str
    fd: bool
    data_bitrate: int
    brs: bool
    settling_tolerance: float
    e2e: bool
    refresh_steps: int
    timeout_steps: int
    faults: FaultPlan
    secoc: SecocParams | None
    attacks: AttackPlan

    # -- construction ---------------------------------------------------
    @classmethod
    def from_dict(cls, raw: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
        data = _merge(_DEFAULTS, raw)
        raw_q = raw.get("quantizer", {})
        if isinstance(raw_q, Mapping) and "rho" in raw_q and "delta" not in raw_q:
            data["quantizer"].pop("delta", None)  # rho replaces the default delta
        c = _Checker(source, data)
        c.section("")
        name = c.get("", "name")
        if not isinstance(name, str) or not name:
            raise c.fail("name", "must be a non-empty string")
        if (name in (".", "..") or any(ch in name for ch in '/\\') or not name.isprintable()
                or name != name.strip()):
            raise c.fail("name", f"must be a plain name (it names the output folder), got {name!r}")
        if not isinstance(c.get("", "description"), str):
            raise c.fail("description", "must be a string")
        duration = c.number("", "duration_s", positive=True)
        period = c.number("", "control_period_s", positive=True)
        if period > duration:
            raise c.fail("control_period_s", f"longer than duration_s ({period} > {duration})")
        if duration / period > 10_000_000:
            raise c.fail("duration_s", "more than 10,000,000 control periods")
        seed = c.integer("", "seed", 0, 2**63 - 1)

        c.section("graph")
        n = c.integer("graph", "followers", 1, 120)
        edges = c.get("graph", "edges")
        if not isinstance(edges, list):
            raise c.fail("graph.edges", "must be a list of [source, destination] pairs")
        for edge in edges:
            if (
                not isinstance(edge, list) or len(edge) != 2
                or any(isinstance(x, bool) or not isinstance(x, int) for x in edge)
            ):
                raise c.fail("graph.edges", f"each edge must be a [source, destination] pair "
                             f"of node numbers, got {edge!r}")
        try:
            graph = CommunicationGraph.from_edges(n, edges)
        except (CanConsensusError, TypeError) as exc:
            raise c.fail("graph.edges", str(exc)) from None

        c.section("initial")
        x10 = c.number("initial", "leader_position")
        x20 = c.number("initial", "leader_velocity")
        x1 = c.numbers("initial", "positions", n)
        x2 = c.numbers("initial", "velocities", n)

        q = c.section("quantizer")
        kind = c.choice("quantizer", "kind", QUANTIZER_NAMES)
        qparams = {key: q[key] for key in q if key != "kind"}
        for key, value in qparams.items():
            # numbers only (omega may also be "derived"): the compiled quantizers take
            # their parameters typed, and a list or a string there is a TypeError
            if key == "omega" and value == "derived":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise c.fail(f"quantizer.{key}", f"must be a number, got {value!r}")
        try:
            make_quantizer(kind, **qparams)
        except CanConsensusError as exc:
            raise c.fail("quantizer", str(exc)) from None

        z = c.section("zoom")
        enabled = c.get("zoom", "enabled")
        if not isinstance(enabled, bool):
            raise c.fail("zoom.enabled", f"must be true or false, got {enabled!r}")
        k0 = c.number("zoom", "k0", positive=True)
        eps = c.number("zoom", "eps", positive=True)
        theta = c.number("zoom", "theta", positive=True)
        zoom_out = c.integer("zoom", "zoom_out_steps", 1, 64)
        psi = c.number("zoom", "psi", positive=True) if "psi" in z else None
        pi = c.number("zoom", "pi", positive=True) if "pi" in z else None
        if pi is not None and pi >= 1:
            raise c.fail("zoom.pi", f"must lie in (0, 1), got {pi}")

        c.section("states")
        coding = c.choice("states", "coding", STATE_CODINGS)
        coding_args = (
            c.integer("states", "position_bits", 2, 32),
            c.integer("states", "velocity_bits", 2, 32),
            c.number("states", "position_step", positive=True),
            c.number("states", "velocity_step", positive=True),
        )
        try:
            differential = DifferentialCoding(*coding_args)
        except CanConsensusError as exc:
            raise c.fail("states", str(exc)) from None
        if coding == "exact":
            differential = EXACT_CODING
        if (
            coding == "differential"
            and differential.position_bits + differential.velocity_bits > 51
        ):
            raise c.fail(
                "states", "position_bits + velocity_bits must fit 51 bits (one 8-byte frame)"
            )

        event = c.get("states", "event_triggered")
        if not isinstance(event, bool):
            raise c.fail("states.event_triggered", f"must be true or false, got {event!r}")
        if event and coding == "float32":
            raise c.fail("states.event_triggered", "needs differential or exact coding "
                         "(it suppresses frames whose innovation codewords are zero)")
        heartbeat = c.integer("states", "heartbeat_steps", 1, 65535)

        c.section("sensor")
        s_pr = c.number("sensor", "position_resolution", positive=True)
        s_vr = c.number("sensor", "velocity_resolution", positive=True)
        s_pb = c.integer("sensor", "position_bits", 2, 32)
        s_vb = c.integer("sensor", "velocity_bits", 2, 32)
        _check_sensor_range(c, "position", s_pr, s_pb,
                            max(abs(x10) + abs(x20) * duration, *(abs(x) for x in x1)),
                            "the initial positions and the leader's path")
        _check_sensor_range(c, "velocity", s_vr, s_vb, max(abs(x20), *(abs(v) for v in x2)),
                            "the initial velocities")

        p = c.section("plant")
        base = {key: p[key] for key in p if key != "points"}
        overrides = p.get("points", [{}] * (n + 1))
        if not isinstance(overrides, list) or len(overrides) != n + 1:
            raise c.fail("plant.points", f"must be a list of {n + 1} tables (leader first)")
        points = []
        for i, extra in enumerate(overrides):
            if not isinstance(extra, Mapping):
                raise c.fail(f"plant.points[{i}]", "must be a table")
            merged = {**base, **extra}
            for key, value in merged.items():
                if key not in _SECTIONS["plant"] or key == "points":
                    raise c.fail(f"plant.points[{i}].{key}", "unknown key")
                if isinstance(value, bool) or not isinstance(value, int | float):
                    raise c.fail(f"plant.points[{i}].{key}", f"must be a number, got {value!r}")
            try:
                points.append(HangingPoint(**{k: float(v) for k, v in merged.items()}))
            except CanConsensusError as exc:
                raise c.fail(f"plant.points[{i}]", str(exc)) from None

        c.section("can")
        bitrate = c.integer("can", "bitrate", 1000, 1_000_000)
        plant_io = c.choice("can", "plant_io", ("shared", "separate"))
        fd = c.boolean("can", "fd")
        brs = c.boolean("can", "brs")
        data_bitrate = c.integer("can", "data_bitrate", 1000, MAX_DATA_BITRATE)
        if fd and brs and data_bitrate < bitrate:
            raise c.fail("can.data_bitrate", f"must be >= can.bitrate ({bitrate}) with "
                         f"can.brs = true, got {data_bitrate}")
        c.section("metrics")
        tol = c.number("metrics", "settling_tolerance", positive=True)

        c.section("protection")
        e2e = c.boolean("protection", "e2e")
        if e2e and coding != "differential":
            raise c.fail("protection.e2e", "needs states.coding = 'differential' "
                         "(float32 and exact STATE frames leave no room for CRC and counter)")
        refresh = c.integer("protection", "refresh_steps", 0, 65535)
        if refresh and coding == "float32":
            raise c.fail("protection.refresh_steps", "float32 states are absolute already")
        timeout = c.integer("protection", "timeout_steps", 1, 65535)
        faults = _fault_plan(c, n, duration)
        secoc = _secoc(c, fd, n)
        attacks = _attack_plan(c, n)

        scenario = cls(
            data=data, source=source, name=name, duration_s=duration, control_period_s=period,
            seed=seed, graph=graph, leader_position=x10, leader_velocity=x20, positions=x1,
            velocities=x2, quantizer_kind=kind, quantizer_params=qparams, zoom_enabled=enabled,
            k0=k0, eps=eps, theta=theta, zoom_out_steps=zoom_out, psi_override=psi,
            pi_override=pi, state_coding=coding, event_triggered=event,
            heartbeat_steps=heartbeat, differential=differential,
            sensor_position_resolution=s_pr, sensor_velocity_resolution=s_vr,
            sensor_position_bits=s_pb, sensor_velocity_bits=s_vb, points=tuple(points),
            bitrate=bitrate, plant_io=plant_io, fd=fd, data_bitrate=data_bitrate, brs=brs,
            settling_tolerance=tol,
            e2e=e2e, refresh_steps=refresh, timeout_steps=timeout, faults=faults,
            secoc=secoc, attacks=attacks,
        )
        if enabled:
            scenario.zoom_design  # noqa: B018 - validate the design eagerly
        return scenario

    def with_overrides(
        self,
        *,
        quantizer: str | None = None,
        zoom: bool | None = None,
        duration_s: float | None = None,
        state_coding: str | None = None,
        event_triggered: bool | None = None,
        extra: Mapping[str, Any] | None = None,
    ) -> Scenario:
        """A copy with CLI-style overrides applied (validated again)."""
        data = copy.deepcopy(self.data)
        if quantizer is not None:
            data["quantizer"]["kind"] = quantizer
        if zoom is not None:
            data["zoom"]["enabled"] = zoom
        if duration_s is not None:
            data["duration_s"] = duration_s
        if state_coding is not None:
            data["states"]["coding"] = state_coding
            if state_coding != "differential":
                # float32 and exact STATE frames have no room for the E2E header,
                # and float32 states are absolute: no refresh either.
                data["protection"]["e2e"] = False
                if state_coding == "float32":
                    data["protection"]["refresh_steps"] = 0
        if event_triggered is not None:
            data["states"]["event_triggered"] = event_triggered
        if extra:
            data = _merge(data, extra)
        return Scenario.from_dict(data, self.source)

    # -- derived --------------------------------------------------------
    @property
    def n_followers(self) -> int:
        return self.graph.n_followers

    @property
    def n_steps(self) -> int:
        """Control periods in the run; the run visits steps 0..n_steps inclusive."""
        return round(self.duration_s / self.control_period_s)

    def make_quantizer(self) -> Quantizer:
        return make_quantizer(self.quantizer_kind, **self.quantizer_params)

    @cached_property
    def zoom_design(self) -> ZoomDesign:
        """The Lyapunov design; a :class:`ScenarioError` naming the file if it has none."""
        try:
            omega = self.make_quantizer_omega()
            m_range = float(self.quantizer_params["M"])
            return design_zoom(self.graph.lbar(), omega, m_range, self.eps, self.theta)
        except (CanConsensusError, ArithmeticError) as exc:  # overflow on extreme eps/theta
            text = first_line(exc)
            if isinstance(exc, ArithmeticError):
                text = f"no design for eps = {self.eps!r}, theta = {self.theta!r} ({text})"
            raise ScenarioError(f"{self.source}: zoom: {text}") from None

    def make_quantizer_omega(self) -> float:
        """The omega the design uses (resolves ``"derived"``), whatever the quantizer kind."""
        adaptive = make_quantizer("adaptive", **self.quantizer_params)
        return float(adaptive.omega)  # type: ignore[attr-defined]

    @property
    def psi(self) -> float:
        return self.psi_override if self.psi_override is not None else self.zoom_design.psi

    @property
    def pi(self) -> float:
        return self.pi_override if self.pi_override is not None else self.zoom_design.pi

    def make_zoom(self) -> ZoomSchedule:
        if not self.zoom_enabled:
            return ZoomSchedule(self.k0, 0.5, 1.0, self.control_period_s, enabled=False)
        return ZoomSchedule(
            self.k0, self.pi, self.psi, self.control_period_s, zoom_out_steps=self.zoom_out_steps
        )

    def to_toml(self) -> str:
        return dump_toml(self.data)


def _check_sensor_range(
    c: _Checker, what: str, resolution: float, bits: int, reach: float, of: str
) -> None:
    """A SENSOR field of ``bits`` signed bits at ``resolution`` must hold what it measures."""
    full = resolution * (2 ** (bits - 1) - 1)
    if not math.isfinite(full):
        raise c.fail(f"sensor.{what}_resolution", f"too coarse, got {resolution!r}")
    if full < reach:
        raise c.fail(
            f"sensor.{what}_resolution",
            f"{bits} bits at {resolution:g} cover only +-{full:g}, but {of} reach {reach:g} "
            f"(raise sensor.{what}_bits or the resolution)",
        )


def _secoc(c: _Checker, fd: bool, n_followers: int) -> SecocParams | None:
    raw = c.get("protection", "secoc")
    if raw is False:
        return None
    where = "protection.secoc"
    if raw is True:
        raw = {}
    if not isinstance(raw, Mapping) or not set(raw) <= {"mac_bits", "freshness_bits"}:
        raise c.fail(where, "must be false or a table {mac_bits, freshness_bits}")
    params = SecocParams(**dict(raw.items()))
    for key, lo, hi in (("mac_bits", 8, 128), ("freshness_bits", 4, 32)):
        value = getattr(params, key)
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise c.fail(f"{where}.{key}", f"must be an integer in {lo}..{hi}, got {value!r}")
    if not fd:
        raise c.fail(where, f"needs can.fd = true: a {params.mac_bits}-bit MAC and "
                     f"{params.freshness_bits}-bit freshness do not fit beside the fields "
                     "of a classic 8-byte frame (--secoc sets both)")
    # The freshness value is the sender's step and a counter of its frames within the step
    # (network/secoc.py). The plant sends a SYNC and a SENSOR per agent each step; the
    # counter needs a value for each, and the truncated freshness sent must tell apart the
    # 2 steps behind and 1 ahead a receiver accepts: 2 << counter_bits values each way.
    frames = n_followers + 2
    counter_bits = max(4, (frames - 1).bit_length())
    if params.freshness_bits < counter_bits + 2:
        raise c.fail(f"{where}.freshness_bits", (
            f"{params.freshness_bits} bits cannot tell apart the steps a receiver accepts "
            f"when a sender numbers {2 ** counter_bits} frames a step (the plant sends "
            f"{frames}): at least {counter_bits + 2}"))
    return dataclasses.replace(params, counter_bits=counter_bits)


def _attack_plan(c: _Checker, n_followers: int) -> AttackPlan:
    c.section("attacks")
    agents = {Role.LEADER, *[node_name(Role.FOLLOWER, i) for i in range(1, n_followers + 1)]}

    def tables(key: str, keys: set[str], optional: frozenset[str] = frozenset()) -> list[Any]:
        entries = c.get("attacks", key)
        if not isinstance(entries, list):
            raise c.fail(f"attacks.{key}", f"must be a list of {{{', '.join(sorted(keys))}}} "
                         "tables")
        for k, entry in enumerate(entries):
            if not isinstance(entry, Mapping) or not keys <= set(entry) <= keys | optional:
                raise c.fail(f"attacks.{key}[{k}]", f"must be a table with "
                             f"{', '.join(sorted(keys))}")
        return entries

    spoofs = []
    for k, e in enumerate(tables("spoof", {"class", "node", "start_s", "duration_s"},
                                 frozenset({"strategy", "bias"}))):
        where = f"attacks.spoof[{k}]"
        if e["class"] not in SPOOFABLE:
            raise c.fail(f"{where}.class", f"must be one of {', '.join(SPOOFABLE)}")
        # whose identifier: SYNC the plant's; CMD a follower's; STATE, REFRESH and SENSOR
        # (the plant's measurement of that hanging point) an agent's
        owners = ({"plant"} if e["class"] == "SYNC" else
                  agents - {Role.LEADER} if e["class"] == "CMD" else agents)
        if e["node"] not in owners:
            raise c.fail(f"{where}.node", f"{e['class']} frames are sent under the ID of "
                         f"{', '.join(sorted(owners))}")
        for key in ("start_s", "duration_s"):
            c.check_number(f"{where}.{key}", e[key], minimum=0.0)
        strategy = e.get("strategy", Strategy.BIAS)
        if strategy not in tuple(Strategy):
            raise c.fail(f"{where}.strategy", f"must be one of {', '.join(Strategy)}")
        bias = e.get("bias")
        if bias is not None:
            bias = c.check_number(f"{where}.bias", bias)
        spoofs.append(Spoof(str(e["class"]), str(e["node"]), float(e["start_s"]),
                            float(e["duration_s"]), Strategy(strategy), bias))
    replays = []
    for k, e in enumerate(tables("replay", {"start_s", "duration_s", "at_s"})):
        where = f"attacks.replay[{k}]"
        for key in ("start_s", "duration_s", "at_s"):
            c.check_number(f"{where}.{key}", e[key], minimum=0.0)
        if float(e["at_s"]) < float(e["start_s"]) + float(e["duration_s"]):
            raise c.fail(f"{where}.at_s", "frames are sent again after they were captured: "
                         "at_s must be >= start_s + duration_s")
        replays.append(ReplayAttack(float(e["start_s"]), float(e["duration_s"]),
                                    float(e["at_s"])))
    masquerades = []
    for k, e in enumerate(tables("masquerade", {"node", "start_s"})):
        where = f"attacks.masquerade[{k}]"
        if e["node"] not in agents - {Role.LEADER}:
            raise c.fail(f"{where}.node", "must be a follower (follower_1, ...)")
        c.check_number(f"{where}.start_s", e["start_s"], minimum=0.0)
        masquerades.append(Masquerade(str(e["node"]), float(e["start_s"])))
    return AttackPlan(tuple(spoofs), tuple(replays), tuple(masquerades))


def _fault_plan(c: _Checker, n_followers: int, run_s: float = math.inf) -> FaultPlan:
    c.section("faults")
    probability = {}
    for key in ("loss", "loss_sync", "loss_state", "loss_cmd", "loss_sensor", "corrupt"):
        p = c.number("faults", key, minimum=0.0)
        if p > 1:
            raise c.fail(f"faults.{key}", f"a probability must lie in [0, 1], got {p}")
        probability[key] = p
    loss = {kind: probability[f"loss_{kind.lower()}"] or probability["loss"]
            for kind in ("SYNC", "STATE", "CMD", "SENSOR")}
    burst = c.integer("faults", "burst_length", 1, 10_000)
    bits = c.integer("faults", "corrupt_bits", 1, 64)
    silent_raw = c.get("faults", "silent")
    if not isinstance(silent_raw, list):
        raise c.fail("faults.silent", "must be a list of {node, start_s, duration_s} tables")
    nodes = {Role.LEADER, *[node_name(Role.FOLLOWER, i) for i in range(1, n_followers + 1)]}
    silent = []
    for k, entry in enumerate(silent_raw):
        where = f"faults.silent[{k}]"
        if not isinstance(entry, Mapping) or set(entry) != {"node", "start_s", "duration_s"}:
            raise c.fail(where, "must be a table with node, start_s and duration_s")
        if not isinstance(entry["node"], str) or entry["node"] not in nodes:
            raise c.fail(f"{where}.node", f"must be one of {', '.join(sorted(nodes))}")
        for key in ("start_s", "duration_s"):
            c.check_number(f"{where}.{key}", entry[key], minimum=0.0)
        silent.append(SilentInterval(entry["node"], float(entry["start_s"]),
                                     float(entry["duration_s"])))
    bus_faults = []
    for section, keys, node_choices in (
        ("babble", {"start_s", "duration_s"}, None),
        ("bus_off", {"node", "start_s"}, nodes | {"plant"}),
    ):
        entries = c.get("faults", section)
        if not isinstance(entries, list):
            raise c.fail(f"faults.{section}", f"must be a list of {{{', '.join(sorted(keys))}}}"
                         " tables")
        for k, entry in enumerate(entries):
            where = f"faults.{section}[{k}]"
            if not isinstance(entry, Mapping) or set(entry) != keys:
                raise c.fail(where, f"must be a table with {', '.join(sorted(keys))}")
            if node_choices is not None and (
                not isinstance(entry["node"], str) or entry["node"] not in node_choices
            ):
                raise c.fail(f"{where}.node", f"must be one of {', '.join(sorted(node_choices))}")
            for key in sorted(keys - {"node"}):
                c.check_number(f"{where}.{key}", entry[key], minimum=0.0)
            start = float(entry["start_s"])
            length = float(entry.get("duration_s", 0.0))
            if section == "babble":
                # The babbler queues its frames at once; frames past the end of the run
                # are never sent, so a babble is cut at the run's end (not queued for ever).
                length = min(length, max(0.0, run_s - start))
            bus_faults.append(BusFault(
                section, str(entry.get("node", "babbler")), start, length,
            ))
    delay = c.number("faults", "delay_s", minimum=0.0)
    jitter = c.number("faults", "jitter_s", minimum=0.0)
    if delay + jitter >= run_s:  # no frame would reach the bus before the run ends
        key = "faults.delay_s" if delay >= run_s else "faults.jitter_s"
        raise c.fail(key, f"delay_s + jitter_s must be shorter than the run ({run_s:g} s), "
                     f"got {delay:g} + {jitter:g}")
    return FaultPlan(loss=loss, burst_length=burst, corrupt=probability["corrupt"],
                     corrupt_bits=bits, silent=tuple(silent), bus=tuple(bus_faults),
                     delay_s=delay, jitter_s=jitter)


def load_scenario(spec: str | Path) -> Scenario:
    """Load a built-in scenario by name (``paper``, ``single``) or a TOML file."""
    text: str
    source: str
    if isinstance(spec, str) and spec in BUILTIN_SCENARIOS:
        source = f"{spec}.toml"
        text = resources.files("canconsensus.scenario.builtin").joinpath(source).read_text("utf-8")
    else:
        path = Path(spec)
        source = str(path)
        if path.is_dir():
            raise ScenarioError(f"{source}: is a folder, not a scenario file")
        # Not is_file(): a FIFO or a shell's process substitution, <(...), is read as cat
        # reads it (the nodes of --processes get a copy written to their run folder).
        if not path.exists():
            names = ", ".join(BUILTIN_SCENARIOS)
            raise ScenarioError(f"{source}: no such scenario file (built-in scenarios: {names})")
        try:
            text = path.read_text("utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ScenarioError(f"{source}: cannot read: {exc}") from None
    return Scenario.from_dict(loads_toml(text, source, ScenarioError), source)


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {type(value).__name__} to TOML")


def dump_toml(data: Mapping[str, Any]) -> str:
    """Write a scenario dict as TOML.

    Written by hand because the standard library reads TOML but does not
    write it, and a scenario (scalars, lists, one level of tables) is small.
    """
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, Mapping)]
    for key, value in data.items():
        if isinstance(value, Mapping):
            lines.append(f"\n[{key}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in value.items())
    return "\n".join(lines) + "\n"


def with_followers(base: Scenario, n_followers: int) -> Scenario:
    """``base`` grown (or shrunk) to ``n_followers`` followers on a two-way chain.

    The leader talks to the first and the last follower, neighbours along the
    chain listen to each other both ways (the paper's graph for N = 3).
    Initial states repeat the base scenario's pattern. Scaling studies and
    sweeps over the number of followers use it.
    """
    if n_followers < 1:
        raise ScenarioError(f"{base.source}: graph.followers: must be >= 1, got {n_followers}")
    n = n_followers
    edges = [[0, 1]] + ([[0, n]] if n > 1 else [])
    for i in range(1, n):
        edges += [[i, i + 1], [i + 1, i]]
    data = copy.deepcopy(base.data)
    data["name"] = f"{base.name}-n{n}"
    data["graph"] = {"followers": n, "edges": edges}
    pos, vel = list(base.positions), list(base.velocities)
    data["initial"]["positions"] = [pos[i % len(pos)] for i in range(n)]
    data["initial"]["velocities"] = [vel[i % len(vel)] for i in range(n)]
    data["plant"].pop("points", None)
    return Scenario.from_dict(data, base.source)
