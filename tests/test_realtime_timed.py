"""``run --realtime --bus timed``: the timed bus on the wall clock, every node in one process.

A paced run on the timed bus is a bandwidth-limited bus in real time: each frame reaches
its receivers once its wire time has passed, the plant opens a step every period on the
wall clock, and a node that misses its deadline goes on without the frame (as on a site).
With ``--processes`` the nodes share one wall-clock segment through a loopback server.
What holds whatever the host's load: every frame is logged at its end on the wire, no two
frames overlap on the wire, the run keeps its period on average, and the figures are the
meter's.
"""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import pytest

from canconsensus.cli.main import main
from canconsensus.network.wire import message_frame_bits
from canconsensus.studies.logs.reader import read_log

DURATION_S = 1.0
PERIOD_S = 0.01  # the paper's control period


def paced_run(out: Path, *flags: str) -> dict[str, object]:
    assert main(["run", "paper", "--bus", "timed", "--bitrate", "500000", "--realtime",
                 "--duration", str(DURATION_S), "--no-plots", "--out", str(out), *flags]) == 0
    return dict(json.loads((out / "summary.json").read_text("utf-8")))


@pytest.mark.parametrize(("flags", "mode"), [
    ((), "timed"),
    (("--fd", "--data-bitrate", "2000000"), "timed"),
    # every node its own OS process, each on its own bus of one wall-clock segment that a
    # python-can-remote server on 127.0.0.1 hosts
    (("--processes",), "processes/timed"),
], ids=["classic", "fd", "processes"])
@pytest.mark.slow
def test_a_paced_timed_run_is_a_bandwidth_limited_bus_on_the_wall_clock(
    tmp_path: Path, flags: tuple[str, ...], mode: str
) -> None:
    summary = paced_run(tmp_path, *flags)
    assert summary["mode"] == mode
    assert summary["clock"] == "timestamps"  # the wall clock is the run's time
    assert summary["fd"] is ("--fd" in flags)
    jitter = summary["period_jitter_s"]
    assert isinstance(jitter, dict)
    assert 0 <= jitter["p50"] <= jitter["p99"] <= jitter["max"]
    steps = round(DURATION_S / PERIOD_S)
    # every step opens with SYNC and 4 SENSOR frames, and one more SYNC closes the run
    frames = list(read_log(tmp_path / "run.log"))
    assert len(frames) == summary["frames"]
    syncs = [m for m in frames if m.arbitration_id == 0x080]
    assert len(syncs) == steps + 2
    assert summary["frames"] >= (steps + 1) * 5
    # stamped on time.time()'s clock at each frame's end on the wire: consecutive ends
    # are at least the later frame's wire time apart (one frame on the wire at a time)
    assert frames[0].timestamp > 1e9
    for before, after in itertools.pairwise(frames):
        bits = message_frame_bits(after)
        wire_s = bits.nominal / 500_000 + bits.data / 2_000_000
        # (candump keeps microseconds)
        assert after.timestamp - before.timestamp >= wire_s - 2.5e-6, (before, after)
    # paced: step n opens at n h after step 0 on the wall clock (each SYNC stamped at its
    # end on the wire, a frame's time after it was queued)
    span = syncs[-2].timestamp - syncs[0].timestamp
    assert span == pytest.approx(steps * PERIOD_S, abs=0.05)
    assert summary["bus_load"] == pytest.approx(
        float(summary["bus_time_s"]) / float(summary["wire_duration_s"]), rel=1e-12)
    if mode == "timed":  # the segment's own figures (in the server's process otherwise)
        assert summary["timing"]["bus"] == "timed"  # type: ignore[index]


def test_processes_on_the_timed_bus_need_realtime(tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "paper", "--bus", "timed", "--processes", "--no-plots",
                 "--out", str(tmp_path)]) != 0
    assert "needs --realtime" in capsys.readouterr().err


@pytest.mark.slow
def test_a_paced_timed_run_takes_bus_faults(tmp_path: Path) -> None:
    """A babbling node on the wall-clock segment: its frames win arbitration for their
    interval, and the run goes on after it."""
    summary = paced_run(tmp_path, "--babble", "0.3+0.02")
    assert summary["babble_events"] == 1
    frames = list(read_log(tmp_path / "run.log"))
    assert sum(m.arbitration_id == 0x001 for m in frames) > 0
