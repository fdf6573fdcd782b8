"""The logger node: records every frame and measures the run from the frames alone.

Log writers are chosen by file suffix through ``can.Logger`` (candump
``.log``, ``.asc``, ``.blf``, ``.csv``, ... and our ``.mcap`` writer, which
python-can finds through the ``can.io.message_writer`` entry point).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can

from ..dbc import Decoded
from ..mcap_log import McapWriter
from ..traffic import TrafficMeter
from .base import BACKBONE, PLANT_BUS, Node

LOG = logging.getLogger(__name__)

__all__ = ["LoggerNode"]


class LoggerNode(Node):
    role = "logger"
    deadline_rank = 2

    def __init__(
        self,
        *args: Any,
        log_paths: Sequence[Path] = (),
        dbc_text: str | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.meter = TrafficMeter(self.scenario, self.codec)
        self.writers: list[can.Listener] = []
        self._channel_names: dict[int, str] = {}
        separate = self.buses[PLANT_BUS] is not self.buses[BACKBONE]
        self._channel_names[id(self.buses[BACKBONE])] = BACKBONE
        if separate:
            self._channel_names[id(self.buses[PLANT_BUS])] = PLANT_BUS
        for path in log_paths:
            extra: dict[str, Any] = {}
            if path.suffix.lower() == ".mcap":
                attachments = {"scenario.toml": self.scenario.to_toml()}
                if dbc_text is not None:
                    attachments["network.dbc"] = dbc_text
                extra = {"database": self.codec.db, "attachments": attachments}
            self.writers.append(can.Logger(str(path), **extra))

    def receive(self, msg: can.Message, bus: can.BusABC) -> None:
        """Record a frame from one of the logger's buses."""
        msg.channel = self._channel_names.get(id(bus), BACKBONE)
        for writer in self.writers:
            writer.on_message_received(msg)
        self.meter.add(msg, msg.channel)
        if self.meter.closed:
            self.done = True

    def handle(self, msg: can.Message) -> None:  # pragma: no cover - receive() is used
        self.receive(msg, self.buses[BACKBONE])

    def accepts(self, decoded: Decoded) -> bool:
        return False

    def waiting(self) -> bool:
        return False

    def record_faults(self, events: list[dict[str, Any]]) -> None:
        """Injected faults (known to the transmitters) into the MCAP log, channel /can/faults."""
        ordered = sorted(events, key=lambda e: (e["t"], e["id"], e["node"]))
        for writer in self.writers:
            if isinstance(writer, McapWriter):
                writer.write_events("/faults", ordered)

    def stop_writers(self) -> None:
        for writer in self.writers:
            writer.stop()
        self.writers = []

    def shutdown(self) -> None:
        self.stop_writers()
        super().shutdown()

    def result(self) -> dict[str, Any]:
        out = super().result()
        out["traffic"] = self.meter.summary()
        out["windowed_bits"] = self.meter.windowed()
        return out
