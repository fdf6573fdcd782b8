"""The lockstep co-simulation: every node in this process, talking only through frames.

:func:`run_cosim` runs every node over python-can (``virtual`` by default), polling them
in a fixed order, so the same scenario gives the same frames in the same order every
time; on the timed bus :mod:`.timed_lockstep` drives the nodes in virtual time instead.
:func:`make_node` builds any role's node on its buses.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import can

from canconsensus.errors import CanConsensusError, NodeTimeoutError
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.network.traffic import Clock
from canconsensus.scenario.model import Scenario
from canconsensus.sim.assemble import assemble
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.nodes.base import Node
from canconsensus.sim.nodes.controller import make_agent_node
from canconsensus.sim.nodes.logger import LoggerNode
from canconsensus.sim.nodes.plant import PlantNode
from canconsensus.sim.reference import SimResult
from canconsensus.sim.timed_lockstep import BusFaults, drive_timed, segments_of, timing_summary

__all__ = ["make_node", "run_cosim"]


def make_node(
    role: str,
    agent: int | None,
    scenario: Scenario,
    codec: FrameCodec,
    buses: Mapping[str, can.BusABC],
    *,
    realtime: bool = False,
    log_paths: Sequence[Path] = (),
    dbc_text: str | None = None,
    clocked: bool = False,
    writer_process: bool = False,
    clock: Clock = Clock.TIMESTAMPS,
) -> Node:
    node: Node
    if role == "plant":
        node = PlantNode(scenario, codec, buses, realtime=realtime, clocked=clocked)
    elif role == "leader":
        node = make_agent_node(0, scenario, codec, buses, realtime=realtime, clocked=clocked)
    elif role == "follower":
        if agent is None or not 1 <= agent <= scenario.n_followers:
            raise CanConsensusError(
                f"follower: give an ID in 1..{scenario.n_followers}, got {agent!r}"
            )
        node = make_agent_node(agent, scenario, codec, buses, realtime=realtime,
                               clocked=clocked)
    elif role == "logger":
        return LoggerNode(  # records every frame: no acceptance filters
            scenario, codec, buses, realtime=realtime, log_paths=log_paths, dbc_text=dbc_text,
            writer_process=writer_process, clock=clock,
        )
    else:
        raise CanConsensusError(f"unknown node role {role!r}: plant, leader, follower or logger")
    node.install_filters()
    return node


def _node_roles(scenario: Scenario) -> list[tuple[str, int | None]]:
    return [
        ("plant", None),
        ("leader", None),
        *[("follower", i) for i in range(1, scenario.n_followers + 1)],
        ("logger", None),
    ]


def run_cosim(
    scenario: Scenario,
    *,
    bus: BusConfig | None = None,
    realtime: bool = False,
    log_paths: Sequence[Path] = (),
    max_idle_rounds: int = 1000,
) -> tuple[SimResult, dict[str, Any]]:
    """Every node in this process, in deterministic lockstep; (result, node results)."""
    config, scenario = (bus or BusConfig()).agreed(scenario)
    config = config.resolved(scenario)
    db = build_database(scenario)
    codec = FrameCodec(db, scenario)
    text = str(db.as_dbc_string())
    nodes: list[Node] = []
    try:
        timed = config.interface == "timed"
        if timed and realtime:
            raise CanConsensusError("the timed bus runs in virtual time; drop --realtime")
        for role, agent in _node_roles(scenario):
            buses = config.open_for(scenario)
            try:
                node = make_node(role, agent, scenario, codec, buses, realtime=realtime,
                                 log_paths=log_paths, dbc_text=text, clocked=timed,
                                 writer_process=True, clock=config.clock(realtime))
            except BaseException:
                for opened in {id(b): b for b in buses.values()}.values():
                    opened.shutdown()
                raise
            nodes.append(node)
        bus_faults = None
        f = scenario.faults
        if (f.bus or f.delay_s or f.jitter_s) and not timed:
            raise CanConsensusError(
                "delay, jitter, babbling and bus-off faults need the timed bus (--bus timed): "
                "python-can's virtual bus has no time, no arbitration and no error counters"
            )
        if timed:
            segments = segments_of(config)
            bus_faults = BusFaults(scenario, nodes, str(config.channel))
            try:
                drive_timed(nodes, segments, bus_faults)
            finally:
                bus_faults.shutdown()
        else:
            segments = []
            _drive(nodes, max_idle_rounds)
        results = {n.name: n.result() for n in nodes}
        if bus_faults is not None:
            results["plant"]["fault_events"].extend(bus_faults.events)
        events = [e for r in results.values() for e in r.get("fault_events", [])]
        for node in nodes:
            if isinstance(node, LoggerNode) and events:
                node.record_faults(events)
        if segments:
            results["plant"]["timing"] = timing_summary(segments, scenario)
    finally:
        for node in nodes:
            node.shutdown()
    mode = "virtual" if config.interface == "virtual" else config.interface
    return assemble(scenario, results, mode), results


def _drive(nodes: Sequence[Node], max_idle_rounds: int) -> None:
    """Poll every node's buses in a fixed order until every node is done."""
    polls: list[tuple[Node, can.BusABC, bool]] = [
        (node, bus, isinstance(node, LoggerNode)) for node in nodes for bus in node.unique_buses()
    ]
    workers = [n for n in nodes if not isinstance(n, LoggerNode)]
    ranks = sorted({n.deadline_rank for n in workers})
    nodes[0].start()
    idle = 0
    while True:
        progressed = False
        for node, bus, is_logger in polls:
            if is_logger:
                node.receive_all(bus)  # type: ignore[attr-defined]
                continue  # the logger never sends: what it takes is no progress
            while (msg := bus.recv(0)) is not None:
                progressed = True
                node.handle(msg)
        if progressed:
            idle = 0
            continue
        if all(n.done for n in workers):
            return
        # Nothing in flight: whoever waits has missed frames. Controllers first.
        for rank in ranks:
            if any(n.on_deadline() for n in workers if n.deadline_rank == rank and not n.done):
                break
        else:
            idle += 1
            if idle > max_idle_rounds:
                waiting = ", ".join(n.name for n in workers if not n.done)
                raise NodeTimeoutError(
                    f"lockstep stalled: {waiting} wait for frames that never come"
                )
