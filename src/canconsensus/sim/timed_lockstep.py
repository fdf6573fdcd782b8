"""The lockstep on the timed bus: frames take their wire time, nodes act at their deadlines.

Also the faults of the bus itself (babbling, bus-off) and the timing figures of a timed
run (queue delays per message class, utilisation).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any, Final, cast

import can

from canconsensus.errors import NodeTimeoutError
from canconsensus.network.ids import message_class
from canconsensus.plugins.segment import Segment  # typed: compiled, its calls are direct
from canconsensus.scenario.faults import BusFault
from canconsensus.scenario.model import Scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.nodes.base import BACKBONE, Node, Waker
from canconsensus.sim.nodes.logger import LoggerNode
from canconsensus.sim.nodes.plant import PlantNode

__all__ = ["BusFaults", "Wakeups", "drive_timed", "timing_summary"]

_INF: Final = math.inf  # compiled, a Final constant is inlined (math.inf: a module look-up)


def segments_of(config: BusConfig) -> list[Any]:
    from canconsensus.plugins.timedbus import get_segment

    channels = [config.channel] + ([config.plant_channel] if config.plant_channel else [])
    return [get_segment(str(c)) for c in channels]


class _Release(Waker):
    """A node's delayed frames as a wake-up of their own."""

    def __init__(self, node: Node) -> None:
        self.node = node

    def next_wakeup(self) -> float | None:
        return self.node.outbox_wakeup()

    def wakeup(self, t: float) -> None:
        self.node._now = t
        self.node.release(t)


class BusFaults(Waker):
    """Faults of the bus itself on the timed bus: babbling and bus-off, at their times."""

    def __init__(self, scenario: Scenario, nodes: Sequence[Node], channel: str) -> None:
        # A masquerade holds its victim bus-off: its error frames come again every period
        # (a victim recovers after 128 x 11 recessive bits, a few milliseconds).
        h = scenario.control_period_s
        held = [BusFault("masquerade", m.node, m.start_s + k * h)
                for m in scenario.attacks.masquerade
                for k in range(max(0, math.ceil((scenario.duration_s - m.start_s) / h)))]
        self.pending = sorted([*scenario.faults.bus, *held], key=lambda f: f.start_s)
        self.nodes = {n.name: n for n in nodes}
        self.channel = channel
        self.events: list[dict[str, Any]] = []
        self.babbler: can.BusABC | None = None
        self.done = not self.pending
        self.deadline_rank = 0
        #: the nodes a masquerade holds bus-off
        self.held: set[str] = set()

    def next_wakeup(self) -> float | None:
        return self.pending[0].start_s if self.pending else None

    def wakeup(self, t: float) -> None:
        from canconsensus.network.faults import BABBLE_ID, BUS_OFF_ERRORS
        from canconsensus.network.wire import data_frame_bits

        while self.pending and self.pending[0].start_s <= t:
            fault = self.pending.pop(0)
            if fault.kind == "babble":
                if self.babbler is None:
                    # it adopts the segment's bitrate (a babble at 250 kbit/s failed to
                    # join at the timed bus's default 500 kbit/s)
                    # and the segment's clock (virtual, or the wall in a paced run)
                    self.babbler = BusConfig("timed", self.channel, kwargs={
                        "bitrate": None, "clock": None}).open(self.channel)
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
                if fault.kind == "masquerade":
                    if fault.node not in self.held:  # one event: the victim taken off
                        self.held.add(fault.node)
                        self.events.append({"t": t, "node": fault.node, "kind": "masquerade",
                                            "id": -1, "detail": "held bus-off by error "
                                            "frames; the attacker speaks in its place"})
                    continue
                self.events.append({"t": t, "node": fault.node, "kind": "bus_off", "id": -1,
                                    "detail": f"TEC > 255, recovers at {recovery:.6f} s"})
        self.done = not self.pending

    def shutdown(self) -> None:
        if self.babbler is not None:
            self.babbler.shutdown()


class Wakeups:
    """Everything that acts on its own at a time, and when each acts next.

    The sources are the nodes (the plant opens and closes its steps, a controller stops
    waiting half a period after SYNC), their delayed frames (:class:`_Release`) and the
    bus's own faults. A source's next wake-up depends on its node's state only, so it is
    asked again only after that node took a frame or woke (:meth:`refresh`). Shared by
    the virtual-time driver (:func:`drive_timed`) and the wall-clock one
    (:mod:`.wall_lockstep`).
    """

    def __init__(self, nodes: Sequence[Node], bus_faults: BusFaults | None) -> None:
        self.workers = [n for n in nodes if not isinstance(n, LoggerNode)]
        delayed = any(n.faults is not None and (n.faults.plan.delay_s or n.faults.plan.jitter_s)
                      for n in self.workers)
        # Everything that acts on its own at a time, and the node whose state sets it.
        pairs: list[tuple[Node | None, Waker]] = [(n, n) for n in self.workers]
        if bus_faults is not None:
            pairs.append((None, bus_faults))
        if delayed:
            pairs += [(n, _Release(n)) for n in self.workers]
        self.sources = pairs
        self._wakers: list[Waker] = [src for _, src in pairs]
        self.owned: dict[int, list[int]] = {}
        for index, (owner, _) in enumerate(pairs):
            if owner is not None:
                self.owned.setdefault(id(owner), []).append(index)
        self.wake = [self._next(index) for index in range(len(pairs))]
        #: min(wake), kept up to date by refresh(): the driver asks for it once a frame
        self._soonest = min(self.wake, default=math.inf)

    def _next(self, index: int) -> float:
        t = self._wakers[index].next_wakeup()
        return _INF if t is None else float(t)

    def slots(self, node: Node) -> list[int]:
        """The wake-up slots ``node``'s state sets (pass them to :meth:`refresh`)."""
        return self.owned[id(node)]

    def refresh(self, slots: Sequence[int]) -> None:
        wake, wakers = self.wake, self._wakers
        soonest = self._soonest
        stale = False  # the soonest wake-up moved later: look at them all again
        for index in slots:
            t = wakers[index].next_wakeup()
            new = _INF if t is None else float(t)
            old = wake[index]
            if new == old:
                continue
            wake[index] = new
            if new < soonest:
                soonest = new
            elif old == soonest:
                stale = True
        if stale:
            soonest = _INF
            for t_wake in wake:
                if t_wake < soonest:  # noqa: PLR1730 (hot path)
                    soonest = t_wake
        self._soonest = soonest

    def earliest(self) -> float:
        return self._soonest

    def fire(self, limit: float, busy: Callable[[], bool]) -> None:
        """Wake every source due by ``limit``, each at its own time, in a fixed order;
        ``busy()`` tells whether frames still wait for the bus (a plant whose period
        ends then counts an overrun: the step's frames did not fit in it)."""
        due = [(index, t) for index, t in enumerate(self.wake) if t <= limit]
        for index, t in due:
            owner, src = self.sources[index]
            if isinstance(src, PlantNode) and src.closing_due and busy():
                src.overruns += 1
            if isinstance(src, Node):
                src._now = t
            src.wakeup(t)
            self.refresh(self.owned[id(owner)] if owner is not None else (index,))

    def stuck(self, bus_faults: BusFaults | None) -> bool:
        """Nothing is due and a node still waits. A masquerade's victim, held bus-off,
        heard neither the last SYNC frames nor the end of the run: it ends where it was
        cut off (False). Anyone else waits for nothing (True)."""
        plant = self.workers[0]
        stuck = [n for n in self.workers if not n.done]
        held = bus_faults.held if bus_faults is not None else set()
        if plant.done and stuck and all(n.name in held for n in stuck):
            for node in stuck:
                node.done = True
            return False
        return True

    def waiting(self) -> str:
        return ", ".join(n.name for n in self.workers if not n.done)


def drive_timed(
    nodes: Sequence[Node], segments: Sequence[Segment], bus_faults: BusFaults | None = None
) -> None:
    """Lockstep on the timed bus: frames take their wire time, nodes act at their deadlines.

    Between events every node drains what has been delivered; then virtual time
    moves to the earliest of the next delivery on any segment and the next node
    wake-up (:class:`Wakeups`).
    """
    wakeups = Wakeups(nodes, bus_faults)
    workers = wakeups.workers
    plant = workers[0]
    single = segments[0] if len(segments) == 1 else None
    # Per bus: its node and the wake-up slots the node's state sets (None: the logger,
    # which never sends or wakes on its own).
    polls: list[tuple[Node, Any, list[int] | None]] = [
        (node, bus, None if isinstance(node, LoggerNode) else wakeups.slots(node))
        for node in nodes for bus in node.unique_buses()
    ]
    polled = {id(bus): (node, bus, slots) for node, bus, slots in polls}

    # The logger takes what waits on all its buses at once, in delivery order: drained bus
    # by bus, a run with its plant I/O on a second segment would log the two interleaved.
    logger_buses = {id(n): n.unique_buses() for n in nodes if isinstance(n, LoggerNode)}

    def busy() -> bool:
        return any(seg.pending() for seg in segments)

    plant.start()
    wakeups.refresh(range(len(wakeups.sources)))
    poll_all = True
    while True:
        if poll_all:
            now = segments[0].now
            for node, bus, slots in polls:
                if bus.inbox:
                    _drain(node, bus, slots, now, wakeups, logger_buses)
            poll_all = False
        if plant.done and all(n.done for n in workers):
            if busy():  # let the closing SYNC reach the logger
                for seg in segments:
                    while seg.advance():
                        pass
                poll_all = True
                continue
            if any(bus.inbox for _, bus, _ in polls):  # the logger's frames since its last poll
                poll_all = True
                continue
            return
        t_wake = wakeups.earliest()
        if single is not None:
            if single.advance_through(t_wake):
                # Only the buses the frame reached can have anything new. The logger
                # never sends and nobody waits on it: its frames wait in its inbox (in
                # order, with their delivery times) until the next full poll.
                now = single.now
                for receiver in single.last_receivers:
                    entry = polled.get(id(receiver))  # None: a bus of no node (babbler)
                    if entry is not None and entry[2] is not None:
                        _drain(entry[0], entry[1], entry[2], now, wakeups, logger_buses)
                continue
        else:
            t_delivery = _INF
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
        if t_wake == _INF:
            if not wakeups.stuck(bus_faults):
                continue
            raise NodeTimeoutError(
                f"timed lockstep stalled: {wakeups.waiting()} wait with nothing due")
        for seg in segments:
            seg.advance_until(t_wake)  # delivers whatever ends by then, moves the clock
        poll_all = True
        wakeups.fire(t_wake, busy)


def _drain(node: Node, bus: Any, slots: list[int] | None, now: float, wakeups: Wakeups,
           logger_buses: dict[int, list[can.BusABC]]) -> None:
    """``node`` takes every frame waiting on ``bus`` (a TimedBus in virtual time) at ``now``;
    then its wake-up slots are asked again (None: the logger, which takes all its buses at
    once). A module function with typed arguments, and the inbox popped directly (what the
    bus's ``recv(0)`` does in virtual time): this runs for every frame a node receives."""
    node._now = now
    if slots is None:
        logger = cast("LoggerNode", node)
        buses = logger_buses[id(node)]
        if len(buses) == 1:  # its frames in one batch, straight from the inbox
            frames = list(buses[0].inbox)  # type: ignore[attr-defined]
            buses[0].inbox.clear()  # type: ignore[attr-defined]
            logger.receive_frames(frames, buses[0])
        else:
            logger.receive_all_in_order(buses)
        return
    inbox = bus.inbox
    while inbox:
        node.handle(inbox.popleft())
    wakeups.refresh(slots)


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
