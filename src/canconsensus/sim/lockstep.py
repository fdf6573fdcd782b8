"""The lockstep co-simulation: every node in this process, talking only through frames.

:func:`run_cosim` runs every node over python-can (``virtual`` by default), polling them
in a fixed order, so the same scenario gives the same frames in the same order every
time; on the timed bus :mod:`.timed_lockstep` drives the nodes in virtual time instead,
and :mod:`.wall_lockstep` on the wall clock when the run is paced (``realtime``).
:func:`make_node` builds any role's node on its buses.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import can

from canconsensus.errors import CanConsensusError, NodeTimeoutError
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.network.traffic import Clock
from canconsensus.scenario.model import Scenario
from canconsensus.sim.assemble import assemble
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.nodes.attacker import AttackerNode
from canconsensus.sim.nodes.base import BACKBONE, Node
from canconsensus.sim.nodes.controller import make_agent_node
from canconsensus.sim.nodes.logger import LoggerNode
from canconsensus.sim.nodes.plant import PlantNode
from canconsensus.sim.reference import SimResult
from canconsensus.sim.timed_lockstep import BusFaults, drive_timed, segments_of, timing_summary
from canconsensus.sim.wall_lockstep import drive_wall

if TYPE_CHECKING:
    from can.typechecking import CanFilter

__all__ = ["acceptance_filters", "make_node", "run_cosim", "secoc_keys"]


def secoc_keys(
    scenario: Scenario, codec: FrameCodec, keys: Mapping[str, bytes] | None
) -> Mapping[str, bytes] | None:
    """The keys a run uses (None without SecOC), given to ``codec`` to sign frames with;
    one line if SecOC has none."""
    if scenario.secoc is None:
        return None
    if keys is None:
        raise CanConsensusError("SecOC needs the nodes' keys: --keys FILE (made by "
                                "canconsensus keys SCENARIO -o FILE)")
    codec.sign_with(keys, scenario.secoc.mac_bits, scenario.secoc.freshness_bits,
                    scenario.secoc.counter_bits)
    return keys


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
    keys: Mapping[str, bytes] | None = None,
) -> Node:
    """Any role's node on its buses; with ``keys`` (SecOC), a node that acts on frames
    checks every frame's authenticator (the codec signs what it sends)."""
    node: Node
    if role == "attacker":
        # its own codec: the network's DBC, and no key to sign with
        node = AttackerNode(scenario, FrameCodec(codec.db, scenario), buses,
                            realtime=realtime, clocked=clocked)
        node.install_filters()
        return node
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
    if keys is not None:
        node.verify_with(keys)
    node.install_filters()
    return node


def acceptance_filters(
    role: str, agent: int | None, scenario: Scenario, codec: FrameCodec
) -> list[CanFilter] | None:
    """The acceptance filters of ``role``'s node (:meth:`Node.acceptance_filters`) before
    its buses are open (None: the logger, which records every frame), for a bus that takes
    them only when it opens (:meth:`BusConfig.open`). Found by building the node on a bus
    of its own in this process: which IDs a node listens to is its own business."""
    if role == "logger":
        return None
    probe = can.Bus(interface="virtual", channel=f"canconsensus-probe-{id(codec)}")
    try:
        return make_node(role, agent, scenario, codec, {BACKBONE: probe}).acceptance_filters()
    finally:
        probe.shutdown()


def _node_roles(scenario: Scenario) -> list[tuple[str, int | None]]:
    # The attacker is polled right after the plant: it hears each SYNC first.
    attacker = [("attacker", None)] if scenario.attacks.active else []
    return [
        ("plant", None),
        *attacker,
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
    keys: Mapping[str, bytes] | None = None,
) -> tuple[SimResult, dict[str, Any]]:
    """Every node in this process, in deterministic lockstep; (result, node results).

    ``keys`` (node name -> AES-128 key) are the SecOC keys of a scenario with
    ``[protection] secoc``: each node signs its frames with its own and checks every
    frame it acts on with its sender's."""
    config, scenario = (bus or BusConfig()).agreed(scenario)
    config = config.resolved(scenario)
    db = build_database(scenario)
    codec = FrameCodec(db, scenario)
    keys = secoc_keys(scenario, codec, keys)
    # the DBC's text goes into the MCAP log; cantools writes it from a deep copy of the
    # database, a third of a short run's set-up: only a run that writes logs pays for it
    text = str(db.as_dbc_string()) if log_paths else None
    nodes: list[Node] = []
    try:
        timed = config.interface == "timed"
        if timed and realtime:  # the segments run on the wall clock by themselves
            config = dataclasses.replace(config, kwargs={**config.kwargs, "clock": "wall"})
        for role, agent in _node_roles(scenario):
            buses = config.open_for(scenario)
            try:
                node = make_node(role, agent, scenario, codec, buses, realtime=realtime,
                                 log_paths=log_paths, dbc_text=text, clocked=timed,
                                 writer_process=True, clock=config.clock(realtime),
                                 keys=keys)
            except BaseException:
                for opened in {id(b): b for b in buses.values()}.values():
                    opened.shutdown()
                raise
            nodes.append(node)
        bus_faults = None
        f = scenario.faults
        if scenario.attacks.masquerade and not timed:
            raise CanConsensusError(
                "a masquerade drives its victim bus-off: it needs the timed bus (--bus timed)")
        if (f.bus or f.delay_s or f.jitter_s) and not timed:
            raise CanConsensusError(
                "delay, jitter, babbling and bus-off faults need the timed bus (--bus timed): "
                "python-can's virtual bus has no time, no arbitration and no error counters"
            )
        with _heap_frozen(not realtime):  # paced, the plant freezes it itself (Node.start)
            if timed:
                segments = segments_of(config)
                bus_faults = BusFaults(scenario, nodes, str(config.channel))
                try:
                    (drive_wall if realtime else drive_timed)(nodes, segments, bus_faults)
                finally:
                    bus_faults.shutdown()
            else:
                segments = []
                _drive(nodes, max_idle_rounds)
        results = {n.name: n.result() for n in nodes}
        if bus_faults is not None:
            results["plant"]["fault_events"].extend(bus_faults.events)
        events = [e for r in results.values() for e in r.get("fault_events", [])]
        attacks = [e for r in results.values() for e in r.get("attack_events", [])]
        for node in nodes:
            if isinstance(node, LoggerNode) and events:
                node.record_faults(events)
            if isinstance(node, LoggerNode) and attacks:
                node.record_faults(attacks, channel="/attacks")
        if segments:
            results["plant"]["timing"] = timing_summary(segments, scenario)
    finally:
        _shut_down(nodes)
    mode = "virtual" if config.interface == "virtual" else config.interface
    return assemble(scenario, results, mode), results


def _shut_down(nodes: Sequence[Node]) -> None:
    """Shut every node down, its buses and log writer with it, even after one of them
    raised (a log writer that failed); then raise the first error."""
    error: BaseException | None = None
    for node in nodes:
        try:
            node.shutdown()
        except BaseException as exc:  # the others still close: re-raised below
            error = error or exc
    if error is not None:
        raise error


@contextlib.contextmanager
def _heap_frozen(freeze: bool) -> Iterator[None]:
    """What the process holds before the run, out of the garbage collector's reach while it
    runs (``gc.freeze``), unless someone froze it already: the run's collections then walk
    only the run's own objects. A full collection walks the whole heap; in a process that
    holds much (a notebook, a benchmark's recorded frames) one took 57 ms of a 1.5 s timed
    run."""
    if not freeze or gc.get_freeze_count():
        yield
        return
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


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
