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

from .law import consensus_input
from .plant import HangingPoint, zoh_step
from .quantizers import Quantizer
from .scenario import Scenario
from .statecodec import (
    DifferentialCodec,
    Float32Codec,
    sensor_raw,
    sensor_value,
)

LOG = logging.getLogger(__name__)

__all__ = [
    "AgentController",
    "PlantSimulator",
    "StateCodec",
    "make_state_codec",
]

StateCodec = DifferentialCodec | Float32Codec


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
    sensor_clamped: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        s = self.scenario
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
    state_saturations: int = field(default=0, init=False)
    input_saturations: int = field(default=0, init=False)
    states_suppressed: int = field(default=0, init=False)

    def __post_init__(self) -> None:
        self.own = make_state_codec(self.scenario)
        self.neighbours = {
            j: (a_ij, make_state_codec(self.scenario))
            for j, a_ij in self.scenario.graph.in_neighbours(self.agent)
        }
        if self.agent > 0 and self.quantizer is None:
            self.quantizer = self.scenario.make_quantizer()

    @property
    def is_leader(self) -> bool:
        return self.agent == 0

    def encode_state(
        self, x1: float, x2: float, k: float, step: int = 0
    ) -> tuple[float, float, bool, bool]:
        """Codewords of this agent's measured state; updates the sender's estimate.

        Returns ``(c1, c2, saturated, send)``. With event-triggered
        transmission a frame whose innovation codewords are both zero is not
        sent (its receivers add a zero innovation, exactly as the sender
        does), except every ``heartbeat_steps`` steps, so that silence stays
        distinguishable from loss.
        """
        c1, c2, saturated = self.own.encode(x1, x2, k)
        self.own.apply(c1, c2, k)  # type: ignore[arg-type]
        if saturated:
            self.state_saturations += 1
        send = (
            not self.scenario.event_triggered
            or c1 != 0
            or c2 != 0
            or saturated
            or step % self.scenario.heartbeat_steps == 0
        )
        if not send:
            self.states_suppressed += 1
        return c1, c2, saturated, send

    def receive_silence(self, j: int) -> None:
        """Neighbour j sent no STATE this step: under event triggering, a zero innovation."""
        self.neighbours[j][1].apply(0, 0, 1.0)  # type: ignore[arg-type]

    def receive_state(self, j: int, c1: float, c2: float, k: float) -> None:
        """Decode neighbour j's STATE codewords into the local estimate of j."""
        self.neighbours[j][1].apply(c1, c2, k)  # type: ignore[arg-type]

    def compute_input(self, x1: float, x2: float, k: float) -> tuple[float, int, float, bool]:
        """Eq. 13 on own measurement and neighbour estimates; (u, index, q(u), saturated)."""
        assert self.quantizer is not None
        u = consensus_input(
            x1, x2, ((a_ij, codec.x1, codec.x2) for a_ij, codec in self.neighbours.values())
        )
        if not math.isfinite(u):
            u = math.copysign(self.quantizer.range(k) * 2, u) if not math.isnan(u) else 0.0
        index, saturated = self.quantizer.encode_flagged(u, k)
        if saturated:
            self.input_saturations += 1
        return u, index, self.quantizer.decode(index, k), saturated
