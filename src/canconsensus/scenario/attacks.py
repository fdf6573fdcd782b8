"""The attack plan of a scenario (section ``[attacks]``) and its SecOC settings.

A rogue node on the bus (:mod:`canconsensus.sim.nodes.attacker`) carries the plan out:
it knows the DBC and every E2E rule (anyone can compute a CRC-8), but no SecOC key.
The plan is plain data, validated with the rest of the scenario.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum
from typing import Any

__all__ = ["AttackPlan", "Masquerade", "ReplayAttack", "SecocParams", "Spoof", "Strategy"]

#: The classes a spoofer can forge: every frame some node acts on.
SPOOFABLE = ("SYNC", "STATE", "REFRESH", "CMD", "SENSOR")


class Strategy(StrEnum):
    """How a forged frame's values are chosen."""

    BIAS = "bias"  # the victim's last genuine value plus a constant
    EXTREME = "extreme"  # the largest value the signal holds (a runaway command)


@dataclass(frozen=True)
class Spoof:
    """Forged ``cls`` frames under ``node``'s identifier, one a step in [start, start+D)."""

    cls: str  # SYNC, STATE, REFRESH, CMD or SENSOR
    node: str  # whose frames: plant (SYNC), leader or follower_i (the agent's frames)
    start_s: float
    duration_s: float
    strategy: Strategy = Strategy.BIAS
    bias: float | None = None  # in the signal's raw units; None: the class's default

    def covers(self, t: float) -> bool:
        return self.start_s <= t < self.start_s + self.duration_s


@dataclass(frozen=True)
class ReplayAttack:
    """Frames captured in [start, start+D) are sent again from ``at_s`` on."""

    start_s: float
    duration_s: float
    at_s: float


@dataclass(frozen=True)
class Masquerade:
    """``node`` is driven bus-off at ``start_s`` (timed bus) and the attacker speaks for it."""

    node: str
    start_s: float


@dataclass(frozen=True)
class SecocParams:
    """``[protection] secoc = {mac_bits, freshness_bits}`` (AUTOSAR SecOC).

    ``counter_bits`` is not a key: the scenario derives it, enough bits to number the
    frames its busiest sender (the plant: a SYNC and one SENSOR per agent) sends in one
    step, at least 4.
    """

    mac_bits: int = 24
    freshness_bits: int = 8
    counter_bits: int = 4

    @property
    def authenticator_bits(self) -> int:
        return self.mac_bits + self.freshness_bits


@dataclass(frozen=True)
class AttackPlan:
    spoof: tuple[Spoof, ...] = ()
    replay: tuple[ReplayAttack, ...] = ()
    masquerade: tuple[Masquerade, ...] = ()

    @property
    def active(self) -> bool:
        return bool(self.spoof or self.replay or self.masquerade)

    def windows(self, run_s: float) -> list[tuple[float, float]]:
        """Every attack's [start, end) in seconds (a masquerade lasts to the run's end)."""
        out = [(s.start_s, s.start_s + s.duration_s) for s in self.spoof]
        out += [(r.at_s, r.at_s + r.duration_s) for r in self.replay]
        out += [(m.start_s, run_s) for m in self.masquerade]
        return out

    def as_dict(self) -> dict[str, Any]:
        return {
            "spoof": [{"class": s.cls, "node": s.node, "start_s": s.start_s,
                       "duration_s": s.duration_s, "strategy": str(s.strategy),
                       **({} if s.bias is None else {"bias": s.bias})} for s in self.spoof],
            "replay": [{"start_s": r.start_s, "duration_s": r.duration_s, "at_s": r.at_s}
                       for r in self.replay],
            "masquerade": [{"node": m.node, "start_s": m.start_s} for m in self.masquerade],
        }
