"""Seeded fault injection: which frames a node's transmitter loses, corrupts or withholds.

Pure decisions, no I/O: every sending node owns a :class:`FaultInjector`
seeded from the scenario seed and the node's name, so the same scenario and
seed give the same faults, frame for frame, in one process or many.

Faults (scenario section ``[faults]``, CLI ``--loss``, ``--corrupt``,
``--silent``):

* loss: each frame of a message class is lost with a probability; with
  ``burst_length`` > 1 a loss starts a burst of that many frames of the
  same source;
* corruption: flips ``corrupt_bits`` random bits of the data field of a
  STATE or CMD frame (a fault past the CAN controller's CRC, e.g. in a
  gateway, which only end-to-end protection can catch);
* silence: a node sends no STATE frame over an interval, then returns;
* delay and jitter (timed bus only): a controller's frames reach the bus
  ``delay_s`` plus a uniform ``[0, jitter_s)`` after it sends them (its
  computation and driver latency);
* babbling (timed bus only): from ``start_s`` for ``duration_s`` a faulty
  node floods the backbone with 8-byte frames of ID 0x001, which win every
  arbitration against SYNC (0x080) and everything below it;
* bus-off (timed bus only): at ``start_s`` a node's transmitter meets 32
  errors in a row, its transmit error counter passes 255 and it goes
  bus-off (ISO 11898 fault confinement), sending and receiving nothing until
  it recovers after 128 x 11 recessive bit times."""

from __future__ import annotations

import hashlib
import random
from dataclasses import dataclass

from canconsensus.network.ids import MessageClass
from canconsensus.scenario.faults import FaultPlan

__all__ = ["BABBLE_ID", "BUS_OFF_ERRORS", "FaultEvent", "FaultInjector"]

_STATE = MessageClass.STATE  # per frame: a module global is cheaper than the enum's attribute
_CORRUPTIBLE = (MessageClass.STATE, MessageClass.CMD)

BABBLE_ID = 0x001
BUS_OFF_ERRORS = 32  # 32 x 8 = 256 > 255: bus-off


@dataclass(frozen=True)
class FaultEvent:
    t: float
    node: str
    kind: str  # "lost", "corrupted", "silenced"
    arbitration_id: int
    detail: str = ""


class FaultInjector:
    """The fault decisions of one node's transmitter."""

    def __init__(self, plan: FaultPlan, seed: int, node: str) -> None:
        self.plan = plan
        self.node = node
        digest = hashlib.sha256(f"{seed}/{node}".encode()).digest()
        self._rng = random.Random(int.from_bytes(digest[:8], "little"))
        self._burst: dict[int, int] = {}
        self.events: list[FaultEvent] = []
        self._silent = tuple(s for s in plan.silent if s.node == node)

    def transmit(
        self, t: float, kind: str, arbitration_id: int, data: bytes
    ) -> bytes | None:
        """The data that reaches the bus, or None if the frame is lost or withheld."""
        if kind == _STATE and any(s.covers(t) for s in self._silent):
            self.events.append(FaultEvent(t, self.node, "silenced", arbitration_id))
            return None
        left = self._burst.get(arbitration_id, 0)
        if left > 0:
            self._burst[arbitration_id] = left - 1
            self.events.append(FaultEvent(t, self.node, "lost", arbitration_id, "burst"))
            return None
        p = self.plan.loss.get(kind, 0.0)
        if p > 0 and self._rng.random() < p:
            self._burst[arbitration_id] = self.plan.burst_length - 1
            self.events.append(FaultEvent(t, self.node, "lost", arbitration_id))
            return None
        if (
            self.plan.corrupt > 0
            and kind in _CORRUPTIBLE
            and data
            and self._rng.random() < self.plan.corrupt
        ):
            flipped = bytearray(data)
            positions = self._rng.sample(range(8 * len(data)), min(self.plan.corrupt_bits,
                                                                     8 * len(data)))
            for pos in positions:
                flipped[pos // 8] ^= 1 << (pos % 8)
            self.events.append(FaultEvent(
                t, self.node, "corrupted", arbitration_id,
                "bits " + ",".join(str(p) for p in sorted(positions)),
            ))
            return bytes(flipped)
        return data

    def latency(self) -> float:
        """Extra seconds before a controller's frame reaches the bus (delay + jitter)."""
        if self.plan.jitter_s > 0:
            return self.plan.delay_s + self.plan.jitter_s * self._rng.random()
        return self.plan.delay_s
