"""``run_node``: one node on its own buses, as each process of ``run --processes`` runs it."""

from __future__ import annotations

import can

from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.scenario.model import Scenario
from canconsensus.sim.lockstep import make_node
from canconsensus.sim.node_runner import run_node
from canconsensus.sim.nodes.base import BACKBONE
from canconsensus.sim.nodes.plant import PlantNode


def test_paced_plant_keeps_a_step_its_frames_completed_early(paper: Scenario) -> None:
    """Every frame of every step waits on the plant's bus before the run starts, so each
    step completes as soon as it opens. The paced plant then waits for the next period
    and opens the next step; that step must get its own period, not be closed at once
    as if its frames were missing (the check once looked at the period of the step open
    when the wait began: every other step closed empty, its frames counted late)."""
    scenario = paper.with_overrides(duration_s=0.4, extra={"control_period_s": 0.04})
    codec = FrameCodec(build_database(scenario), scenario)
    channel = "test-node-runner-paced-plant"
    plant_bus = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    controllers = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        plant = make_node("plant", None, scenario, codec, {BACKBONE: plant_bus},
                          realtime=True)
        assert isinstance(plant, PlantNode)
        n_steps = scenario.n_steps
        for step in range(n_steps + 1):
            t = step * scenario.control_period_s
            for agent in range(scenario.graph.n_agents):
                controllers.send(codec.state(agent, step, 0, 0, 0, False, t))
            for agent in range(1, scenario.graph.n_agents):
                controllers.send(codec.cmd(agent, step, 0, 0, False, t))
        result = run_node(plant, step_timeout=0.5 * scenario.control_period_s,
                          start_timeout=5.0)
    finally:
        controllers.shutdown()
        plant_bus.shutdown()
    assert result["frames_missing"] == 0
    assert result["frames_late"] == 0
    assert len(result["t"]) == n_steps + 1  # every step opened, in its own period
