"""The public API: one import for a notebook, typed results, one bitrate per run."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import canconsensus
from canconsensus.cli.main import main
from canconsensus.report.summary import Accuracy, RunResult, TrafficSummary

README = Path(__file__).resolve().parents[1] / "README.md"


def _readme_python() -> str:
    blocks = re.findall(r"```python\n(.*?)```", README.read_text("utf-8"), re.S)
    assert len(blocks) == 1, "the README has one Python example"
    return blocks[0]


@pytest.mark.slow
def test_the_readme_python_example_runs(tmp_path: Path) -> None:
    """In a fresh interpreter, as a reader would paste it."""
    proc = subprocess.run([sys.executable, "-c", _readme_python()], capture_output=True,
                          text=True, timeout=300, check=False, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    first, second = proc.stdout.splitlines()
    error, bits = (float(x) for x in first.split())
    assert 0 < error < 2
    assert bits == pytest.approx(124_297, rel=1e-3)
    assert second == "bus load 49.7%"


def test_timed_bus_and_meter_read_one_bitrate() -> None:
    """The bus runs at the bitrate the run names, and the wire figures are measured
    against the same one (before, the meter read the scenario's 500 kbit/s)."""
    result = canconsensus.run("paper", bus="timed", bitrate=250_000, duration_s=2.0)
    traffic = result.traffic
    assert traffic is not None
    assert traffic.bitrate == 250_000
    assert result.summary()["timing"]["bitrate"] == 250_000
    assert traffic.bus_load == pytest.approx(0.50, abs=0.01)
    assert traffic.bus_load == pytest.approx(result.summary()["timing"]["utilisation"],
                                             rel=0.01)
    assert result.scenario.bitrate == 250_000
    # without a bitrate the timed bus runs at the scenario's own
    default = canconsensus.run("paper", bus="timed", duration_s=2.0)
    assert default.summary()["timing"]["bitrate"] == default.scenario.bitrate == 500_000


def test_summary_is_the_cli_summary_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                         ) -> None:
    out = tmp_path / "cli"
    assert main(["run", "paper", "--duration", "1", "--no-plots", "--log-format", "log",
                 "--out", str(out)]) == 0
    capsys.readouterr()
    written = json.loads((out / "summary.json").read_text("utf-8"))
    result = canconsensus.run("paper", duration_s=1.0, out=tmp_path / "api", plots=False,
                              log_formats=["log"])
    api = result.summary()
    assert api == json.loads((tmp_path / "api" / "summary.json").read_text("utf-8"))
    for summary in (written, api):
        summary.pop("wall_time_s")
    assert api == written
    assert (tmp_path / "api" / "trajectory.csv").read_bytes() == (
        out / "trajectory.csv").read_bytes()
    assert (tmp_path / "api" / "run.log").read_bytes() == (out / "run.log").read_bytes()


def test_typed_views_of_a_run() -> None:
    result = canconsensus.run("paper", duration_s=1.0)
    assert isinstance(result, RunResult)
    summary = result.summary()
    assert isinstance(result.accuracy, Accuracy)
    assert result.accuracy.final_position_error == summary["final_position_error"]
    traffic = result.traffic
    assert isinstance(traffic, TrafficSummary)
    assert traffic.frames == summary["frames"] == 1213
    assert traffic.by_class["STATE"].wire_bits == summary["by_class"]["STATE"]["wire_bits"]
    assert traffic.by_channel["backbone"].bus_load == summary["by_channel"]["backbone"][
        "bus_load"]
    assert result.zoom.k0 == 1.0
    assert result.faults.frames_dropped == 0
    assert result.trajectory.x1.shape == (101, 4)
    # summary() is a copy: changing it changes nothing
    summary["frames"] = -1
    assert result.summary()["frames"] == 1213


def test_reference_has_no_traffic_and_the_same_trajectory() -> None:
    ref = canconsensus.reference("paper", duration_s=1.0)
    assert ref.traffic is None
    assert ref.mode == "reference"
    assert ref.trajectory.equal(canconsensus.run("paper", duration_s=1.0).trajectory)


def test_api_module_attributes() -> None:
    assert canconsensus.design("paper").psi == pytest.approx(2.4523, abs=1e-4)
    assert canconsensus.load_scenario("paper", duration_s=2.0).duration_s == 2.0
    assert "run" in dir(canconsensus)
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        _ = canconsensus.nope  # type: ignore[attr-defined]


def test_replay_through_the_api(tmp_path: Path) -> None:
    result = canconsensus.run("paper", duration_s=0.5, out=tmp_path, plots=False,
                              log_formats=["log"])
    replayed = canconsensus.replay(tmp_path / "run.log")
    traffic = result.traffic
    assert traffic is not None
    assert replayed.traffic.wire_bits == traffic.wire_bits == replayed.summary()["wire_bits"]
    assert replayed.traffic.bits_per_second == traffic.bits_per_second
    accuracy = replayed.accuracy
    assert accuracy is not None
    assert accuracy.final_position_error == result.accuracy.final_position_error
    assert accuracy.max_quantization_error is None  # no log holds the controllers' input
    assert not replayed.damaged
