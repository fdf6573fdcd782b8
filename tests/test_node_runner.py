"""``run_node``: one node on its own buses, as each process of ``run --processes`` runs it."""

from __future__ import annotations

import time
from typing import Any

import can
from can.interfaces.virtual import VirtualBus

from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.scenario.model import Scenario
from canconsensus.sim.lockstep import make_node
from canconsensus.sim.node_runner import run_node
from canconsensus.sim.nodes.base import BACKBONE
from canconsensus.sim.nodes.plant import PlantNode


class _StallingBus(VirtualBus):
    """python-can's virtual bus, whose reader is descheduled once (as on a busy host): the
    first ``recv`` once the plant has reached a step sleeps first. (The plant's own methods
    cannot be wrapped: compiled, its class is native.)"""

    stall: tuple[PlantNode, int, float] | None = None

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.stall is not None and self.stall[0].step == self.stall[1]:
            time.sleep(self.stall[2])
            self.stall = None
        return super().recv(timeout)


def _paced_plant_with_every_frame_queued(
    paper: Scenario, channel: str, stall_at_step: int | None = None
) -> tuple[dict[str, Any], int]:
    """Run a paced plant whose bus holds every step's frames before it starts; with
    ``stall_at_step``, the plant's process stalls for 2.5 periods at the first frame of
    that step. (its result, the number of steps)"""
    scenario = paper.with_overrides(duration_s=0.4, extra={"control_period_s": 0.04})
    codec = FrameCodec(build_database(scenario), scenario)
    plant_bus = _StallingBus(channel=channel, preserve_timestamps=True)
    controllers = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        plant = make_node("plant", None, scenario, codec, {BACKBONE: plant_bus},
                          realtime=True)
        assert isinstance(plant, PlantNode)
        if stall_at_step is not None:
            plant_bus.stall = (plant, stall_at_step, 2.5 * scenario.control_period_s)
        for step in range(scenario.n_steps + 1):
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
    return result, scenario.n_steps


def test_paced_plant_keeps_a_step_its_frames_completed_early(paper: Scenario) -> None:
    """Every frame of every step waits on the plant's bus before the run starts, so each
    step completes as soon as it opens. The paced plant then waits for the next period
    and opens the next step; that step must get its own period, not be closed at once
    as if its frames were missing (the check once looked at the period of the step open
    when the wait began: every other step closed empty, its frames counted late)."""
    result, n_steps = _paced_plant_with_every_frame_queued(paper, "test-node-runner-early")
    assert result["frames_missing"] == 0
    assert result["frames_late"] == 0
    assert len(result["t"]) == n_steps + 1  # every step opened, in its own period


def test_a_paced_plant_behind_its_clock_takes_the_frames_already_queued(
    paper: Scenario,
) -> None:
    """The plant's process stalls for 2.5 periods; the frames of the steps it is then
    behind on wait on its bus. It takes them before it closes those steps (it used to
    close each overdue step after one frame: 13 frames of two steps missing, then late)."""
    result, n_steps = _paced_plant_with_every_frame_queued(
        paper, "test-node-runner-stall", stall_at_step=3)
    assert result["frames_missing"] == 0
    assert result["frames_late"] == 0
    assert len(result["t"]) == n_steps + 1
