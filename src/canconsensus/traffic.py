"""Measuring a run from its frames: bits on the wire and the consensus accuracy.

The logger node feeds every frame it sees into a :class:`TrafficMeter`; a
replay feeds it the frames of a log. Both therefore report the same figures
for the same frames. Accuracy comes from the SENSOR frames of every hanging
point (the leader's included), filed under their step by the SYNC frames.
"""

from __future__ import annotations

import math
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from .dbc import FrameCodec, message_class
from .metrics import consensus_metrics
from .scenario import Scenario
from .wire import frame_bits_for_message, windowed_bits

__all__ = ["BACKBONE_CLASSES", "TrafficMeter"]

BACKBONE_CLASSES = ("SYNC", "STATE")
PEAK_WINDOW_S = 0.1


@dataclass
class TrafficMeter:
    scenario: Scenario
    codec: FrameCodec
    frames: int = 0
    wire_bits: int = 0
    payload_bits: int = 0
    information_bits: int = 0
    unknown_frames: int = 0
    malformed_frames: int = 0
    by_class: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    by_channel: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    _times: list[float] = field(default_factory=list)
    _bits: list[int] = field(default_factory=list)
    _classes: list[str] = field(default_factory=list)
    _sync_step: int | None = None
    _sensor: dict[int, dict[int, tuple[float, float]]] = field(default_factory=dict)
    _info_bits_by_id: dict[int, int] = field(default_factory=dict)
    _first_ts: float | None = None
    _last_ts: float | None = None
    closed: bool = False

    def __post_init__(self) -> None:
        for m in self.codec.db.messages:
            self._info_bits_by_id[m.frame_id] = sum(sig.length for sig in m.signals)

    def add(self, msg: can.Message, channel: str | None = None) -> None:
        """Account for one frame; never raises on a frame it cannot read."""
        self.frames += 1
        try:
            bits = frame_bits_for_message(msg)
        except ValueError:
            self.malformed_frames += 1
            return
        kind = message_class(msg.arbitration_id) if not msg.is_extended_id else "OTHER"
        decoded = self.codec.decode(msg)
        if decoded is None:
            self.unknown_frames += 1
            kind = "OTHER"
        self.wire_bits += bits
        payload = 8 * len(msg.data)
        self.payload_bits += payload
        info = self._info_bits_by_id.get(msg.arbitration_id, 0) if decoded else 0
        self.information_bits += info
        c = self.by_class[kind]
        c["frames"] += 1
        c["wire_bits"] += bits
        ch = self.by_channel[str(channel if channel is not None else msg.channel or "")]
        ch["frames"] += 1
        ch["wire_bits"] += bits
        ts = float(msg.timestamp)
        if self._first_ts is None:
            self._first_ts = ts
        self._last_ts = ts
        self._times.append(ts)
        self._bits.append(bits)
        self._classes.append(kind)
        if decoded is None:
            return
        if decoded.kind == "SYNC":
            counter = int(decoded.values["COUNTER"])
            if self._sync_step is None:
                self._sync_step = counter
            else:
                self._sync_step += (counter - self._sync_step) % 65536
            if self._sync_step > self.scenario.n_steps:
                self.closed = True
        elif decoded.kind == "SENSOR" and self._sync_step is not None:
            s = self.scenario
            step = self._sync_step
            cnt = decoded.values.get("CNT")
            if cnt is not None and int(cnt) != step % 16:
                # A SENSOR frame delivered ahead of its SYNC: file it by its counter.
                step += (int(cnt) - step) % 16
            self._sensor.setdefault(step, {})[decoded.agent] = (
                int(decoded.values["POS"]) * s.sensor_position_resolution,
                int(decoded.values["VEL"]) * s.sensor_velocity_resolution,
            )

    # -- figures --------------------------------------------------------------
    def duration_s(self) -> float:
        """The run's length in simulated time: n_steps control periods."""
        if self._sensor:
            steps = sorted(self._sensor)
            return (steps[-1] - steps[0]) * self.scenario.control_period_s
        if self._first_ts is None or self._last_ts is None:
            return 0.0
        return self._last_ts - self._first_ts

    def sensor_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, x1, x2) over steps at which every hanging point reported."""
        n_agents = self.scenario.graph.n_agents
        steps = [n for n in sorted(self._sensor) if len(self._sensor[n]) == n_agents]
        t = np.array([n * self.scenario.control_period_s for n in steps])
        x1 = np.array([[self._sensor[n][i][0] for i in range(n_agents)] for n in steps])
        x2 = np.array([[self._sensor[n][i][1] for i in range(n_agents)] for n in steps])
        return t, x1.reshape(len(steps), n_agents), x2.reshape(len(steps), n_agents)

    def windowed(self, window_s: float = PEAK_WINDOW_S) -> dict[str, list[int]]:
        start = self._first_ts or 0.0
        out: dict[str, list[int]] = {}
        times = np.asarray(self._times)
        bits = np.asarray(self._bits)
        classes = np.asarray(self._classes)
        n_windows = 0
        for kind in sorted(set(self._classes)):
            mask = classes == kind
            series = windowed_bits(times[mask], bits[mask], window_s, start)
            n_windows = max(n_windows, len(series))
            out[kind] = series
        for kind, series in out.items():
            series.extend([0] * (n_windows - len(series)))
        return out

    def summary(self, bitrate: int | None = None) -> dict[str, Any]:
        s = self.scenario
        bitrate = bitrate or s.bitrate
        duration = self.duration_s()
        per_s = (lambda x: x / duration) if duration > 0 else (lambda x: math.nan)
        windows = self.windowed(PEAK_WINDOW_S)
        totals = np.sum(np.array(list(windows.values())), axis=0) if windows else np.zeros(1)
        peak = float(np.max(totals)) / (bitrate * PEAK_WINDOW_S) if totals.size else 0.0
        backbone = sum(self.by_class[k]["wire_bits"] for k in BACKBONE_CLASSES)
        out: dict[str, Any] = {
            "frames": self.frames,
            "wire_bits": self.wire_bits,
            "bits_per_second": per_s(self.wire_bits),
            "payload_bits_per_second": per_s(self.payload_bits),
            "information_bits_per_second": per_s(self.information_bits),
            "backbone_bits_per_second": per_s(backbone),
            "plant_io_bits_per_second": per_s(self.wire_bits - backbone),
            "bitrate": bitrate,
            "bus_load": per_s(self.wire_bits) / bitrate,
            "peak_bus_load": peak,
            "unknown_frames": self.unknown_frames,
            "malformed_frames": self.malformed_frames,
            "by_class": {
                k: {"frames": v["frames"], "wire_bits": v["wire_bits"],
                    "bits_per_second": per_s(v["wire_bits"])}
                for k, v in sorted(self.by_class.items())
            },
            "by_channel": {
                k: {"frames": v["frames"], "wire_bits": v["wire_bits"],
                    "bits_per_second": per_s(v["wire_bits"]),
                    "bus_load": per_s(v["wire_bits"]) / bitrate}
                for k, v in sorted(self.by_channel.items())
            },
        }
        t, x1, x2 = self.sensor_arrays()
        if len(t):
            out.update(consensus_metrics(t, x1, x2, tolerance=s.settling_tolerance))
        return out
