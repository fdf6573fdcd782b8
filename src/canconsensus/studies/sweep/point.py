"""One point of a sweep: its stable id, its run over CAN and the row that run gives."""

from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Mapping
from typing import Any

from canconsensus.errors import ParameterError
from canconsensus.scenario.model import Scenario
from canconsensus.studies.sweep.grid import FLOAT32

POINT_FORMAT = 3  # bump when a point file's row changes meaning
#: The buses a point can run on; the timed bus models the scenario's bitrate.
SWEEP_BUSES = ("timed", "virtual")
DEFAULT_BUS = "timed"
COST_KEY = "bits_per_second"
BACKBONE_KEY = "backbone_bits_per_second"
# The final error without the luck of one sample: max over the last 10% of the run.
ERROR_KEY = "tail_position_error"

PARAM_COLUMNS = (
    "point_id", "quantizer", "input_quantizer", "state_coding", "state_bits", "velocity_bits",
    "input_bits", "position_step", "velocity_step", "event_triggered", "control_period_s",
    "seed", "omega", "followers", "loss", "duration_s", "bus",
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


def point_id(scenario: Scenario, bus: str = DEFAULT_BUS) -> str:
    """Stable id of the scenario a point runs: readable prefix + hash of every parameter
    and of the bus it runs on."""
    params: dict[str, Any] = {"format": POINT_FORMAT, "version": _version(),
                              "scenario": scenario.data}
    if bus != "virtual":  # the ids of points on the virtual bus stay what they were
        params["bus"] = bus
    canonical = json.dumps(params, sort_keys=True, default=str)
    digest = hashlib.sha256(canonical.encode("utf-8")).hexdigest()[:16]
    kind = FLOAT32 if scenario.state_coding == FLOAT32 else scenario.quantizer_kind
    bits = "f32" if scenario.state_coding == FLOAT32 else f"{scenario.differential.position_bits}b"
    if getattr(scenario, "event_triggered", False):
        bits += "-et"
    if _state_loss(scenario) > 0:
        bits += f"-loss{_state_loss(scenario):g}"
    return f"{kind}-{bits}-h{scenario.control_period_s:g}-{digest}"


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


def run_point(
    scenario_data: Mapping[str, Any], source: str, bus: str = DEFAULT_BUS
) -> dict[str, Any]:
    """Run one point over CAN, in this process, and return its row.

    ``bus`` is one of :data:`SWEEP_BUSES`: ``timed`` (the default) models arbitration
    and the scenario's bitrate, so a point whose frames do not fit in a period shows it;
    ``virtual`` is python-can's own bus, on which every frame arrives at once. Where no
    frame is late the two give the same row but for ``bus`` and the timed bus's queue
    figures. Takes the resolved scenario as a plain dict so that a process pool or a
    Dask worker can receive it; runs on any machine with canconsensus.
    """
    from canconsensus.report.summary import summarize
    from canconsensus.sim.buses import BusConfig
    from canconsensus.sim.lockstep import run_cosim  # python-can only where points run

    if bus not in SWEEP_BUSES:
        raise ParameterError(f"bus {bus!r}: a sweep runs on {' or '.join(SWEEP_BUSES)}")
    scenario = Scenario.from_dict(scenario_data, source)
    started = time.perf_counter()
    config = BusConfig(bus, bitrate=scenario.bitrate) if bus == "timed" else None
    result, nodes = run_cosim(scenario, bus=config)
    wall = time.perf_counter() - started
    row = _point_params(scenario, point_id(scenario, bus))
    row["bus"] = bus
    summary = _flatten_summary(summarize(result))
    for key in ("control_period_s", "duration_s", "followers", "state_coding"):
        summary.pop(key, None)  # already parameters
    row.update(summary)
    row.update(_traffic_columns(nodes["logger"]["traffic"]))
    row["wall_time_s"] = wall
    return dict(_json_safe(row))
