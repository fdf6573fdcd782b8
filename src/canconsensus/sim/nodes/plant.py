"""The plant simulator node: every hanging point, SYNC master and zoom coordinator.

Per step n it sends SYNC(n) on the backbone and SENSOR_i(n) for every
hanging point, waits for every follower's CMD_i(n) (and, for the zoom-out
decision, every agent's STATE_j(n) saturation flag), then integrates one
control period and opens step n + 1. After the last step it sends one more
SYNC (step n + 1) that closes the run for every listener.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import Any, ClassVar, Final

import can
from mypy_extensions import mypyc_attr

from canconsensus.network.codec import Decoded, FrameCodec
from canconsensus.network.ids import MessageClass
from canconsensus.scenario.model import Scenario
from canconsensus.sim.nodes.base import SLOT_BITS, Node, slot_of
from canconsensus.sim.roles import PlantSimulator, measured

# Message classes as module globals: cheaper per frame than the enum's attributes.
# (Final: compiled, C statics rather than look-ups in the module dict)
_STATE: Final = MessageClass.STATE
_REFRESH: Final = MessageClass.REFRESH
_CMD: Final = MessageClass.CMD

__all__ = ["PlantNode"]

#: Paced runs sleep until this long before a step is due and spin the rest on the clock:
#: a thread that sleeps to the deadline runs again only when the scheduler wakes it (about
#: 0.15 ms late when idle, up to a tick, 4 ms at HZ = 250, when another task holds its core).
SPIN_S = 0.001 if len(os.sched_getaffinity(0)) > 1 else 0.0  # one CPU: spinning starves


def wait_until(target: float) -> None:
    """Return at ``target`` (``time.perf_counter`` seconds): sleep, then spin the last
    :data:`SPIN_S`. The clock is read again after every sleep, so a sleep that starts late
    (the thread waited for the GIL) or ends early cannot carry the step past its time."""
    clock = time.perf_counter
    while (left := target - clock()) > SPIN_S:
        time.sleep(left - SPIN_S)
    while clock() < target:
        pass


@mypyc_attr(allow_interpreted_subclasses=True)
class PlantNode(Node):
    role: ClassVar[str] = "plant"
    deadline_rank: ClassVar[int] = 1

    def __init__(
        self,
        scenario: Scenario,
        codec: FrameCodec,
        buses: Mapping[str, can.BusABC],
        *,
        realtime: bool = False,
        clocked: bool = False,
    ) -> None:
        super().__init__(scenario, codec, buses, realtime=realtime, clocked=clocked)
        s = self.scenario
        self.sim = PlantSimulator(s)
        self.decoder = s.make_quantizer()
        self.zoom = s.make_zoom()
        self.n_agents = s.graph.n_agents
        self.followers = range(1, self.n_agents)
        # The plant waits for every STATE's saturation flag, unless STATE frames carry
        # none (float32) or may be suppressed (event-triggered): then it takes those
        # that arrived with the step's commands.
        self._wait_states = s.state_coding != "float32" and not s.event_triggered
        self._read_states = s.state_coding != "float32"
        self._cmd_slots = [slot_of(_CMD, i) for i in self.followers]
        #: per agent: the slots of its STATE and its REFRESH
        self._state_slots = [(slot_of(_STATE, j), slot_of(_REFRESH, j))
                             for j in range(self.n_agents)]
        self.beta = 0
        self.saturated = False
        self.saturated_steps = 0
        self.overruns = 0
        self.late_used = 0
        self.open_at: float | None = None
        self.t: list[float] = []
        self.k: list[float] = []
        self.betas: list[int] = []
        self.phases: list[int] = []
        self.x1: list[list[float]] = []
        self.x2: list[list[float]] = []
        self.m1: list[list[float]] = []
        self.m2: list[list[float]] = []
        self.qu: list[list[float]] = []
        self.sync_wall: list[float] = []
        self._t0: float | None = None

    def late(self, decoded: Decoded, step: int | None) -> None:
        """A CMD of the step just closed: the motor takes it from now on (used next step)."""
        if decoded.kind == _CMD and step is not None and step == self.step - 1:
            index = int(decoded.values["Q"])
            if abs(index) <= self.decoder.max_index:
                k = self.zoom.k(int(decoded.values["BETA"]))
                self.sim.set_command(decoded.agent, self.decoder.decode(index, k))
                self.late_used += 1

    def accepts(self, decoded: Decoded) -> bool:
        return decoded.kind == _CMD or (
            decoded.kind in (_STATE, _REFRESH) and self._read_states
        )

    def start(self) -> None:
        super().start()
        self.open_at = None
        self._open_step()

    @property
    def paced_origin(self) -> float | None:
        """A paced run's time origin: ``time.perf_counter()`` when step 0 opened (None
        before it, or unpaced). Step n opens at this plus n h."""
        return self._t0

    @property
    def closing_due(self) -> bool:
        """The next wake-up closes a step at its period's end (rather than opening one)."""
        return self.open_at is None and not self.done

    def next_wakeup(self) -> float | None:
        """Timed bus: open the next step at its start, or close this one at its end."""
        if self.done:
            return None
        if self.open_at is not None:
            return self.open_at
        return (self.step + 1) * self.period

    def reopen_at(self) -> float | None:
        """When the next step opens (None: not set). A call, not ``self.open_at`` again after
        a call that may set it: mypy keeps the narrowing across the call, and mypyc's
        compiled checks would trust it."""
        return self.open_at

    def wakeup(self, t: float) -> None:
        if self.open_at is not None:
            self.open_at = None
            self._open_step()
            return
        # The period ended before every frame of the step came.
        self.on_deadline()
        open_at = self.reopen_at()  # on_deadline() may have opened the next step
        if open_at is not None and open_at <= t:
            self.open_at = None
            self._open_step()

    def _open_step(self) -> None:
        n = self.step
        if n > 0:
            self.beta = self.zoom.advance(n, self.saturated)
        if self.realtime:
            if self._t0 is None:
                self._t0 = time.perf_counter()
            wait_until(self._t0 + n * self.period)
            self.sync_wall.append(time.perf_counter() - self._t0)
        ts = self.timestamp(n)
        k = self.zoom.k(self.beta)
        self.t.append(n * self.period)
        self.k.append(k)
        self.betas.append(self.beta)
        self.phases.append(self.zoom.phase)
        self.x1.append(list(self.sim.x1))
        self.x2.append(list(self.sim.x2))
        self.send(self.codec.sync(n, self.beta, ts))
        m1, m2 = [], []
        for i in range(self.n_agents):
            rp, rv = self.sim.measure(i)
            a, b = measured(self.scenario, rp, rv)
            m1.append(a)
            m2.append(b)
            self.send(self.codec.sensor(i, n, rp, rv, ts))
        self.m1.append(m1)
        self.m2.append(m2)

    def waiting(self) -> bool:
        return not self.done

    def _complete(self) -> bool:
        pending = self._pending
        base = self.step << SLOT_BITS
        for cmd in self._cmd_slots:
            if (base | cmd) not in pending:
                return False
        if self._wait_states:
            for state, refresh in self._state_slots:
                if (base | state) not in pending and (base | refresh) not in pending:
                    return False
        return True

    def advance(self) -> None:
        # A step closes only once it has been opened (on the timed bus the next one
        # opens at its own time; frames filed under it before then wait).
        while not self.done and self.open_at is None and self._complete():
            self._close_step()

    def on_deadline(self) -> bool:
        if self.done:
            return False
        for i in self.followers:
            if not self.has(_CMD, i):
                self.frames_missing += 1
        if self._wait_states:
            self.frames_missing += sum(
                not (self.has(_STATE, j) or self.has(_REFRESH, j)) for j in range(self.n_agents)
            )
        self._close_step()
        self.advance()
        return True

    def _close_step(self) -> None:
        saturated = False
        if self._read_states:
            for j in range(self.n_agents):
                self.take(_REFRESH, j)  # absolute states carry no saturation flag
                values = self.take(_STATE, j)
                if values is not None:
                    saturated |= bool(values["SAT"])
        row = [0.0] * self.n_agents
        for i in self.followers:
            values = self.take(_CMD, i)
            if values is None:  # missing: the motor holds its last command
                row[i] = self.sim.commands[i]
                continue
            saturated |= bool(values["SAT"])
            index = int(values["Q"])
            if abs(index) > self.decoder.max_index:
                self.frames_unknown += 1
                row[i] = self.sim.commands[i]
                continue
            row[i] = self.decoder.decode(index, self.zoom.k(int(values["BETA"])))
            self.sim.set_command(i, row[i])
        self.qu.append(row)
        self.saturated = saturated
        self.saturated_steps += saturated
        self.drop_step(self.step)
        if self.step >= self.last_step:
            self.done = True
            # One more SYNC closes the run for every listener.
            self.send(self.codec.sync(self.step + 1, self.beta, self.timestamp(self.step + 1)))
            return
        self.sim.step()
        self.step += 1
        if self.clocked:
            self.open_at = self.step * self.period  # the driver wakes us then
        else:
            self._open_step()

    def result(self) -> dict[str, Any]:
        out = super().result()
        out.update(
            t=self.t, k=self.k, beta=self.betas, phase=self.phases, x1=self.x1, x2=self.x2,
            m1=self.m1, m2=self.m2, qu=self.qu,
            force_limited_steps=sum(self.sim.force_limited_steps),
            sensor_clamped=self.sim.sensor_clamped,
            saturated_steps=self.saturated_steps,
            overruns=self.overruns,
            late_frames_used=self.late_used,
        )
        if self.sync_wall:
            out["sync_wall"] = self.sync_wall
        return out
