"""The scenario file's layout: one frozen dataclass per TOML section, defaults on the fields.

:class:`ScenarioFile` holds the top-level keys and one field per section, in the order the
sections are listed in error messages; each section's dataclass holds its keys in the same
way. The two tables :mod:`canconsensus.scenario.model` validates with are derived from them:

* :data:`KEYS` - the allowed keys of each section (``""`` is the top level), in field order;
* :func:`defaults` - the dict a scenario is merged onto: every field with a default, in
  field order, sections as nested dicts.

A field without a default (``graph.followers``, ...) must be given; a field whose default is
``None`` (``quantizer.rho``, ``zoom.psi``, ...) may be given and is otherwise left out. The
dataclasses describe the file; the checks (types, ranges, the messages naming
``file: key``) are :meth:`canconsensus.scenario.model.Scenario.from_dict`'s.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, get_type_hints

__all__ = [
    "KEYS",
    "SECTIONS",
    "CanSection",
    "FaultsSection",
    "GraphSection",
    "InitialSection",
    "MetricsSection",
    "PlantSection",
    "ProtectionSection",
    "QuantizerSection",
    "ScenarioFile",
    "SensorSection",
    "StatesSection",
    "ZoomSection",
    "defaults",
]


@dataclass(frozen=True, kw_only=True)
class GraphSection:
    """``[graph]``: the followers and the directed edges (node 0 is the leader)."""

    followers: int
    edges: list[list[int]]


@dataclass(frozen=True, kw_only=True)
class InitialSection:
    """``[initial]``: the leader's and the followers' initial states."""

    leader_position: float
    leader_velocity: float
    positions: list[float]
    velocities: list[float]


@dataclass(frozen=True, kw_only=True)
class QuantizerSection:
    """``[quantizer]``: the kind and its parameters; ``rho`` replaces ``delta`` if given."""

    kind: str = "adaptive"
    d: float = 0.02
    delta: float = 0.2
    rho: float | None = None
    u_th: float = 14.0
    omega: float | str = 0.84  # or "derived"
    M: float = 1600.0


@dataclass(frozen=True, kw_only=True)
class ZoomSection:
    """``[zoom]``: the zooming variable; ``psi`` and ``pi`` override the Lyapunov design."""

    enabled: bool = True
    k0: float = 1.0
    eps: float = 2.0
    theta: float = 3.0
    psi: float | None = None
    pi: float | None = None
    zoom_out_steps: int = 1


@dataclass(frozen=True, kw_only=True)
class StatesSection:
    """``[states]``: how the followers' states are coded into STATE frames."""

    coding: str = "differential"
    position_bits: int = 12
    velocity_bits: int = 12
    position_step: float = 0.001
    velocity_step: float = 0.001
    event_triggered: bool = False
    heartbeat_steps: int = 10


@dataclass(frozen=True, kw_only=True)
class SensorSection:
    """``[sensor]``: the SENSOR frame's fields."""

    position_resolution: float = 1e-6
    velocity_resolution: float = 1e-6
    position_bits: int = 32
    velocity_bits: int = 24


@dataclass(frozen=True, kw_only=True)
class PlantSection:
    """``[plant]``: the hanging points (eq. 8); ``points`` overrides them one by one."""

    mass: float = 3000.0
    friction: float = 0.15
    normal_force: float = 2000.0
    g: float = 9.81
    force_max: float = 75000.0
    points: list[dict[str, float]] | None = None  # leader first


@dataclass(frozen=True, kw_only=True)
class CanSection:
    """``[can]``: the bus. ``fd``: CAN FD frames, the data phase at ``data_bitrate`` when
    ``brs`` (bit-rate switch) is set, else at ``bitrate`` too."""

    bitrate: int = 500000
    plant_io: str = "shared"
    fd: bool = False
    data_bitrate: int = 2000000
    brs: bool = True


@dataclass(frozen=True, kw_only=True)
class MetricsSection:
    """``[metrics]``: how the run is measured."""

    settling_tolerance: float = 0.01


@dataclass(frozen=True, kw_only=True)
class ProtectionSection:
    """``[protection]``: end-to-end protection, refreshes and timeouts of STATE frames."""

    e2e: bool = False
    refresh_steps: int = 0
    timeout_steps: int = 3
    #: false, or {mac_bits, freshness_bits}: SecOC-authenticated frames (needs can.fd)
    secoc: Any = False


@dataclass(frozen=True, kw_only=True)
class FaultsSection:
    """``[faults]``: what to inject (see :mod:`canconsensus.scenario.faults`)."""

    loss: float = 0.0
    loss_sync: float = 0.0
    loss_state: float = 0.0
    loss_cmd: float = 0.0
    loss_sensor: float = 0.0
    burst_length: int = 1
    corrupt: float = 0.0
    corrupt_bits: int = 1
    silent: list[dict[str, Any]] = field(default_factory=list)
    babble: list[dict[str, Any]] = field(default_factory=list)
    bus_off: list[dict[str, Any]] = field(default_factory=list)
    delay_s: float = 0.0
    jitter_s: float = 0.0


@dataclass(frozen=True, kw_only=True)
class AttacksSection:
    """``[attacks]``: what a rogue node does (see :mod:`canconsensus.scenario.attacks`)."""

    spoof: list[dict[str, Any]] = field(default_factory=list)
    replay: list[dict[str, Any]] = field(default_factory=list)
    masquerade: list[dict[str, Any]] = field(default_factory=list)


@dataclass(frozen=True, kw_only=True)
class ScenarioFile:
    """The whole file: the top-level keys, then the sections."""

    name: str = "unnamed"
    description: str = ""
    duration_s: float = 30.0
    control_period_s: float = 0.01
    seed: int = 0
    graph: GraphSection
    initial: InitialSection
    quantizer: QuantizerSection = field(default_factory=QuantizerSection)
    zoom: ZoomSection = field(default_factory=ZoomSection)
    states: StatesSection = field(default_factory=StatesSection)
    sensor: SensorSection = field(default_factory=SensorSection)
    plant: PlantSection = field(default_factory=PlantSection)
    can: CanSection = field(default_factory=CanSection)
    metrics: MetricsSection = field(default_factory=MetricsSection)
    protection: ProtectionSection = field(default_factory=ProtectionSection)
    faults: FaultsSection = field(default_factory=FaultsSection)
    attacks: AttacksSection = field(default_factory=AttacksSection)


def _sections(cls: type) -> dict[str, type]:
    """The fields of ``cls`` whose type is a section dataclass, by name."""
    hints = get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)
            if dataclasses.is_dataclass(hints[f.name])}


#: the sections, by name (``""`` is the top level)
SECTIONS: dict[str, type] = {"": ScenarioFile, **_sections(ScenarioFile)}

#: the allowed keys of each section (``""`` is the top level), in field order
KEYS: dict[str, tuple[str, ...]] = {
    name: tuple(f.name for f in dataclasses.fields(cls)) for name, cls in SECTIONS.items()
}


def defaults(cls: type = ScenarioFile) -> dict[str, Any]:
    """The defaults of ``cls``'s fields, in field order, sections as nested dicts (fresh)."""
    sections = _sections(cls)
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:
            value = defaults(sections[f.name]) if f.name in sections else f.default_factory()
        else:
            continue  # required
        if value is not None:  # None: optional, absent unless given
            out[f.name] = value
    return out
