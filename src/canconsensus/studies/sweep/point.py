"""One point of a sweep: its stable id, its run over CAN and the row that run gives."""

from __future__ import annotations

import hashlib
import json
import math
import random
import time
from collections.abc import Mapping
from typing import Any

from canconsensus.consensus.roles import sending_nodes
from canconsensus.errors import ParameterError
from canconsensus.network.keys import generate_keys
from canconsensus.scenario.model import Scenario
from canconsensus.studies.sweep.grid import FLOAT32, rate_text

# bump when a point file's row changes meaning (4: CAN FD columns; 5: SecOC columns)
POINT_FORMAT = 5
#: The buses a point can run on; the timed bus models the scenario's bitrate.
SWEEP_BUSES = ("timed", "virtual")
DEFAULT_BUS = "timed"
COST_KEY = "bits_per_second"
BACKBONE_KEY = "backbone_bits_per_second"
#: Time on the wire over the run's duration (``bus_time_s / wire_duration_s``), of all the
#: traffic and of the backbone (SYNC + STATE) alone: with CAN FD's two bitrates, bits alone
#: no longer give time.
BUS_LOAD_KEY = "bus_load"
BACKBONE_LOAD_KEY = "backbone_bus_load"
#: The Pareto front's x axes (``--x``): the name, then the row keys of the whole wire's
#: cost and the backbone's.
X_AXES = {"bits": (COST_KEY, BACKBONE_KEY), "bus-load": (BUS_LOAD_KEY, BACKBONE_LOAD_KEY)}
DEFAULT_X = "bits"
# The final error without the luck of one sample: max over the last 10% of the run.
ERROR_KEY = "tail_position_error"

PARAM_COLUMNS = (
    "point_id", "quantizer", "input_quantizer", "state_coding", "state_bits", "velocity_bits",
    "input_bits", "position_step", "velocity_step", "event_triggered", "control_period_s",
    "seed", "omega", "followers", "loss", "can", "data_bitrate", "secoc", "secoc_mac_bits",
    "secoc_freshness_bits", "duration_s", "bus",
)
#: The SecOC keys of a point are drawn from ``random.Random(KEY_SEED + str(seed))``
#: (:func:`study_keys`): study keys, the same on every run, public by construction.
KEY_SEED = "canconsensus-sweep-keys-"

#: The can column: classic CAN or CAN FD.
CLASSIC, FD = "classic", "fd"
#: The meter's figures (network/traffic.py ``summary``). ``bus_load`` is time on the wire
#: (``bus_time_s / wire_duration_s``): with FD's two bitrates, bits alone no longer give it.
TRAFFIC_COLUMNS = (
    "bits_per_second", "backbone_bits_per_second", "plant_io_bits_per_second",
    "sync_bits_per_second", "state_bits_per_second", "cmd_bits_per_second",
    "sensor_bits_per_second", "payload_bits_per_second", "information_bits_per_second",
    "frames", "fd", "fd_frames", "wire_bits", "wire_bits_nominal", "wire_bits_data",
    "bitrate", "bus_time_s", "wire_duration_s", "bus_load", "peak_bus_load",
    "unknown_frames", "malformed_frames", "clock", "kernel_rx_drops",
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
    can = ""
    if scenario.fd:  # classic points keep the ids they had
        can = f"-fd{rate_text(scenario.data_bitrate)}" if scenario.brs else "-fd-nobrs"
    if scenario.secoc is not None:
        can += "-secoc"
    return f"{kind}-{bits}-h{scenario.control_period_s:g}{can}-{digest}"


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
        "can": FD if s.fd else CLASSIC,
        # FD's data-phase bitrate, as the meter reports it (unused with can.brs = false);
        # classic CAN has none
        "data_bitrate": s.data_bitrate if s.fd else None,
        # SecOC: every frame carries a MAC and a freshness value after its payload
        "secoc": s.secoc is not None,
        "secoc_mac_bits": s.secoc.mac_bits if s.secoc is not None else None,
        "secoc_freshness_bits": s.secoc.freshness_bits if s.secoc is not None else None,
        "control_period_s": s.control_period_s,
        "seed": s.seed,
        "omega": s.make_quantizer_omega(),
        "followers": s.n_followers,
        "duration_s": s.n_steps * s.control_period_s,
    }


def study_keys(scenario: Scenario) -> dict[str, bytes] | None:
    """The SecOC keys of a sweep point (node -> 16-byte key); None without SecOC.

    Drawn from the point's seed (``random.Random(KEY_SEED + str(seed))``, which hashes
    the string with SHA-512: the same keys in every process and on every machine), so
    that a point's row is reproducible bit for bit: the MACs change the stuff bits, so
    the wire bits depend on the keys. These are *study keys*: anyone can derive them,
    so they authenticate nothing. A deployment's keys come from ``canconsensus keys``.
    """
    if scenario.secoc is None:
        return None
    nodes = sending_nodes(scenario.graph.n_agents)
    draw = random.Random(f"{KEY_SEED}{scenario.seed}").randbytes
    return generate_keys(nodes, draw).keys_for(nodes)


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
    by_class = traffic.get("by_class", {})
    duration = traffic.get("wire_duration_s")
    backbone_time = sum(by_class.get(cls, {}).get("bus_time_s", 0.0) for cls in ("SYNC", "STATE"))
    out: dict[str, Any] = {}
    for key in TRAFFIC_COLUMNS:
        out[key] = traffic.get(key)
        if key == BUS_LOAD_KEY:  # the backbone's share of the time on the wire, beside it
            out[BACKBONE_LOAD_KEY] = (backbone_time / duration if isinstance(
                duration, int | float) and duration > 0 else None)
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
    Dask worker can receive it; runs on any machine with canconsensus. A point with
    ``[protection] secoc`` signs and checks every frame with :func:`study_keys`.
    """
    from canconsensus.report.summary import summarize
    from canconsensus.sim.buses import BusConfig
    from canconsensus.sim.lockstep import run_cosim  # python-can only where points run

    if bus not in SWEEP_BUSES:
        raise ParameterError(f"bus {bus!r}: a sweep runs on {' or '.join(SWEEP_BUSES)}")
    scenario = Scenario.from_dict(scenario_data, source)
    started = time.perf_counter()
    config = BusConfig(bus, bitrate=scenario.bitrate) if bus == "timed" else None
    result, nodes = run_cosim(scenario, bus=config, keys=study_keys(scenario))
    wall = time.perf_counter() - started
    row = _point_params(scenario, point_id(scenario, bus))
    row["bus"] = bus
    report = summarize(result)
    rejected = report.get("secoc_rejected")  # by status; only with SecOC
    # the frames SecOC rejected, in all (None without SecOC); by status beside it
    row["secoc_rejected"] = (sum(int(n) for n in rejected.values())
                             if isinstance(rejected, Mapping) else None)
    summary = _flatten_summary(report)
    for key in ("control_period_s", "duration_s", "followers", "state_coding"):
        summary.pop(key, None)  # already parameters
    row.update(summary)
    row.update(_traffic_columns(nodes["logger"]["traffic"]))
    row["wall_time_s"] = wall
    return dict(_json_safe(row))
