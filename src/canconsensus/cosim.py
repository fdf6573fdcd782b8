"""The lockstep co-simulation: nodes that talk only through CAN frames.

* :func:`run_cosim` runs every node in this process over python-can
  (``virtual`` by default), polling them in a fixed order, so the same
  scenario gives the same frames in the same order every time.
* :func:`run_node` runs one node on its own (one OS process per node; see
  :mod:`canconsensus.processes`), blocking on its bus.
* :func:`assemble` turns the nodes' results (what each node recorded of its
  own quantities) into the run's trajectory after the run. No node ever
  reads another node's objects while the run goes on.
"""

from __future__ import annotations

import itertools
import json
import logging
import math
import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from . import socketcan
from .dbc import FrameCodec, build_database, message_class
from .errors import CanConsensusError, NodeTimeoutError
from .nodes.base import BACKBONE, PLANT_BUS, Node
from .nodes.controller import make_agent_node
from .nodes.logger import LoggerNode
from .nodes.plant import PlantNode
from .outputs import replace_text
from .reference import RunResult
from .scenario import Scenario
from .traffic import Clock
from .trajectory import Trajectory

LOG = logging.getLogger(__name__)

__all__ = ["BusConfig", "assemble", "make_node", "run_cosim", "run_node"]

_run_ids = itertools.count()


@dataclass
class BusConfig:
    """How to open a node's buses: a python-can interface and one or two channels."""

    interface: str = "virtual"
    channel: str | None = None
    plant_channel: str | None = None
    bitrate: int | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)

    def resolved(self, scenario: Scenario) -> BusConfig:
        """Fill in channel names (unique per run for the in-process virtual bus)."""
        channel = self.channel
        if channel is None:
            channel = f"canconsensus-{os.getpid()}-{next(_run_ids)}"
        plant_channel = self.plant_channel
        if scenario.plant_io == "separate" and plant_channel is None:
            plant_channel = f"{channel}-plant"
        return BusConfig(self.interface, channel, plant_channel, self.bitrate, dict(self.kwargs))

    def open(self, channel: str | None, *, virtual_time: bool = True) -> can.BusABC:
        """A python-can bus on ``channel`` (None: the interface's default channel).

        ``virtual_time``: frames on the virtual bus keep the timestamps their senders
        gave them (a node's step time) instead of the time of sending.
        """
        kwargs: dict[str, Any] = dict(self.kwargs)
        if virtual_time and self.interface in ("virtual", "remote"):
            # Virtual time: frames keep the step time their sender stamped
            # (a remote server hands this on to its virtual bus).
            kwargs.setdefault("preserve_timestamps", True)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        if self.interface != "socketcan":
            return can.Bus(interface=self.interface, channel=channel, **kwargs)
        socketcan.check_interface(channel or "")
        try:
            bus = can.Bus(interface=self.interface, channel=channel, **kwargs)
        except OSError as exc:
            socketcan.close_half_open(exc)
            raise
        # A node that falls behind a burst must not lose frames in the kernel.
        socketcan.enlarge_receive_buffer(bus)
        return bus

    def clock(self, realtime: bool) -> Clock:
        """How the logger times frames on these buses.

        The virtual bus (and a python-can-remote server hosting one) keeps the step time
        each sender stamped, and the timed bus stamps its own virtual time; a bus that
        stamps the wall clock (SocketCAN and every hardware interface) tells the run's
        time only when SYNC is paced by the wall clock (``realtime``). Otherwise each
        frame is timed by the step it follows, as the virtual bus would have stamped it.
        """
        if realtime or self.interface in ("virtual", "remote", "timed"):
            return Clock.TIMESTAMPS
        return Clock.STEPS

    def open_for(self, scenario: Scenario) -> dict[str, can.BusABC]:
        buses = {BACKBONE: self.open(str(self.channel))}
        if scenario.plant_io == "separate":
            buses[PLANT_BUS] = self.open(str(self.plant_channel))
        return buses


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
) -> tuple[RunResult, dict[str, Any]]:
    """Every node in this process, in deterministic lockstep; (result, node results)."""
    config = (bus or BusConfig()).resolved(scenario)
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
            segments = _segments(config)
            bus_faults = BusFaults(scenario, nodes, str(config.channel))
            try:
                _drive_timed(nodes, segments, bus_faults)
            finally:
                bus_faults.shutdown()
        else:
            segments = []
            _drive(nodes, max_idle_rounds)
        results = {_key(n): n.result() for n in nodes}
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


def _key(node: Node) -> str:
    agent = getattr(node, "agent", None)
    return f"{node.role}_{agent}" if node.role == "follower" else node.role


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
                waiting = ", ".join(_key(n) for n in workers if not n.done)
                raise NodeTimeoutError(
                    f"lockstep stalled: {waiting} wait for frames that never come"
                )


def _segments(config: BusConfig) -> list[Any]:
    from .timedbus import get_segment

    channels = [config.channel] + ([config.plant_channel] if config.plant_channel else [])
    return [get_segment(str(c)) for c in channels]


class _Release:
    """A node's delayed frames as a wake-up of their own."""

    def __init__(self, node: Node) -> None:
        self.node = node

    def next_wakeup(self) -> float | None:
        return self.node.outbox_wakeup()

    def wakeup(self, t: float) -> None:
        self.node._now = t
        self.node.release(t)


class BusFaults:
    """Faults of the bus itself on the timed bus: babbling and bus-off, at their times."""

    def __init__(self, scenario: Scenario, nodes: Sequence[Node], channel: str) -> None:
        self.pending = sorted(scenario.faults.bus, key=lambda f: f.start_s)
        self.nodes = {_key(n): n for n in nodes}
        self.channel = channel
        self.events: list[dict[str, Any]] = []
        self.babbler: can.BusABC | None = None
        self.done = not self.pending
        self.deadline_rank = 0

    def next_wakeup(self) -> float | None:
        return self.pending[0].start_s if self.pending else None

    def wakeup(self, t: float) -> None:
        from .faults import BABBLE_ID, BUS_OFF_ERRORS
        from .wire import data_frame_bits

        while self.pending and self.pending[0].start_s <= t:
            fault = self.pending.pop(0)
            if fault.kind == "babble":
                if self.babbler is None:
                    self.babbler = BusConfig("timed", self.channel).open(self.channel)
                data = bytes([0x55] * 8)
                bits = data_frame_bits(BABBLE_ID, data)
                bitrate = self.babbler.segment.bitrate  # type: ignore[attr-defined]
                count = math.ceil(fault.duration_s * bitrate / bits)
                for _ in range(count):  # queued at once: they win arbitration for the interval
                    self.babbler.send(can.Message(arbitration_id=BABBLE_ID, data=data,
                                                  is_extended_id=False))
                self.events.append({"t": t, "node": "babbler", "kind": "babble", "id": BABBLE_ID,
                                    "detail": f"{count} frames over {fault.duration_s:g} s"})
            else:
                node = self.nodes[fault.node]
                bus = node.buses[BACKBONE]
                for _ in range(BUS_OFF_ERRORS):
                    bus.segment.inject_error(bus, transmit=True)  # type: ignore[attr-defined]
                recovery = bus.segment.recovery_time(bus)  # type: ignore[attr-defined]
                self.events.append({"t": t, "node": fault.node, "kind": "bus_off", "id": -1,
                                    "detail": f"TEC > 255, recovers at {recovery:.6f} s"})
        self.done = not self.pending

    def shutdown(self) -> None:
        if self.babbler is not None:
            self.babbler.shutdown()


def _drive_timed(
    nodes: Sequence[Node], segments: Sequence[Any], bus_faults: BusFaults | None = None
) -> None:
    """Lockstep on the timed bus: frames take their wire time, nodes act at their deadlines.

    Between events every node drains what has been delivered; then virtual time
    moves to the earliest of the next delivery on any segment and the next node
    wake-up (the plant opens each step at t = n h and closes it at the period's
    end; a controller stops waiting half a period after SYNC). A node's next
    wake-up depends on its own state only, so it is asked again only after the
    node took a frame or woke.
    """
    workers = [n for n in nodes if not isinstance(n, LoggerNode)]
    delayed = any(n.faults is not None and (n.faults.plan.delay_s or n.faults.plan.jitter_s)
                  for n in workers)
    # Everything that acts on its own at a virtual time, and the node whose state sets it.
    sources: list[tuple[Node | None, Any]] = [(n, n) for n in workers]
    if bus_faults is not None:
        sources.append((None, bus_faults))
    if delayed:
        sources += [(n, _Release(n)) for n in workers]
    owned: dict[int, list[int]] = {}
    for index, (owner, _) in enumerate(sources):
        if owner is not None:
            owned.setdefault(id(owner), []).append(index)
    inf = float("inf")

    def next_wakeup(index: int) -> float:
        t = sources[index][1].next_wakeup()
        return inf if t is None else float(t)

    plant = workers[0]
    single = segments[0] if len(segments) == 1 else None
    # Per bus: its node and the wake-up slots the node's state sets (None: the logger,
    # which never sends or wakes on its own).
    polls: list[tuple[Node, Any, list[int] | None]] = [
        (node, bus, None if isinstance(node, LoggerNode) else owned[id(node)])
        for node in nodes for bus in node.unique_buses()
    ]
    polled = {id(bus): (node, bus, slots) for node, bus, slots in polls}

    # The logger takes what waits on all its buses at once, in delivery order: drained bus
    # by bus, a run with its plant I/O on a second segment would log the two interleaved.
    logger_buses = {id(n): n.unique_buses() for n in nodes if isinstance(n, LoggerNode)}

    def drain(node: Any, bus: Any, slots: list[int] | None, now: float) -> None:
        node._now = now
        if slots is None:
            node.receive_all_in_order(logger_buses[id(node)])
            return
        inbox = bus.inbox
        while inbox:
            node.handle(bus.recv(0))
        for index in slots:
            wake[index] = next_wakeup(index)

    plant.start()
    wake = [next_wakeup(index) for index in range(len(sources))]
    poll_all = True
    while True:
        if poll_all:
            now = segments[0].now
            for node, bus, slots in polls:
                if bus.inbox:
                    drain(node, bus, slots, now)
            poll_all = False
        if plant.done and all(n.done for n in workers):
            if any(seg.pending() for seg in segments):  # let the closing SYNC reach the logger
                for seg in segments:
                    while seg.advance():
                        pass
                poll_all = True
                continue
            if any(bus.inbox for _, bus, _ in polls):  # the logger's frames since its last poll
                poll_all = True
                continue
            return
        t_wake = min(wake, default=inf)
        if single is not None:
            if single.advance_through(t_wake):
                # Only the buses the frame reached can have anything new. The logger
                # never sends and nobody waits on it: its frames wait in its inbox (in
                # order, with their delivery times) until the next full poll.
                now = single.now
                for receiver in single.last_receivers:
                    entry = polled.get(id(receiver))  # None: a bus of no node (babbler)
                    if entry is not None and entry[2] is not None:
                        drain(*entry, now)
                continue
        else:
            t_delivery = inf
            first = None
            for seg in segments:
                t = seg.next_delivery_time()
                if t is not None and t < t_delivery:
                    t_delivery, first = t, seg
            if first is not None and t_delivery <= t_wake:
                first.advance()
                # One virtual time for every segment: a frame that a node sends on another
                # segment in reaction to this one is queued now, not at that segment's last
                # delivery (its clock stood still while this one ran on).
                for seg in segments:
                    if seg is not first:
                        seg.advance_until(first.now)
                poll_all = True
                continue
        if t_wake == inf:
            waiting = ", ".join(_key(n) for n in workers if not n.done)
            raise NodeTimeoutError(f"timed lockstep stalled: {waiting} wait with nothing due")
        for seg in segments:
            seg.advance_until(t_wake)  # delivers whatever ends by then, moves the clock
        poll_all = True
        due = [index for index, t in enumerate(wake) if t == t_wake]
        for index in due:
            owner, src = sources[index]
            if isinstance(src, PlantNode) and src.closing_due and any(
                seg.pending() for seg in segments
            ):
                src.overruns += 1  # the step's frames did not fit in its period
            if isinstance(src, Node):
                src._now = t_wake
            src.wakeup(t_wake)
            for i in owned[id(owner)] if owner is not None else (index,):
                wake[i] = next_wakeup(i)


def timing_summary(segments: Sequence[Any], scenario: Scenario) -> dict[str, Any]:
    """Per message class: frames and queue delays on the timed bus (seconds)."""
    by_class: dict[str, dict[str, float]] = {}
    busy = 0.0
    for seg in segments:
        stats = seg.stats()
        busy += stats["busy_time"]
        for aid, row in stats["per_id"].items():
            c = by_class.setdefault(message_class(int(aid)),
                                    {"frames": 0, "delay_total": 0.0, "delay_max": 0.0})
            c["frames"] += row["frames"]
            c["delay_total"] += row["queue_delay_total"]
            c["delay_max"] = max(c["delay_max"], row["queue_delay_max"])
    return {
        "bus": "timed",
        "bitrate": segments[0].bitrate,
        "delay_s": {
            kind: {"frames": int(c["frames"]),
                   "mean": c["delay_total"] / c["frames"] if c["frames"] else 0.0,
                   "max": c["delay_max"]}
            for kind, c in sorted(by_class.items())
        },
        # over the periods the run's frames fill, as the meter's bus_load (n_steps + 1),
        # or until the bus fell idle if a backlog outlasted them (a bus too slow)
        "utilisation": busy / (len(segments) * max(
            (scenario.n_steps + 1) * scenario.control_period_s,
            *(seg.idle_since for seg in segments))),
    }


def run_node(
    node: Node,
    *,
    step_timeout: float = 2.0,
    idle_timeout: float = 30.0,
    start_timeout: float = 300.0,
) -> dict[str, Any]:
    """Run one node on its own buses until done (one OS process per node).

    Until its first frame a node waits up to ``start_timeout`` (the other nodes may
    still be starting: a launcher, or a person, starts them one after another); after
    it, a bus silent for ``idle_timeout`` means the run is gone.
    """
    buses = node.unique_buses()
    if isinstance(node, LoggerNode) and len(buses) > 1:
        return _run_logger(node, buses, idle_timeout, max(start_timeout, idle_timeout))
    is_logger = isinstance(node, LoggerNode)
    node.start()
    last_frame = time.monotonic()
    silence_limit = max(start_timeout, idle_timeout)
    # With two buses, alternate short waits; with one, block up to the deadline.
    slice_s = step_timeout if len(buses) == 1 else 0.002
    waited = 0.0
    while not node.done:
        got = False
        for bus in buses:
            msg = bus.recv(slice_s)
            if msg is None:
                continue
            got = True
            if is_logger:
                node.receive(msg, bus)  # type: ignore[attr-defined]
            else:
                node.handle(msg)
        now = time.monotonic()
        if got:
            last_frame = now
            waited = 0.0
            silence_limit = idle_timeout
            continue
        waited += slice_s * len(buses)
        if now - last_frame > silence_limit:
            what = "no frame" if silence_limit == idle_timeout else "no first frame"
            raise NodeTimeoutError(f"{_key(node)}: {what} for {silence_limit:g} s")
        if waited >= step_timeout * (1 + node.deadline_rank) and node.waiting():
            waited = 0.0
            node.on_deadline()
    return node.result()


def _run_logger(
    node: LoggerNode, buses: Sequence[can.BusABC], idle_timeout: float, start_timeout: float,
    grace_s: float = 0.2,
) -> dict[str, Any]:
    """The logger on the backbone and the plant bus: one capture of both, in time order.

    Read bus by bus, the two interleave wrongly: the closing SYNC on the backbone can be
    read while the last CMD still waits on the plant bus, and in an unpaced run (timed by
    step) a CMD read after the next SYNC would count in the next step. So the backbone
    is drained first, then the plant bus, and a plant frame is taken only once a
    backbone frame stamped at or after it has been read: by then every plant frame
    stamped before that had been queued (the frames that open and close each step are the
    backbone's). At the end both are drained for ``grace_s`` more.
    """
    backbone, *others = buses
    held: list[tuple[float, int, can.Message, can.BusABC]] = []
    order = itertools.count()  # ties keep the order of reading (backbone first)
    watermark = -math.inf

    def read(bus: can.BusABC, timeout: float) -> int:
        nonlocal watermark
        n = 0
        while (msg := bus.recv(timeout if n == 0 else 0)) is not None:
            ts = float(msg.timestamp)
            if bus is backbone:
                watermark = max(watermark, ts)
            held.append((ts, next(order), msg, bus))
            n += 1
        return n

    def emit(final: bool) -> None:
        held.sort(key=lambda item: (item[0], item[1]))
        cut = len(held) if final else next(
            (i for i, item in enumerate(held) if item[0] > watermark), len(held))
        for _, _, msg, bus in held[:cut]:
            node.receive(msg, bus)
        del held[:cut]

    last_frame = time.monotonic()
    silence_limit = start_timeout
    while not node.done:
        got = read(backbone, 0.002) + sum(read(bus, 0) for bus in others)
        emit(final=False)
        now = time.monotonic()
        if got:
            last_frame, silence_limit = now, idle_timeout
        elif now - last_frame > silence_limit:
            what = "no frame" if silence_limit == idle_timeout else "no first frame"
            raise NodeTimeoutError(f"{_key(node)}: {what} for {silence_limit:g} s")
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        for bus in buses:
            read(bus, 0.01)
    emit(final=True)
    return node.result()


def assemble(scenario: Scenario, results: Mapping[str, Mapping[str, Any]], mode: str) -> RunResult:
    """The run's trajectory from what each node recorded of its own quantities."""
    plant = results["plant"]
    steps = len(plant["t"])
    n_agents = scenario.graph.n_agents
    traj = Trajectory.empty(steps, n_agents)
    traj.t[:] = plant["t"]
    traj.k[:] = plant["k"]
    traj.beta[:] = plant["beta"]
    traj.phase[:] = plant["phase"]
    traj.x1[:] = plant["x1"]
    traj.x2[:] = plant["x2"]
    traj.m1[:] = plant["m1"]
    traj.m2[:] = plant["m2"]
    traj.qu[:] = plant["qu"]
    for i in range(1, n_agents):
        u = results[f"follower_{i}"]["u"]
        traj.u[: len(u), i] = u
    agents = [results["leader"]] + [results[f"follower_{i}"] for i in range(1, n_agents)]
    counters = {
        "saturated_steps": int(plant.get("saturated_steps", 0)),
        "state_saturations": sum(int(a["state_saturations"]) for a in agents),
        "states_suppressed": sum(int(a["states_suppressed"]) for a in agents),
        "input_saturations": sum(int(a.get("input_saturations", 0)) for a in agents),
        "force_limited_steps": int(plant["force_limited_steps"]),
        "sensor_clamped": int(plant["sensor_clamped"]),
        "frames_missing": sum(int(r["frames_missing"]) for r in results.values()),
        "frames_late": sum(int(r["frames_late"]) for r in results.values()),
        "late_frames_used": sum(int(r.get("late_frames_used", 0)) for r in results.values()),
        "overruns": int(plant.get("overruns", 0)),
    }
    if "timing" in plant:
        counters["timing"] = plant["timing"]
    counters.update(fault_counters(scenario, results))
    return RunResult(scenario, mode, traj, counters)


def fault_counters(
    scenario: Scenario, results: Mapping[str, Mapping[str, Any]]
) -> dict[str, Any]:
    """Injected faults and what the receivers made of them, over every node."""
    events = [e for r in results.values() for e in r.get("fault_events", [])]
    corrupted = {(e["id"], round(e["t"], 9)) for e in events if e["kind"] == "corrupted"}
    rejected = {(int(i), float(t)) for r in results.values() for i, t in r.get("crc_rejected", [])}
    detected = len(corrupted & rejected)
    status: dict[str, int] = {}
    for r in results.values():
        for name, count in r.get("e2e_status", {}).items():
            status[name] = status.get(name, 0) + int(count)
    desync = [int(d) * scenario.control_period_s
              for r in results.values() for d in r.get("desync_steps", [])]
    first_miss = [r["first_miss_t"] for r in results.values() if r.get("first_miss_t") is not None]
    out: dict[str, Any] = {
        "babble_events": sum(e["kind"] == "babble" for e in events),
        "bus_off_events": sum(e["kind"] == "bus_off" for e in events),
        "frames_bus_off": sum(int(r.get("frames_bus_off", 0)) for r in results.values()),
        "frames_dropped": sum(e["kind"] == "lost" for e in events),
        "frames_silenced": sum(e["kind"] == "silenced" for e in events),
        "frames_corrupted": len(corrupted),
        "corruptions_detected": detected,
        "corruptions_undetected": len(corrupted) - detected,
        "e2e_status": status,
        "safe_mode_steps": sum(int(r.get("safe_steps", 0)) for r in results.values()),
        "estimate_desync_s": {
            "count": len(desync),
            "mean": sum(desync) / len(desync) if desync else 0.0,
            "max": max(desync, default=0.0),
        },
    }
    silent = scenario.faults.silent
    if silent and first_miss:
        # Receivers notice a missing frame at the step's controller deadline, half a period in.
        start = min(s.start_s for s in silent)
        later = [t for t in first_miss if t >= start - 1e-12]
        if later:
            out["silence_detected_after_s"] = min(later) + 0.5 * scenario.control_period_s - start
    return out


def jitter_summary(sync_wall: Sequence[float], period: float) -> dict[str, float]:
    """Real-time pacing: SYNC period jitter |actual period - h| (p50, p99, max), seconds."""
    t = np.asarray(sync_wall, dtype=float)
    if t.size < 2:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0}
    jitter = np.abs(np.diff(t) - period)
    return {
        "p50": float(np.percentile(jitter, 50)),
        "p99": float(np.percentile(jitter, 99)),
        "max": float(jitter.max()),
    }


def write_node_result(path: Path, result: Mapping[str, Any]) -> None:
    """A node's result as JSON (floats round-trip exactly through repr)."""
    replace_text(path, json.dumps(result))
