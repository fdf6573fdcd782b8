"""The rogue node: an attacker on the bus that forges, replays and masquerades.

It is a node like the others: it listens to every frame and sends frames through the
DBC, with valid E2E CRCs and plausible counters (anyone can compute a CRC-8). It has no
SecOC key: where frames carry an authenticator it copies the victim's freshness pattern
and can only guess the MAC (seeded random bits), which a receiver rejects but for a
chance of 2**-mac_bits.

Each attack acts once a step, on the genuine SYNC of step n: it sends its frames for step
n + 1 at once, so they are on the bus before the genuine frames of that step and, filed
first under that step's counter, win over them (a receiver keeps the first frame of a
step; with E2E the genuine one is then a repeat).
"""

from __future__ import annotations

import random
from collections.abc import Mapping
from typing import Any, ClassVar

import can

from canconsensus.consensus.roles import agent_of
from canconsensus.consensus.statecodec import REFRESH_POSITION_RESOLUTION
from canconsensus.network.codec import Decoded, FrameCodec
from canconsensus.network.ids import (
    CMD_BASE,
    REFRESH_BASE,
    SENSOR_BASE,
    STATE_BASE,
    SYNC_COUNTER_BITS,
    SYNC_ID,
    MessageClass,
)
from canconsensus.scenario.attacks import Spoof, Strategy
from canconsensus.scenario.model import Scenario
from canconsensus.sim.nodes.base import Node

__all__ = ["DEFAULT_BIAS", "AttackerNode"]

#: A spoofer's default bias, in each class's raw units: 300 position codewords (STATE),
#: 0.5 m (REFRESH at 1e-4 m, SENSOR at the scenario's resolution), 100 input levels
#: (CMD) and 3 zoom epochs (SYNC).
DEFAULT_BIAS = {"STATE": 300.0, "REFRESH": 0.5, "CMD": 100.0, "SENSOR": 0.5, "SYNC": 3.0}

_BASES = {"STATE": STATE_BASE, "REFRESH": REFRESH_BASE, "CMD": CMD_BASE,
          "SENSOR": SENSOR_BASE}


class AttackerNode(Node):
    role: ClassVar[str] = "attacker"
    deadline_rank: ClassVar[int] = 3

    def __init__(self, scenario: Scenario, codec: FrameCodec,
                 buses: Mapping[str, can.BusABC], **kwargs: Any) -> None:
        super().__init__(scenario, codec, buses, **kwargs)
        self.plan = scenario.attacks
        self.rng = random.Random(f"canconsensus-attacker-{scenario.seed}")
        self.done = True  # it never holds the run up
        self.beta = 0
        self.sync_step: int | None = None
        #: the last genuine values of each frame ID (what a bias is added to)
        self.last: dict[int, dict[str, Any]] = {}
        self.last_data: dict[int, bytes] = {}
        #: replay: frames captured, by the step they were heard in
        self.captured: dict[int, list[can.Message]] = {}
        self.forged: list[tuple[int, bytes, int]] = []  # (ID, data, step sent in)
        self._own: set[tuple[int, bytes]] = set()
        self.events: list[dict[str, Any]] = []
        self._ranges = {
            (m.frame_id, sig.name[len(m.name) + 1:]): (
                (-(1 << (sig.length - 1)), (1 << (sig.length - 1)) - 1) if sig.is_signed
                else (0, (1 << sig.length) - 1))
            for m in codec.db.messages for sig in m.signals
        }

    # -- listening ------------------------------------------------------------
    def accepts(self, decoded: Decoded) -> bool:
        return True

    def waiting(self) -> bool:
        return False

    def handle(self, msg: can.Message) -> None:
        aid = msg.arbitration_id
        decoded = self.codec.decode(msg)
        if decoded is None:
            return
        data = bytes(msg.data)
        if (aid, data) in self._own:
            return  # its own frame, delivered back (receive_own_messages)
        self.last[aid] = decoded.values
        self.last_data[aid] = data
        if decoded.kind == MessageClass.SYNC:
            counter = int(decoded.values["COUNTER"])
            if self.sync_step is None:
                self.sync_step = counter
            else:
                self.sync_step += (counter - self.sync_step) % (1 << SYNC_COUNTER_BITS)
            self.beta = int(decoded.values["BETA"])
            self.step = self.sync_step
            self._act(self.sync_step)
        elif self.sync_step is not None and self._capturing(self.sync_step * self.period):
            self.captured.setdefault(self.sync_step, []).append(msg)

    def _capturing(self, t: float) -> bool:
        return any(r.start_s <= t < r.start_s + r.duration_s for r in self.plan.replay)

    # -- attacking ------------------------------------------------------------
    def _act(self, n: int) -> None:
        target = n + 1
        if target > self.last_step:
            return
        t = target * self.period
        for spoof in self.plan.spoof:
            if spoof.covers(t):
                self._spoof(spoof, n, target, "spoof")
        for mask in self.plan.masquerade:
            if t >= mask.start_s:
                for cls in ("STATE", "CMD"):
                    self._spoof(Spoof(cls, mask.node, mask.start_s, 1e9,
                                      Strategy.EXTREME if cls == "CMD" else Strategy.BIAS),
                                n, target, "masquerade")
        for replay in self.plan.replay:
            if replay.at_s <= t < replay.at_s + replay.duration_s:
                source = target - round((replay.at_s - replay.start_s) / self.period)
                for old in self.captured.get(source, []):
                    copy = can.Message(arbitration_id=old.arbitration_id, data=old.data,
                                       is_extended_id=False, is_fd=old.is_fd,
                                       bitrate_switch=old.bitrate_switch,
                                       timestamp=self.timestamp(n))
                    self._send(copy, n, "replay", f"step {source} again at step {target}")

    def _value(self, aid: int, signal: str, raw: float) -> int:
        low, high = self._ranges[(aid, signal)]
        return round(min(max(raw, low), high))  # inf: the signal's largest value

    def _spoof(self, spoof: Spoof, n: int, target: int, kind: str) -> None:
        cls = spoof.cls
        agent = 0 if cls == "SYNC" else agent_of(spoof.node)
        if agent is None:
            return
        aid = SYNC_ID if cls == "SYNC" else _BASES[cls] + agent
        extreme = spoof.strategy is Strategy.EXTREME
        bias = DEFAULT_BIAS[cls] if spoof.bias is None else spoof.bias
        last = self.last.get(aid)
        if last is None and cls != "SYNC":
            return  # nothing heard of the victim yet: nothing plausible to send
        ts = self.timestamp(n)
        s = self.scenario
        codec = self.codec
        if cls == "SYNC":
            beta = self.beta + (127 if extreme else int(bias))
            msg = codec.sync(target, self._value(aid, "BETA", beta), ts)
        elif cls == "STATE":
            assert last is not None
            pos = (float("inf") if extreme else int(last.get("POS", 0)) + bias)
            msg = codec.state(agent, target, self.beta, self._value(aid, "POS", pos),
                              int(last.get("VEL", 0)), False, ts)
        elif cls == "REFRESH":
            assert last is not None
            meters = 10.0 if extreme else bias
            raw = int(last["POS"]) + meters / REFRESH_POSITION_RESOLUTION
            msg = codec.refresh(agent, target, self._value(aid, "POS", raw), int(last["VEL"]),
                                ts)
        elif cls == "CMD":
            assert last is not None
            q = float("inf") if extreme else int(last["Q"]) + bias
            msg = codec.cmd(agent, target, self.beta, self._value(aid, "Q", q), False, ts)
        else:  # SENSOR
            assert last is not None
            meters = 10.0 if extreme else bias
            raw = int(last["POS"]) + meters / s.sensor_position_resolution
            msg = codec.sensor(agent, target, self._value(aid, "POS", raw), int(last["VEL"]),
                               ts)
        self._send(msg, n, kind, f"{cls} of {spoof.node} for step {target} "
                   f"({'extreme' if extreme else f'bias {bias:g}'})")

    def _send(self, msg: can.Message, n: int, kind: str, detail: str) -> None:
        if self.codec.secured:
            msg.data = bytearray(self._guess_authenticator(msg.arbitration_id, bytes(msg.data)))
        data = bytes(msg.data)
        self._own.add((msg.arbitration_id, data))
        self.forged.append((msg.arbitration_id, data, n))
        self.events.append({"t": n * self.period, "node": "attacker", "kind": kind,
                            "id": msg.arbitration_id, "detail": detail})
        self._transmit(msg)

    def _guess_authenticator(self, aid: int, data: bytes) -> bytes:
        """The victim's next freshness value, guessed from its last frame, and a random
        MAC: the best an attacker without the key can do."""
        params = self.scenario.secoc
        length = self.codec.payload_length(aid)
        if params is None or length is None:
            return data
        payload = data[:length]
        last = self.last.get(aid, {})
        fb, mb = params.freshness_bits, params.mac_bits
        fv = (int(last.get("FV", 0)) + 1) % (1 << fb)
        mac = self.rng.getrandbits(mb)
        trailer = (fv | (mac << fb)).to_bytes(-(-(fb + mb) // 8), "little")
        return payload + trailer + data[len(payload) + len(trailer):]

    def result(self) -> dict[str, Any]:
        out = super().result()
        out["attack_events"] = self.events
        out["forged"] = [(aid, data.hex(), n) for aid, data, n in self.forged]
        return out
