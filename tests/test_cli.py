"""The command line: outputs, overrides, and one-line errors without tracebacks."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest


def cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "canconsensus", *args],
        capture_output=True, text=True, timeout=timeout, check=False,
    )


@pytest.mark.slow
def test_run_reference_outputs(tmp_path: Path) -> None:
    proc = cli("run", "single", "--reference", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    for key in ("scenario", "mode", "duration_s", "control_period_s", "final_position_error",
                "final_velocity_error", "rms_position_error", "max_position_error",
                "max_quantization_error", "settling_time_s"):
        assert key in summary, key
    assert summary["mode"] == "reference"
    assert summary["scenario"] == "single"
    assert summary["duration_s"] == 30.0
    with (tmp_path / "trajectory.csv").open() as fh:
        header = next(csv.reader(fh))
    assert header[:2] == ["t", "k"]
    assert header[2:10] == ["x1_0", "x2_0", "u_0", "qu_0", "x1_1", "x2_1", "u_1", "qu_1"]
    for png in ("zoom_k", "quantization_error", "speeds", "speed_errors", "position_errors",
                "positions"):
        assert (tmp_path / f"{png}.png").stat().st_size > 1000


@pytest.mark.slow
def test_run_cosim_outputs_and_overrides(tmp_path: Path) -> None:
    proc = cli("run", "paper", "--duration", "2", "--quantizer", "dynamic-uniform", "--no-zoom",
               "--no-plots", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    assert "bit/s on the wire" in proc.stdout
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["mode"] == "virtual"
    assert summary["quantizer"] == "dynamic-uniform"
    assert summary["zoom"]["enabled"] is False
    assert summary["duration_s"] == 2.0
    assert summary["frames"] == 201 * 12 + 1
    lines = (tmp_path / "run.log").read_text().splitlines()
    assert len(lines) == summary["frames"]
    assert (tmp_path / "run.mcap").stat().st_size > 0


@pytest.mark.slow
def test_design_json_keys() -> None:
    proc = cli("design", "paper", "--json")
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert set(data) == {"eta", "theta", "lambda_max_eta", "lambda_min_eta", "lambda_min_theta",
                         "norm_eta_E", "phi_max", "a", "psi", "pi"}
    assert data["psi"] == pytest.approx(2.46, abs=0.02)
    assert data["pi"] == pytest.approx(0.757, abs=0.005)


@pytest.mark.slow
def test_dbc_command_writes_file(tmp_path: Path) -> None:
    out = tmp_path / "x.dbc"
    proc = cli("dbc", "paper", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    golden = Path(__file__).resolve().parents[1] / "dbc" / "gwcf.dbc"
    assert out.read_bytes() == golden.read_bytes()


PAPER = (
    Path(__file__).resolve().parents[1] / "src/canconsensus/scenario/builtin/paper.toml"
).read_text()


@pytest.mark.parametrize(
    ("content", "expected"),
    [
        (PAPER.replace("delta = 0.2", "delta = 1.5"), "quantizer: delta: must lie in (0, 1)"),
        (PAPER.replace("delta = 0.2", "delta = 0.2\nfoo = 1"), "quantizer.foo: unknown key"),
        (PAPER.replace("u_th = 14.0", "u_th = 2000.0"), "quantizer: u_th: must not exceed M"),
        (PAPER.replace("positions = [-1.0, 2.0, 1.0]", "positions = [1.0]"),
         "initial.positions: must be a list of 3 numbers"),
        (PAPER.replace("[2, 1]", "[2, 2]"), "self-loop on node 2"),
        ('duration_s = "long"\n', "duration_s: must be a finite number"),
        ("name = \n", "not valid TOML"),
        ('[graph]\nfollowers = 2\nedges = [[0, 1]]\n[initial]\npositions=[0,0]\nvelocities=[0,0]\n',
         "followers 2 cannot be reached from the leader"),
    ],
)
@pytest.mark.slow
def test_bad_scenario_is_one_line(tmp_path: Path, content: str, expected: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(content)
    proc = cli("run", str(path), "--reference", "--out", str(tmp_path / "out"))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1, proc.stderr
    assert str(path) in lines[0]
    assert expected in lines[0]


def test_debug_shows_traceback(tmp_path: Path) -> None:
    proc = cli("--debug", "run", str(tmp_path / "missing.toml"), "--reference")
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr


def test_bad_flag_is_usage_error() -> None:
    proc = cli("run", "--duration", "-3")
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr


def test_unwritable_log_is_one_line(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    proc = cli("run", "single", "--duration", "1", "--no-plots", "--out", str(blocker / "out"))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_log_writer_failure_is_reported(tmp_path: Path) -> None:
    from canconsensus.errors import CanConsensusError
    from canconsensus.scenario.model import load_scenario
    from canconsensus.sim.lockstep import run_cosim

    bad = tmp_path / "missing-folder" / "run.log"
    with pytest.raises(CanConsensusError, match="writing the logs failed"):
        run_cosim(load_scenario("single").with_overrides(duration_s=1.0), log_paths=[bad])


@pytest.mark.skipif(sys.platform != "linux", reason="the pool forks its drawing processes on Linux")
@pytest.mark.slow
def test_plot_pool_forks_one_worker_that_draws_every_figure_with_its_child(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On Linux the pool has one worker (one matplotlib import); it forks a child for the
    second CPU, and together they draw the traffic and trajectory figures, byte for byte
    the ones drawn here, in the order asked. A folder that is not there fails loudly."""
    from canconsensus.api import reference
    from canconsensus.report import plot_pool
    from canconsensus.report.figure_files import TRAFFIC_FIGURE_FILES, TRAJECTORY_FIGURE_FILES
    from canconsensus.report.plots import plot_bus_traffic, plot_trajectory

    monkeypatch.setattr(plot_pool, "_available_cpus", lambda: 2)
    traj = reference("single", duration_s=2.0).trajectory
    bits = {"SYNC": [47.0, 47.0, 94.0], "STATE": [130.0, 0.0, 260.0]}
    here, there = tmp_path / "here", tmp_path / "pool"
    here.mkdir()
    there.mkdir()
    with plot_pool.PlotPool() as pool:
        assert pool._fork
        assert pool._pool is not None
        assert pool._pool._max_workers == 1  # type: ignore[attr-defined]
        pool.bus_traffic(0.1, bits, 500_000, there)
        pool.trajectory(traj, there, "(single)")
        drawn = pool.paths()
        pool.trajectory(traj, tmp_path / "not-there", "(single)")
        with pytest.raises((OSError, RuntimeError)):
            pool.paths()
    assert [p.name for p in drawn] == [*TRAFFIC_FIGURE_FILES, *TRAJECTORY_FIGURE_FILES]
    for path in [*plot_bus_traffic(0.1, bits, 500_000, here), *plot_trajectory(traj, here,
                                                                               "(single)")]:
        assert (there / path.name).read_bytes() == path.read_bytes(), path.name


def test_plot_pool_shares_weigh_the_traffic_task_double() -> None:
    from canconsensus.report.plot_pool import (
        FigureTask,
        _shares,
        _traffic_figures,
        _trajectory_figures,
    )

    tasks = [FigureTask(_traffic_figures, (), 2), *[FigureTask(_trajectory_figures, ())] * 6]
    shares = _shares(tasks, 2)
    assert sorted(i for share in shares for i in share) == list(range(7))
    assert [sum(2 if tasks[i].draw is _traffic_figures else 1 for i in share)
            for share in shares] == [4, 4]


@pytest.mark.slow
def test_plot_pool_draws_what_plot_trajectory_draws(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """On two CPUs the pool has two workers, below the run's priority (they take what the
    run leaves); their PNGs are, byte for byte, the ones drawn in this process."""
    from canconsensus.api import reference
    from canconsensus.report import plot_pool
    from canconsensus.report.plots import TRAJECTORY_FIGURES, plot_trajectory

    monkeypatch.setattr(plot_pool, "_available_cpus", lambda: 2)
    traj = reference("single", duration_s=2.0).trajectory
    here, there = tmp_path / "here", tmp_path / "pool"
    here.mkdir()
    there.mkdir()
    with plot_pool.PlotPool() as pool:
        assert pool._workers == 2
        assert pool._pool is not None
        niceness = pool._pool.submit(os.nice, 0).result()
        assert niceness == min(19, os.nice(0) + plot_pool.PLOT_NICENESS)
        pool.trajectory(traj, there, "(single)")
        drawn = pool.paths()
    assert [p.name for p in drawn] == list(TRAJECTORY_FIGURES)
    for path in plot_trajectory(traj, here, "(single)"):
        assert (there / path.name).read_bytes() == path.read_bytes(), path.name
