"""Measuring a run from its frames: bits on the wire and the consensus accuracy.

The logger node feeds every frame it sees into a :class:`TrafficMeter`; a
replay feeds it the frames of a log. Both therefore report the same figures
for the same frames. Accuracy comes from the SENSOR frames of every hanging
point (the leader's included), filed under their step by the SYNC frames.
"""

from __future__ import annotations

import copy
import math
from collections import Counter, defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, Final

import can
import numpy as np
from can.typechecking import Channel
from can.util import len2dlc
from mypy_extensions import mypyc_attr

from canconsensus.consensus.metrics import consensus_metrics
from canconsensus.network.codec import Decoded, FrameCodec
from canconsensus.network.ids import BACKBONE_CLASSES, COUNTER_MOD, MessageClass, message_class
from canconsensus.network.wire import (
    data_frame_bits,
    message_frame_bits,
    window_totals,
    windowed_bits,
)
from canconsensus.scenario.model import Scenario

__all__ = ["BACKBONE_CLASSES", "Clock", "TrafficMeter", "as_sent"]

# Per frame: module constants rather than the enum's attributes, Final so that compiled
# they are C statics rather than look-ups in the module dict.
_OTHER: Final = MessageClass.OTHER
_SYNC: Final = MessageClass.SYNC
_SENSOR: Final = MessageClass.SENSOR
_COUNTER_MOD: Final = COUNTER_MOD
_data_frame_bits: Final = data_frame_bits
PEAK_WINDOW_S = 0.1
_MAX_STANDARD_ID: Final = 0x7FF
#: A log is paced when its SYNC frames keep to one schedule, t = t0 + step * h, within this
#: many control periods (5th to 95th percentile of their offsets from it)
PACED_SPREAD_PERIODS = 1.0


class Clock(StrEnum):
    """How a meter times frames: by their timestamps, or by the control step they follow."""

    TIMESTAMPS = "timestamps"
    STEPS = "steps"


@dataclass(frozen=True)
class _Known:
    """What the codec knows of one DBC message, for the fast path."""

    cls: MessageClass  # traffic class by ID range (message_class)
    kind: MessageClass  # FrameCodec's kind (SYNC, STATE, REFRESH, CMD, SENSOR) and agent
    agent: int
    length: int
    info_bits: int
    decode_always: bool  # values needed (SYNC, SENSOR) or decoding might fail


class _Sums:
    """Frames, wire bits, payload bytes and information bits of one (class, channel) since
    the last :meth:`TrafficMeter.flush` (a class of plain ints: compiled, its fields are
    machine integers, where a list's items are objects)."""

    def __init__(self) -> None:
        self.frames = 0
        self.bits = 0
        self.nbytes = 0
        self.info = 0


def as_sent(msg: can.Message) -> can.Message:
    """The frame a log line stands for, where the line cannot be taken literally.

    * An identifier wider than 11 bits marked standard (python-can's own BLF test logs
      have one) exists on the wire only as an extended frame: counted as one.
    * A remote frame marked FD (Vector's ``CANFD ... r`` lines): CAN FD has no remote
      frames, so it is a classic remote frame on an FD-capable channel.
    """
    widen = not msg.is_extended_id and msg.arbitration_id > _MAX_STANDARD_ID
    classic_remote = msg.is_fd and msg.is_remote_frame
    if not (widen or classic_remote):
        return msg
    sent = copy.copy(msg)
    if widen:
        sent.is_extended_id = True
    if classic_remote:
        sent.is_fd = sent.bitrate_switch = sent.error_state_indicator = False
        if sent.dlc > 8:  # the DLC code on the wire (a length of 64 is code 15)
            sent.dlc = len2dlc(sent.dlc)
    return sent


def _standard_data_frame(msg: can.Message, data: bytes | bytearray) -> bool:
    """A classic standard data frame whose DLC is its length (``data``: ``msg.data``), which
    :meth:`TrafficMeter.add_standard` takes; anything else goes the generic way."""
    return not (
        msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame or msg.is_fd
        or msg.dlc != len(data) or msg.arbitration_id > _MAX_STANDARD_ID
    )


@mypyc_attr(allow_interpreted_subclasses=True)  # compiled, still open to subclasses
@dataclass
class TrafficMeter:
    scenario: Scenario
    codec: FrameCodec
    frames: int = 0
    wire_bits: int = 0
    payload_bits: int = 0
    information_bits: int = 0
    unknown_frames: int = 0  # IDs the DBC does not name
    #: frames no CAN controller would send (9 data bytes, ...: not in the wire figures), and
    #: frames whose ID names a DBC message they do not fit (too short: in the wire figures)
    malformed_frames: int = 0
    by_class: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    by_channel: dict[str, Counter[str]] = field(default_factory=lambda: defaultdict(Counter))
    _times: list[float] = field(default_factory=list)
    _bits: list[int] = field(default_factory=list)
    _classes: list[str] = field(default_factory=list)
    _channels: list[str] = field(default_factory=list)  # per frame, its bus
    _sync_step: int | None = None
    _sensor: dict[int, dict[int, tuple[float, float]]] = field(default_factory=dict)
    _info_bits_by_id: dict[int, int] = field(default_factory=dict)
    #: When the run began, if the meter's clock knows it (a live run in virtual time: 0);
    #: None for a log, whose first frames may be anyone's.
    run_start_s: float | None = None
    #: How frames are timed (:class:`Clock`); None: inferred from the SYNC frames (a log).
    clock: Clock | None = None
    #: frames stamped earlier than the frame before them on the same channel
    timestamps_backwards: int = 0
    _last_by_channel: dict[str, float] = field(default_factory=dict)
    #: per frame, the step of the SYNC it follows (-1: before the first SYNC)
    _steps: list[int] = field(default_factory=list)
    _sync_times: list[float] = field(default_factory=list)
    _sync_steps: list[int] = field(default_factory=list)
    _first_ts: float | None = None
    _last_ts: float | None = None
    closed: bool = False
    #: CAN FD frames, and of all frames' wire bits those sent at the data bitrate
    fd_frames: int = 0
    wire_bits_data: int = 0
    #: frame number -> its data-phase bits, for the FD frames with BRS (classic: none)
    _data_bits_at: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for m in self.codec.db.messages:
            self._info_bits_by_id[m.frame_id] = sum(sig.length for sig in m.signals)
        self._acc: dict[tuple[str, Any], _Sums] = {}
        self._n_steps = self.scenario.n_steps  # a property of the scenario, read per SYNC
        # the last windowed() result, keyed on (frames counted, window)
        self._windowed: tuple[tuple[int, float], dict[str, list[int]]] | None = None
        self._known: dict[int, _Known] = {}
        messages = {m.frame_id: m for m in self.codec.db.messages}
        for frame_id, kind, agent in self.codec.catalogue():
            m = messages[frame_id]
            plain = not m.is_multiplexed() and not m.is_container
            self._known[frame_id] = _Known(
                cls=message_class(frame_id), kind=kind, agent=agent,
                length=m.length, info_bits=self._info_bits_by_id.get(frame_id, 0),
                decode_always=kind in (MessageClass.SYNC, MessageClass.SENSOR) or not plain,
            )

    def add(self, msg: can.Message, channel: str | int | None = None) -> None:
        """Account for one frame; never raises on a frame it cannot read."""
        ch = channel if channel is not None else msg.channel
        data = msg.data
        if not _standard_data_frame(msg, data):
            self.add_generic(msg, ch)
            return
        self.add_standard(
            # a tuple, not ``str | int``: compiled, that union is built again every call
            float(msg.timestamp), ch if isinstance(ch, (str, int)) else str(ch or ""),
            msg.arbitration_id, bytes(data),
        )

    def add_frames(
        self, frames: Iterable[can.Message], channel: str,
        also: Callable[[can.Message, str], None] | None = None,
    ) -> None:
        """:meth:`add` of each of ``frames`` (all of one channel), each handed to ``also``
        first if given (the logger's writer process): a logger's poll in one call, the loop
        compiled with the meter and the checks of :meth:`add` inline."""
        for msg in frames:
            if also is not None:
                also(msg, channel)
            data = msg.data
            if _standard_data_frame(msg, data):
                self.add_standard(float(msg.timestamp), channel, msg.arbitration_id, bytes(data))
            else:
                self.add_generic(msg, channel)

    def add_standard(
        self, timestamp: float, channel: str | int | None, arbitration_id: int, data: bytes
    ) -> None:
        """A standard data frame given by its fields (``dlc == len(data)``): the fast path.

        It changes the meter exactly as :meth:`add_generic` would (tests hold the
        two equal), but needs no :class:`can.Message`, memoises wire lengths, and
        decodes only the SYNC and SENSOR frames whose values it uses: a plain
        cantools message of enough bytes always decodes, so its length alone
        proves a STATE or CMD frame known. Counters are summed per (class,
        channel) and folded in by :meth:`flush`.
        """
        try:
            bits = _data_frame_bits(arbitration_id, data, False)  # memoised, as the timed bus
        except ValueError:
            self.frames += 1
            self.malformed_frames += 1
            return
        known = self._known.get(arbitration_id)
        decoded = None
        misfit = False  # a DBC message's ID on a frame that does not fit the message
        if known is not None:
            if len(data) < known.length:
                known, misfit = None, True
            elif known.decode_always:
                decoded = self.codec.decode_data(arbitration_id, data)  # cached per frame
                if decoded is None:  # a frame the DBC cannot read
                    known, misfit = None, True
        cls = self._unreadable(misfit) if known is None else known.cls
        acc = self._acc.get((cls, channel))
        if acc is None:
            acc = self._acc[(cls, channel)] = _Sums()
        acc.frames += 1
        acc.bits += bits
        acc.nbytes += len(data)
        if known is not None:
            acc.info += known.info_bits
        self._record("" if channel is None else str(channel), timestamp, bits, cls, decoded)

    def add_generic(self, msg: can.Message, channel: Channel | None = None) -> None:
        """Any frame, through :func:`message_frame_bits` and :meth:`FrameCodec.decode`."""
        self.flush()
        self.frames += 1
        sent = as_sent(msg)
        try:
            phases = message_frame_bits(sent)
        except ValueError:
            self.malformed_frames += 1
            return
        bits = phases.total
        if sent.is_fd:
            self.fd_frames += 1
        if phases.data:
            self.wire_bits_data += phases.data
            self._data_bits_at[len(self._bits)] = phases.data
        kind = message_class(msg.arbitration_id) if not msg.is_extended_id else _OTHER
        decoded = self.codec.decode(msg)
        if decoded is None:
            # a misfit: its ID names a message it does not fit
            kind = self._unreadable(
                not msg.is_extended_id and self.codec.knows(msg.arbitration_id)
            )
        self.wire_bits += bits
        self.payload_bits += 8 * len(msg.data)
        self.information_bits += self._info_bits_by_id.get(msg.arbitration_id, 0) if decoded else 0
        ch_key = str(channel if channel is not None else msg.channel or "")
        self._count(kind, ch_key, 1, bits, phases.data)
        ts = float(msg.timestamp)
        if self._first_ts is None:
            self._first_ts = ts
        self._last_ts = ts
        self._record(ch_key, ts, bits, kind, decoded)

    def _unreadable(self, misfit: bool) -> MessageClass:
        """Count a frame the DBC cannot read (``misfit``: its ID names a message it does
        not fit; else an ID the DBC does not name); its class is OTHER."""
        if misfit:
            self.malformed_frames += 1
        else:
            self.unknown_frames += 1
        return _OTHER

    def _count(self, cls: str, channel: str, frames: int, bits: int, data_bits: int = 0) -> None:
        """Add frames and their wire bits (``data_bits`` of them in an FD data phase) to a
        class's and a channel's counters."""
        c = self.by_class[cls]
        c["frames"] += frames
        c["wire_bits"] += bits
        ch = self.by_channel[channel]
        ch["frames"] += frames
        ch["wire_bits"] += bits
        if data_bits:
            c["wire_bits_data"] += data_bits
            ch["wire_bits_data"] += data_bits

    def _record(
        self, channel: str, timestamp: float, bits: int, cls: str, decoded: Decoded | None
    ) -> None:
        """One frame's time, bits, class and step, and what its values say (SYNC, SENSOR)."""
        self._in_order(channel, timestamp)
        self._times.append(timestamp)
        self._bits.append(bits)
        self._classes.append(cls)
        self._channels.append(channel)
        if decoded is not None:
            self._note(decoded.kind, decoded.agent, decoded.values, timestamp)
        step = self._sync_step
        self._steps.append(-1 if step is None else step)

    def _in_order(self, channel: str, timestamp: float) -> None:
        """Count a frame stamped earlier than the one before it on its channel (a logger
        that drains two buses in turn interleaves them; that is no disorder)."""
        last = self._last_by_channel.get(channel)
        if last is not None and timestamp < last:
            self.timestamps_backwards += 1
        self._last_by_channel[channel] = timestamp

    def _note(self, kind: str, agent: int, values: dict[str, Any], timestamp: float) -> None:
        """SYNC frames set the step; SENSOR frames give the accuracy figures."""
        if kind == _SYNC:
            counter = int(values["COUNTER"])
            if self._sync_step is None:
                self._sync_step = counter
            else:
                delta = (counter - self._sync_step) % 65536
                if delta >= 32768:
                    # A SYNC of a past step (a log spliced by hand, a frame replayed): as the
                    # nodes do (within half the counter's cycle ahead, else past), it does
                    # not move the step, or every later frame would be 65,000 steps on.
                    return
                self._sync_step += delta
            self._sync_times.append(timestamp)
            self._sync_steps.append(self._sync_step)
            if self._sync_step > self._n_steps:
                self.closed = True
        elif kind == _SENSOR and self._sync_step is not None:
            s = self.scenario
            step = self._sync_step
            cnt = values.get("CNT")
            if cnt is not None and int(cnt) != step % _COUNTER_MOD:
                # A SENSOR frame delivered ahead of its SYNC, or behind the next one on
                # a saturated bus: file it by its counter, at the nearest step it names.
                delta = (int(cnt) - step) % _COUNTER_MOD
                step += delta - _COUNTER_MOD if delta >= _COUNTER_MOD // 2 else delta
            self._sensor.setdefault(step, {})[agent] = (
                int(values["POS"]) * s.sensor_position_resolution,
                int(values["VEL"]) * s.sensor_velocity_resolution,
            )

    def flush(self) -> None:
        """Fold the per-(class, channel) sums of :meth:`add_standard` into the totals."""
        for (cls, channel), sums in self._acc.items():
            n, bits, nbytes, info = sums.frames, sums.bits, sums.nbytes, sums.info
            self.frames += n
            self.wire_bits += bits
            self.payload_bits += 8 * nbytes
            self.information_bits += info
            self._count(cls, "" if channel is None else str(channel), n, bits)
        self._acc.clear()
        if self._times:
            self._first_ts = self._times[0]
            self._last_ts = self._times[-1]

    # -- figures --------------------------------------------------------------
    def clock_used(self) -> Clock:
        """The clock the figures use: as set, else inferred from the SYNC frames.

        A run paced by its SYNC master (virtual time, the timed bus, ``--realtime``) has
        its SYNC frames one control period apart, and its frames' timestamps are the run's
        time. A run that is not paced, on a bus that stamps frames with the wall clock
        (SocketCAN), has not: its timestamps say how fast the host was, not when the
        frames were due. Such frames are timed by the step they belong to instead.

        The test is the schedule, not the spacing: a paced SYNC master sends step n at
        t0 + n h or a little late, so the offsets t - n h stay within a period of each
        other over the whole log. An unpaced host that happens to take about h a step
        (a slow guest) still drifts, step by step, far beyond that.
        """
        if self.clock is not None:
            return self.clock
        if len(self._sync_times) < 3:
            return Clock.TIMESTAMPS
        h = self.scenario.control_period_s
        offsets = (np.asarray(self._sync_times, dtype=float)
                   - np.asarray(self._sync_steps, dtype=float) * h)
        low, high = np.percentile(offsets, [5.0, 95.0])
        return Clock.TIMESTAMPS if high - low <= PACED_SPREAD_PERIODS * h else Clock.STEPS

    def frame_times(self) -> np.ndarray:
        """Every frame's time on the figures' clock (:meth:`clock_used`), seconds."""
        self.flush()
        if self.clock_used() is Clock.TIMESTAMPS:
            return np.asarray(self._times, dtype=float)
        steps = np.asarray(self._steps, dtype=np.int64)
        if steps.size and steps[0] < 0:  # frames before the first SYNC: the step before it
            known = steps[steps >= 0]
            steps = np.where(steps < 0, (known[0] - 1) if known.size else 0, steps)
        # As a sender on the virtual bus stamps its frames: the start of its step.
        return steps * self.scenario.control_period_s

    def duration_s(self) -> float:
        """The run's length in simulated time: the control periods its frames fill.

        Steps 0..n each send their frames at the start of a period, so the traffic
        of a run of n steps fills n + 1 periods (a 30 s run at 100 Hz: 3001 periods,
        30.01 s); dividing by n periods would overstate every rate by 1/n.
        """
        self.flush()
        if self._sensor:
            h = self.scenario.control_period_s
            steps = sorted(self._sensor)
            periods = (steps[-1] - steps[0] + 1) * h
            # Unless the SENSOR frames came late or stopped while the run went on (a node
            # flooding the bus delays them all): then the run lasted from its start to its
            # last frame. Frames the DBC does not know (another device; a capture started
            # early or stopped late) do not make a run longer.
            known = self._known_span()
            return known if known > periods + h else periods
        if self._first_ts is None or self._last_ts is None:
            return 0.0
        times = self.frame_times()
        return float(times[-1] - times[0])

    def _known_span(self) -> float:
        """From the run's start (or the start of the first frame the DBC knows) to the end
        of the last frame it knows."""
        classes = self._classes
        first = next((i for i, c in enumerate(classes) if c != _OTHER), None)
        if first is None:
            return 0.0
        last = len(classes) - 1 - next(i for i, c in enumerate(reversed(classes)) if c != _OTHER)
        times = self.frame_times()
        start = float(times[first]) - self._frame_seconds(first)  # frames are stamped at ends
        if self.run_start_s is not None:
            start = min(start, self.run_start_s)
        return float(times[last]) - start

    def _frame_seconds(self, index: int) -> float:
        """Time on the wire of frame number ``index``: its nominal bits at the bitrate and
        its data-phase bits (CAN FD with BRS) at the data bitrate."""
        data = self._data_bits_at.get(index, 0)
        s = self.scenario
        if not data:
            return self._bits[index] / s.bitrate
        return (self._bits[index] - data) / s.bitrate + data / s.data_bitrate

    def bus_time_s(self, bits: int, data_bits: int, bitrate: int | None = None) -> float:
        """Seconds on the wire of ``bits``, ``data_bits`` of them at the data bitrate."""
        s = self.scenario
        bitrate = bitrate or s.bitrate
        if not data_bits:
            return bits / bitrate
        return (bits - data_bits) / bitrate + data_bits / s.data_bitrate

    def sensor_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t, x1, x2) over steps at which every hanging point reported."""
        n_agents = self.scenario.graph.n_agents
        agents = range(n_agents)
        steps = [n for n in sorted(self._sensor) if len(self._sensor[n]) == n_agents]
        # One flat row of (x1, x2) pairs per step, agent by agent, then split.
        flat = np.array([[v for i in agents for v in self._sensor[n][i]] for n in steps],
                        dtype=float).reshape(len(steps), n_agents, 2)
        t = np.array(steps, dtype=float) * self.scenario.control_period_s
        return t, flat[:, :, 0], flat[:, :, 1]

    def windowed(self, window_s: float = PEAK_WINDOW_S) -> dict[str, list[int]]:
        """Wire bits per ``window_s`` window and traffic class, from the first frame on."""
        self.flush()
        key = (len(self._times), window_s)
        if self._windowed is None or self._windowed[0] != key:
            self._windowed = (key, self._bin_windows(window_s))
        return {kind: list(series) for kind, series in self._windowed[1].items()}

    def windowed_by_channel(self, window_s: float = PEAK_WINDOW_S) -> dict[str, list[int]]:
        """Wire bits per ``window_s`` window and bus (channel), on the windows of
        :meth:`windowed`."""
        times = self.frame_times()
        start = float(times[0]) if times.size else 0.0
        bits = np.asarray(self._bits, dtype=np.int64)
        names = np.asarray(self._channels, dtype=object)
        out = {name: windowed_bits(times[names == name], bits[names == name], window_s, start)
               for name in sorted(set(self._channels))}
        n_windows = max((len(series) for series in out.values()), default=0)
        for series in out.values():
            series.extend([0] * (n_windows - len(series)))
        return out

    def _bin_windows(self, window_s: float) -> dict[str, list[int]]:
        times = self.frame_times()
        start = float(times[0]) if times.size else 0.0
        out: dict[str, list[int]] = {}
        bits = np.asarray(self._bits, dtype=np.int64)
        # Classes as small integers: comparing a 36k-element array of strings per
        # class cost more than the binning itself.
        codes: dict[str, int] = {}
        index = np.fromiter((codes.setdefault(c, len(codes)) for c in self._classes),
                            dtype=np.int64, count=len(self._classes))
        n_windows = 0
        for kind in sorted(codes):
            mask = index == codes[kind]
            series = windowed_bits(times[mask], bits[mask], window_s, start)
            n_windows = max(n_windows, len(series))
            out[kind] = series
        for series in out.values():
            series.extend([0] * (n_windows - len(series)))
        return out

    def _peak_load(self, bitrate: int, channel: str | None = None) -> float:
        """The largest load (time on the wire) over the 100 ms windows of :meth:`windowed`,
        of every frame or of ``channel``'s.

        Only windows that hold a frame are binned (:func:`window_totals`): a log with a long
        gap between frames costs memory per frame, not per window.
        """
        every = self.frame_times()
        if not every.size:
            return 0.0
        start = float(every[0])
        times, bits = every, np.asarray(self._bits, dtype=np.int64)
        on: np.ndarray | None = None
        if channel is not None:
            on = np.fromiter((c == channel for c in self._channels), dtype=bool,
                             count=len(self._channels))
            times, bits = times[on], bits[on]
        windows, totals = window_totals(times, bits, PEAK_WINDOW_S, start)
        if not windows.size:
            return 0.0
        if not self._data_bits_at:  # classic CAN (or FD without BRS): bits at the bitrate
            if channel is None:
                return float(np.max(totals)) / (bitrate * PEAK_WINDOW_S)
            return float(np.max(totals / bitrate)) / PEAK_WINDOW_S
        # CAN FD: the data phases at the data bitrate. Every window with a data phase holds
        # a frame, so its bits land on one of ``windows``.
        index = np.fromiter(self._data_bits_at, dtype=np.int64, count=len(self._data_bits_at))
        data = np.fromiter(self._data_bits_at.values(), dtype=np.int64, count=len(index))
        at = every[index]
        if on is not None:
            keep = on[index]
            at, data = at[keep], data[keep]
        fast_windows, fast_totals = window_totals(at, data, PEAK_WINDOW_S, start)
        fast = np.zeros(windows.size, dtype=np.int64)
        fast[np.searchsorted(windows, fast_windows)] = fast_totals
        busy = (totals - fast) / bitrate + fast / self.scenario.data_bitrate
        return float(np.max(busy)) / PEAK_WINDOW_S

    def summary(self, bitrate: int | None = None) -> dict[str, Any]:
        self.flush()
        s = self.scenario
        bitrate = bitrate or s.bitrate
        duration = self.duration_s()
        per_s = (lambda x: x / duration) if duration > 0 else (lambda x: math.nan)
        data_bits = self.wire_bits_data

        def phases(bits: int, data: int) -> dict[str, Any]:
            return {"wire_bits_nominal": bits - data, "wire_bits_data": data,
                    "bus_time_s": self.bus_time_s(bits, data, bitrate)}

        def load(bits: int, data: int) -> float:
            """Time on the wire per second; classic CAN (or FD without BRS): bits/bitrate."""
            return per_s(bits) / bitrate if not data else per_s(self.bus_time_s(bits, data,
                                                                                 bitrate))

        bus_load = load(self.wire_bits, data_bits)
        backbone = sum(self.by_class[k]["wire_bits"] for k in BACKBONE_CLASSES)
        by_channel = {
            k: {"frames": v["frames"], "wire_bits": v["wire_bits"],
                **phases(v["wire_bits"], v["wire_bits_data"]),
                "bits_per_second": per_s(v["wire_bits"]),
                "bus_load": load(v["wire_bits"], v["wire_bits_data"])}
            for k, v in sorted(self.by_channel.items())
        }
        if len(by_channel) > 1:
            # Frames on several buses (can.plant_io = "separate", a log of two channels):
            # each bus has its own bitrate's worth of time. The load is the busiest bus's,
            # not the sum, which could pass 100% with room on both.
            bus_load = max(v["bus_load"] for v in by_channel.values())
            peak = max(self._peak_load(bitrate, k) for k in by_channel)
        else:
            peak = self._peak_load(bitrate)

        out: dict[str, Any] = {
            "frames": self.frames,
            "wire_bits": self.wire_bits,
            **phases(self.wire_bits, data_bits),
            "fd": bool(self.fd_frames or s.fd),
            "fd_frames": self.fd_frames,
            "data_bitrate": s.data_bitrate if (self.fd_frames or s.fd) else None,
            "wire_duration_s": duration,
            "bits_per_second": per_s(self.wire_bits),
            "payload_bits_per_second": per_s(self.payload_bits),
            "information_bits_per_second": per_s(self.information_bits),
            "backbone_bits_per_second": per_s(backbone),
            "plant_io_bits_per_second": per_s(self.wire_bits - backbone),
            "bitrate": bitrate,
            "bus_load": bus_load,
            "peak_bus_load": peak,
            "clock": self.clock_used().value,
            "unknown_frames": self.unknown_frames,
            "malformed_frames": self.malformed_frames,
            "by_class": {
                k: {"frames": v["frames"], "wire_bits": v["wire_bits"],
                    **phases(v["wire_bits"], v["wire_bits_data"]),
                    "bits_per_second": per_s(v["wire_bits"])}
                for k, v in sorted(self.by_class.items())
            },
            "by_channel": by_channel,
        }
        t, x1, x2 = self.sensor_arrays()
        if len(t):
            out.update(consensus_metrics(t, x1, x2, tolerance=s.settling_tolerance))
        return out
