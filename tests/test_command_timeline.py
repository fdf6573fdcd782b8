"""tools/command_timeline.py: a real ``canconsensus run``, its phases in order (no timing)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _timeline(*args: str) -> dict:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "command_timeline.py"), "--json", *args],
        capture_output=True, text=True, check=False, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    assert "final position error" in proc.stderr  # the command's headline, off stdout
    return json.loads(proc.stdout)


@pytest.mark.slow
def test_every_phase_of_a_run_with_logs_and_plots(tmp_path: Path) -> None:
    out = tmp_path / "run"
    report = _timeline("paper", "--duration", "1", "--out", str(out))
    phases = [p["phase"] for p in report["phases"]]
    assert phases[0].startswith("start-up")
    for expected in ("the co-simulation (its drive loop)", "logs: the writer's tail, closed",
                     "trajectory.csv", "figures: drawn after the run", "plot workers ended"):
        assert expected in phases
    assert phases[-1].startswith("the rest")
    ends = [p["end_s"] for p in report["phases"]]
    assert ends == sorted(ends)
    assert all(p["seconds"] >= 0 for p in report["phases"])
    assert sum(p["seconds"] for p in report["phases"]) <= report["wall_s"]
    # the run folder the command wrote, figures and logs included
    summary = json.loads((out / "summary.json").read_text("utf-8"))
    assert {"run.log", "run.mcap", "zoom_k.png", "bus_load.png"} <= set(summary["files"])
    assert all((out / name).is_file() for name in summary["files"])
    # the helpers (log writer, plot workers) ran as processes of their own
    assert report["cpu_s"]["this_process"] > 0
    assert report["cpu_s"]["helpers"] > 0
    assert report["least_wall_s"] >= report["cpu_s"]["this_process"]


@pytest.mark.slow
def test_phases_a_run_without_plots_does_not_have(tmp_path: Path) -> None:
    report = _timeline("single", "--duration", "1", "--no-plots", "--bus", "timed",
                       "--out", str(tmp_path / "run"))
    phases = [p["phase"] for p in report["phases"]]
    assert "the co-simulation (its drive loop)" in phases
    assert "figures: drawn after the run" not in phases


def test_a_failed_command_is_its_one_line_and_no_timeline() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "tools" / "command_timeline.py"), "--json", "nosuch"],
        capture_output=True, text=True, check=False, timeout=300,
    )
    assert proc.returncode == 1
    assert proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "canconsensus run: error: nosuch: no such scenario file "
        "(built-in scenarios: paper, single)"]
