"""Faults and protection on the paper scenario: seeded, measured, asserted."""

from __future__ import annotations

from pathlib import Path

import can
import pytest

from canconsensus.errors import CanConsensusError
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.report.summary import summarize
from canconsensus.scenario.model import Scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim
from canconsensus.sim.reference import run_reference


@pytest.fixture(scope="module")
def lossless(paper: Scenario) -> float:
    return float(summarize(run_cosim(paper)[0])["final_position_error"])


def faulty(paper: Scenario, **faults: object) -> Scenario:
    return paper.with_overrides(extra={"seed": 1, "faults": faults})


@pytest.mark.slow
def test_ten_percent_state_loss_still_reaches_consensus(paper: Scenario, lossless: float) -> None:
    result, _ = run_cosim(faulty(paper, loss_state=0.1))
    summary = summarize(result)
    assert summary["frames_dropped"] > 1000
    assert summary["final_position_error"] <= 2 * lossless
    # Lost innovations desynchronise estimates until the next REFRESH (every 0.5 s).
    desync = summary["estimate_desync_s"]
    assert desync["count"] > 0
    assert desync["max"] <= 1.5


@pytest.mark.slow
def test_same_seed_same_faults(paper: Scenario) -> None:
    s = faulty(paper.with_overrides(duration_s=3.0), loss_state=0.2, corrupt=0.1)
    a, b = run_cosim(s)[0], run_cosim(s)[0]
    assert a.trajectory.equal(b.trajectory)
    assert a.counters == b.counters
    other = run_cosim(s.with_overrides(extra={"seed": 2}))[0]
    assert other.counters["frames_dropped"] != a.counters["frames_dropped"]


@pytest.mark.slow
def test_single_bit_corruption_is_always_detected(paper: Scenario, tmp_path: Path) -> None:
    log = tmp_path / "run.log"
    s = faulty(paper.with_overrides(duration_s=10.0), corrupt=0.05, corrupt_bits=1)
    result, _nodes = run_cosim(s, log_paths=[log])
    summary = summarize(result)
    assert summary["frames_corrupted"] > 50
    assert summary["corruptions_detected"] == summary["frames_corrupted"]
    assert summary["corruptions_undetected"] == 0
    # From the log: every CMD frame that fails its CRC was kept from the motor.
    codec = FrameCodec(build_database(s), s)
    decoder = s.make_quantizer()
    applied = result.trajectory.qu
    bad_cmds = 0
    for msg in can.LogReader(str(log)):
        d = codec.decode(msg)
        if d is None or d.kind != "CMD":
            continue
        step = round(msg.timestamp / s.control_period_s)
        value = decoder.decode(max(-decoder.max_index, min(decoder.max_index, int(d.values["Q"]))),
                               result.trajectory.k[step])
        if d.crc_ok:
            assert applied[step, d.agent] == value
        else:
            bad_cmds += 1
            assert applied[step, d.agent] != value or value == applied[step - 1, d.agent]
    assert bad_cmds > 0


def test_unprotected_corruption_goes_undetected(paper: Scenario) -> None:
    s = faulty(paper.with_overrides(duration_s=3.0, extra={"protection": {"e2e": False}}),
               corrupt=0.05)
    summary = summarize(run_cosim(s)[0])
    assert summary["frames_corrupted"] > 0
    assert summary["corruptions_detected"] == 0
    assert summary["corruptions_undetected"] == summary["frames_corrupted"]


@pytest.mark.slow
def test_silent_follower_is_detected_falls_back_and_rejoins(
    paper: Scenario, lossless: float
) -> None:
    s = faulty(paper, silent=[{"node": "follower_2", "start_s": 10.0, "duration_s": 1.0}])
    result, nodes = run_cosim(s)
    summary = summarize(result)
    h = paper.control_period_s
    assert summary["frames_silenced"] == 100
    assert summary["silence_detected_after_s"] <= 1.5 * h
    # Its first frames back jump the alive counter: classified WRONG_SEQUENCE.
    assert summary["e2e_status"].get("WRONG_SEQUENCE", 0) > 0
    # Its neighbours (followers 1 and 3) fell back to holding the nominal speed ...
    assert nodes["follower_1"]["safe_steps"] > 0
    assert nodes["follower_3"]["safe_steps"] > 0
    # ... for the silence plus at most one refresh period, then rejoined.
    refresh = paper.refresh_steps
    for f in ("follower_1", "follower_3"):
        assert nodes[f]["safe_steps"] <= 100 + refresh
    assert summary["final_position_error"] <= 2 * lossless


def test_timed_bus_equals_reference_when_it_fits(paper: Scenario) -> None:
    s = paper.with_overrides(duration_s=5.0)
    result, _ = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    assert result.trajectory.equal(run_reference(s).trajectory)
    assert result.counters["overruns"] == 0
    timing = result.counters["timing"]
    assert timing["bitrate"] == 500_000
    assert set(timing["delay_s"]) == {"SYNC", "STATE", "CMD", "SENSOR"}
    assert timing["delay_s"]["SYNC"]["max"] == 0.0  # highest priority, idle bus at t = n h
    assert timing["delay_s"]["SENSOR"]["mean"] > timing["delay_s"]["CMD"]["mean"]


def test_timed_bus_overruns_when_the_schedule_does_not_fit(paper: Scenario) -> None:
    s = paper.with_overrides(duration_s=2.0, extra={"can": {"bitrate": 50_000}})
    result, _ = run_cosim(s, bus=BusConfig("timed", bitrate=50_000))
    assert result.counters["overruns"] > 0.9 * s.n_steps
    assert result.counters["frames_late"] > 0


@pytest.mark.slow
def test_timed_bus_cli_with_loss(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "canconsensus", "run", "--bus", "timed", "--bitrate", "250000",
         "--loss", "0.1", "--seed", "1", "--duration", "5", "--no-plots", "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "lost" in proc.stdout
    assert "queue delay max" in proc.stdout
    assert "0 overruns" in proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["mode"] == "timed"
    assert summary["frames_dropped"] > 0
    assert summary["bitrate"] == 250_000
    assert summary["overruns"] == 0
    assert "delay_s" in summary["timing"]


def test_injected_faults_are_logged_in_mcap(paper: Scenario, tmp_path: Path) -> None:
    from mcap.reader import make_reader

    log = tmp_path / "run.mcap"
    s = faulty(paper.with_overrides(duration_s=2.0), loss_state=0.1, corrupt=0.05)
    result, _ = run_cosim(s, log_paths=[log])
    with log.open("rb") as fh:
        kinds = [
            __import__("json").loads(m.data)["kind"]
            for _, _, m in make_reader(fh).iter_messages(topics=["/can/faults"])
        ]
    assert kinds.count("lost") == result.counters["frames_dropped"]
    assert kinds.count("corrupted") == result.counters["frames_corrupted"]


@pytest.mark.slow
def test_babbling_node_floods_the_timed_bus_and_the_loop_recovers(paper: Scenario) -> None:
    s = faulty(paper.with_overrides(duration_s=15.0),
               babble=[{"start_s": 10.0, "duration_s": 0.5}])
    result, nodes = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    c = result.counters
    assert c["babble_events"] == 1
    assert 40 <= c["overruns"] <= 80  # the 0.5 s flood, about 50 periods
    assert c["safe_mode_steps"] > 0
    assert len(result.trajectory.t) == s.n_steps + 1
    babble = [e for e in nodes["plant"]["fault_events"] if e["kind"] == "babble"]
    assert babble
    assert babble[0]["id"] == 0x001
    with pytest.raises(CanConsensusError, match="need the timed bus"):
        run_cosim(s)  # python-can's virtual bus has no arbitration to flood


def test_a_flood_to_the_end_of_the_run_loads_the_bus_at_most_fully(paper: Scenario) -> None:
    """A babbler from t = 0 on starves every SENSOR frame after the first steps: the rates
    then divide by the traffic's own span, not by the few steps the SENSOR frames name
    (which gave a bus load of 419% at 500 kbit/s)."""
    s = faulty(paper.with_overrides(duration_s=0.5),
               babble=[{"start_s": 0.0, "duration_s": 1e300}])
    _, nodes = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    traffic = nodes["logger"]["traffic"]
    assert 0.99 <= traffic["bus_load"] <= 1.001
    assert traffic["peak_bus_load"] <= 1.01


@pytest.mark.slow
def test_bus_off_follower_recovers_after_128_times_11_bits(paper: Scenario) -> None:
    s = faulty(paper.with_overrides(duration_s=12.0),
               bus_off=[{"node": "follower_2", "start_s": 10.0}])
    result, nodes = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    assert result.counters["bus_off_events"] == 1
    event = next(e for e in nodes["plant"]["fault_events"] if e["kind"] == "bus_off")
    assert event["detail"] == f"TEC > 255, recovers at {10.0 + 128 * 11 / 500_000:.6f} s"
    assert result.counters["frames_missing"] > 0
    assert len(result.trajectory.t) == s.n_steps + 1


@pytest.mark.slow
def test_delay_and_jitter_make_frames_late_on_the_timed_bus(
    paper: Scenario, lossless: float
) -> None:
    s = faulty(paper, delay_s=0.004, jitter_s=0.001)
    result, _ = run_cosim(s, bus=BusConfig("timed", bitrate=500_000))
    c = result.counters
    # Controllers' frames leave 4-5 ms late: past the followers' half-period deadline,
    # so they are used one step late (innovations and refreshes alike) ...
    assert c["frames_late"] > 1000
    assert c["late_frames_used"] == c["frames_late"]
    # ... and consensus holds.
    assert summarize(result)["final_position_error"] <= 2 * lossless
    short = s.with_overrides(duration_s=2.0)
    a = run_cosim(short, bus=BusConfig("timed", bitrate=500_000))[0]
    b = run_cosim(short, bus=BusConfig("timed", bitrate=500_000))[0]
    assert a.trajectory.equal(b.trajectory)  # seeded jitter: deterministic
    with pytest.raises(CanConsensusError, match="need the timed bus"):
        run_cosim(short)


@pytest.mark.parametrize(("section", "keys"), [
    ("protection", {"refresh_steps": 16}),  # a REFRESH every 16 steps: the same 4-bit counter
    ("states", {"event_triggered": True, "heartbeat_steps": 16}),  # a heartbeat every 16
])
def test_a_message_every_16_steps_is_never_taken_for_a_repeat(
    paper: Scenario, section: str, keys: dict[str, object]
) -> None:
    """E2E judges a protected frame by the step its counter stands for, not by the counter's
    delta: a frame 16 steps after the last one of its ID carries the same 4-bit counter, and
    counted as REPEATED it was dropped (REFRESH frames lost, heartbeats missed)."""
    s = paper.with_overrides(duration_s=3.0, extra={section: keys})
    _, nodes = run_cosim(s)
    for name in ("follower_1", "follower_2", "follower_3"):
        node = nodes[name]
        assert "REPEATED" not in node["e2e_status"], name
        assert node["frames_missing"] == 0, name
        assert node["safe_steps"] == 0, name
        assert node.get("heartbeats_missed", 0) == 0, name
