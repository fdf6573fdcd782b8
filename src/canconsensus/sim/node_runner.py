"""One node on its own buses, blocking on them (one OS process per node).

See :mod:`canconsensus.sim.processes` for the launcher and ``canconsensus node`` for the
command.
"""

from __future__ import annotations

import itertools
import json
import math
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import can

from canconsensus.errors import NodeTimeoutError
from canconsensus.files import replace_text
from canconsensus.sim.nodes.base import Node
from canconsensus.sim.nodes.logger import LoggerNode
from canconsensus.sim.nodes.plant import PlantNode

__all__ = ["run_node", "write_node_result"]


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
        return _run_logger(node, buses, idle_timeout, start_timeout)
    is_logger = isinstance(node, LoggerNode)
    node.start()
    # A paced plant keeps its period as a site's would: it closes each step at the
    # period's end with what came (a command that comes later is late, and the motor
    # takes it from then on), so a slow link shows as late frames, not as late steps.
    origin = node.paced_origin if isinstance(node, PlantNode) else None

    def due(origin: float) -> float:
        """When the open step's period ends (it is the step open now, not the one open
        when a wait began: a step completed by the frames just taken has opened the next
        one, at its time; checked against the old step, that new step was closed at once,
        as if its frames were missing: half the steps of a paced run, every frame late)."""
        return origin + (node.step + 1) * node.period

    last_frame = time.monotonic()
    silence_limit, what = start_timeout, "no first frame"  # then idle_timeout, "no frame"
    # With two buses, alternate short waits; with one, block up to the deadline.
    slice_s = step_timeout if len(buses) == 1 else 0.002
    waited = 0.0
    while not node.done:
        got = False
        wait_s = slice_s
        if origin is not None:
            wait_s = min(slice_s, max(due(origin) - time.perf_counter(), 0.0))
        for bus in buses:
            msg = bus.recv(wait_s)
            if msg is None:
                continue
            got = True
            if is_logger:
                node.receive(msg, bus)  # type: ignore[attr-defined]
            else:
                node.handle(msg)
        late = False
        if origin is not None and not node.done and time.perf_counter() >= due(origin):
            # Late (the process was descheduled, or a frame took the whole wait): what
            # the buses hold came while this node was not looking, so it is taken first.
            # (Closed after the one frame just read, each overdue step lost the rest of
            # its frames, queued in time, as missing and then late.)
            late = True
            got = _take_queued(node, buses) or got
            if not node.done and time.perf_counter() >= due(origin):
                node.on_deadline()  # the period is over: close the step, open the next
        if got or late:
            waited = 0.0
            if got:
                last_frame = time.monotonic()
                silence_limit, what = idle_timeout, "no frame"
            continue
        now = time.monotonic()
        waited += slice_s * len(buses)
        if now - last_frame > silence_limit:
            raise NodeTimeoutError(f"{node.name}: {what} for {silence_limit:g} s")
        if (origin is None and waited >= step_timeout * (1 + node.deadline_rank)
                and node.waiting()):
            waited = 0.0
            node.on_deadline()
    if is_logger:
        # The closing SYNC ends the logger's run, but a node behind the clock (a busy
        # host) may still send its last frames: take them until the bus is quiet.
        for bus in buses:
            while (msg := bus.recv(LOGGER_GRACE_S)) is not None:
                node.receive(msg, bus)  # type: ignore[attr-defined]
    return node.result()


#: At most this many frames are taken off the buses at once before a late step closes: a
#: flood cannot hold the step open for ever.
QUEUED_LIMIT = 1000


def _take_queued(node: Node, buses: Sequence[can.BusABC]) -> bool:
    """Handle the frames already queued on ``buses`` (no wait); whether there were any."""
    got = False
    for bus in buses:
        for _ in range(QUEUED_LIMIT):
            if node.done or (msg := bus.recv(0)) is None:
                break
            got = True
            node.handle(msg)
    return got


#: How long the logger listens on after the closing SYNC, until the bus is quiet (s).
LOGGER_GRACE_S = 0.2


def _run_logger(
    node: LoggerNode, buses: Sequence[can.BusABC], idle_timeout: float, start_timeout: float,
    grace_s: float = LOGGER_GRACE_S,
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
    silence_limit, what = start_timeout, "no first frame"
    while not node.done:
        got = read(backbone, 0.002) + sum(read(bus, 0) for bus in others)
        emit(final=False)
        now = time.monotonic()
        if got:
            last_frame, silence_limit, what = now, idle_timeout, "no frame"
        elif now - last_frame > silence_limit:
            raise NodeTimeoutError(f"{node.name}: {what} for {silence_limit:g} s")
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        for bus in buses:
            read(bus, 0.01)
    emit(final=True)
    return node.result()


def write_node_result(path: Path, result: Mapping[str, Any]) -> None:
    """A node's result as JSON (floats round-trip exactly through repr)."""
    replace_text(path, json.dumps(result))
