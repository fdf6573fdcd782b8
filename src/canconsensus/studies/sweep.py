"""Bandwidth-versus-accuracy sweeps: a grid of scenarios, each run over CAN.

Every point of a sweep is one full co-simulation on python-can's virtual bus
(:func:`canconsensus.sim.lockstep.run_cosim`, never the bus-free reference), so its
bits per second are bits on the wire, stuffing included.

The axes
--------
* ``quantizers``: input quantizer kinds (``adaptive``, ``dynamic-uniform``,
  ``logarithmic``, ``uniform``, ``hysteresis``) and the pseudo-kind
  ``float32``: the naive baseline, states as plain 32-bit floats
  (``states.coding = "float32"``) with the scenario's own input quantizer.
* ``state_bits``: width of both state codewords (position and velocity) of
  the differential coding. The codeword steps scale with the width so that
  the codeword *range* stays the scenario's own:
  ``step = scenario_step * 2**(scenario_bits - bits)`` (for the paper
  scenario, 12 bits at 1 mm: ``step = 0.001 * 2**(12 - bits)``). It does not
  apply to ``float32`` points. ``None`` (the value when the axis is not
  swept) keeps the scenario's own position and velocity codewords. Each row
  reports ``state_bits`` and ``velocity_bits`` (the state codewords) apart
  from ``input_bits``, the input codeword of the CMD frame.
* ``periods``: the control period h (s), i.e. the message rate.
* ``seeds``: the scenario seed. It seeds the fault injection only: without
  faults (``loss``), seeds give identical figures.
* ``event_triggered``: event-triggered STATE transmission on or off
  (``states.event_triggered``: a frame whose innovation codewords are both
  zero is not sent, but for heartbeats). float32 points never use it.
* ``omegas``: the input quantizer's uniform step omega (``quantizer.omega``;
  it also changes the zoom design, psi and pi).
* ``input_bits``: the width of the input codeword (the CMD frame's ``Q``),
  apart from the state codewords: each width runs the finest omega whose
  codebook fits it (:func:`canconsensus.consensus.quantizers.omega_for_bits`; the
  quantizers with a uniform part only). It sets omega, so it and ``omegas``
  are not swept together.
* ``followers``: the number of followers N, by
  :func:`canconsensus.scenario.with_followers`: the paper's graph,
  generalised (the leader talks to followers 1 and N, followers i and i + 1
  are linked both ways); the initial states repeat the scenario's own
  lists. The scenario's own N leaves it unchanged. Longer chains need a
  wider quantizer range M for the zoom design (an error says so).
* ``loss``: the probability that a STATE frame is lost
  (``faults.loss_state``, as ``canconsensus run --loss``); the losses are
  drawn from the scenario seed, so with loss the seeds axis matters.

A point is identified by a stable hash of the scenario it runs (every
parameter, after the overrides), so two grid entries that run the same
scenario are one point, and a point's result file ``points/<id>.json``
stays valid across reruns: a rerun skips every point that has one.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import hashlib
import io
import json
import math
import multiprocessing
import os
import signal
import time
import tomllib
from collections.abc import Callable, Iterable, Mapping, Sequence
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from itertools import product
from pathlib import Path
from typing import Any, TextIO

from canconsensus.consensus.quantizers import MAX_INPUT_BITS, QUANTIZER_NAMES, omega_for_bits
from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.files import write_json
from canconsensus.scenario.model import Scenario, load_scenario, with_followers
from canconsensus.studies.pareto import pareto_front

__all__ = [
    "DEFAULT_TARGET_ERROR",
    "SWEEP_KINDS",
    "SweepGrid",
    "SweepOutcome",
    "SweepPoint",
    "default_grid",
    "front_rows",
    "front_table",
    "headline",
    "headline_text",
    "load_study",
    "plot_pareto",
    "point_scenario",
    "run_point",
    "run_sweep",
    "scenario_grid",
    "write_results",
]

FLOAT32 = "float32"
#: The sweep's kinds: every input quantizer, then the float32 state baseline.
SWEEP_KINDS = (
    "adaptive", "dynamic-uniform", "logarithmic", "uniform", "hysteresis", FLOAT32,
)
assert set(SWEEP_KINDS) - {FLOAT32} == set(QUANTIZER_NAMES)
DEFAULT_TARGET_ERROR = 2.5e-3
DASK_CONNECT_TIMEOUT = "10s"
POINT_FORMAT = 3  # bump when a point file's row changes meaning
COST_KEY = "bits_per_second"
BACKBONE_KEY = "backbone_bits_per_second"
# The final error without the luck of one sample: max over the last 10% of the run.
ERROR_KEY = "tail_position_error"

PARAM_COLUMNS = (
    "point_id", "quantizer", "input_quantizer", "state_coding", "state_bits", "velocity_bits",
    "input_bits", "position_step", "velocity_step", "event_triggered", "control_period_s",
    "seed", "omega", "followers", "loss", "duration_s",
)
TRAFFIC_COLUMNS = (
    "bits_per_second", "backbone_bits_per_second", "plant_io_bits_per_second",
    "sync_bits_per_second", "state_bits_per_second", "cmd_bits_per_second",
    "sensor_bits_per_second", "payload_bits_per_second", "information_bits_per_second",
    "frames", "wire_bits", "bitrate", "bus_load", "peak_bus_load", "unknown_frames",
    "malformed_frames", "clock", "kernel_rx_drops",
)




def _version() -> str:
    """The package's version (read here, not from ``canconsensus``: a study sits below
    the public API that the package's ``__init__`` exposes)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("canconsensus")
    except PackageNotFoundError:  # pragma: no cover - running from a source tree
        return "0+unknown"

# --------------------------------------------------------------------------- the grid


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


def point_id(scenario: Scenario) -> str:
    """Stable id of the scenario a point runs: readable prefix + hash of every parameter."""
    canonical = json.dumps(
        {"format": POINT_FORMAT, "version": _version(), "scenario": scenario.data},
        sort_keys=True, default=str,
    )
    digest = hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:16]
    kind = FLOAT32 if scenario.state_coding == FLOAT32 else scenario.quantizer_kind
    bits = "f32" if scenario.state_coding == FLOAT32 else f"{scenario.differential.position_bits}b"
    if getattr(scenario, "event_triggered", False):
        bits += "-et"
    if _state_loss(scenario) > 0:
        bits += f"-loss{_state_loss(scenario):g}"
    return f"{kind}-{bits}-h{scenario.control_period_s:g}-{digest}"


# --------------------------------------------------------------------------- one point


def _point_params(scenario: Scenario, pid: str) -> dict[str, Any]:
    s = scenario
    finite = s.state_coding == "differential"
    return {
        "point_id": pid,
        "quantizer": FLOAT32 if s.state_coding == FLOAT32 else s.quantizer_kind,
        "input_quantizer": s.quantizer_kind,
        "state_coding": s.state_coding,
        "state_bits": s.differential.position_bits if finite else None,
        "velocity_bits": s.differential.velocity_bits if finite else None,
        "input_bits": s.make_quantizer().bits,  # the CMD codeword of k q(u/k)
        "position_step": s.differential.position_step if finite else None,
        "velocity_step": s.differential.velocity_step if finite else None,
        "event_triggered": bool(getattr(s, "event_triggered", False)),
        "loss": _state_loss(s),
        "control_period_s": s.control_period_s,
        "seed": s.seed,
        "omega": s.make_quantizer_omega(),
        "followers": s.n_followers,
        "duration_s": s.n_steps * s.control_period_s,
    }


def _state_loss(scenario: Scenario) -> float:
    faults = getattr(scenario, "faults", None)
    return float(getattr(faults, "loss", {}).get("STATE", 0.0)) if faults is not None else 0.0


def _flatten_summary(summary: Mapping[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in summary.items():
        if key == "quantizer":
            continue  # the input quantizer: already the input_quantizer column
        if isinstance(value, Mapping):
            for sub, v in value.items():
                name = sub if sub.startswith(f"{key}_") else f"{key}_{sub}"
                out[name] = v
        else:
            out[key] = value
    return out


def _traffic_columns(traffic: Mapping[str, Any]) -> dict[str, Any]:
    out = {key: traffic.get(key) for key in TRAFFIC_COLUMNS}
    by_class = traffic.get("by_class", {})
    for cls in ("SYNC", "STATE", "CMD", "SENSOR", *sorted(set(by_class) - {
            "SYNC", "STATE", "CMD", "SENSOR"})):
        out[f"{cls.lower()}_bits_per_second"] = by_class.get(cls, {}).get("bits_per_second", 0.0)
    return out


def _json_safe(value: Any) -> Any:
    """NaN and infinities become None (JSON has neither); tuples become lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return _json_safe(value.item())
    return value


def run_point(scenario_data: Mapping[str, Any], source: str) -> dict[str, Any]:
    """Run one point over CAN (in-process virtual bus) and return its row.

    Takes the resolved scenario as a plain dict so that a process pool or a
    Dask worker can receive it; runs on any machine with canconsensus.
    """
    from canconsensus.report.summary import summarize
    from canconsensus.sim.lockstep import run_cosim  # python-can only where points run

    scenario = Scenario.from_dict(scenario_data, source)
    started = time.perf_counter()
    result, nodes = run_cosim(scenario)
    wall = time.perf_counter() - started
    row = _point_params(scenario, point_id(scenario))
    summary = _flatten_summary(summarize(result))
    for key in ("control_period_s", "duration_s", "followers", "state_coding"):
        summary.pop(key, None)  # already parameters
    row.update(summary)
    row.update(_traffic_columns(nodes["logger"]["traffic"]))
    row["wall_time_s"] = wall
    return dict(_json_safe(row))


# --------------------------------------------------------------------------- the study file


_STUDY_KEYS = {
    "scenario": "scenario", "quantizers": "quantizers", "state_bits": "state_bits",
    "period": "periods", "periods": "periods", "control_period_s": "periods",
    "seeds": "seeds", "omega": "omegas", "omegas": "omegas", "input_bits": "input_bits",
    "followers": "followers",
    "event_triggered": "event_triggered",
    "loss": "loss", "duration": "duration_s", "duration_s": "duration_s",
    "target_error": "target_error",
}


def load_study(path: Path) -> dict[str, Any]:
    """Read a study file's ``[sweep]`` table: lists of axis values (see :class:`SweepGrid`).

    Keys: scenario (a built-in name or a path relative to the study file),
    quantizers, state_bits, period (or periods), seeds, omega, input_bits, followers,
    event_triggered
    (booleans),
    loss, duration (a number), target_error (a number). Returns a dict
    keyed like SweepGrid's fields, plus ``scenario`` and ``target_error``.
    """
    source = str(path)
    try:
        raw = tomllib.loads(Path(path).read_text("utf-8-sig"))  # a BOM is not TOML's
    except FileNotFoundError:
        raise ScenarioError(f"{source}: no such study file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{source}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{source}: not valid TOML: {exc}") from None
    table = raw.get("sweep")
    if not isinstance(table, dict):
        raise ScenarioError(f"{source}: sweep: missing [sweep] table")
    for key in raw:
        if key != "sweep":
            raise ScenarioError(f"{source}: {key}: unknown table (a study file has only [sweep])")
    out: dict[str, Any] = {}
    given: dict[str, str] = {}  # field -> the key that set it
    for key, value in table.items():
        if key not in _STUDY_KEYS:
            allowed = ", ".join(sorted(set(_STUDY_KEYS)))
            raise ScenarioError(f"{source}: sweep.{key}: unknown key (expected one of: {allowed})")
        field_name = _STUDY_KEYS[key]
        where = f"{source}: sweep.{key}"
        if field_name in given:
            raise ScenarioError(f"{where}: the same axis as sweep.{given[field_name]}; "
                                "give only one of them")
        given[field_name] = key
        if field_name == "scenario":
            if not isinstance(value, str) or not value:
                raise ScenarioError(f"{where}: must be a scenario name or path")
            candidate = Path(path).parent / value
            out[field_name] = str(candidate) if candidate.is_file() else value
        elif field_name in ("duration_s", "target_error"):
            out[field_name] = _positive_number(value, where)
        else:
            values = value if isinstance(value, list) else [value]
            if not values:
                raise ScenarioError(f"{where}: needs at least one value")
            out[field_name] = tuple(_axis_value(field_name, v, where) for v in values)
    return out


def _positive_number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not (
        math.isfinite(value) and value > 0
    ):
        raise ScenarioError(f"{where}: must be a finite number > 0, got {value!r}")
    return float(value)


# What a scenario accepts: states.position_bits, graph.followers, seed; an input codeword
# as wide as a codebook may be (quantizers.MAX_INPUT_BITS).
_INT_RANGES = {"state_bits": (2, 32), "input_bits": (2, MAX_INPUT_BITS), "followers": (1, 120),
               "seeds": (0, 2**63 - 1)}


def _axis_value(name: str, value: Any, where: str) -> Any:
    if name == "quantizers":
        if value not in SWEEP_KINDS:
            raise ScenarioError(
                f"{where}: unknown kind {value!r}; choose from {', '.join(SWEEP_KINDS)}"
            )
        return value
    if name in _INT_RANGES:
        lo, hi = _INT_RANGES[name]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            span = "non-negative integers" if name == "seeds" else f"integers in {lo}..{hi}"
            raise ScenarioError(f"{where}: must hold {span}, got {value!r}")
        return value
    if name == "event_triggered":
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: must hold true or false, got {value!r}")
        return value
    if name == "loss":
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
            raise ScenarioError(f"{where}: must hold probabilities in [0, 1], got {value!r}")
        return float(value)
    return _positive_number(value, where)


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


# --------------------------------------------------------------------------- running


@dataclass
class SweepOutcome:
    """What a sweep did: every row in grid order, and how each point got there."""

    rows: list[dict[str, Any]]
    total: int
    ran: int
    skipped: int
    failed: list[dict[str, Any]] = field(default_factory=list)
    interrupted: bool = False
    headline: dict[str, Any] = field(default_factory=dict)
    out_dir: Path | None = None
    wall_time_s: float = 0.0


def default_jobs() -> int:
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = os.cpu_count() or 1
    return max(1, min(2, cores))


def _load_point(path: Path, pid: str) -> dict[str, Any] | None:
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError):
        return None
    if (not isinstance(data, dict) or data.get("format") != POINT_FORMAT
            or data.get("point_id") != pid or not isinstance(data.get("row"), dict)):
        return None
    return data["row"]


class _Progress:
    """One line on stderr: points done / total, elapsed, time left."""

    def __init__(self, stream: TextIO | None, total: int, skipped: int) -> None:
        self.stream = stream
        self.total = total
        self.skipped = skipped
        self.ran = 0
        self.failed = 0
        self.started = time.monotonic()
        self.tty = bool(stream is not None and getattr(stream, "isatty", lambda: False)())

    def update(self, *, failed: bool = False) -> None:
        if failed:
            self.failed += 1
        else:
            self.ran += 1
        self.show()

    def show(self) -> None:
        if self.stream is None:
            return
        done = self.skipped + self.ran + self.failed
        elapsed = time.monotonic() - self.started
        left = self.total - done
        if self.ran + self.failed and left:
            eta = f"~{_clock(elapsed / (self.ran + self.failed) * left)} left"
        elif left:
            eta = "estimating time left"
        else:
            eta = "done"
        extra = f", {self.skipped} resumed" if self.skipped else ""
        extra += f", {self.failed} failed" if self.failed else ""
        line = f"sweep: {done}/{self.total} points{extra}, {_clock(elapsed)} elapsed, {eta}"
        if self.tty:
            self.stream.write("\r" + line.ljust(78) + ("\n" if not left else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        unfinished = self.skipped + self.ran + self.failed < self.total
        if self.tty and self.stream is not None and unfinished:
            self.stream.write("\n")
            self.stream.flush()


def _clock(seconds: float) -> str:
    seconds = max(0, round(seconds))
    h, rest = divmod(seconds, 3600)
    m, s = divmod(rest, 60)
    return f"{h}:{m:02d}:{s:02d}" if h else f"{m:02d}:{s:02d}"


def _ignore_sigint() -> None:  # pragma: no cover - runs in pool workers
    # Ctrl-C reaches the whole process group: the parent alone handles it.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _pool_context() -> Any:
    methods = multiprocessing.get_all_start_methods()
    if "forkserver" not in methods:
        return multiprocessing.get_context("spawn")
    context = multiprocessing.get_context("forkserver")
    # The fork server imports what a point runs once; each worker forked from it then
    # starts with python-can, cantools, numpy and scipy loaded instead of importing them
    # itself (about a second per worker, while the other worker already runs points).
    context.set_forkserver_preload(
        ["canconsensus.sim.lockstep", "canconsensus.report.run_folder", "scipy.linalg"]
    )
    return context


def _terminate_pool(executor: cf.ProcessPoolExecutor) -> None:
    terminate = getattr(executor, "terminate_workers", None)  # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    for proc in list((getattr(executor, "_processes", None) or {}).values()):
        if proc.is_alive():
            proc.terminate()


Job = tuple[str, Mapping[str, Any], str]  # (point id, scenario data, source)
OnResult = Callable[[str, dict[str, Any] | None, BaseException | None], None]


def _expected_cost(scenario: Scenario) -> tuple[int, bool]:
    """How long a point will take, for ordering: the frames it sends at most (every
    step: SYNC, a SENSOR and a STATE per hanging point, a CMD per follower), and
    periodic before event-triggered, which sends no more and usually fewer."""
    n_agents = scenario.graph.n_agents
    return (scenario.n_steps * (1 + 2 * n_agents + scenario.n_followers),
            not scenario.event_triggered)


def _run_serial(jobs: Sequence[Job], on_result: OnResult) -> bool:
    for pid, data, source in jobs:
        try:
            row = run_point(data, source)
        except KeyboardInterrupt:
            return True
        except Exception as exc:
            on_result(pid, None, exc)
        else:
            on_result(pid, row, None)
    return False


def _run_pool(jobs: Sequence[Job], n_workers: int, on_result: OnResult) -> bool:
    executor = cf.ProcessPoolExecutor(
        max_workers=n_workers, mp_context=_pool_context(), initializer=_ignore_sigint
    )
    futures: dict[cf.Future[dict[str, Any]], str] = {}
    handled: set[cf.Future[dict[str, Any]]] = set()

    def handle(fut: cf.Future[dict[str, Any]]) -> None:
        handled.add(fut)
        exc = fut.exception()
        on_result(futures[fut], None if exc else fut.result(), exc)

    try:
        for pid, data, source in jobs:
            futures[executor.submit(run_point, data, source)] = pid
        for fut in cf.as_completed(futures):
            handle(fut)
    except KeyboardInterrupt:
        for fut in futures:
            fut.cancel()
        for fut in futures:  # keep what finished while we were told to stop
            if fut not in handled and fut.done() and not fut.cancelled():
                exc = fut.exception()
                if exc is None or not isinstance(exc, BrokenProcessPool):
                    handle(fut)
        _terminate_pool(executor)
        executor.shutdown(wait=True, cancel_futures=True)
        return True
    executor.shutdown(wait=True)
    return False


def _dask_client(address: str) -> tuple[Any, Any]:
    """(client, the distributed module); one-line errors without Dask or a cluster."""
    try:
        import distributed  # optional extra
    except ImportError:
        raise CanConsensusError(
            f"--scheduler {address}: Dask is not installed: pip install 'canconsensus[dask]'"
        ) from None
    try:
        return distributed.Client(address, timeout=DASK_CONNECT_TIMEOUT), distributed
    except (OSError, TimeoutError, ValueError) as exc:
        message = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise CanConsensusError(f"--scheduler {address}: cannot connect: {message}") from None


def _run_dask(jobs: Sequence[Job], dask: tuple[Any, Any], on_result: OnResult) -> bool:
    client, distributed = dask
    futures: dict[Any, str] = {}
    try:
        for pid, data, source in jobs:
            key = f"canconsensus-{pid}-{os.getpid()}-{time.monotonic_ns()}"
            futures[client.submit(run_point, dict(data), source, key=key, pure=False)] = pid
        for fut in distributed.as_completed(list(futures)):
            exc = fut.exception()
            on_result(futures[fut], None if exc else fut.result(), exc)
    except KeyboardInterrupt:
        client.cancel([f for f in futures if not f.done()])
        return True
    finally:
        client.close()
    return False


def run_sweep(
    base: Scenario,
    grid: SweepGrid,
    out_dir: Path,
    *,
    jobs: int | None = None,
    scheduler: str | None = None,
    target_error: float = DEFAULT_TARGET_ERROR,
    progress: TextIO | None = None,
    plots: bool = True,
    banner: str | None = None,
) -> SweepOutcome:
    """Run every point of ``grid`` not yet in ``out_dir/points`` and write the results.

    Points run in a process pool of ``jobs`` workers (default
    :func:`default_jobs`; 1 runs them in this process), or on the Dask
    cluster at ``scheduler`` (``tcp://HOST:PORT``). Each finished point is
    saved at once as ``points/<id>.json``; a Ctrl-C stops the sweep, keeps
    every finished point and still writes the results of what is done
    (``outcome.interrupted``). ``banner`` goes to ``progress`` once the points
    are valid and the cluster is reached, so a failure before is its only line.
    """
    started = time.perf_counter()
    resolved: dict[str, Scenario] = {}
    for point in grid.points():  # validate every point before running any
        scenario = point_scenario(base, point)
        resolved.setdefault(point_id(scenario), scenario)
    points_dir = out_dir / "points"
    rows: dict[str, dict[str, Any]] = {}
    pending: list[Job] = []
    for pid, scenario in resolved.items():
        row = _load_point(points_dir / f"{pid}.json", pid)
        if row is not None:
            rows[pid] = row
        else:
            pending.append((pid, scenario.data, scenario.source))
    # Longest first, so that the pool does not end on one long point while the other
    # workers idle (results keep the grid's order whatever order points run in).
    pending.sort(key=lambda job: _expected_cost(resolved[job[0]]), reverse=True)
    # Connect before any file is made: no Dask or no cluster is one line, no empty folder.
    dask = _dask_client(scheduler) if scheduler and pending else None
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        points_dir.mkdir(exist_ok=True)
    except BaseException:
        if dask is not None:
            dask[0].close()
        raise
    if progress is not None and banner:
        print(banner, file=progress, flush=True)
    skipped = len(rows)
    failed: list[dict[str, Any]] = []
    bar = _Progress(progress, len(resolved), skipped)
    if progress is not None and skipped:
        bar.show()

    def on_result(pid: str, row: dict[str, Any] | None, exc: BaseException | None) -> None:
        if row is None:
            message = str(exc).splitlines()[0] if exc is not None and str(exc) else repr(exc)
            failed.append({"point_id": pid, "error": f"{type(exc).__name__}: {message}"})
            bar.update(failed=True)
            return
        row["point_id"] = pid  # the id this machine gave it (a worker's may differ)
        rows[pid] = row
        write_json(points_dir / f"{pid}.json",
                   {"format": POINT_FORMAT, "point_id": pid, "row": row})
        bar.update()

    interrupted = False
    if pending:
        if dask is not None:
            interrupted = _run_dask(pending, dask, on_result)
        else:
            n_workers = min(jobs or default_jobs(), len(pending))
            if n_workers <= 1:
                interrupted = _run_serial(pending, on_result)
            else:
                interrupted = _run_pool(pending, n_workers, on_result)
    bar.close()

    ordered = [rows[pid] for pid in resolved if pid in rows]
    outcome = SweepOutcome(
        rows=ordered, total=len(resolved), ran=len(rows) - skipped, skipped=skipped,
        failed=failed, interrupted=interrupted, out_dir=out_dir,
    )
    outcome.headline = headline(ordered, target_error)
    outcome.wall_time_s = time.perf_counter() - started
    write_results(out_dir, outcome, base=base, grid=grid, plots=plots)
    return outcome


# --------------------------------------------------------------------------- results


def columns(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """Parameters first, then every other key in order of first appearance."""
    cols = list(PARAM_COLUMNS)
    seen = set(cols)
    for row in rows:
        for key in row:
            if key not in seen:
                seen.add(key)
                cols.append(key)
    return cols


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns(rows), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                         for k, v in row.items()})
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(buf.getvalue(), encoding="utf-8")
    tmp.replace(path)


def write_results(
    out_dir: Path,
    outcome: SweepOutcome,
    *,
    base: Scenario | None = None,
    grid: SweepGrid | None = None,
    plots: bool = True,
) -> None:
    """results.csv, results.json, pareto.txt and (with ``plots``) pareto.png."""
    rows = outcome.rows
    write_csv(out_dir / "results.csv", rows)
    front = [rows[i]["point_id"] for i in _front_indices(rows)]
    table = front_table(rows, outcome.headline)
    tmp = out_dir / "pareto.txt.tmp"
    tmp.write_text(table, encoding="utf-8")
    tmp.replace(out_dir / "pareto.txt")
    write_json(out_dir / "results.json", {
        "scenario": base.name if base else None,
        "scenario_source": base.source if base else None,
        "grid": grid.as_dict() if grid else None,
        "points": outcome.total,
        "ran": outcome.ran,
        "skipped": outcome.skipped,
        "failed": outcome.failed,
        "interrupted": outcome.interrupted,
        "wall_time_s": outcome.wall_time_s,
        "cost": COST_KEY,
        "error": ERROR_KEY,
        "pareto_front": front,
        "headline": outcome.headline,
        "columns": columns(rows),
        "rows": rows,
    })
    if plots and rows:
        plot_pareto(rows, out_dir / "pareto.png", target_error=outcome.headline.get("target_error"))


def _xy(row: Mapping[str, Any], cost: str = COST_KEY) -> tuple[float | None, float | None]:
    x, y = row.get(cost), row.get(ERROR_KEY)
    return (x if isinstance(x, int | float) else None, y if isinstance(y, int | float) else None)


def _front_indices(rows: Sequence[Mapping[str, Any]], cost: str = COST_KEY) -> list[int]:
    return pareto_front([_xy(r, cost) for r in rows])


def front_rows(rows: Sequence[Mapping[str, Any]], cost: str = COST_KEY) -> list[Mapping[str, Any]]:
    """The rows on the (cost, tail position error) Pareto front, cheapest first."""
    return [rows[i] for i in _front_indices(rows, cost)]


def _fmt_bits(row: Mapping[str, Any]) -> str:
    """The state codeword width; +et when event-triggered."""
    bits = "f32" if row.get("state_bits") is None else str(row["state_bits"])
    return bits + ("+et" if row.get("event_triggered") else "")


def front_table(rows: Sequence[Mapping[str, Any]], head: Mapping[str, Any] | None = None) -> str:
    """The Pareto front as a text table (plus the headline), as printed and saved."""
    header = ("quantizer", "bits", "h (s)", "omega", "seed", "wire bit/s", "backbone",
              "plant I/O", "tail err (m)", "rms err (m)", "point")
    lines = [f"Pareto front: {COST_KEY} (total, on the wire) vs {ERROR_KEY}, "
             f"{len(front_rows(rows))} of {len(rows)} points"]
    table = [header]
    for r in front_rows(rows):
        table.append((
            str(r.get("quantizer")), _fmt_bits(r), f"{r.get('control_period_s'):g}",
            f"{r.get('omega'):g}" if isinstance(r.get("omega"), int | float) else "",
            str(r.get("seed")), _num(r.get(COST_KEY)), _num(r.get(BACKBONE_KEY)),
            _num(r.get("plant_io_bits_per_second")), _sci(r.get(ERROR_KEY)),
            _sci(r.get("rms_position_error")), str(r.get("point_id")),
        ))
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        lines.append("  ".join(cell.rjust(w) if 5 <= i <= 9 else cell.ljust(w)
                               for i, (cell, w) in enumerate(zip(row, widths, strict=True)))
                     .rstrip())
    if head:
        lines.append("")
        lines.append(headline_text(head))
    return "\n".join(lines) + "\n"


def _num(value: Any) -> str:
    return f"{value:,.0f}" if isinstance(value, int | float) else "-"


def _sci(value: Any) -> str:
    return f"{value:.3g}" if isinstance(value, int | float) else "-"


# --------------------------------------------------------------------------- the headline


def _cheapest(
    rows: Iterable[tuple[int, Mapping[str, Any]]],
) -> tuple[int, Mapping[str, Any]] | None:
    best = None
    for i, row in rows:
        key = (row[COST_KEY], row[ERROR_KEY], i)
        if best is None or key < best[0]:
            best = (key, (i, row))
    return None if best is None else best[1]


def _brief(row: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("point_id", "quantizer", "input_quantizer", "state_coding", "state_bits",
            "event_triggered", "omega",
            "seed", COST_KEY, BACKBONE_KEY, "plant_io_bits_per_second", ERROR_KEY)
    return {k: row.get(k) for k in keys}


def headline(
    rows: Sequence[Mapping[str, Any]],
    target_error: float = DEFAULT_TARGET_ERROR,
    *,
    fallback: bool = True,
) -> dict[str, Any]:
    """Cheapest adaptive point against the cheapest float32 point reaching ``target_error``.

    For each control period, among the rows whose tail position error is
    at most ``target_error``, take the adaptive row (finite-bit
    differential states, adaptive input quantizer) and the float32 row with
    the fewest bits per second on the wire (ties: smaller error, then grid
    order). ``ratio`` = adaptive bits/s / float32 bits/s (below 1: adaptive
    is cheaper); ``backbone_ratio`` is the same for SYNC + STATE traffic
    alone. The headline period is the one whose adaptive point is cheapest;
    every period is listed under ``by_period``.

    When no period has both, ``tightest_common`` (with ``fallback``) holds
    the same comparison at the tightest error that both kinds reach at one
    period, ``min over h of max(best adaptive error, best float32 error)``.
    """
    valid = [
        (i, r) for i, r in enumerate(rows)
        if all(isinstance(r.get(k), int | float) and math.isfinite(r[k])
               for k in (COST_KEY, ERROR_KEY, "control_period_s"))
    ]
    periods = sorted({float(r["control_period_s"]) for _, r in valid})
    by_period = []
    for h in periods:
        at_h = [(i, r) for i, r in valid if float(r["control_period_s"]) == h]
        reach = [(i, r) for i, r in at_h if r[ERROR_KEY] <= target_error]
        entry: dict[str, Any] = {"control_period_s": h}
        for kind in ("adaptive", FLOAT32):
            all_kind = [r for _, r in at_h if r.get("quantizer") == kind]
            best = _cheapest((i, r) for i, r in reach if r.get("quantizer") == kind)
            entry[kind] = _brief(best[1]) if best else None
            entry[f"{kind}_best_error"] = min((r[ERROR_KEY] for r in all_kind), default=None)
        a, f = entry["adaptive"], entry[FLOAT32]
        if a and f:
            entry["ratio"] = a[COST_KEY] / f[COST_KEY]
            entry["backbone_ratio"] = (
                a[BACKBONE_KEY] / f[BACKBONE_KEY]
                if isinstance(a.get(BACKBONE_KEY), int | float)
                and isinstance(f.get(BACKBONE_KEY), int | float) and f[BACKBONE_KEY] > 0
                else None
            )
        else:
            entry["ratio"] = None
            entry["backbone_ratio"] = None
        by_period.append(entry)
    out: dict[str, Any] = {
        "target_error": target_error, "error": ERROR_KEY, "cost": COST_KEY,
        "reached": False, "control_period_s": None, "adaptive": None, FLOAT32: None,
        "ratio": None, "backbone_ratio": None, "tightest_common": None,
        "by_period": by_period,
    }
    both = [e for e in by_period if e["ratio"] is not None]
    if both:
        best_entry = min(both, key=lambda e: (e["adaptive"][COST_KEY], e["control_period_s"]))
        out.update({k: best_entry[k] for k in
                    ("control_period_s", "adaptive", FLOAT32, "ratio", "backbone_ratio")})
        out["reached"] = True
    elif fallback:
        common = [max(e["adaptive_best_error"], e[f"{FLOAT32}_best_error"]) for e in by_period
                  if e["adaptive_best_error"] is not None
                  and e[f"{FLOAT32}_best_error"] is not None]
        if common:
            tight = headline(rows, min(common), fallback=False)
            out["tightest_common"] = {k: v for k, v in tight.items() if k != "by_period"}
    out["message"] = headline_text(out)
    return out


def _omega(row: Mapping[str, Any]) -> str:
    value = row.get("omega")
    return f", omega {value:g}" if isinstance(value, int | float) else ""


def headline_text(head: Mapping[str, Any]) -> str:
    """One line (or two) saying what the headline found."""
    target = head.get("target_error")
    if head.get("reached"):
        a, f = head["adaptive"], head[FLOAT32]
        text = (
            f"headline: tail position error <= {target:g} m "
            f"at h = {head['control_period_s']:g} s: "
            f"adaptive ({a['state_bits']}-bit states"
            f"{', event-triggered' if a.get('event_triggered') else ''}{_omega(a)}) "
            f"{a[COST_KEY]:,.0f} bit/s vs float32 ({_omega(f).removeprefix(', ')}) "
            f"{f[COST_KEY]:,.0f} bit/s on the wire, ratio {head['ratio']:.3f}"
        )
        if head.get("backbone_ratio") is not None:
            text += (f" (backbone SYNC+STATE {a[BACKBONE_KEY]:,.0f} vs {f[BACKBONE_KEY]:,.0f}"
                     f" bit/s, ratio {head['backbone_ratio']:.3f})")
        return text
    periods = head.get("by_period", [])
    missing = [kind for kind in ("adaptive", FLOAT32)
               if periods and all(e.get(f"{kind}_best_error") is None for e in periods)]
    if missing:  # the grid cannot answer the question: say so rather than show blanks
        return (f"headline: none (the grid has no finished {' and no '.join(missing)} point "
                "to compare; add it with --quantizers)")
    bests = []
    for e in periods:
        a_err, f_err = e.get("adaptive_best_error"), e.get(f"{FLOAT32}_best_error")
        bests.append(f"h = {e['control_period_s']:g} s: best adaptive {_sci(a_err)}, "
                     f"best float32 {_sci(f_err)}")
    detail = "; ".join(bests) if bests else "no finished points"
    text = (f"headline: no control period at which both an adaptive and a float32 point reach "
            f"tail position error <= {target:g} m ({detail})")
    tight = head.get("tightest_common")
    if tight and tight.get("reached"):
        text += "\n  tightest error both reach: " + headline_text(tight).removeprefix("headline: ")
    return text


# --------------------------------------------------------------------------- the plot

_VARIED_LABELS = {"omega": "omega", "followers": "N followers", "loss": "STATE loss",
                  "seed": "seed"}


def _point_label(row: Mapping[str, Any], varied: Sequence[str]) -> str:
    parts = [_fmt_bits(row)]
    for key in varied:
        value = row.get(key)
        prefix = {"omega": "ω", "followers": "N", "loss": "p", "seed": "s"}[key]
        parts.append(f"{prefix}{value:g}" if isinstance(value, int | float) else f"{prefix}?")
    return " ".join(parts)


_COLOURS = {
    "adaptive": "tab:blue", "dynamic-uniform": "tab:orange", "logarithmic": "tab:green",
    "uniform": "tab:purple", "hysteresis": "tab:brown", FLOAT32: "black",
}
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def plot_pareto(
    rows: Sequence[Mapping[str, Any]], path: Path, *, target_error: float | None = None
) -> Path:
    """Bits/s on the wire against tail position error, log axes, the front joined.

    Left: every bit on the wire; right: the backbone (SYNC + STATE) alone.
    One colour per quantizer (float32 in black), one marker per control
    period; each point is labelled with its state codeword width.
    """
    import matplotlib.pyplot as plt  # plotting only (plots sets the Agg backend)
    from matplotlib.lines import Line2D

    from canconsensus.report.plots import save_figure

    periods = sorted({float(r["control_period_s"]) for r in rows
                      if isinstance(r.get("control_period_s"), int | float)})
    marker_of = {h: _MARKERS[i % len(_MARKERS)] for i, h in enumerate(periods)}
    kinds = [k for k in SWEEP_KINDS if any(r.get("quantizer") == k for r in rows)]
    varied = [k for k in _VARIED_LABELS if len({r.get(k) for r in rows}) > 1]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    for ax, cost, title in ((axes[0], COST_KEY, "all traffic on the wire"),
                            (axes[1], BACKBONE_KEY, "backbone only (SYNC + STATE)")):
        plotted = False
        for row in rows:
            x, y = _xy(row, cost)
            if x is None or y is None or x <= 0 or y <= 0:
                continue
            kind = row.get("quantizer")
            ax.scatter(x, y, color=_COLOURS.get(str(kind), "grey"),
                       marker=marker_of.get(float(row.get("control_period_s") or 0), "o"),
                       s=46, zorder=3, alpha=0.85,
                       edgecolors="none" if kind != FLOAT32 else "white")
            ax.annotate(_point_label(row, varied), (x, y), textcoords="offset points",
                        xytext=(4, 4),
                        fontsize=7, color=_COLOURS.get(str(kind), "grey"))
            plotted = True
        front = [(x, y) for x, y in (_xy(r, cost) for r in front_rows(rows, cost))
                 if x and y and x > 0 and y > 0]
        if front:
            fx, fy = zip(*front, strict=True)
            ax.step(fx, fy, where="post", color="tab:red", lw=1.2, alpha=0.8, zorder=2)
            ax.plot(fx, fy, ls="none", marker="o", ms=11, mfc="none", mec="tab:red", zorder=4)
        if target_error:
            ax.axhline(target_error, color="grey", ls=":", lw=1)
        if plotted:
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.set(xlabel=f"{cost.replace('_', ' ')} (bit/s)", title=title)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("tail position error, last 10% (m)")
    handles = [Line2D([], [], ls="none", marker="o", color=_COLOURS.get(k, "grey"), label=k)
               for k in kinds]
    handles += [Line2D([], [], ls="none", marker=marker_of[h], color="grey", label=f"h = {h:g} s")
                for h in periods]
    handles.append(Line2D([], [], color="tab:red", marker="o", mfc="none", label="Pareto front"))
    if target_error:
        handles.append(Line2D([], [], color="grey", ls=":", label=f"target {target_error:g} m"))
    # beside the plots, where it hides no point
    axes[1].legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                   borderaxespad=0.0)
    bits_label = "state codeword bits" + (
        " (+et: event-triggered)" if any(r.get("event_triggered") for r in rows) else "")
    what = ", ".join([bits_label] + [_VARIED_LABELS[k] for k in varied])
    fig.suptitle(f"Bandwidth vs consensus accuracy (labels: {what})")
    return save_figure(fig, path)


def load_base(spec: str | Path | None, study: Mapping[str, Any] | None = None) -> Scenario:
    """The base scenario: the CLI's, else the study file's, else ``paper``."""
    return load_scenario(spec or (study or {}).get("scenario") or "paper")
