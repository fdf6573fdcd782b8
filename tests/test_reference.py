"""Tests for canconsensus.sim.reference (the bus-free loop) and canconsensus.consensus.metrics.

These reproduce the paper's figures: Fig. 5's quantization errors of system (51)
and the consensus of the section 5 example under zooming.
"""

from __future__ import annotations

import csv
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from canconsensus.consensus.metrics import consensus_metrics
from canconsensus.consensus.trajectory import Trajectory
from canconsensus.consensus.zoom import HOLD, ZOOM_IN
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.sim.reference import SimResult, run_reference

FIELDS = ("t", "k", "beta", "phase", "x1", "x2", "m1", "m2", "u", "qu")


def metrics_of(result: SimResult) -> dict[str, object]:
    tr = result.trajectory
    return consensus_metrics(
        tr.t, tr.x1, tr.x2, tolerance=result.scenario.settling_tolerance, u=tr.u, qu=tr.qu
    )


@pytest.fixture(scope="module")
def paper() -> Scenario:
    return load_scenario("paper")


@pytest.fixture(scope="module")
def single() -> Scenario:
    return load_scenario("single")


@pytest.fixture(scope="module")
def paper_run(paper: Scenario) -> SimResult:
    return run_reference(paper)


@pytest.fixture(scope="module")
def paper_no_zoom_run(paper: Scenario) -> SimResult:
    return run_reference(paper.with_overrides(zoom=False))


@pytest.fixture(scope="module")
def single_run(single: Scenario) -> SimResult:
    return run_reference(single)


@pytest.fixture(scope="module")
def single_uniform_run(single: Scenario) -> SimResult:
    return run_reference(single.with_overrides(quantizer="dynamic-uniform"))


# --------------------------------------------------------------------------- paper figures


def test_fig5_adaptive_quantization_error_near_012(single_run: SimResult) -> None:
    e1 = metrics_of(single_run)["max_quantization_error"]
    assert 0.10 <= e1 <= 0.13


def test_fig5_dynamic_uniform_quantization_error_reaches_omega_half(
    single_uniform_run: SimResult,
) -> None:
    e2 = metrics_of(single_uniform_run)["max_quantization_error"]
    assert 0.40 <= e2 <= 0.42 + 1e-9


def test_fig5_adaptive_beats_dynamic_uniform(
    single_run: SimResult, single_uniform_run: SimResult
) -> None:
    assert (
        metrics_of(single_run)["max_quantization_error"]
        < metrics_of(single_uniform_run)["max_quantization_error"]
    )


def test_paper_followers_reach_the_leader(paper_run: SimResult) -> None:
    m = metrics_of(paper_run)
    assert m["final_position_error"] < 5e-3
    assert m["final_velocity_error"] < 5e-3
    assert m["settling_time_s"] is not None
    assert 0.0 < m["settling_time_s"] < paper_run.scenario.duration_s
    # Initially follower 2 is 2 m from the leader.
    assert m["max_position_error"] == pytest.approx(2.0)


def test_zooming_shrinks_the_final_error(
    paper_run: SimResult, paper_no_zoom_run: SimResult
) -> None:
    zoomed = metrics_of(paper_run)["final_position_error"]
    unzoomed = metrics_of(paper_no_zoom_run)["final_position_error"]
    assert unzoomed >= 5 * zoomed


def test_single_follower_converges(single_run: SimResult) -> None:
    m = metrics_of(single_run)
    assert m["final_position_error"] < 5e-3
    assert m["settling_time_s"] is not None


def test_no_saturation_in_the_paper_runs(paper_run: SimResult, single_run: SimResult) -> None:
    for result in (paper_run, single_run):
        assert result.counters["saturated_steps"] == 0
        assert result.counters["force_limited_steps"] == 0


# --------------------------------------------------------------------------- the trajectory


def test_trajectory_shape(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    steps, agents = paper.n_steps + 1, paper.n_followers + 1
    for name in ("t", "k", "beta", "phase"):
        assert getattr(tr, name).shape == (steps,)
    for name in ("x1", "x2", "m1", "m2", "u", "qu"):
        assert getattr(tr, name).shape == (steps, agents)
    assert tr.agents == agents
    np.testing.assert_array_equal(tr.t, np.arange(steps) * paper.control_period_s)
    assert paper_run.mode == "reference"


def _csv_row_by_row(tr: Trajectory, path: Path) -> None:
    """trajectory.csv as it was written before its columns were taken off at once: each
    number a NumPy scalar, then ``repr(float(...))``."""
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(tr.header())
        for r in range(len(tr.t)):
            row: list[object] = [repr(float(tr.t[r])), repr(float(tr.k[r]))]
            for i in range(tr.agents):
                row += [repr(float(tr.x1[r, i])), repr(float(tr.x2[r, i])),
                        repr(float(tr.u[r, i])), repr(float(tr.qu[r, i]))]
            row += [int(tr.beta[r]), int(tr.phase[r])]
            w.writerow(row)


def test_trajectory_csv_is_the_row_by_row_file_and_reads_back_exactly(
    paper_run: SimResult, tmp_path: Path
) -> None:
    """The paper run's trajectory.csv, and one of awkward numbers (signed zeros, NaN,
    infinities, subnormals, float32 and integer columns), byte for byte the file written
    number by number; the paper run's numbers read back as they were."""
    odd = Trajectory.empty(6, 2)
    values = [-0.0, math.nan, math.inf, -math.inf, 5e-324, 1 / 3]
    odd.t[:] = values
    odd.k = np.array(values, dtype=np.float32)  # a column of another float type
    odd.x1[:, 1] = values[::-1]
    odd.u = np.arange(12).reshape(6, 2)  # and one of integers
    odd.beta[:] = [0, 1, -1, 2**40, 3, 0]
    for name, tr in (("paper", paper_run.trajectory), ("odd", odd)):
        tr.write_csv(tmp_path / f"{name}.csv")
        _csv_row_by_row(tr, tmp_path / f"{name}_rows.csv")
        assert (tmp_path / f"{name}.csv").read_bytes() == (
            tmp_path / f"{name}_rows.csv").read_bytes(), name
    tr = paper_run.trajectory
    with (tmp_path / "paper.csv").open(newline="") as fh:
        rows = list(csv.reader(fh))
    table = np.array([[float(x) for x in row] for row in rows[1:]])
    np.testing.assert_array_equal(table[:, 0], tr.t)
    np.testing.assert_array_equal(table[:, 2::4][:, :tr.agents], tr.x1)
    np.testing.assert_array_equal(table[:, -2], tr.beta)


def test_initial_state(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    np.testing.assert_array_equal(tr.x1[0], [paper.leader_position, *paper.positions])
    np.testing.assert_array_equal(tr.x2[0], [paper.leader_velocity, *paper.velocities])
    assert tr.beta[0] == 0
    assert tr.k[0] == paper.k0


def test_leader_moves_at_constant_speed_one(paper_run: SimResult) -> None:
    tr = paper_run.trajectory
    assert np.all(tr.x2[:, 0] == 1.0)
    np.testing.assert_allclose(tr.x1[:, 0], tr.t, rtol=0, atol=1e-9)
    assert np.all(tr.u[:, 0] == 0.0)
    assert np.all(tr.qu[:, 0] == 0.0)


def test_run_is_deterministic(paper: Scenario, paper_run: SimResult) -> None:
    again = run_reference(paper)
    assert again.trajectory.equal(paper_run.trajectory)
    assert paper_run.trajectory.equal(again.trajectory)
    for name in FIELDS:
        np.testing.assert_array_equal(
            getattr(again.trajectory, name), getattr(paper_run.trajectory, name)
        )
    assert again.counters == paper_run.counters


def test_trajectory_equal_detects_a_change(paper: Scenario, paper_run: SimResult) -> None:
    other = run_reference(paper)
    other.trajectory.x1[5, 2] += 1e-12
    assert not other.trajectory.equal(paper_run.trajectory)


def test_k_follows_pi_to_the_beta(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    expected = np.array([paper.k0 * paper.pi ** int(b) for b in tr.beta])
    np.testing.assert_array_equal(tr.k, expected)


def test_zoom_in_every_psi(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    h, psi = paper.control_period_s, paper.psi
    assert np.all(np.diff(tr.beta) >= 0)  # no saturation: only zoom-in
    changes = np.nonzero(np.diff(tr.beta))[0] + 1
    np.testing.assert_array_equal(np.diff(tr.beta)[changes - 1], 1)
    assert len(changes) == math.floor(paper.duration_s / psi)
    for m, n in enumerate(changes, start=1):
        # The first step at or after m * psi.
        assert n * h >= m * psi - 1e-9
        assert (n - 1) * h < m * psi + 1e-9
    np.testing.assert_array_equal(np.nonzero(tr.phase == ZOOM_IN)[0], changes)
    assert np.all(tr.phase[tr.phase != ZOOM_IN] == HOLD)


def test_no_zoom_holds_k(paper_no_zoom_run: SimResult, paper: Scenario) -> None:
    tr = paper_no_zoom_run.trajectory
    assert np.all(tr.beta == 0)
    assert np.all(tr.k == paper.k0)
    assert np.all(tr.phase == HOLD)


def test_commands_are_the_quantized_inputs(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    q = paper.make_quantizer()
    for n in range(0, len(tr.t), 7):
        for i in range(1, tr.agents):
            assert tr.qu[n, i] == q.quantize(tr.u[n, i], tr.k[n])


def test_quantization_error_obeys_eq7(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    p = paper.quantizer_params
    for n in range(len(tr.t)):
        k = tr.k[n]
        for i in range(1, tr.agents):
            u = tr.u[n, i]
            if Fraction(abs(u)) < Fraction(k) * Fraction(p["u_th"]):
                bound = p["delta"] * abs(u) + k * (1 - p["delta"]) * p["d"]
            else:
                bound = k * p["omega"] / 2
            assert abs(tr.qu[n, i] - u) <= bound + 1e-9 * max(1.0, abs(u))


def test_dynamic_uniform_error_obeys_eq5(single_uniform_run: SimResult) -> None:
    tr = single_uniform_run.trajectory
    err = np.abs(tr.qu[:, 1] - tr.u[:, 1])
    assert np.all(err <= tr.k * 0.84 / 2 + 1e-12)


def test_eq13_input_for_single_follower(single_run: SimResult) -> None:
    # One follower listening to the leader: u = -(x1 - x10) - (x2 - x20) on the
    # states the follower received; the sensor and codeword resolutions are fine.
    tr = single_run.trajectory
    expected = -(tr.m1[:, 1] - tr.m1[:, 0]) - (tr.m2[:, 1] - tr.m2[:, 0])
    np.testing.assert_allclose(tr.u[:, 1], expected, atol=0.01)


def test_measurements_track_true_states(paper_run: SimResult, paper: Scenario) -> None:
    tr = paper_run.trajectory
    assert np.max(np.abs(tr.m1 - tr.x1)) <= paper.sensor_position_resolution
    assert np.max(np.abs(tr.m2 - tr.x2)) <= paper.sensor_velocity_resolution


# --------------------------------------------------------------------------- metrics


def test_metrics_on_a_synthetic_run() -> None:
    t = np.arange(6) * 0.5
    x1 = np.array([[0, 1.0], [0, 0.5], [0, 0.02], [0, 0.005], [0, -0.004], [0, 0.001]])
    x1[:, 0] += t  # moving leader; errors are relative
    x1[:, 1] += t
    x2 = np.zeros_like(x1)
    x2[:, 1] = [0.3, 0.2, 0.1, 0.0, -0.02, 0.003]
    u = np.zeros_like(x1)
    qu = np.zeros_like(x1)
    u[:, 1] = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]
    qu[:, 1] = [1.1, 2.0, 2.7, 4.0, 5.0, 6.0]
    m = consensus_metrics(t, x1, x2, tolerance=0.01, u=u, qu=qu)
    assert m["final_position_error"] == pytest.approx(0.001)
    assert m["final_velocity_error"] == pytest.approx(0.003)
    assert m["max_position_error"] == pytest.approx(1.0)
    errors = np.array([1.0, 0.5, 0.02, 0.005, 0.004, 0.001])
    assert m["rms_position_error"] == pytest.approx(math.sqrt(np.mean(errors**2)))
    assert m["settling_time_s"] == pytest.approx(1.5)  # below 0.01 from t = 1.5 on
    assert m["max_quantization_error"] == pytest.approx(0.3)
    assert m["settling_tolerance"] == 0.01


def test_metrics_never_settles() -> None:
    t = np.arange(4) * 1.0
    x1 = np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, 0.5]])
    m = consensus_metrics(t, x1, np.zeros_like(x1))
    assert m["settling_time_s"] is None
    assert "max_quantization_error" not in m


def test_metrics_settled_from_the_start() -> None:
    t = np.arange(3) * 0.1 + 2.0
    x1 = np.zeros((3, 3))
    m = consensus_metrics(t, x1, np.zeros_like(x1))
    assert m["settling_time_s"] == pytest.approx(2.0)
    assert m["final_position_error"] == 0.0


def test_metrics_worst_follower_and_leader_column_ignored_for_quantization() -> None:
    t = np.arange(2) * 1.0
    x1 = np.array([[10.0, 10.2, 9.7], [11.0, 11.001, 10.999]])
    x2 = np.array([[1.0, 1.0, 1.0], [1.0, 1.004, 0.99]])
    u = np.array([[99.0, 0.0, 0.0], [99.0, 0.0, 0.0]])  # leader column must not count
    qu = np.array([[0.0, 0.05, -0.02], [0.0, 0.0, 0.0]])
    m = consensus_metrics(t, x1, x2, tolerance=0.01, u=u, qu=qu)
    assert m["final_position_error"] == pytest.approx(0.001)
    assert m["final_velocity_error"] == pytest.approx(0.01)
    assert m["max_position_error"] == pytest.approx(0.3)
    assert m["settling_time_s"] == pytest.approx(1.0)
    assert m["max_quantization_error"] == pytest.approx(0.05)
