"""The study file: a TOML ``[sweep]`` table of axis values, and the base scenario."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from canconsensus.consensus.quantizers import MAX_INPUT_BITS
from canconsensus.errors import ScenarioError
from canconsensus.files import loads_toml
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.studies.sweep.grid import CAN_MODES, DATA_BITRATE_RANGE, SWEEP_KINDS
from canconsensus.studies.sweep.point import X_AXES

_STUDY_KEYS = {
    "scenario": "scenario", "quantizers": "quantizers", "state_bits": "state_bits",
    "period": "periods", "periods": "periods", "control_period_s": "periods",
    "seeds": "seeds", "omega": "omegas", "omegas": "omegas", "input_bits": "input_bits",
    "followers": "followers",
    "event_triggered": "event_triggered",
    "loss": "loss", "can": "can", "data_bitrate": "data_bitrate", "secoc": "secoc",
    "duration": "duration_s", "duration_s": "duration_s",
    "target_error": "target_error", "x": "x",
}


def load_study(path: Path) -> dict[str, Any]:
    """Read a study file's ``[sweep]`` table: lists of axis values (see :class:`SweepGrid`).

    Keys: scenario (a built-in name or a path relative to the study file),
    quantizers, state_bits, period (or periods), seeds, omega, input_bits, followers,
    event_triggered (booleans), loss, can ("classic", "fd"), data_bitrate (bit/s, for
    the FD points), secoc (booleans: SecOC off or on; on runs CAN FD), duration (a
    number), target_error (a number), x (the Pareto front's x axis: "bits" or
    "bus-load"). Returns a dict keyed like SweepGrid's
    fields, plus ``scenario``, ``target_error`` and ``x``.
    """
    source = str(path)
    try:
        text = Path(path).read_text("utf-8-sig")  # a BOM is not TOML's
    except FileNotFoundError:
        raise ScenarioError(f"{source}: no such study file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{source}: cannot read: {exc}") from None
    raw = loads_toml(text, source, ScenarioError)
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
        elif field_name == "x":
            if value not in X_AXES:
                raise ScenarioError(f"{where}: must be one of {', '.join(X_AXES)}, "
                                    f"got {value!r}")
            out[field_name] = value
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
               "seeds": (0, 2**63 - 1), "data_bitrate": DATA_BITRATE_RANGE}


def _axis_value(name: str, value: Any, where: str) -> Any:
    if name == "quantizers":
        if value not in SWEEP_KINDS:
            raise ScenarioError(
                f"{where}: unknown kind {value!r}; choose from {', '.join(SWEEP_KINDS)}"
            )
        return value
    if name == "can":
        if value not in CAN_MODES:
            raise ScenarioError(f"{where}: must hold {' or '.join(map(repr, CAN_MODES))}, "
                                f"got {value!r}")
        return value
    if name in _INT_RANGES:
        lo, hi = _INT_RANGES[name]
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            span = "non-negative integers" if name == "seeds" else f"integers in {lo}..{hi}"
            raise ScenarioError(f"{where}: must hold {span}, got {value!r}")
        return value
    if name in ("event_triggered", "secoc"):
        if not isinstance(value, bool):
            raise ScenarioError(f"{where}: must hold true or false, got {value!r}")
        return value
    if name == "loss":
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value <= 1:
            raise ScenarioError(f"{where}: must hold probabilities in [0, 1], got {value!r}")
        return float(value)
    return _positive_number(value, where)


def load_base(spec: str | Path | None, study: Mapping[str, Any] | None = None) -> Scenario:
    """The base scenario: the CLI's, else the study file's, else ``paper``."""
    return load_scenario(spec or (study or {}).get("scenario") or "paper")
