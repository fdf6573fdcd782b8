"""The logger node: records every frame and measures the run from the frames alone.

Log writers are chosen by file suffix through ``can.Logger`` (candump
``.log``, ``.asc``, ``.blf``, ``.csv``, ... and our ``.mcap`` writer, which
python-can finds through the ``can.io.message_writer`` entry point).
"""

from __future__ import annotations

import copy
import functools
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, ClassVar

import can

from canconsensus.network.codec import Decoded
from canconsensus.network.ids import SYNC_ID
from canconsensus.network.socketcan import receive_drops
from canconsensus.network.traffic import Clock, TrafficMeter
from canconsensus.sim.logwriter import LogWriterProcess, check_distinct, open_writers
from canconsensus.sim.nodes.base import BACKBONE, PLANT_BUS, Node

__all__ = ["LoggerNode"]


class LoggerNode(Node):
    role: ClassVar[str] = "logger"
    deadline_rank: ClassVar[int] = 2

    def __init__(
        self,
        *args: Any,
        log_paths: Sequence[Path] = (),
        dbc_text: str | None = None,
        writer_process: bool = False,
        clock: Clock = Clock.TIMESTAMPS,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.meter = TrafficMeter(self.scenario, self.codec, clock=clock)
        if not self.realtime:
            self.meter.run_start_s = 0.0  # virtual time: the plant opens step 0 at t = 0
        self.writers: list[can.Listener] = []
        self.writer_process: LogWriterProcess | None = None
        self._channel_names: dict[int, str] = {}
        separate = self.buses[PLANT_BUS] is not self.buses[BACKBONE]
        self._channel_names[id(self.buses[BACKBONE])] = BACKBONE
        if separate:
            self._channel_names[id(self.buses[PLANT_BUS])] = PLANT_BUS
        if log_paths and writer_process:
            # In one process with every other node: write on the other core.
            # Paced, its start-up must not share the cores with the paced steps: not its
            # imports, nor opening the files (some 70 ms of a core at the first frames,
            # the first periods' frames late), so the files open before the run starts.
            self.writer_process = LogWriterProcess(
                log_paths, self.scenario.to_toml(), dbc_text, open_at_start=self.realtime)
            if self.realtime:
                try:
                    self.writer_process.wait_ready()
                except BaseException:  # Ctrl-C, or it failed: nothing may wait for it at exit
                    self.writer_process.abort()
                    raise
        elif log_paths:
            check_distinct(log_paths)
            self.writers = open_writers(log_paths, self.scenario.to_toml(), dbc_text,
                                        self.codec.db)

    def receive(self, msg: can.Message, bus: can.BusABC) -> None:
        """Record a frame from one of the logger's buses (the frame itself is not changed)."""
        channel = self._channel_names.get(id(bus), BACKBONE)
        if self.writer_process is not None:
            self.writer_process.add(msg, channel)
            if self.realtime and msg.arbitration_id == SYNC_ID:
                # Paced: hand the writer each step as the next opens, so that its share of
                # the cores is done long before the next step is due.
                self.writer_process.flush()
        elif self.writers:
            logged = copy.copy(msg)  # delivered frames may be shared with other receivers
            logged.channel = channel
            for writer in self.writers:
                writer.on_message_received(logged)
        self.meter.add(msg, channel)
        if self.meter.closed:
            self.done = True

    def receive_all(self, bus: can.BusABC) -> None:
        """:meth:`receive` every frame waiting on ``bus`` (what a lockstep driver calls):
        ``recv(0)`` until it has none, each frame taken as the previous one is done."""
        self.receive_frames(iter(functools.partial(bus.recv, 0), None), bus)

    def receive_frames(self, frames: Iterable[can.Message], bus: can.BusABC) -> None:
        """:meth:`receive` each of ``frames``, from ``bus`` in delivery order (the timed
        driver pops its bus's inbox at once; :meth:`receive_all` reads it as it goes)."""
        writer = self.writer_process
        if not self.writers and (writer is None or not self.realtime):
            # Nothing to write here (none, or the writer process's, unpaced): the frames go
            # to the meter (and the writer) as one batch, the channel and the end of the
            # run looked up once per poll rather than once per frame (a closing SYNC ends
            # it the same: nothing looks at done in between).
            channel = self._channel_names.get(id(bus), BACKBONE)
            self.meter.add_frames(frames, channel, None if writer is None else writer.add)
            if self.meter.closed:
                self.done = True
            return
        for msg in frames:
            self.receive(msg, bus)

    def receive_all_in_order(self, buses: list[can.BusABC]) -> None:
        """:meth:`receive_all` of several buses at once, merged by timestamp (stable: equal
        times keep the buses' order), as one capture of the whole network would list them."""
        if len(buses) == 1:
            self.receive_all(buses[0])
            return
        waiting: list[tuple[float, can.Message, can.BusABC]] = []
        for bus in buses:
            while (msg := bus.recv(0)) is not None:
                waiting.append((float(msg.timestamp), msg, bus))
        waiting.sort(key=lambda item: item[0])
        for _, msg, bus in waiting:
            self.receive(msg, bus)

    def handle(self, msg: can.Message) -> None:  # pragma: no cover - receive() is used
        self.receive(msg, self.buses[BACKBONE])

    def accepts(self, decoded: Decoded) -> bool:
        return False

    def waiting(self) -> bool:
        return False

    def record_faults(self, events: list[dict[str, Any]], channel: str = "/faults") -> None:
        """Injected faults (known to the transmitters) into the MCAP log, channel /can/faults
        (an attacker's frames: /can/attacks)."""
        ordered = sorted(events, key=lambda e: (e["t"], e["id"], e["node"]))
        if self.writer_process is not None:
            self.writer_process.faults(ordered, channel)
        if not self.writers:
            return
        # Here, not at the top: the MCAP writer's module imports mcap (about 27 ms), which
        # a process that writes no log of its own (every node of a run whose logs go to a
        # writer process) need not pay.
        from canconsensus.plugins.mcap_log import McapWriter

        for writer in self.writers:
            if isinstance(writer, McapWriter):
                writer.write_events(channel, ordered)

    def stop_writers(self) -> None:
        """Close every log file (waiting for the writer process, if there is one)."""
        for writer in self.writers:
            writer.stop()
        self.writers = []
        if self.writer_process is not None:
            process, self.writer_process = self.writer_process, None
            process.close()

    def shutdown(self) -> None:
        try:
            self.stop_writers()  # raises if the log writer failed: the buses close anyway
        finally:
            super().shutdown()

    def result(self) -> dict[str, Any]:
        out = super().result()
        out["traffic"] = self.meter.summary()
        # Frames the kernel dropped before this node could read them are missing from every
        # figure above: say how many (None where the bus cannot tell).
        drops = [receive_drops(bus) for bus in self.unique_buses()]
        known = [d for d in drops if d is not None]
        out["traffic"]["kernel_rx_drops"] = sum(known) if known else None
        out["windowed_bits"] = self.meter.windowed()
        return out
