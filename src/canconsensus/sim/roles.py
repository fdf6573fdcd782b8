"""What each role computes in one control period, free of any bus. Pure math.

The bus-free reference loop and the CAN nodes both drive these classes; the
nodes feed them values decoded from frames, the reference feeds them the same
values directly. Both therefore compute the same numbers by construction.

Per step n (t = n h), with zoom epoch beta_n announced by the SYNC master:

1. the plant measures every hanging point (SENSOR resolution);
2. every agent encodes its measured state for its neighbours (STATE);
3. every follower decodes its neighbours' states, applies eq. 13 and
   quantizes its input (CMD);
4. the plant decodes each command and integrates one period (ZOH).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Final, NamedTuple

from canconsensus.consensus.hanging_point import HangingPoint, zoh_step
from canconsensus.consensus.law import consensus_input
from canconsensus.consensus.quantizers import Quantizer
from canconsensus.consensus.statecodec import (
    REFRESH_POSITION_BITS,
    REFRESH_POSITION_RESOLUTION,
    REFRESH_VELOCITY_BITS,
    REFRESH_VELOCITY_RESOLUTION,
    DifferentialCodec,
    Float32Codec,
    sensor_raw,
    sensor_value,
)
from canconsensus.network.ids import MessageClass
from canconsensus.scenario.model import Scenario

LOG = logging.getLogger(__name__)

__all__ = [
    "AgentController",
    "PlantSimulator",
    "StateCodec",
    "StateWord",
    "make_state_codec",
    "refresh_value",
    "state_word",
]

StateCodec = DifferentialCodec | Float32Codec


class StateWord(NamedTuple):
    """What an agent sends of its state in one step.

    ``kind`` is STATE (innovation codewords, or float32 values), REFRESH
    (absolute raw integers) or None (suppressed by event triggering: a zero
    innovation). ``c1`` and ``c2`` (position, velocity) are integers (codewords,
    raw REFRESH values), floats only for a STATE of the float32 baseline.
    """

    kind: MessageClass | None
    c1: int | float
    c2: int | float
    saturated: bool


_new_tuple: Final = tuple.__new__  # Final: compiled, a C static


_STATE_WORD: Final = StateWord  # compiled, a C static rather than a module look-up


def state_word(kind: MessageClass | None, c1: int | float, c2: int | float,
               saturated: bool) -> StateWord:
    """``StateWord(kind, c1, c2, saturated)`` without the NamedTuple's ``__new__``, a Python
    function even in compiled code (a word is made for every STATE sent and taken)."""
    word: StateWord = _new_tuple(_STATE_WORD, (kind, c1, c2, saturated))
    return word


def make_state_codec(scenario: Scenario) -> StateCodec:
    if scenario.state_coding == "float32":
        return Float32Codec()
    return DifferentialCodec(scenario.differential, scenario.control_period_s)


@dataclass
class PlantSimulator:
    """Every hanging point, the leader's included (true states, exact ZOH)."""

    scenario: Scenario
    x1: list[float] = field(init=False)
    x2: list[float] = field(init=False)
    commands: list[float] = field(init=False)
    force_limited_steps: list[int] = field(init=False)
    sensor_clamped: int = field(init=False)

    def __post_init__(self) -> None:
        s = self.scenario
        self.sensor_clamped = 0
        self.x1 = [s.leader_position, *s.positions]
        self.x2 = [s.leader_velocity, *s.velocities]
        self.commands = [0.0] * len(self.x1)
        self.force_limited_steps = [0] * len(self.x1)
        self._warned = [False] * len(self.x1)

    @property
    def points(self) -> tuple[HangingPoint, ...]:
        return self.scenario.points

    def measure(self, i: int) -> tuple[int, int]:
        """Raw SENSOR integers (position, velocity) of hanging point i."""
        s = self.scenario
        rp, cp = sensor_raw(self.x1[i], s.sensor_position_resolution, s.sensor_position_bits)
        rv, cv = sensor_raw(self.x2[i], s.sensor_velocity_resolution, s.sensor_velocity_bits)
        if cp or cv:
            self.sensor_clamped += 1
        return rp, rv

    def set_command(self, i: int, command: float) -> None:
        self.commands[i] = command

    def step(self) -> None:
        """Integrate one control period with the commands set for it."""
        h = self.scenario.control_period_s
        for i, point in enumerate(self.points):
            a, force, limited = point.acceleration(self.commands[i])
            if limited:
                self.force_limited_steps[i] += 1
                if not self._warned[i]:
                    self._warned[i] = True
                    LOG.warning(
                        "hanging point %d: motor force limited to %.0f N (command %.4g m/s^2)",
                        i, force, self.commands[i],
                    )
            self.x1[i], self.x2[i] = zoh_step(self.x1[i], self.x2[i], a, h)


def measured(scenario: Scenario, raw_position: int, raw_velocity: int) -> tuple[float, float]:
    """A SENSOR frame's raw integers as physical values."""
    return (
        sensor_value(raw_position, scenario.sensor_position_resolution),
        sensor_value(raw_velocity, scenario.sensor_velocity_resolution),
    )


@dataclass
class AgentController:
    """The controller of agent ``i`` (0 = leader): state coder and, for followers, eq. 13."""

    scenario: Scenario
    agent: int
    quantizer: Quantizer | None = None
    own: StateCodec = field(init=False)
    neighbours: dict[int, tuple[float, StateCodec]] = field(init=False)
    state_saturations: int = field(init=False)
    input_saturations: int = field(init=False)
    states_suppressed: int = field(init=False)
    safe_steps: int = field(init=False)
    missed: dict[int, int] = field(init=False)
    desync_since: dict[int, int | None] = field(init=False)
    desync_steps: list[int] = field(init=False)

    def __post_init__(self) -> None:
        self.own = make_state_codec(self.scenario)
        # counters set here, not as field defaults: mypyc's dataclasses skip those of
        # init=False fields
        self.state_saturations = self.input_saturations = 0
        self.states_suppressed = self.safe_steps = 0
        self.neighbours = {
            j: (a_ij, make_state_codec(self.scenario))
            for j, a_ij in self.scenario.graph.in_neighbours(self.agent)
        }
        self.missed = dict.fromkeys(self.neighbours, 0)
        self.desync_since = dict.fromkeys(self.neighbours, None)
        self.desync_steps = []
        self._safe = False
        if self.agent > 0 and self.quantizer is None:
            self.quantizer = self.scenario.make_quantizer()

    def encode_state(self, x1: float, x2: float, k: float, step: int = 0) -> StateWord:
        """What this agent sends of its measured state at ``step``; updates its own estimate.

        * every ``refresh_steps`` steps (step 0 included) a REFRESH with the
          absolute state, to which sender and receivers reset their estimates
          (so a lost STATE frame costs at most one refresh period);
        * otherwise a STATE with the innovation codewords; with event-triggered
          transmission a STATE whose codewords are both zero is suppressed
          (kind None: receivers add a zero innovation, exactly as the sender
          does), except every ``heartbeat_steps`` steps, so that silence stays
          distinguishable from loss.
        """
        s = self.scenario
        if s.refresh_steps and step % s.refresh_steps == 0:
            rp, _ = sensor_raw(x1, REFRESH_POSITION_RESOLUTION, REFRESH_POSITION_BITS)
            rv, _ = sensor_raw(x2, REFRESH_VELOCITY_RESOLUTION, REFRESH_VELOCITY_BITS)
            self.own.reset(*refresh_value(rp, rv))  # type: ignore[union-attr]
            return state_word(MessageClass.REFRESH, rp, rv, False)
        own = self.own
        c1: int | float
        c2: int | float
        if isinstance(own, DifferentialCodec):
            cp, cv, saturated = own.encode(x1, x2, k)
            own.apply(cp, cv, k)
            c1, c2 = cp, cv
        else:
            f1, f2, saturated = own.encode(x1, x2, k)
            own.apply(f1, f2, k)
            c1, c2 = f1, f2
        if saturated:
            self.state_saturations += 1
        if (
            s.event_triggered
            and c1 == 0
            and c2 == 0
            and not saturated
            and step % s.heartbeat_steps != 0
        ):
            self.states_suppressed += 1
            return state_word(None, c1, c2, False)
        return state_word(MessageClass.STATE, c1, c2, saturated)

    def receive(self, j: int, word: StateWord | None, k: float, step: int) -> None:
        """Neighbour j's word of this step (None: nothing arrived by the deadline)."""
        codec = self.neighbours[j][1]
        if word is None:
            # Nothing by the deadline: the estimate runs on by its prediction (a zero
            # innovation; a float32 estimate just holds). Under event triggering that
            # is what silence means; otherwise the frame was lost, and unless its
            # innovation was zero the two estimates now differ until a REFRESH.
            if isinstance(codec, DifferentialCodec):
                codec.apply(0, 0, 1.0)
            if self.scenario.event_triggered:
                return
            self.missed[j] += 1
            if self.scenario.refresh_steps and self.desync_since[j] is None:
                self.desync_since[j] = step
            return
        self.missed[j] = 0
        if word.kind == MessageClass.REFRESH:
            codec.reset(*refresh_value(int(word.c1), int(word.c2)))  # type: ignore[union-attr]
            since = self.desync_since[j]
            if since is not None:
                # A REFRESH of the very step that missed its deadline (a late one, used a
                # step late) is a late frame, as receive_late's, not a loss: no episode.
                if step > since:
                    self.desync_steps.append(step - since)
                self.desync_since[j] = None
        elif word.kind is None:
            codec.apply(0, 0, 1.0)
        elif isinstance(codec, DifferentialCodec):
            # a STATE of differential coding carries integer codewords
            codec.apply(int(word.c1), int(word.c2), k)
        else:
            codec.apply(word.c1, word.c2, k)

    def receive_late(self, j: int, c1: int, c2: int, k: float) -> None:
        """Neighbour j's STATE of the previous step, after its deadline.

        At the deadline the estimate ran on by its prediction; adding the
        decoded innovation now, before this step's prediction, gives exactly
        the sender's estimate again.
        """
        codec = self.neighbours[j][1]
        if not isinstance(codec, DifferentialCodec):
            return
        c = codec.coding
        codec.x1 += c1 * (k * c.position_step)
        codec.x2 += c2 * (k * c.velocity_step)
        self.missed[j] = 0
        self.desync_since[j] = None

    @property
    def safe_mode(self) -> bool:
        """Timed out on a neighbour, or back from a time-out without a fresh REFRESH."""
        # loops rather than any() over generators: compiled, once a step, several times
        # cheaper
        timeout = self.scenario.timeout_steps
        for m in self.missed.values():
            if m >= timeout:
                self._safe = True
                return True
        if self._safe:
            for d in self.desync_since.values():
                if d is not None:
                    return True
            self._safe = False
        return self._safe

    def compute_input(self, x1: float, x2: float, k: float) -> tuple[float, int, float, bool]:
        """Eq. 13 on own measurement and neighbour estimates; (u, index, q(u), saturated).

        In safe mode (a neighbour timed out) the follower ignores its neighbours
        and commands ``u = -(x2 - v0)``: it holds the leader's nominal speed v0
        until every neighbour is back (and refreshed, when refreshes are on).
        """
        assert self.quantizer is not None
        if self.safe_mode:
            self.safe_steps += 1
            u = -(x2 - self.scenario.leader_velocity)
        else:
            u = consensus_input(
                x1, x2, [(a_ij, codec.x1, codec.x2) for a_ij, codec in self.neighbours.values()]
            )
        if not math.isfinite(u):
            u = math.copysign(self.quantizer.range(k) * 2, u) if not math.isnan(u) else 0.0
        index, saturated = self.quantizer.encode_flagged(u, k)
        if saturated:
            self.input_saturations += 1
        return u, index, self.quantizer.decode(index, k), saturated


def refresh_value(raw_position: int, raw_velocity: int) -> tuple[float, float]:
    """A REFRESH frame's raw integers as the estimate both sides reset to."""
    return (
        sensor_value(raw_position, REFRESH_POSITION_RESOLUTION),
        sensor_value(raw_velocity, REFRESH_VELOCITY_RESOLUTION),
    )
