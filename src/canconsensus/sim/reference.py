"""The bus-free reference loop: the closed loop of the paper, sampled at the control period.

It drives the same role classes (:mod:`canconsensus.sim.roles`) in the same
order as the CAN co-simulation, feeding them directly the values that the
frames would carry, so the two trajectories agree value for value.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from canconsensus.consensus.trajectory import Trajectory
from canconsensus.scenario.model import Scenario
from canconsensus.sim.roles import AgentController, PlantSimulator, measured

__all__ = ["SimResult", "run_reference"]


@dataclass
class SimResult:
    scenario: Scenario
    mode: str
    trajectory: Trajectory
    counters: dict[str, Any] = field(default_factory=dict)


def run_reference(scenario: Scenario) -> SimResult:
    s = scenario
    n_agents = s.graph.n_agents
    steps = s.n_steps + 1
    traj = Trajectory.empty(steps, n_agents)
    plant = PlantSimulator(s)
    plant_decoder = s.make_quantizer()  # the plant decodes CMD codewords on its own
    zoom = s.make_zoom()
    ctrls = [AgentController(s, i) for i in range(n_agents)]
    listeners = [s.graph.out_neighbours(j) for j in range(n_agents)]
    h = s.control_period_s
    saturated = False
    saturated_steps = 0
    for n in range(steps):
        beta = zoom.beta if n == 0 else zoom.advance(n, saturated)
        k = zoom.k(beta)
        traj.t[n] = n * h
        traj.k[n] = k
        traj.beta[n] = beta
        traj.phase[n] = zoom.phase
        meas = []
        for i in range(n_agents):
            m1, m2 = measured(s, *plant.measure(i))
            meas.append((m1, m2))
            traj.x1[n, i] = plant.x1[i]
            traj.x2[n, i] = plant.x2[i]
            traj.m1[n, i] = m1
            traj.m2[n, i] = m2
        saturated = False
        for j in range(n_agents):
            word = ctrls[j].encode_state(meas[j][0], meas[j][1], k, n)
            saturated |= word.saturated
            for i in listeners[j]:
                ctrls[i].receive(j, word, k, n)
        for i in range(1, n_agents):
            u, index, _, sat = ctrls[i].compute_input(meas[i][0], meas[i][1], k)
            saturated |= sat
            qu = plant_decoder.decode(index, k)
            traj.u[n, i] = u
            traj.qu[n, i] = qu
            plant.set_command(i, qu)
        saturated_steps += saturated
        plant.step()
    counters = {
        "saturated_steps": saturated_steps,
        "state_saturations": sum(c.state_saturations for c in ctrls),
        "states_suppressed": sum(c.states_suppressed for c in ctrls),
        "input_saturations": sum(c.input_saturations for c in ctrls),
        "force_limited_steps": sum(plant.force_limited_steps),
        "sensor_clamped": plant.sensor_clamped,
    }
    return SimResult(s, "reference", traj, counters)
