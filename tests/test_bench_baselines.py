"""The benchmark's baselines carry the frames they claim to (tools/bench.py; no timing here)."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import can
import pytest

from canconsensus.scenario.model import load_scenario
from canconsensus.sim.lockstep import run_cosim

if TYPE_CHECKING:
    from conftest import LoadScript

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def bench(load_script: LoadScript) -> ModuleType:
    return load_script(ROOT / "tools" / "bench.py")


@pytest.fixture(scope="module")
def short():
    return load_scenario("paper").with_overrides(duration_s=0.2)


def test_schedule_is_the_runs_frames(bench, short) -> None:
    schedule = bench.record_schedule(short)
    _, nodes = run_cosim(short)
    assert len(schedule) == nodes["logger"]["traffic"]["frames"]
    n_buses = short.graph.n_agents + 2
    assert {src for src, _ in schedule} == set(range(n_buses - 1))  # every node but the logger
    assert [m.timestamp for _, m in schedule] == sorted(m.timestamp for _, m in schedule)


@pytest.mark.parametrize("carry", ["raw_virtual", "raw_virtual_exact", "raw_virtual_sent"])
def test_raw_virtual_baselines_carry_every_frame(bench, short, carry) -> None:
    schedule = bench.record_schedule(short)
    n_buses = short.graph.n_agents + 2
    channel = {"raw_virtual": "bench-raw", "raw_virtual_exact": "bench-raw-exact",
               "raw_virtual_sent": "bench-raw"}[carry]
    spy = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        if carry == "raw_virtual_sent":  # the frames as the co-simulation sends them
            bench.raw_virtual(bench.as_sent(schedule), n_buses)
        else:
            getattr(bench, carry)(schedule, n_buses)
        seen = []
        while (msg := spy.recv(0)) is not None:
            seen.append((msg.arbitration_id, bytes(msg.data)))
    finally:
        spy.shutdown()
    assert seen == [(m.arbitration_id, bytes(m.data)) for _, m in schedule]


def test_codec_floor_rebuilds_every_frame_byte_for_byte(bench, short) -> None:
    schedule = bench.record_schedule(short)
    assert {bench.message_class(m.arbitration_id) for _, m in schedule} >= {
        "SYNC", "SENSOR", "STATE", "CMD"}
    bench.codec_floor(schedule, short)  # raises on a frame that does not decode or encode back


def test_codec_floor_notices_a_frame_it_cannot_rebuild(bench, short) -> None:
    schedule = bench.record_schedule(short)
    src, msg = next((s, m) for s, m in schedule if bench.message_class(m.arbitration_id) == "STATE")
    data = bytearray(msg.data)
    data[-1] ^= 0x01  # one payload bit: the E2E CRC no longer matches
    bad = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=False, data=data,
                      timestamp=msg.timestamp)
    with pytest.raises(RuntimeError, match=r"codec_floor: frame 0x1[0-9A-F]{2} does not decode"):
        bench.codec_floor([(src, bad)], short)


def test_bare_pacing_floor_is_the_plants_wait_alone(bench, monkeypatch) -> None:
    monkeypatch.setattr(bench, "REALTIME_DURATION_S", 0.1)  # ten periods of h = 10 ms
    jitter = bench._bare_pacing_jitter()
    assert set(jitter) == {"p50", "p99", "max"}
    assert 0.0 <= jitter["p50"] <= jitter["p99"] <= jitter["max"]


@pytest.mark.skipif(not Path("/proc/stat").exists(), reason="/proc/stat is Linux's")
def test_cpu_ticks_read_the_machines_steal(bench) -> None:
    before = bench._cpu_ticks()
    after = bench._cpu_ticks()
    assert before is not None
    assert after is not None
    (stolen_0, all_0), (stolen_1, all_1) = before, after
    assert 0 <= stolen_0 <= all_0
    assert stolen_0 <= stolen_1
    assert all_0 <= all_1


def test_the_mcap_baselines_write_and_read_the_same_frames(bench, short, tmp_path) -> None:
    """The MCAP read baseline (mcap's own record readers) gives every frame ours gives, and
    the write sides write every frame they are given."""
    from canconsensus.network.dbc import build_database

    log = tmp_path / "run.log"
    run_cosim(short, log_paths=[log])
    frames = list(can.LogReader(str(log)))
    bench.write_log(tmp_path / "w.mcap", frames, database=build_database(short))
    bench.write_log(tmp_path / "w.log", frames)
    assert len(list(can.LogReader(str(tmp_path / "w.log")))) == len(frames)
    ours = bench.read_mcap(tmp_path / "w.mcap")
    theirs = bench.read_mcap(tmp_path / "w.mcap", mcaps_own=True)
    assert [(m.timestamp, m.arbitration_id, bytes(m.data)) for m in ours] == [
        (m.timestamp, m.arbitration_id, bytes(m.data)) for m in theirs]
    assert len(ours) == len(frames) > 0

