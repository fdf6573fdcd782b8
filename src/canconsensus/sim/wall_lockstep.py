"""The timed bus in real time: every node in this process, on wall-clock segments.

``run --realtime --bus timed``: the segments run on the wall clock by themselves
(:class:`~canconsensus.plugins.timedbus.WallSegment`), so a frame reaches its receivers
once its wire time has passed, and the nodes act at their own times on the same clock
(the plant opens each step at t = n h and closes it at the period's end; a controller
stops waiting half a period after SYNC) as in virtual time (:class:`.Wakeups`).

Nothing happens in this process but what this loop does, so it knows when the next thing
is due: the earlier of the next delivery on any segment and the next wake-up. It sleeps
until then and spins the last stretch, as the plant paces its steps
(:func:`~canconsensus.sim.nodes.plant.wait_until`).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from typing import Any

from canconsensus.errors import NodeTimeoutError
from canconsensus.sim.nodes.base import Node
from canconsensus.sim.nodes.logger import LoggerNode
from canconsensus.sim.nodes.plant import PlantNode, wait_until
from canconsensus.sim.timed_lockstep import BusFaults, Wakeups

__all__ = ["drive_wall"]

#: After the run's last frame, how long the closing SYNC may take to leave a busy bus (s).
DRAIN_TIMEOUT_S = 5.0


def _next_delivery_in(segments: Sequence[Any]) -> float:
    """Seconds until the next transmission on any segment ends (inf: the bus is idle)."""
    soonest = math.inf
    for seg in segments:
        end = seg.next_delivery_ticks()
        if end is not None:
            soonest = min(soonest, (end - seg.now_ticks) / seg.ticks_per_second)
    return max(soonest, 0.0)  # it may have ended since next_delivery_ticks looked


def drive_wall(
    nodes: Sequence[Node], segments: Sequence[Any], bus_faults: BusFaults | None = None
) -> None:
    """Run the nodes (clocked, paced) on wall-clock timed segments until every one is done.

    The run's time is ``time.perf_counter()`` since the plant opened step 0
    (:attr:`~canconsensus.sim.nodes.plant.PlantNode.paced_origin`): the clock the plant
    paces itself by.
    """
    wakeups = Wakeups(nodes, bus_faults)
    workers = wakeups.workers
    plant = workers[0]
    # (node, one of its buses: TimedBus, slots its state sets or None for the logger)
    polls: list[tuple[Node, Any, list[int] | None]] = [
        (node, bus, None if isinstance(node, LoggerNode) else wakeups.slots(node))
        for node in nodes for bus in node.unique_buses()]
    logger_buses = {id(n): n.unique_buses() for n in nodes if isinstance(n, LoggerNode)}
    clock = time.perf_counter

    def busy() -> bool:
        return any(seg.pending() for seg in segments)

    def poll(now: float) -> None:
        for node, bus, slots in polls:
            node._now = now
            if slots is None:
                node.receive_all_in_order(logger_buses[id(node)])  # type: ignore[attr-defined]
                continue
            got = False
            while (msg := bus.recv(0)) is not None:
                node.handle(msg)
                got = True
            if got:
                wakeups.refresh(slots)

    plant.start()
    # the plant's clock: it paces its steps from when it opened step 0
    t0 = plant.paced_origin if isinstance(plant, PlantNode) else None
    if t0 is None:
        raise ValueError("drive_wall needs a paced plant (realtime=True)")
    wakeups.refresh(range(len(wakeups.sources)))
    while True:
        poll(clock() - t0)
        if plant.done and all(n.done for n in workers):
            break
        t_wake = wakeups.earliest()
        now = clock() - t0
        if t_wake <= now:
            wakeups.fire(now, busy)
            continue
        delivery = _next_delivery_in(segments)
        if t_wake == math.inf and delivery == math.inf:
            if any(bus.inbox for _, bus, _ in polls):  # delivered since the poll
                continue
            if not wakeups.stuck(bus_faults):
                continue
            raise NodeTimeoutError(
                f"real-time timed lockstep stalled: {wakeups.waiting()} wait with nothing due")
        # Sleep to the next frame's end or node's time, spinning the last stretch: a
        # sleeping thread wakes when the scheduler runs it again, up to a tick late on a
        # busy host, and a frame's receivers act on it at once.
        wait_until(clock() + delivery if delivery < t_wake - now else t0 + t_wake)
    # The closing SYNC (and whatever a node sent last) still crosses the bus.
    deadline = clock() + DRAIN_TIMEOUT_S
    while busy() and clock() < deadline:
        time.sleep(max(_next_delivery_in(segments), 0.0))
    poll(clock() - t0)
