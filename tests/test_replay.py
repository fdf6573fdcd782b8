"""Replay of traffic logs: same figures as the live run, damage never fatal, play-back.

Golden data in tests/data/replay/:

* ``mixed.log``: one candump line of every shape python-can's reader knows
  (fast-path lines and the ones left to python-can), for parser equality.
* ``paper_0.5s.mcap`` / ``.log``: a 0.5 s run of the paper scenario, with
  ``paper_0.5s.live.json``, the live logger node's figures of that run, and
  ``paper_0.5s.toml``, the scenario it ran (the MCAP file carries it too).
  Regenerate all three together with ``run_cosim(load_scenario("paper")
  .with_overrides(duration_s=0.5), log_paths=[...])`` and
  ``node_results["logger"]["traffic"]`` if the wire format changes.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import math
import random
import signal
import struct
import subprocess
import sys
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from canconsensus.cli import main, replay_cmd
from canconsensus.errors import CanConsensusError, DbcError, LogFormatError, ParameterError
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database, dbc_text
from canconsensus.network.traffic import Clock, TrafficMeter
from canconsensus.network.wire import data_frame_bits, frame_bits
from canconsensus.plugins.mcap_log import McapWriter
from canconsensus.scenario.model import load_scenario
from canconsensus.sim.lockstep import run_cosim
from canconsensus.studies.replay import (
    MAX_PLOT_WINDOWS,
    play,
    plot_window_s,
    read_log,
    replay,
)

DATA = Path(__file__).parent / "data" / "replay"
FORMATS = ("mcap", "log", "asc", "blf")

#: Figures that do not depend on timestamps: equal to the last bit in every format.
EXACT_KEYS = (
    "frames", "wire_bits", "bits_per_second", "payload_bits_per_second",
    "information_bits_per_second", "backbone_bits_per_second", "plant_io_bits_per_second",
    "bitrate", "bus_load", "unknown_frames", "malformed_frames", "by_class", "fd",
    "wire_bits_nominal", "wire_bits_data", "bus_time_s",
    "final_position_error", "final_velocity_error", "rms_position_error",
    "max_position_error", "settling_time_s",
)


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------


@contextlib.contextmanager
def deadline(seconds: float) -> Iterator[None]:
    """Fail (instead of hanging) if the block runs longer than ``seconds``."""

    def _expired(signum: int, frame: Any) -> None:
        raise TimeoutError(f"took longer than {seconds} s: a reader loops")

    previous = signal.signal(signal.SIGALRM, _expired)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def same(a: Any, b: Any) -> bool:
    """Equality that treats NaN as equal to NaN (summaries hold NaN for 'no data')."""
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    return bool(a == b)


def assert_same_figures(got: dict[str, Any], live: dict[str, Any], *, peak_exact: bool) -> None:
    for key in EXACT_KEYS:
        assert key in got, key
        assert same(got[key], live[key]), (key, got[key], live[key])
    # The peak load bins frames into 0.1 s windows by timestamp. The co-simulation stamps
    # frames at k * 0.01 s in floating point (0.30000000000000004, ...); .log and .asc keep
    # microseconds, BLF nanoseconds from a start rounded to the millisecond (0.0999999990
    # for 0.1). The binning takes a timestamp within a microsecond below a window edge to
    # the next window, so every complete log gives the live peak exactly; only a log that
    # lost frames (damage) may move it, by less than 0.01 of a window at 500 kbit/s.
    if peak_exact:
        assert got["peak_bus_load"] == live["peak_bus_load"]
    else:
        assert got["peak_bus_load"] == pytest.approx(live["peak_bus_load"], abs=0.01)


def frames_of(path: Path) -> list[can.Message]:
    return list(read_log(path))


def candump_line(msg: can.Message) -> str:
    return f"({msg.timestamp:f}) backbone {msg.arbitration_id:03X}#{msg.data.hex().upper()} R\n"


def same_message(a: can.Message, b: can.Message) -> bool:
    fields = ("timestamp", "arbitration_id", "is_extended_id", "is_remote_frame",
              "is_error_frame", "is_fd", "bitrate_switch", "error_state_indicator", "dlc",
              "channel", "is_rx")
    return all(getattr(a, f) == getattr(b, f) for f in fields) and bytes(a.data) == bytes(
        b.data
    )


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    """A 2 s co-simulation of the paper scenario, logged in every format."""
    folder = tmp_path_factory.mktemp("run")
    scenario = load_scenario("paper").with_overrides(duration_s=2.0)
    paths = {fmt: folder / f"run.{fmt}" for fmt in FORMATS}
    _, nodes = run_cosim(scenario, log_paths=list(paths.values()))
    return {"scenario": scenario, "paths": paths, "live": nodes["logger"]["traffic"]}


def blf_frames(run: dict[str, Any]) -> list[can.Message]:
    return frames_of(run["paths"]["log"])


def write_blf(path: Path, msgs: list[can.Message], compression_level: int) -> None:
    writer = can.BLFWriter(path, compression_level=compression_level)
    for m in msgs:
        writer.on_message_received(m)
    writer.stop()


BLF_HEADER = 144
BLF_CONTAINER_DATA = BLF_HEADER + 32  # base object header (16) + container header (16)


def rewrite_first_container(path: Path, patch: Any) -> None:
    """Apply ``patch(bytearray)`` to the first container's (decompressed) data, keep the rest."""
    raw = bytearray(path.read_bytes())
    sig, hsize, hver, size, otype = struct.unpack_from("<4sHHLL", raw, BLF_HEADER)
    assert sig == b"LOBJ"
    assert otype == 10
    method, _usize = struct.unpack_from("<H6xL4x", raw, BLF_HEADER + 16)
    body = bytes(raw[BLF_CONTAINER_DATA:BLF_HEADER + size])
    rest = raw[BLF_HEADER + size + size % 4:]
    data = bytearray(zlib.decompress(body) if method == 2 else body)
    patch(data)
    packed = zlib.compress(bytes(data)) if method == 2 else bytes(data)
    new_size = 32 + len(packed)
    out = bytearray(raw[:BLF_HEADER])
    out += struct.pack("<4sHHLL", b"LOBJ", hsize, hver, new_size, otype)
    out += struct.pack("<H6xL4x", method, len(data))
    out += packed + b"\x00" * (new_size % 4) + rest
    struct.pack_into("<Q", out, 16, len(out))  # the header's file size
    path.write_bytes(bytes(out))


def inner_offsets(data: bytes | bytearray) -> list[int]:
    """Offsets of the inner objects of a container written by python-can's BLFWriter."""
    offsets, pos = [], 0
    while pos + 16 <= len(data) and data[pos:pos + 4] == b"LOBJ":
        offsets.append(pos)
        size = struct.unpack_from("<L", data, pos + 8)[0]
        pos += size + size % 4
    return offsets


# --------------------------------------------------------------------------------------
# replay = live run, every format
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_replay_gives_the_live_figures(run: dict[str, Any], fmt: str) -> None:
    path = run["paths"][fmt]
    got = replay(path, scenario=None if fmt == "mcap" else run["scenario"])
    assert got["mode"] == "replay"
    assert got["source"] == str(path)
    assert got["damage"] is None
    assert got["damaged"] is False
    assert_same_figures(got, run["live"], peak_exact=True)
    if fmt in ("mcap", "log"):  # these keep the channel name
        assert got["by_channel"] == run["live"]["by_channel"]


def test_default_scenario_gives_the_same_figures(run: dict[str, Any]) -> None:
    """Rates come from the SENSOR steps in the log, not the scenario's duration (30 s)."""
    got = replay(run["paths"]["log"])
    assert got["scenario"] == "paper"
    assert_same_figures(got, run["live"], peak_exact=True)


def test_mcap_attachments_win(run: dict[str, Any]) -> None:
    got = replay(run["paths"]["mcap"], scenario="single")
    assert got["scenario_source"].endswith("scenario.toml")
    assert got["dbc_source"].endswith("network.dbc")
    assert_same_figures(got, run["live"], peak_exact=True)


def test_dbc_file(run: dict[str, Any], tmp_path: Path) -> None:
    dbc = tmp_path / "paper.dbc"
    dbc.write_text(dbc_text(run["scenario"]))
    got = replay(run["paths"]["log"], dbc=dbc, scenario=run["scenario"])
    assert got["dbc_source"] == str(dbc)
    assert_same_figures(got, run["live"], peak_exact=True)
    wrong = tmp_path / "single.dbc"
    wrong.write_text(dbc_text(load_scenario("single")))
    with pytest.raises(DbcError):
        replay(run["paths"]["log"], dbc=wrong, scenario=run["scenario"])


def test_golden_run() -> None:
    live = json.loads((DATA / "paper_0.5s.live.json").read_text())
    got = replay(DATA / "paper_0.5s.mcap")
    assert_same_figures(got, live, peak_exact=True)
    # A candump log holds no scenario: give the one it was recorded with.
    got = replay(DATA / "paper_0.5s.log", scenario=DATA / "paper_0.5s.toml")
    assert_same_figures(got, live, peak_exact=True)


@pytest.mark.slow
def test_out_dir_summary_and_plots(run: dict[str, Any], tmp_path: Path) -> None:
    out = tmp_path / "out"
    got = replay(run["paths"]["mcap"], out_dir=out)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "replay"
    assert summary["source"] == str(run["paths"]["mcap"])
    assert summary["damage"] is None
    for key in ("frames", "wire_bits", "bits_per_second", "final_position_error"):
        assert summary[key] == got[key] == run["live"][key]
    for name in ("bits_per_second.png", "bus_load.png", "position_errors.png", "speeds.png"):
        assert (out / name).stat().st_size > 1000
    replay(run["paths"]["log"], out_dir=tmp_path / "np", plots=False)
    assert sorted(p.name for p in (tmp_path / "np").iterdir()) == ["summary.json"]


def test_a_rerun_into_the_same_folder_takes_away_the_earlier_plots(tmp_path: Path) -> None:
    """A replay folder describes one log: --no-plots after a replay with plots removes the
    plots it listed under ``files``, and leaves a user's own file alone."""
    out = tmp_path / "out"
    first = replay(DATA / "paper_0.5s.log", out_dir=out)
    assert first["files"] == ["bits_per_second.png", "bus_load.png", "position_errors.png",
                              "speeds.png", "summary.json"]
    assert all((out / name).is_file() for name in first["files"])
    (out / "notes.txt").write_text("mine\n")
    second = replay(DATA / "paper_0.5s.log", out_dir=out, plots=False)
    assert second["files"] == ["summary.json"]
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "summary.json"]
    assert json.loads((out / "summary.json").read_text())["files"] == ["summary.json"]


def test_a_run_folder_is_not_replayed_into(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                           ) -> None:
    """Replaying a run's log into the run's own folder would overwrite its summary.json
    (and take away its plots): one line, and the folder as it was."""
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text('{"mode": "virtual", "files": ["run.log"]}')
    (out / "run.log").write_bytes((DATA / "paper_0.5s.log").read_bytes())
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main.main(["replay", str(out / "run.log"), "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert "holds the output of a run" in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_python_can_reads_our_asc_and_blf(run: dict[str, Any]) -> None:
    reference = frames_of(run["paths"]["mcap"])
    assert len(reference) == run["live"]["frames"]
    for fmt in ("asc", "blf"):
        theirs = list(can.LogReader(run["paths"][fmt]))
        ours = frames_of(run["paths"][fmt])
        assert len(theirs) == len(ours) == len(reference)
        for a, b, r in zip(theirs, ours, reference, strict=True):
            assert same_message(a, b)
            assert (a.arbitration_id, bytes(a.data)) == (r.arbitration_id, bytes(r.data))
            assert a.timestamp == pytest.approx(r.timestamp, abs=2e-6)


def test_csv_and_trc_round_trip(run: dict[str, Any], tmp_path: Path) -> None:
    msgs = frames_of(run["paths"]["log"])[:300]
    for suffix in (".csv", ".trc"):
        path = tmp_path / f"x{suffix}"
        with can.Logger(path) as logger:
            for m in msgs:
                logger.on_message_received(m)
        stream = read_log(path)
        got = list(stream)
        assert stream.damage is None
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (m.arbitration_id, bytes(m.data)) for m in msgs
        ]


# --------------------------------------------------------------------------------------
# the fast paths equal the readers and meters of record
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("path", [DATA / "mixed.log", DATA / "paper_0.5s.log"])
def test_fast_candump_parser_equals_python_can(path: Path) -> None:
    theirs = list(can.CanutilsLogReader(path))
    stream = read_log(path)
    ours = list(stream)
    assert stream.damage is None
    assert len(ours) == len(theirs) > 10
    for a, b in zip(ours, theirs, strict=True):
        assert same_message(a, b), (a, b)


@given(
    arbitration_id=st.integers(0, 0x7FF),
    data=st.one_of(
        st.binary(max_size=8),
        st.sampled_from([0, 0xFF, 0x0F, 0xF0, 0xAA, 0x55]).flatmap(
            lambda b: st.integers(0, 8).map(lambda n: bytes([b] * n))
        ),
    ),
)
def test_data_frame_bits_equals_wire(arbitration_id: int, data: bytes) -> None:
    assert data_frame_bits(arbitration_id, data) == frame_bits(arbitration_id, data)


def test_data_frame_bits_rejects_what_wire_rejects() -> None:
    for args, message in (
        ((0x800, b""), "standard identifier out of range: 0x800"),
        ((0x100, bytes(9)), "a classic CAN data frame carries at most 8 bytes, got 9"),
        ((-1, b""), "standard identifier out of range: -0x1"),
    ):
        with pytest.raises(ValueError, match=message):
            data_frame_bits(*args)


class _GenericMeter(TrafficMeter):
    """The meter with every frame through its generic (slow) path."""

    def add(self, msg: can.Message, channel: str | int | None = None) -> None:
        self.add_generic(msg, channel if channel is not None else msg.channel)


def _meter_pair() -> tuple[TrafficMeter, TrafficMeter]:
    scenario = load_scenario("paper").with_overrides(duration_s=2.0)
    codec = FrameCodec(build_database(scenario), scenario)
    return _GenericMeter(scenario, codec), TrafficMeter(scenario, codec)


def _assert_meters_agree(base: TrafficMeter, fast: TrafficMeter) -> None:
    assert same(fast.summary(), base.summary())
    assert fast.closed == base.closed
    assert fast._sensor == base._sensor
    assert fast.windowed() == base.windowed()


def test_replay_meter_equals_traffic_meter_on_a_run(run: dict[str, Any]) -> None:
    base, fast = _meter_pair()
    mixed = [m for m in frames_of(DATA / "mixed.log") if m.timestamp < 100]
    for m in frames_of(run["paths"]["mcap"]) + mixed:
        base.add(m)
        fast.add(m)
    _assert_meters_agree(base, fast)


def test_a_sensor_frame_behind_the_next_sync_is_filed_at_its_own_step() -> None:
    """On a saturated timed bus a SENSOR frame can arrive after the next step's SYNC. The
    meter files it at the nearest step its counter names (the step before), not 15 ahead,
    which stretched the run's duration and cut every rate of a 125 kbit/s run by 0.5%."""
    for meter in _meter_pair():
        codec, n_agents = meter.codec, meter.scenario.graph.n_agents
        for step in range(3):
            meter.add(codec.sync(step, 0, step * 0.01))
            late = step == 1  # step 1's SENSOR of agent 0 comes after SYNC(2)
            for agent in range(n_agents):
                if not (late and agent == 0):
                    meter.add(codec.sensor(agent, step, 100 * step, 0, step * 0.01))
        meter.add(codec.sensor(0, 1, 100, 0, 0.025))  # behind SYNC(2)
        assert sorted(meter._sensor) == [0, 1, 2]
        assert meter._sensor[1][0] == meter._sensor[1][1]  # same position as its peers
        assert meter.duration_s() == 3 * meter.scenario.control_period_s


def _clock_of_syncs(times: list[float]) -> Clock:
    meter = _meter_pair()[1]
    for step, t in enumerate(times):
        meter.add(meter.codec.sync(step, 0, t))
    return meter.clock_used()


def test_the_clock_of_a_log_is_inferred_from_its_sync_schedule() -> None:
    """A paced log keeps t = t0 + n h, a few ms late at worst; an unpaced one drifts. One CI
    guest took about h a step unpaced (median spacing within 2% of h), which the earlier
    test by median spacing took for paced."""
    h = load_scenario("paper").control_period_s
    rng = random.Random(1)
    n = 300
    assert _clock_of_syncs([1e9 + k * h for k in range(n)]) is Clock.TIMESTAMPS
    late = [1e9 + k * h + rng.uniform(0.0, 0.004) for k in range(n)]
    assert _clock_of_syncs(late) is Clock.TIMESTAMPS
    # unpaced at h a step on average: each step 6 to 14 ms, median within 2% of h
    t, unpaced = 1e9, []
    for _ in range(n):
        unpaced.append(t)
        t += h * rng.uniform(0.6, 1.4)
    spacing = sorted(b - a for a, b in itertools.pairwise(unpaced))
    assert abs(spacing[len(spacing) // 2] - h) <= 0.05 * h
    assert _clock_of_syncs(unpaced) is Clock.STEPS
    assert _clock_of_syncs([1e9 + k * 0.003 for k in range(n)]) is Clock.STEPS  # fast host


def test_windowed_follows_frames_added_after_a_summary(run: dict[str, Any]) -> None:
    """summary() and windowed() share one computation; a later frame must show in both."""
    base, fast = _meter_pair()
    msgs = frames_of(run["paths"]["mcap"])
    half = len(msgs) // 2
    for m in msgs[:half]:
        base.add(m)
        fast.add(m)
    early = fast.windowed()
    fast.summary()
    early["SYNC"].append(-1)  # a caller's change to its copy is not the meter's
    assert fast.windowed() == base.windowed()
    for m in msgs[half:]:
        base.add(m)
        fast.add(m)
    _assert_meters_agree(base, fast)
    assert sum(map(sum, fast.windowed().values())) == fast.summary()["wire_bits"]


_known_ids = [0x080, 0x100, 0x101, 0x103, 0x104, 0x201, 0x203, 0x204, 0x300, 0x303, 0x304]


@st.composite
def frames(draw: st.DrawFn) -> can.Message:
    kind = draw(st.sampled_from(["std", "std", "std", "ext", "remote", "error", "fd", "dlc"]))
    arb = draw(st.one_of(st.sampled_from(_known_ids), st.integers(0, 0xFFF)))
    data = draw(st.binary(max_size=8))
    ts = draw(st.floats(0, 5, allow_nan=False))
    ch = draw(st.sampled_from([None, "backbone", "plant", 0, 1]))
    if kind == "ext":
        return can.Message(timestamp=ts, arbitration_id=arb | 0x10000, is_extended_id=True,
                           data=data, channel=ch)
    if kind == "remote":
        return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=False,
                           is_remote_frame=True, dlc=len(data), channel=ch)
    if kind == "error":
        return can.Message(timestamp=ts, is_error_frame=True, channel=ch)
    if kind == "fd":
        return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=False, is_fd=True,
                           data=draw(st.binary(max_size=64)), channel=ch)
    if kind == "dlc":
        return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=False, data=data,
                           dlc=draw(st.integers(0, 15)), channel=ch)
    return can.Message(timestamp=ts, arbitration_id=arb, is_extended_id=False, data=data,
                       channel=ch)


@pytest.mark.slow
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames(), max_size=80))
def test_replay_meter_equals_traffic_meter_on_any_frames(msgs: list[can.Message]) -> None:
    base, fast = _meter_pair()
    # A SYNC first, so SENSOR frames are filed and the accuracy path runs too.
    sync = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x05\x00\x00")
    for m in [sync, *msgs]:
        base.add(m)
        fast.add(m)
    _assert_meters_agree(base, fast)


# --------------------------------------------------------------------------------------
# foreign frames
# --------------------------------------------------------------------------------------

FOREIGN = [
    can.Message(timestamp=2.05, arbitration_id=0x7FF, is_extended_id=False, data=b"\x01\x02"),
    can.Message(timestamp=9.5, arbitration_id=0x7FF, is_extended_id=False, data=b"\x03"),
    can.Message(timestamp=2.05, arbitration_id=0x1FF, is_extended_id=False, data=b"\x00" * 5),
    # SENSOR_0's ID on one byte: a frame the DBC names but cannot read, malformed
    can.Message(timestamp=2.06, arbitration_id=0x300, is_extended_id=False, data=b"\x00"),
    can.Message(timestamp=2.06, arbitration_id=0x18FF0001, is_extended_id=True, data=b"\x01"),
]


def _check_foreign(got: dict[str, Any], live: dict[str, Any]) -> None:
    assert got["frames"] == live["frames"] + len(FOREIGN)
    assert got["unknown_frames"] == len(FOREIGN) - 1
    assert got["malformed_frames"] == 1
    assert got["by_class"]["OTHER"]["frames"] == len(FOREIGN)
    extra = sum(frame_bits(m.arbitration_id, m.data, m.is_extended_id) for m in FOREIGN)
    assert got["wire_bits"] == live["wire_bits"] + extra
    # Foreign frames add their bits, not their time: the run still lasts its SENSOR steps
    # (frames after the run's end stretched every rate to the capture's length before).
    duration = live["wire_bits"] / live["bits_per_second"]
    assert got["bits_per_second"] == pytest.approx((live["wire_bits"] + extra) / duration)
    for key in ("final_position_error", "final_velocity_error", "rms_position_error"):
        assert got[key] == live[key]


def test_unknown_frames_in_a_candump_log_are_counted(run: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "foreign.log"
    lines = run["paths"]["log"].read_text()
    lines += "".join(
        f"({m.timestamp:f}) backbone {m.arbitration_id:08X}#{m.data.hex()} R\n"
        if m.is_extended_id else candump_line(m)
        for m in FOREIGN
    )
    path.write_text(lines)
    _check_foreign(replay(path, scenario=run["scenario"]), run["live"])


def test_unknown_frames_in_an_mcap_log_are_counted(run: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "foreign.mcap"
    writer = McapWriter(path, attachments={"scenario.toml": run["scenario"].to_toml()})
    for m in [*frames_of(run["paths"]["mcap"]), *FOREIGN]:
        writer.on_message_received(m)
    writer.stop()
    _check_foreign(replay(path), run["live"])


# --------------------------------------------------------------------------------------
# damaged logs: partial results, damage reported, bounded time
# --------------------------------------------------------------------------------------


def test_truncated_candump_log(run: dict[str, Any], tmp_path: Path) -> None:
    raw = run["paths"]["log"].read_bytes()
    cut = len(raw) // 2
    while raw[cut - 1:cut] == b"\n":  # make sure the cut falls inside a line
        cut += 1
    path = tmp_path / "cut.log"
    path.write_bytes(raw[:cut])
    whole_lines = raw[:cut].count(b"\n")
    with deadline(20):
        got = replay(path, scenario=run["scenario"])
    d = got["damage"]
    assert d["stopped"]
    assert d["line"] == whole_lines + 1
    assert got["frames"] == d["frames_before"] == whole_lines
    assert 0 < got["frames"] < run["live"]["frames"]
    assert "final_position_error" in got


def test_garbage_lines_in_a_candump_log_are_skipped(run: dict[str, Any], tmp_path: Path) -> None:
    lines = run["paths"]["log"].read_bytes().splitlines(keepends=True)
    garbage = [b"this is not a frame\n", b"(0.5) backbone 3G0#00 R\n", b"\xff\xfe\x00\x01 R\n",
               b"(0.5) backbone\n"]
    at = [100, 500, 501, 2000]
    for k, (i, g) in enumerate(zip(at, garbage, strict=True)):
        lines.insert(i + k, g)
    path = tmp_path / "garbage.log"
    path.write_bytes(b"".join(lines))
    with deadline(20):
        got = replay(path, scenario=run["scenario"])
    d = got["damage"]
    assert d["bad_lines"] == len(garbage)
    assert d["first_bad_line"] == at[0] + 1
    assert not d["stopped"]
    assert_same_figures(got, run["live"], peak_exact=False)


def test_garbage_lines_in_an_asc_log_are_skipped(run: dict[str, Any], tmp_path: Path) -> None:
    lines = run["paths"]["asc"].read_text().splitlines(keepends=True)
    frame_lines = [i for i, line in enumerate(lines) if " Rx " in line]
    bad = frame_lines[300]
    lines.insert(bad, " 0.990000 1  300             Rx   d 8 00 ZZ 00 00 00 24 F4 00\n")
    lines.insert(frame_lines[900] + 1, "complete nonsense that ASCReader ignores\n")
    path = tmp_path / "garbage.asc"
    path.write_text("".join(lines))
    with deadline(20):
        got = replay(path, scenario=run["scenario"])
    d = got["damage"]
    assert d["bad_lines"] == 1
    assert d["first_bad_line"] == bad + 1
    assert_same_figures(got, run["live"], peak_exact=False)


def test_truncated_asc_log(run: dict[str, Any], tmp_path: Path) -> None:
    raw = run["paths"]["asc"].read_bytes()
    cut = len(raw) * 2 // 3
    while raw[cut - 1:cut] == b"\n":  # make sure the cut falls inside a line
        cut += 1
    path = tmp_path / "cut.asc"
    path.write_bytes(raw[:cut])
    with deadline(20):
        got = replay(path, scenario=run["scenario"])
    assert got["damage"]["stopped"]
    assert 0 < got["frames"] < run["live"]["frames"]


def test_truncated_mcap(run: dict[str, Any], tmp_path: Path) -> None:
    raw = run["paths"]["mcap"].read_bytes()
    path = tmp_path / "cut.mcap"
    path.write_bytes(raw[: len(raw) * 2 // 3])
    with deadline(30):
        got = replay(path)
    d = got["damage"]
    assert d["stopped"]
    assert d["offset"] is not None
    assert d["offset"] <= len(raw) * 2 // 3
    assert 0 < got["frames"] < run["live"]["frames"]
    assert got["scenario_source"].endswith("scenario.toml")  # attachments come first


@pytest.mark.parametrize("compression_level", [0, -1])
def test_truncated_blf(run: dict[str, Any], tmp_path: Path, compression_level: int) -> None:
    src = tmp_path / "whole.blf"
    write_blf(src, blf_frames(run), compression_level)
    raw = src.read_bytes()
    path = tmp_path / "cut.blf"
    path.write_bytes(raw[: len(raw) // 2])
    with deadline(20):
        got = replay(path, scenario=run["scenario"])
    d = got["damage"]
    assert d["stopped"]
    assert d["offset"] == BLF_HEADER
    assert 0 < got["frames"] < run["live"]["frames"]


@pytest.mark.parametrize("compression_level", [0, -1])
def test_zero_size_blf_object(run: dict[str, Any], tmp_path: Path, compression_level: int) -> None:
    """python-can's BLFReader loops for ever on an inner object of size 0; we stop there."""
    path = tmp_path / "zero.blf"
    write_blf(path, blf_frames(run), compression_level)
    bad = 100

    def zero_size(data: bytearray) -> None:
        struct.pack_into("<L", data, inner_offsets(data)[bad] + 8, 0)

    rewrite_first_container(path, zero_size)
    with deadline(20):
        stream = read_log(path)
        got = list(stream)
    assert len(got) == bad
    assert stream.damage is not None
    assert stream.damage.stopped
    assert stream.damage.offset == BLF_HEADER
    assert "claims 0 bytes" in stream.damage.reason
    with deadline(20):
        summary = replay(path, scenario=run["scenario"])
    assert summary["frames"] == bad
    assert summary["damaged"]
    # python-can itself would never finish: it yields the same frame again and again.
    with can.BLFReader(path) as reader:
        looping = list(itertools.islice(reader, 3 * len(blf_frames(run))))
    if len(looping) <= len(blf_frames(run)):  # pragma: no cover - fixed upstream
        pytest.skip("python-can's BLFReader no longer loops on a zero-size object")


def test_bad_blf_container(run: dict[str, Any], tmp_path: Path) -> None:
    path = tmp_path / "bad.blf"
    msgs = blf_frames(run)
    writer = can.BLFWriter(path, max_container_size=16 * 1024)
    for m in msgs:
        writer.on_message_received(m)
    writer.stop()
    raw = bytearray(path.read_bytes())
    # Second container: find it after the first and zero its size.
    size1 = struct.unpack_from("<L", raw, BLF_HEADER + 8)[0]
    second = BLF_HEADER + size1 + size1 % 4
    assert raw[second:second + 4] == b"LOBJ"
    struct.pack_into("<L", raw, second + 8, 0)
    path.write_bytes(bytes(raw))
    with deadline(20):
        stream = read_log(path)
        got = list(stream)
    assert stream.damage is not None
    assert stream.damage.offset == second
    assert 0 < len(got) < len(msgs)
    # A corrupt zlib stream in the first container: nothing readable, one clear error.
    raw[BLF_CONTAINER_DATA: BLF_CONTAINER_DATA + 20] = b"\xff" * 20
    path.write_bytes(bytes(raw))
    with deadline(20), pytest.raises(LogFormatError, match="no CAN frames"):
        replay(path, scenario=run["scenario"])


def test_not_a_log_at_all(tmp_path: Path) -> None:
    for name, content in (("x.blf", b"hello"), ("x.log", b"\x00\x01garbage\n" * 10),
                          ("x.mcap", b"not an mcap file"), ("x.asc", b"")):
        path = tmp_path / name
        path.write_bytes(content)
        with deadline(20), pytest.raises(LogFormatError):
            replay(path)


def test_stray_timestamp_is_one_clear_error(tmp_path: Path) -> None:
    """An epoch timestamp among times from the log's start: a span of 54 years."""
    path = tmp_path / "stray.log"
    path.write_text("(0.000100) can0 123#00 R\n(1700000000.0) can0 123#00 R\n")
    with pytest.raises(LogFormatError, match="span"):
        replay(path)


@pytest.mark.slow
def test_a_long_gap_costs_memory_per_frame_not_per_window(tmp_path: Path) -> None:
    """Two frames eleven days apart took 2.4 GB and 75 s: every 0.1 s window of the span,
    empty or not, held a Python int per class. The peak needs only the windows with frames,
    and the figures bin coarser windows (at most MAX_PLOT_WINDOWS)."""
    path = tmp_path / "gap.log"
    path.write_text("(0.000000) can0 080#000000\n(1000000.000000) can0 080#010000\n")
    got = replay(path, out_dir=tmp_path / "out")
    bits = data_frame_bits(0x080, bytes(3))
    assert got["frames"] == 2
    assert got["log_span_s"] == 1e6
    assert got["peak_bus_load"] == bits / (got["bitrate"] * 0.1)
    assert {Path(p).name for p in got["plots"]} == {"bits_per_second.png", "bus_load.png"}
    assert plot_window_s(1e6) == 100.0  # 10,000 windows of 100 s


def test_the_figures_window_grows_in_steps_of_one_two_five() -> None:
    assert plot_window_s(0.0) == plot_window_s(18.0) == plot_window_s(1000.0) == 0.1
    assert plot_window_s(1000.1) == 0.2
    assert plot_window_s(3000.0) == 0.5
    assert plot_window_s(6000.0) == 1.0
    assert plot_window_s(1e7) == 1000.0
    for span in (1.0, 1234.5, 98765.0, 3e7):
        assert span / plot_window_s(span) <= MAX_PLOT_WINDOWS


def test_a_timestamp_that_is_not_a_number_is_named(tmp_path: Path) -> None:
    """"timestamps run from nan s to nan s" before, which named neither the frame nor NaN."""
    path = tmp_path / "nan.log"
    path.write_text("(0.000100) can0 123#00 R\n(nan) can0 123#00 R\n(inf) can0 123#00 R\n")
    with pytest.raises(LogFormatError, match=r"frame 2 has timestamp nan \(2 frame"):
        replay(path)


@pytest.mark.slow
def test_timestamps_going_backwards_are_counted_and_said(run: dict[str, Any],
                                                        tmp_path: Path) -> None:
    """The run's log in reverse order gave "2 bit/s ... final error 2 m" and no word why."""
    path = tmp_path / "backwards.log"
    lines = run["paths"]["log"].read_text().splitlines()
    path.write_text("\n".join(reversed(lines)) + "\n")
    got = replay(path, scenario=run["scenario"])
    steps = run["scenario"].n_steps
    assert got["timestamps_backwards"] >= steps  # every step's frames before the last one's
    assert replay(run["paths"]["log"], scenario=run["scenario"])["timestamps_backwards"] == 0
    assert "WARNING: " in replay_cmd.headline(got)


def test_unknown_suffix_and_missing_file(tmp_path: Path) -> None:
    (tmp_path / "x.pcap").write_bytes(b"")
    with pytest.raises(LogFormatError, match="unknown log format"):
        read_log(tmp_path / "x.pcap")
    with pytest.raises(LogFormatError, match="no such log file"):
        replay(tmp_path / "missing.log")


# --------------------------------------------------------------------------------------
# play
# --------------------------------------------------------------------------------------


def _drain(bus: can.BusABC) -> list[can.Message]:
    got = []
    while (m := bus.recv(0)) is not None:
        got.append(m)
    return got


def test_play_onto_a_virtual_bus(run: dict[str, Any]) -> None:
    channel = "test-replay-play"
    with can.Bus(interface="virtual", channel=channel) as rx, \
            can.Bus(interface="virtual", channel=channel) as tx:
        result = play(run["paths"]["log"], tx, speed=8.0)
        got = _drain(rx)
    sent = frames_of(run["paths"]["log"])
    assert result["frames"] == len(got) == len(sent) == run["live"]["frames"]
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in sent
    ]
    t = result["timing_error_s"]
    assert 0 <= t["p50"] <= t["p99"] <= t["max"] < 0.5
    assert result["wall_s"] == pytest.approx(2.0 / 8.0, abs=0.3)
    with pytest.raises(ParameterError):
        play(run["paths"]["log"], tx, speed=0)


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    replay_cmd.add_subparser(parser.add_subparsers(dest="command"))
    return parser.parse_args(argv)


def test_cli_play_in_process(run: dict[str, Any], tmp_path: Path) -> None:
    channel = "test-replay-cli-play"
    out = tmp_path / "out"
    args = _parse(["replay", str(run["paths"]["mcap"]), "--play", "--speed", "10",
                   "-c", channel, "--out", str(out), "--no-plots"])
    assert args.interface == "virtual"
    buf = io.StringIO()
    with can.Bus(interface="virtual", channel=channel) as rx, contextlib.redirect_stdout(buf):
        assert args.func(args) == 0
        got = _drain(rx)
    assert len(got) == run["live"]["frames"]
    lines = buf.getvalue().splitlines()
    assert "bit/s" in lines[0]
    assert "bus load" in lines[0]
    assert "final error" in lines[0]
    # how long it will take, before it starts (at --speed 1e-9 that is years)
    assert lines[1] == (f"playing {len(got)} frames, 2.01 s of traffic at speed 10: "
                        "0.201 s (Ctrl-C stops)")
    assert lines[2].startswith(f"played {len(got)} frames")
    summary = json.loads((out / "summary.json").read_text())
    assert summary["play"]["frames"] == len(got)


# --------------------------------------------------------------------------------------
# the command line, as a user runs it
# --------------------------------------------------------------------------------------

#: Runs main() with the replay subcommand registered even if cli/main.py does not list it.
DRIVER = (
    "import sys\n"
    "from canconsensus.cli import main, replay_cmd\n"
    "if replay_cmd not in main.SUBCOMMANDS:\n"
    "    main.SUBCOMMANDS = (*main.SUBCOMMANDS, replay_cmd)\n"
    "sys.exit(main.main(sys.argv[1:]))\n"
)


def _registered() -> bool:
    return any(getattr(m, "__name__", "").endswith("replay_cmd") for m in main.SUBCOMMANDS)


def _cli(args: list[str], *, via_module: bool) -> subprocess.CompletedProcess[str]:
    head = ["-m", "canconsensus"] if via_module else ["-c", DRIVER]
    return subprocess.run([sys.executable, *head, *args], capture_output=True, text=True,
                          timeout=120, check=False)


@pytest.mark.slow
@pytest.mark.parametrize("via_module", [True, False], ids=["python-m", "main"])
def test_cli(run: dict[str, Any], tmp_path: Path, via_module: bool) -> None:
    if via_module and not _registered():
        pytest.skip("cli/main.py does not register replay_cmd yet")
    short = tmp_path / "short.blf"
    short.write_bytes(run["paths"]["blf"].read_bytes()[:100])
    (tmp_path / "x.pcap").write_bytes(b"")
    for bad in (tmp_path / "x.pcap", tmp_path / "missing.log", short):
        proc = _cli(["replay", str(bad)], via_module=via_module)
        assert proc.returncode != 0
        assert "Traceback" not in proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
        assert str(bad) in proc.stderr
    proc = _cli(["replay", str(run["paths"]["log"]), "--no-plots"], via_module=via_module)
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip()
    assert "\n" not in line
    assert f"{run['live']['frames']} frames" in line
    assert "bit/s" in line
    assert "bus load" in line


@pytest.mark.slow
def test_cli_reports_damage(run: dict[str, Any], tmp_path: Path) -> None:
    raw = run["paths"]["log"].read_bytes()
    path = tmp_path / "cut.log"
    path.write_bytes(raw[: len(raw) // 3] + b"(1.0) backbone 30")
    proc = _cli(["replay", str(path), "--no-plots"], via_module=False)
    assert proc.returncode == 0, proc.stderr
    assert "DAMAGED" in proc.stdout
    assert "stopped at line" in proc.stdout


def test_errors_are_canconsensus_errors() -> None:
    assert issubclass(LogFormatError, CanConsensusError)


def test_a_log_without_a_scenario_says_which_it_was_measured_as(run: dict[str, Any]) -> None:
    """Only MCAP carries the run's scenario: any other log is measured as --scenario's, and
    the default (paper) is said aloud, since its bitrates and SecOC shape the figures."""
    assumed = replay(run["paths"]["log"], plots=False)
    assert assumed["scenario_assumed"] is True
    assert "measured as scenario 'paper' (the log names none" in replay_cmd.headline(assumed)
    for asked in (replay(run["paths"]["log"], scenario="paper", plots=False),  # given
                  replay(run["paths"]["mcap"], plots=False)):  # the run's own, attached
        assert asked["scenario_assumed"] is False
        assert "measured as scenario" not in replay_cmd.headline(asked)


def test_a_sync_of_a_past_step_does_not_move_the_step(run: dict[str, Any], tmp_path: Path) -> None:
    """A SYNC frame of an earlier step spliced into a log (or replayed on the bus) is a past
    step, as the nodes take it: it used to move the step 65,533 on, and every rate with it."""
    from canconsensus.network.ids import SYNC_ID

    msgs = frames_of(run["paths"]["log"])
    syncs = [i for i, m in enumerate(msgs) if m.arbitration_id == SYNC_ID]
    stale = msgs[syncs[3]]  # step 3's SYNC, again just after step 5's
    spliced = [*msgs[:syncs[5] + 1], stale, *msgs[syncs[5] + 1:]]
    path = tmp_path / "spliced.log"
    path.write_text("".join(candump_line(m) for m in spliced))
    original, damaged = replay(run["paths"]["log"], plots=False), replay(path, plots=False)
    assert damaged["frames"] == original["frames"] + 1
    assert damaged["wire_duration_s"] == original["wire_duration_s"]
    assert damaged["bus_load"] == pytest.approx(original["bus_load"], rel=1e-3)
    assert damaged["final_position_error"] == original["final_position_error"]


@pytest.mark.slow
def test_replay_windows_by_channel_add_up_to_all(tmp_path: Path) -> None:
    """A two-bus log (plant I/O apart): the meter's windows per channel, which the bus load
    figure draws, add up to its windows by class, window by window."""
    s = load_scenario("paper").with_overrides(duration_s=1.0,
                                              extra={"can": {"plant_io": "separate"}})
    log = tmp_path / "run.mcap"
    run_cosim(s, log_paths=[log])
    summary = replay(log, out_dir=tmp_path / "out")
    assert summary["bus_load"] == max(v["bus_load"] for v in summary["by_channel"].values())
    meter = TrafficMeter(s, FrameCodec(build_database(s), s))
    for msg in read_log(log):
        meter.add(msg)
    by_channel, by_class = meter.windowed_by_channel(), meter.windowed()
    assert set(by_channel) == {"backbone", "plant"}
    assert [sum(c) for c in zip(*by_channel.values(), strict=True)] == [
        sum(c) for c in zip(*by_class.values(), strict=True)]
