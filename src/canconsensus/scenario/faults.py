"""The fault plan of a scenario (section ``[faults]``): what to inject, where and when.

:class:`canconsensus.network.faults.FaultInjector` carries it out at each node's
transmitter; the plan itself is plain data, validated with the rest of the scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

__all__ = ["BusFault", "FaultPlan", "SilentInterval"]


@dataclass(frozen=True)
class SilentInterval:
    node: str  # "leader", "follower_2", ...
    start_s: float
    duration_s: float

    def covers(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


@dataclass(frozen=True)
class BusFault:
    """A fault of the bus itself (timed bus): ``kind`` is "babble" or "bus_off"."""

    kind: str
    node: str
    start_s: float
    duration_s: float = 0.0


@dataclass(frozen=True)
class FaultPlan:
    loss: dict[str, float] = field(default_factory=dict)  # by message class
    burst_length: int = 1
    corrupt: float = 0.0
    corrupt_bits: int = 1
    silent: tuple[SilentInterval, ...] = ()
    bus: tuple[BusFault, ...] = ()
    delay_s: float = 0.0
    jitter_s: float = 0.0

    @property
    def active(self) -> bool:
        return bool(any(self.loss.values()) or self.corrupt > 0 or self.silent
                    or self.delay_s > 0 or self.jitter_s > 0)

    def as_dict(self) -> dict[str, Any]:
        return {
            "loss": dict(self.loss),
            "burst_length": self.burst_length,
            "corrupt": self.corrupt,
            "corrupt_bits": self.corrupt_bits,
            "silent": [
                {"node": s.node, "start_s": s.start_s, "duration_s": s.duration_s}
                for s in self.silent
            ],
            "delay_s": self.delay_s,
            "jitter_s": self.jitter_s,
            "bus": [
                {"kind": b.kind, "node": b.node, "start_s": b.start_s, "duration_s": b.duration_s}
                for b in self.bus
            ],
        }
