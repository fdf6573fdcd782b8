"""A run's figures as typed records: accuracy, zoom, traffic on the wire, fault counters.

:class:`RunResult` is what :func:`canconsensus.run` returns. It holds the run's
summary (exactly what ``canconsensus run`` writes as summary.json, see
docs/summary.md) and reads it out as records, so that a notebook writes
``result.traffic.bits_per_second`` rather than ``summary["bits_per_second"]``.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, Self

from canconsensus.consensus.trajectory import Trajectory
from canconsensus.scenario.model import Scenario
from canconsensus.sim.reference import SimResult

__all__ = [
    "Accuracy",
    "ChannelTraffic",
    "ClassTraffic",
    "FaultCounters",
    "ReplayResult",
    "RunResult",
    "TrafficSummary",
    "ZoomSummary",
    "summarize",
]


def _pick(cls: type[Any], data: Mapping[str, Any]) -> dict[str, Any]:
    return {f.name: data[f.name] for f in fields(cls) if f.name in data}


@dataclass(frozen=True)
class Accuracy:
    """Consensus accuracy, from the measured positions and speeds (m, m/s, s)."""

    final_position_error: float
    final_velocity_error: float
    rms_position_error: float
    max_position_error: float
    tail_position_error: float  # max over the last 10% of the run
    settling_time_s: float | None  # None: never settled within the tolerance
    settling_tolerance: float
    max_quantization_error: float | None = None  # None where the input is not known (replay)

    @classmethod
    def from_summary(cls, data: Mapping[str, Any]) -> Self:
        return cls(**_pick(cls, data))


@dataclass(frozen=True)
class ZoomSummary:
    enabled: bool
    k0: float
    psi: float | None
    pi: float | None
    final_k: float
    final_beta: int
    zoom_in_events: int
    zoom_out_events: int


@dataclass(frozen=True)
class ClassTraffic:
    """One message class's share of the wire."""

    frames: int
    wire_bits: int
    bits_per_second: float
    wire_bits_nominal: int = 0  # at the nominal bitrate (classic CAN: all of them)
    wire_bits_data: int = 0  # in CAN FD data phases, at the data bitrate
    bus_time_s: float = 0.0  # the sum of the frames' times on the wire


@dataclass(frozen=True)
class ChannelTraffic:
    """One channel's (backbone, plant I/O) share of the wire."""

    frames: int
    wire_bits: int
    bits_per_second: float
    bus_load: float
    wire_bits_nominal: int = 0
    wire_bits_data: int = 0
    bus_time_s: float = 0.0


@dataclass(frozen=True)
class TrafficSummary:
    """Bits on the wire, as the logger (or a replay) measured them from the frames."""

    frames: int
    wire_bits: int
    bits_per_second: float
    payload_bits_per_second: float
    information_bits_per_second: float
    backbone_bits_per_second: float
    plant_io_bits_per_second: float
    bitrate: int
    bus_load: float
    peak_bus_load: float
    clock: str
    unknown_frames: int
    malformed_frames: int
    by_class: Mapping[str, ClassTraffic]
    by_channel: Mapping[str, ChannelTraffic]
    kernel_rx_drops: int | None = None
    #: CAN FD: whether the frames were FD, how many, and the data phase's bitrate
    fd: bool = False
    fd_frames: int = 0
    data_bitrate: int | None = None
    wire_bits_nominal: int = 0
    wire_bits_data: int = 0
    #: the sum of every frame's time on the wire; ``bus_load`` is it over
    #: ``wire_duration_s``
    bus_time_s: float = 0.0
    wire_duration_s: float = 0.0

    @classmethod
    def from_summary(cls, data: Mapping[str, Any]) -> Self:
        values = _pick(cls, data)
        values["by_class"] = {k: ClassTraffic(**v) for k, v in data["by_class"].items()}
        values["by_channel"] = {k: ChannelTraffic(**v) for k, v in data["by_channel"].items()}
        return cls(**values)


@dataclass(frozen=True)
class FaultCounters:
    """Injected faults and what the receivers made of them."""

    frames_dropped: int
    frames_corrupted: int
    corruptions_detected: int
    corruptions_undetected: int
    frames_silenced: int
    babble_events: int
    bus_off_events: int
    frames_bus_off: int
    frames_missing: int
    frames_late: int
    late_frames_used: int
    overruns: int
    safe_mode_steps: int
    e2e_status: Mapping[str, int]

    @classmethod
    def from_summary(cls, data: Mapping[str, Any]) -> Self:
        return cls(**_pick(cls, data))


def summarize(result: SimResult) -> dict[str, Any]:
    """The summary of a simulated run: scenario, zoom, accuracy and counters."""
    from canconsensus.consensus.metrics import consensus_metrics

    s = result.scenario
    traj = result.trajectory
    summary: dict[str, Any] = {
        "scenario": s.name,
        "mode": result.mode,
        "duration_s": s.n_steps * s.control_period_s,
        "control_period_s": s.control_period_s,
        "followers": s.n_followers,
        "quantizer": s.quantizer_kind,
        "quantizer_bits": s.make_quantizer().bits,
        "state_coding": s.state_coding,
        "zoom": {
            "enabled": s.zoom_enabled,
            "k0": s.k0,
            "psi": s.psi if s.zoom_enabled else None,
            "pi": s.pi if s.zoom_enabled else None,
            "final_k": float(traj.k[-1]),
            "final_beta": int(traj.beta[-1]),
            "zoom_in_events": int((traj.phase == 1).sum()),
            "zoom_out_events": int((traj.phase == -1).sum()),
        },
    }
    summary.update(
        consensus_metrics(
            traj.t, traj.m1, traj.m2, tolerance=s.settling_tolerance, u=traj.u, qu=traj.qu
        )
    )
    summary.update(result.counters)
    return summary


@dataclass
class RunResult:
    """A finished run: its scenario, trajectory and every figure of its summary.json."""

    scenario: Scenario
    mode: str
    trajectory: Trajectory
    _summary: dict[str, Any]
    #: wire bits per 100 ms window and message class (None without a bus)
    windowed_bits: Mapping[str, list[int]] | None = None

    def summary(self) -> dict[str, Any]:
        """A copy of the summary: what ``canconsensus run`` writes as summary.json."""
        return copy.deepcopy(self._summary)

    @property
    def accuracy(self) -> Accuracy:
        return Accuracy.from_summary(self._summary)

    @property
    def zoom(self) -> ZoomSummary:
        return ZoomSummary(**self._summary["zoom"])

    @property
    def traffic(self) -> TrafficSummary | None:
        """The wire figures; None for the bus-free reference loop."""
        if "wire_bits" not in self._summary:
            return None
        return TrafficSummary.from_summary(self._summary)

    @property
    def faults(self) -> FaultCounters:
        return FaultCounters.from_summary(self._summary)

    @property
    def period_jitter_s(self) -> Mapping[str, float] | None:
        """Real-time pacing: SYNC period jitter p50, p99 and max (None unless paced)."""
        return self._summary.get("period_jitter_s")


@dataclass
class ReplayResult:
    """A measured log: its wire figures, and its accuracy where it has SENSOR frames."""

    _summary: dict[str, Any]

    def summary(self) -> dict[str, Any]:
        """A copy of the summary: what ``canconsensus replay --out`` writes as summary.json."""
        return copy.deepcopy(self._summary)

    @property
    def traffic(self) -> TrafficSummary:
        return TrafficSummary.from_summary(self._summary)

    @property
    def accuracy(self) -> Accuracy | None:
        """None for a log without the SENSOR frames of every hanging point."""
        if "final_position_error" not in self._summary:
            return None
        return Accuracy.from_summary(self._summary)

    @property
    def damaged(self) -> bool:
        """True if reading stopped at damage; ``summary()["damage"]`` says where."""
        return bool(self._summary.get("damaged"))
