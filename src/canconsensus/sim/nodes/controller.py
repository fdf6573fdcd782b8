"""The agent controller nodes: the leader (agent 0) and the followers (1..N).

Each step n, once SYNC(n) and its own SENSOR_i(n) have arrived, an agent
encodes its measured state into STATE_i(n). A follower then waits for the
STATE_j(n) of every neighbour it listens to, decodes them into its
estimates, applies eq. 13 and sends CMD_i(n), the codeword of
``k q(u_i/k)``. A STATE frame that does not come leaves the follower
holding its last estimate of that neighbour (and is counted).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar, Final

import can
from mypy_extensions import mypyc_attr

from canconsensus.network.codec import Decoded, FrameCodec
from canconsensus.network.ids import MessageClass
from canconsensus.scenario.model import Scenario
from canconsensus.sim.nodes.base import SLOT_BITS, Node, slot_of
from canconsensus.sim.roles import AgentController, StateWord, measured, state_word

# Message classes as module globals: cheaper per frame than the enum's attributes.
# (Final: compiled, C statics rather than look-ups in the module dict)
_SYNC: Final = MessageClass.SYNC
_STATE: Final = MessageClass.STATE
_REFRESH: Final = MessageClass.REFRESH
_SENSOR: Final = MessageClass.SENSOR
_SYNC_SLOT: Final = slot_of(MessageClass.SYNC, 0)

__all__ = ["FollowerNode", "LeaderNode", "make_agent_node"]


@mypyc_attr(allow_interpreted_subclasses=True)
class _AgentNode(Node):
    role: ClassVar[str] = "agent"
    deadline_rank: ClassVar[int] = 0

    def __init__(
        self,
        agent: int,
        scenario: Scenario,
        codec: FrameCodec,
        buses: Mapping[str, can.BusABC],
        *,
        realtime: bool = False,
        clocked: bool = False,
    ) -> None:
        self.agent = agent
        super().__init__(scenario, codec, buses, realtime=realtime, clocked=clocked)
        self.ctrl = AgentController(self.scenario, agent)
        self.zoom = self.scenario.make_zoom()  # only to turn beta into k
        self.listens = tuple(self.ctrl.neighbours)
        self._sensor_slot = slot_of(_SENSOR, agent)
        #: per neighbour listened to: its agent and the slots of its STATE and its REFRESH
        self._links = [(j, slot_of(_STATE, j), slot_of(_REFRESH, j)) for j in self.listens]
        self._float_states = self.scenario.state_coding == "float32"
        self.state_sent = False
        self.measurement = (0.0, 0.0)
        self.measured_step = -1
        self.late_used = 0
        self.steps_skipped = 0
        self.beta = 0

    def accepts(self, decoded: Decoded) -> bool:
        if decoded.kind == _SYNC:
            return True
        if decoded.kind == _SENSOR:
            return decoded.agent == self.agent
        return decoded.kind in (_STATE, _REFRESH) and decoded.agent in self.listens

    def advance(self) -> None:
        while not self.done and self._try_step():
            pass

    def _try_step(self) -> bool:
        """Progress on the current step; True when the step closed."""
        if not self.state_sent:
            pending = self._pending
            sync = pending.get((self.step << SLOT_BITS) | _SYNC_SLOT)
            if sync is None:
                if not self._skip_to_latest_sync():
                    return False
                sync = pending[(self.step << SLOT_BITS) | _SYNC_SLOT]
            if self.step > self.last_step:  # the closing SYNC
                self.done = True
                return False
            sensor = pending.pop((self.step << SLOT_BITS) | self._sensor_slot, None)
            if sensor is None:
                return False
            self.beta = int(sync["BETA"])
            self.measurement = measured(self.scenario, int(sensor["POS"]), int(sensor["VEL"]))
            self.measured_step = self.step
            self._send_state()
        return self._after_state()

    def _skip_to_latest_sync(self) -> bool:
        """SYNC frames of later steps came while this step's never did (a flooded or
        bus-off bus): go on from the latest of them, counting the steps skipped."""
        later = [step for step in self.filed_steps(_SYNC_SLOT) if step > self.step]
        if not later:
            return False
        target = max(later)
        self.steps_skipped += target - self.step
        self.frames_missing += target - self.step
        self.on_skip(target - self.step)
        self.drop_step(target - 1)
        self.step = target
        return True

    def on_skip(self, steps: int) -> None:
        """Steps passed by without this node (see :meth:`_skip_to_latest_sync`)."""

    def _send_state(self) -> None:
        k = self.zoom.k(self.beta)
        x1, x2 = self.measurement  # (compiled, a *-call would go the generic way)
        word = self.ctrl.encode_state(x1, x2, k, self.step)
        ts = self.timestamp(self.step)
        if word.kind == _STATE:
            self.send(self.codec.state(self.agent, self.step, self.beta, word.c1, word.c2,
                                       word.saturated, ts))
        elif word.kind == _REFRESH:
            self.send(self.codec.refresh(self.agent, self.step, int(word.c1), int(word.c2), ts))
        self.state_sent = True

    def _after_state(self) -> bool:
        self._next_step()
        return True

    def _next_step(self) -> None:
        self.drop_step(self.step)
        self.state_sent = False
        self.step += 1

    #: Fraction of the period after SYNC at which a controller stops waiting.
    DEADLINE = 0.5

    def next_wakeup(self) -> float | None:
        if self.done or ((self.step << SLOT_BITS) | _SYNC_SLOT) not in self._pending:
            return None
        return (self.step + self.DEADLINE) * self.period

    def wakeup(self, t: float) -> None:
        self.on_deadline()

    def on_deadline(self) -> bool:
        # Without SYNC nothing starts; a missing SENSOR keeps the last measurement.
        if self.done or not self.has_slot(_SYNC_SLOT, self.step):
            return False
        if not self.state_sent:
            if self.step > self.last_step:
                self.done = True
                return True
            sync = self._pending[(self.step << SLOT_BITS) | _SYNC_SLOT]
            self.beta = int(sync["BETA"])
            self.frames_missing += 1
            self._send_state()
        return self._deadline_after_state()

    def _deadline_after_state(self) -> bool:
        self._next_step()
        self.advance()
        return True

    def result(self) -> dict[str, Any]:
        out = super().result()
        out.update(
            agent=self.agent,
            state_saturations=self.ctrl.state_saturations,
            states_suppressed=self.ctrl.states_suppressed,
            late_frames_used=self.late_used,
            steps_skipped=self.steps_skipped,
        )
        return out


@mypyc_attr(allow_interpreted_subclasses=True)
class LeaderNode(_AgentNode):
    """Agent 0 (:func:`make_agent_node` gives it that number)."""

    role: ClassVar[str] = "leader"


@mypyc_attr(allow_interpreted_subclasses=True)
class FollowerNode(_AgentNode):
    role: ClassVar[str] = "follower"

    def __init__(
        self,
        agent: int,
        scenario: Scenario,
        codec: FrameCodec,
        buses: Mapping[str, can.BusABC],
        *,
        realtime: bool = False,
        clocked: bool = False,
    ) -> None:
        super().__init__(agent, scenario, codec, buses, realtime=realtime, clocked=clocked)
        self.u: list[float] = []
        self.qu: list[float] = []
        self.event_triggered = self.scenario.event_triggered
        self.heartbeat = self.scenario.heartbeat_steps
        self.last_heard = dict.fromkeys(self.listens, 0)
        self.states_silent = 0
        self.heartbeats_missed = 0
        self.first_miss_t: float | None = None

    def _after_state(self) -> bool:
        pending = self._pending
        base = self.step << SLOT_BITS
        for _, state, refresh in self._links:
            if (base | state) not in pending and (base | refresh) not in pending:
                return False
        self._command()
        return True

    def _command(self) -> None:
        for j, state, refresh in self._links:
            word = self._word(state, refresh)
            if word is None:
                if self.event_triggered:
                    # Silence is a zero innovation; a whole heartbeat period of it is loss.
                    self.states_silent += 1
                    if self.step - self.last_heard[j] > self.heartbeat:
                        self.heartbeats_missed += 1
                else:
                    self.frames_missing += 1  # hold the last estimate of j
                    if self.first_miss_t is None:
                        self.first_miss_t = self.step * self.period
                k_j = 1.0
            else:
                self.last_heard[j] = self.step
                k_j = self.zoom.k(word[1])
            self.ctrl.receive(j, None if word is None else word[0], k_j, self.step)
        k = self.zoom.k(self.beta)
        x1, x2 = self.measurement
        u, index, qu, sat = self.ctrl.compute_input(x1, x2, k)
        self.u.append(u)
        self.qu.append(qu)
        self.send(self.codec.cmd(self.agent, self.step, self.beta, index, sat,
                                 self.timestamp(self.step)))
        self._next_step()

    def late(self, decoded: Decoded, step: int | None) -> None:
        """A frame of the step just closed, used in this one.

        A late SENSOR is still the freshest measurement; a late STATE's
        innovation corrects the estimate of its sender before this step's
        prediction, which puts both estimates level again.
        """
        if decoded.kind == _SENSOR and step is not None and decoded.agent == self.agent:
            if not self.state_sent and step >= self.measured_step:
                self.measurement = measured(
                    self.scenario, int(decoded.values["POS"]), int(decoded.values["VEL"])
                )
                self.measured_step = step
                self.late_used += 1
            return
        if (decoded.kind == _REFRESH and step == self.step - 1
                and decoded.agent in self.listens):
            self.ctrl.receive(decoded.agent, state_word(_REFRESH, int(decoded.values["POS"]),
                                                       int(decoded.values["VEL"]), False),
                              1.0, step)
            self.late_used += 1
            return
        if (decoded.kind == _STATE and step == self.step - 1 and not self._float_states
                and decoded.agent in self.listens):
            k = self.zoom.k(int(decoded.values["BETA"]))
            self.ctrl.receive_late(decoded.agent, int(decoded.values["POS"]),
                                   int(decoded.values["VEL"]), k)
            self.late_used += 1

    def _word(self, state: int, refresh: int) -> tuple[StateWord, int] | None:
        """A neighbour's word of the current step and its beta, if it arrived (given the
        slots of its STATE and its REFRESH)."""
        values = self.take_slot(refresh, self.step)
        if values is not None:
            return state_word(_REFRESH, int(values["POS"]), int(values["VEL"]), False), 0
        values = self.take_slot(state, self.step)
        if values is None:
            return None
        if self._float_states:
            return state_word(_STATE, float(values["POS"]), float(values["VEL"]), False), 0
        return (state_word(_STATE, int(values["POS"]), int(values["VEL"]), bool(values["SAT"])),
                int(values["BETA"]))

    def _deadline_after_state(self) -> bool:
        self._command()
        self.advance()
        return True

    def on_skip(self, steps: int) -> None:
        # No input was computed for the skipped steps: the motor held its last command.
        last = (self.u[-1], self.qu[-1]) if self.u else (0.0, 0.0)
        self.u.extend([last[0]] * steps)
        self.qu.extend([last[1]] * steps)

    def result(self) -> dict[str, Any]:
        out = super().result()
        out.update(
            u=self.u, qu=self.qu, input_saturations=self.ctrl.input_saturations,
            states_silent=self.states_silent, heartbeats_missed=self.heartbeats_missed,
            safe_steps=self.ctrl.safe_steps, desync_steps=self.ctrl.desync_steps,
            first_miss_t=self.first_miss_t,
        )
        return out


def make_agent_node(agent: int, *args: Any, **kwargs: Any) -> _AgentNode:
    return (LeaderNode if agent == 0 else FollowerNode)(agent, *args, **kwargs)
