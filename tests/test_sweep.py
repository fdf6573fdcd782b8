"""Tests for canconsensus.studies.sweep: grids, point ids, resumability, Pareto front, headline."""

from __future__ import annotations

import argparse
import csv
import dataclasses
import importlib.util
import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.cli import sweep_cmd
from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.scenario.model import load_scenario
from canconsensus.studies import sweep
from canconsensus.studies.pareto import dominates, pareto_front
from canconsensus.studies.sweep import (
    FLOAT32,
    SweepGrid,
    SweepPoint,
    build_grid,
    default_grid,
    executors,
    headline,
    load_study,
    point_id,
    point_scenario,
    run_sweep,
)

FAST = settings(max_examples=80, deadline=None)
HAVE_DASK = importlib.util.find_spec("distributed") is not None

# A small grid: 3 points of 1 s at h = 0.02 (50 steps each).
SMALL = {"quantizers": ("adaptive", FLOAT32), "state_bits": (6, 10), "periods": (0.02,),
         "duration_s": 1.0}


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


def small_grid(paper, **over: Any) -> SweepGrid:
    return build_grid(paper, {**SMALL, **over})


def strip_wall(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="canconsensus")
    sub = parser.add_subparsers(dest="command", required=True)
    sweep_cmd.add_subparser(sub)
    args = parser.parse_args(argv)
    return args.func(args)


# --------------------------------------------------------------------------- Pareto front


def brute_front(points: list[tuple[float | None, float | None]]) -> list[int]:
    ok = [i for i, (x, y) in enumerate(points)
          if x is not None and y is not None and math.isfinite(x) and math.isfinite(y)]
    return [i for i in ok if not any(dominates(points[j], points[i]) for j in ok)]


def test_pareto_front_by_hand() -> None:
    pts = [(10.0, 1.0), (5.0, 2.0), (5.0, 3.0), (20.0, 0.5), (20.0, 2.0), (7.0, 2.0),
           (5.0, 2.0), (1.0, math.nan), (None, 0.1), (30.0, 0.5)]
    # (5, 2) twice: identical points do not dominate each other; (7, 2) is
    # dominated by (5, 2); (20, 2) by (10, 1); (30, 0.5) by (20, 0.5).
    assert pareto_front(pts) == [1, 6, 0, 3]
    assert pareto_front([]) == []
    assert pareto_front([(1.0, 1.0)]) == [0]


@FAST
@given(st.lists(st.tuples(st.integers(0, 8).map(float), st.integers(0, 8).map(float)),
                max_size=30))
def test_pareto_front_matches_definition(pts: list[tuple[float, float]]) -> None:
    front = pareto_front(pts)
    assert sorted(front) == brute_front(pts)
    xs = [pts[i][0] for i in front]
    assert xs == sorted(xs)  # cheapest first


# --------------------------------------------------------------------------- headline


def row(q: str, h: float, bps: float, err: float, bits: int | None = 8, **kw: Any) -> dict:
    return {"point_id": f"{q}-{bits}-{h}-{bps}", "quantizer": q, "state_bits": bits,
            "control_period_s": h, "bits_per_second": bps,
            "backbone_bits_per_second": bps / 2, sweep.ERROR_KEY: err, **kw}


def test_headline_ratio_on_synthetic_rows() -> None:
    rows = [
        row("adaptive", 0.01, 100.0, 2e-3, 4),      # misses the target
        row("adaptive", 0.01, 110.0, 5e-4, 8),      # cheapest adaptive reaching it at h = 0.01
        row("adaptive", 0.01, 120.0, 1e-4, 12),
        row(FLOAT32, 0.01, 150.0, 9e-4, None),
        row(FLOAT32, 0.01, 140.0, 3e-3, None),      # cheaper but misses
        row("dynamic-uniform", 0.01, 10.0, 1e-5),   # not part of the comparison
        row("adaptive", 0.02, 60.0, 1e-3, 8),       # at the target exactly: reaches it
        row(FLOAT32, 0.02, 80.0, 1.5e-3, None),     # no float32 reaches it at h = 0.02
        row(FLOAT32, 0.05, 20.0, 1e-4, None),       # no adaptive at all at h = 0.05
    ]
    head = headline(rows, 1e-3)
    assert head["reached"] is True
    assert head["control_period_s"] == 0.01
    assert head["adaptive"]["point_id"] == rows[1]["point_id"]
    assert head[FLOAT32]["point_id"] == rows[3]["point_id"]
    assert head["ratio"] == pytest.approx(110 / 150)
    assert head["backbone_ratio"] == pytest.approx(55 / 75)
    by_h = {e["control_period_s"]: e for e in head["by_period"]}
    assert by_h[0.02]["ratio"] is None
    assert by_h[0.02]["adaptive"]["bits_per_second"] == 60
    assert by_h[0.02]["float32_best_error"] == 1.5e-3
    assert by_h[0.05]["adaptive"] is None
    assert "ratio 0.733" in head["message"]


def test_headline_picks_the_cheapest_period_and_reports_misses() -> None:
    rows = [row("adaptive", 0.01, 100.0, 1e-4), row(FLOAT32, 0.01, 200.0, 1e-4, None),
            row("adaptive", 0.02, 50.0, 1e-4), row(FLOAT32, 0.02, 80.0, 1e-4, None)]
    head = headline(rows, 1e-3)
    assert head["control_period_s"] == 0.02
    assert head["ratio"] == pytest.approx(50 / 80)
    missed = headline(rows, 1e-5)
    assert missed["reached"] is False
    assert missed["ratio"] is None
    assert "no control period" in missed["message"]
    assert "best adaptive 0.0001" in missed["message"]
    # Rows without figures (a failed or NaN point) are ignored.
    assert headline([row("adaptive", 0.01, math.nan, 1e-4)], 1e-3)["reached"] is False


def test_headline_says_when_the_grid_has_no_baseline() -> None:
    rows = [row("adaptive", 0.01, 100.0, 1e-4), row("adaptive", 0.01, 120.0, 2e-4, 12)]
    message = headline(rows, 1e-3)["message"]
    assert message.startswith("headline: none")
    assert "no finished float32 point" in message
    only_f32 = headline([row(FLOAT32, 0.01, 200.0, 1e-4, None)], 1e-3)["message"]
    assert "no finished adaptive point" in only_f32


# --------------------------------------------------------------------------- grids and ids


def test_default_grid(paper) -> None:
    grid = default_grid(paper)
    points = grid.points()
    assert len(points) == 14  # at most ~16 points
    assert {p.omega for p in points} == {None}
    assert {p.event_triggered for p in points if p.quantizer == "adaptive"} == {False, True}
    kinds = {p.quantizer for p in points}
    assert {"adaptive", FLOAT32} <= kinds
    assert len({p.state_bits for p in points if p.quantizer == "adaptive"}) >= 3
    assert all(p.state_bits is None for p in points if p.quantizer == FLOAT32)
    assert len({p.control_period_s for p in points}) >= 2
    ids = [point_id(point_scenario(paper, p)) for p in points]
    assert len(set(ids)) == len(ids)


def test_axes_given_sweep_and_the_rest_keep_the_scenario(paper) -> None:
    assert build_grid(paper, {}) == default_grid(paper)
    timed = build_grid(paper, {"duration_s": 2.0})
    assert len(timed.points()) == 14
    assert timed.duration_s == 2.0
    bits = build_grid(paper, {"state_bits": (4, 8)}).points()
    assert [(p.quantizer, p.state_bits, p.control_period_s, p.omega) for p in bits] == [
        ("adaptive", 4, 0.01, None), ("adaptive", 8, 0.01, None)]
    # Unswept state bits stay None: the scenario's own codewords (see test_sweep_review).
    assert sweep.scenario_grid(paper).points() == [SweepPoint("adaptive", None, 0.01)]


def test_point_scenarios_and_stable_ids(paper) -> None:
    s8 = point_scenario(paper, SweepPoint("adaptive", 8, 0.02))
    assert s8.differential.position_bits == s8.differential.velocity_bits == 8
    # step = 0.001 * 2**(12 - bits): the codeword range stays the scenario's.
    assert s8.differential.position_step == pytest.approx(0.016)
    assert s8.differential.velocity_step == pytest.approx(0.016)
    assert s8.control_period_s == 0.02
    assert s8.state_coding == "differential"
    f = point_scenario(paper, SweepPoint(FLOAT32, None, 0.01))
    assert f.state_coding == FLOAT32
    assert f.quantizer_kind == paper.quantizer_kind
    du = point_scenario(paper, SweepPoint("dynamic-uniform", 12, 0.01, omega=0.42))
    assert du.quantizer_kind == "dynamic-uniform"
    assert du.quantizer_params["omega"] == 0.42
    # Same scenario, same id (whatever the path to it); the id names the point.
    same = point_scenario(paper, SweepPoint("adaptive", 12, 0.01, followers=3))
    assert point_id(same) == point_id(paper.with_overrides(extra={"protection": {"e2e": False}}))
    again = point_scenario(load_scenario("paper"), SweepPoint("adaptive", 8, 0.02))
    assert point_id(s8) == point_id(again)
    assert point_id(s8).startswith("adaptive-8b-h0.02-")
    assert point_id(s8) != point_id(point_scenario(paper, SweepPoint("adaptive", 8, 0.02, seed=1)))
    # float32 ignores the bits axis: one point per period.
    grid = SweepGrid((FLOAT32, "adaptive"), (4, 8), (0.01,))
    assert [p.quantizer for p in grid.points()] == [FLOAT32, "adaptive", "adaptive"]


def test_event_triggered_axis(paper) -> None:
    grid = build_grid(paper, {"quantizers": ("adaptive", FLOAT32), "state_bits": (8,),
                              "periods": (0.02,), "event_triggered": (False, True)})
    points = grid.points()
    assert [(p.quantizer, p.event_triggered) for p in points] == [
        ("adaptive", False), ("adaptive", True), (FLOAT32, None)]
    et = point_scenario(paper, points[1])
    assert et.event_triggered is True
    assert point_id(et).startswith("adaptive-8b-et-h0.02-")
    # float32 cannot skip frames: its points stay periodic even on an event-triggered base.
    base_et = paper.with_overrides(event_triggered=True)
    assert point_scenario(base_et, points[2]).event_triggered is False


def test_followers_axis_generalises_the_paper_graph(paper) -> None:
    wide = paper.with_overrides(extra={"quantizer": {"M": 25600.0}})
    s = point_scenario(wide, SweepPoint("adaptive", 8, 0.01, followers=5))
    assert s.n_followers == 5
    assert len(s.data["graph"]["edges"]) == 2 + 2 * 4
    assert s.positions == (-1.0, 2.0, 1.0, -1.0, 2.0)
    assert point_scenario(paper, SweepPoint("adaptive", 8, 0.01, followers=1)).n_followers == 1
    # The zoom design of a longer chain needs a wider range M: a clear error.
    with pytest.raises(ScenarioError, match=r"sweep point adaptive 8b h=0.01 N=5 .*zoom"):
        point_scenario(paper, SweepPoint("adaptive", 8, 0.01, followers=5))


def test_loss_axis(paper, tmp_path: Path) -> None:
    grid = small_grid(paper, quantizers=("adaptive",), state_bits=(8,), loss=(0.0, 0.3),
                      seeds=(0, 1))
    assert [(p.loss, p.seed) for p in grid.points()] == [(0.0, 0), (0.0, 1), (0.3, 0), (0.3, 1)]
    lossy = point_scenario(paper, grid.points()[2])
    assert lossy.faults.loss["STATE"] == 0.3
    assert "-loss0.3-h0.02-" in point_id(lossy)
    out = run_sweep(paper, grid, tmp_path / "loss", jobs=1, plots=False)
    clean0, clean1, lossy0, lossy1 = out.rows
    assert [r["loss"] for r in out.rows] == [0.0, 0.0, 0.3, 0.3]
    # Without loss the seed changes nothing; with loss frames go missing.
    assert strip_wall([clean0])[0] == {**strip_wall([clean1])[0], "seed": 0,
                                       "point_id": clean0["point_id"]}
    for r in (lossy0, lossy1):
        assert r["frames_missing"] > 0
        assert r["state_bits_per_second"] < clean0["state_bits_per_second"]
    study = tmp_path / "study.toml"
    study.write_text("[sweep]\nloss = [1.5]\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"sweep.loss: must hold probabilities"):
        load_study(study)


@pytest.mark.parametrize(("kind", "bits"), [("adaptive", 12), ("adaptive", 14),
                                          ("adaptive", 7), ("uniform", 4), ("uniform", 9)])
def test_omega_for_bits_is_the_finest_step_that_fits(paper, kind: str, bits: int) -> None:
    from canconsensus.consensus.quantizers import make_quantizer, omega_for_bits

    params = paper.quantizer_params
    omega = omega_for_bits(kind, bits, **params)
    assert make_quantizer(kind, **{**params, "omega": omega}).bits == bits
    # rounded up to 3 significant digits (at most 1%): 2% finer needs a wider codeword
    assert make_quantizer(kind, **{**params, "omega": 0.98 * omega}).bits > bits
    assert float(f"{omega:.3g}") == omega


def test_omega_for_bits_refuses_what_cannot_be(paper) -> None:
    from canconsensus.consensus.quantizers import omega_for_bits

    with pytest.raises(CanConsensusError, match="needs at least 6"):  # 17 log levels + sign
        omega_for_bits("adaptive", 5, **paper.quantizer_params)
    with pytest.raises(CanConsensusError, match="no uniform step omega"):
        omega_for_bits("logarithmic", 8, **paper.quantizer_params)
    # codebooks are lists in every node: wider than 2**20 levels a side is refused, at once
    with pytest.raises(CanConsensusError, match="at most 21 bits"):
        omega_for_bits("adaptive", 30, **paper.quantizer_params)


def test_input_bits_axis(paper, tmp_path: Path) -> None:
    from canconsensus.network.dbc import build_database

    grid = small_grid(paper, quantizers=("adaptive", FLOAT32), state_bits=(8,),
                      input_bits=(12, 14))
    points = grid.points()
    assert [(p.quantizer, p.input_bits) for p in points] == [
        ("adaptive", 12), ("adaptive", 14), (FLOAT32, 12), (FLOAT32, 14)]
    assert "input=14b" in points[1].label()
    for point in points:
        s = point_scenario(paper, point)
        assert s.make_quantizer().bits == point.input_bits
        cmd = build_database(s).get_message_by_name("CMD_1")
        assert cmd.get_signal_by_name("CMD_1_Q").length == point.input_bits
    one = dataclasses.replace(grid, quantizers=("adaptive",), input_bits=(14,))
    out = run_sweep(paper, one, tmp_path / "in", jobs=1, plots=False)
    (row,) = out.rows
    assert row["input_bits"] == 14
    assert row["state_bits"] == 8
    assert row["omega"] == point_scenario(paper, points[1]).make_quantizer_omega()
    # the input width sets omega: the two are not swept together
    with pytest.raises(CanConsensusError, match="sweep one of them"):
        small_grid(paper, omegas=(0.5,), input_bits=(12,))
    study = tmp_path / "study.toml"
    study.write_text("[sweep]\ninput_bits = [12, 40]\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"sweep.input_bits: must hold integers in 2..21"):
        load_study(study)
    study.write_text("[sweep]\ninput_bits = [12, 14]\n", encoding="utf-8")
    assert load_study(study)["input_bits"] == (12, 14)


def test_bad_points_fail_before_any_run(paper, tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"sweep point adaptive 30b .*bits"):
        run_sweep(paper, small_grid(paper, state_bits=(30,)), tmp_path / "out")
    assert not (tmp_path / "out").exists()
    with pytest.raises(CanConsensusError, match="unknown kind"):
        SweepGrid(("nonsense",), (8,), (0.01,))


def test_study_file(paper, tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text(textwrap.dedent("""
        [sweep]
        scenario = "paper"
        quantizers = ["adaptive", "float32"]
        state_bits = [6, 10]
        period = [0.02]
        duration = 1.0
        target_error = 0.5
    """), encoding="utf-8")
    loaded = load_study(study)
    assert loaded["quantizers"] == ("adaptive", FLOAT32)
    assert loaded["periods"] == (0.02,)
    assert loaded["duration_s"] == 1.0
    grid = build_grid(paper, loaded)
    assert len(grid.points()) == 3
    assert grid.duration_s == 1.0
    own = tmp_path / "mine.toml"
    own.write_text(paper.with_overrides(duration_s=3.0).to_toml(), encoding="utf-8")
    study.write_text('[sweep]\nscenario = "mine.toml"\nstate_bits = [8]\n', encoding="utf-8")
    assert sweep.load_base(None, load_study(study)).duration_s == 3.0
    assert sweep.load_base("paper", load_study(study)).duration_s == 30.0  # the CLI's wins
    bad = tmp_path / "bad.toml"
    bad.write_text("[sweep]\nbitz = [1]\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"bad.toml: sweep.bitz: unknown key"):
        load_study(bad)
    bad.write_text("[sweep]\nquantizers = ['adaptive', 'zzz']\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"sweep.quantizers: unknown kind 'zzz'"):
        load_study(bad)


def test_unswept_state_bits_keep_the_scenarios_own_codewords(paper) -> None:
    """--period alone must not rewrite a 12/10-bit scenario's velocity codeword to 12 bits."""
    base = paper.with_overrides(extra={"states": {"velocity_bits": 10, "velocity_step": 0.004}})
    points = build_grid(base, {"periods": (0.01, 0.02)}).points()
    assert [p.state_bits for p in points] == [None, None]
    for p in points:
        s = point_scenario(base, p)
        assert s.differential == base.differential  # 12 bits at 1 mm, 10 bits at 4 mm/s
    assert "own-bits" in points[0].label()
    # A symmetric scenario gives the same point (same id) whether the bits are swept or not.
    own = point_scenario(paper, SweepPoint("adaptive", None, 0.01))
    assert point_id(own) == point_id(point_scenario(paper, SweepPoint("adaptive", 12, 0.01)))
    # Sweeping the bits still sets both codewords.
    swept = point_scenario(base, build_grid(base, {"state_bits": (8,)}).points()[0])
    assert (swept.differential.position_bits, swept.differential.velocity_bits) == (8, 8)


# --------------------------------------------------------------------------- running sweeps


@pytest.mark.slow
def test_results_files_and_resume(paper, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    first = run_sweep(paper, small_grid(paper), out, jobs=1, target_error=0.5)
    assert (first.total, first.ran, first.skipped, first.failed) == (3, 3, 0, [])
    for name in ("results.csv", "results.json", "pareto.png", "pareto.txt"):
        assert (out / name).stat().st_size > 0
    with (out / "results.csv").open(encoding="utf-8") as fh:
        table = list(csv.DictReader(fh))
    assert [r["quantizer"] for r in table] == ["adaptive", "adaptive", FLOAT32]
    for column in ("quantizer", "state_bits", "control_period_s", "seed", "omega",
                   "final_position_error", "rms_position_error", "max_position_error",
                   "settling_time_s", "max_quantization_error", "bits_per_second",
                   "backbone_bits_per_second", "plant_io_bits_per_second", "bus_load",
                   "state_bits_per_second", "sync_bits_per_second", "point_id"):
        assert column in table[0], column
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert len(results["rows"]) == 3
    assert results["headline"]["target_error"] == 0.5
    for r in results["rows"]:
        assert r["bits_per_second"] == pytest.approx(
            r["backbone_bits_per_second"] + r["plant_io_bits_per_second"])
        assert r["backbone_bits_per_second"] == pytest.approx(
            r["sync_bits_per_second"] + r["state_bits_per_second"])
    f32 = results["rows"][2]
    assert f32["state_bits"] is None
    assert f32["state_coding"] == FLOAT32
    # float32 states cost more on the wire than 6-bit differential codewords.
    assert f32["state_bits_per_second"] > results["rows"][0]["state_bits_per_second"]
    assert (out / "pareto.txt").read_text("utf-8").startswith("Pareto front")
    points = sorted((out / "points").glob("*.json"))
    assert [p.stem for p in points] == sorted(r["point_id"] for r in results["rows"])
    stamps = {p: p.stat().st_mtime_ns for p in points}

    again = run_sweep(paper, small_grid(paper), out, jobs=1, target_error=0.5, plots=False)
    assert (again.ran, again.skipped) == (0, 3)
    assert again.rows == first.rows
    assert {p: p.stat().st_mtime_ns for p in points} == stamps
    assert json.loads((out / "results.json").read_text("utf-8"))["skipped"] == 3

    # A grown grid runs only the new point; a damaged point file is run again.
    points[0].write_text("{not json", encoding="utf-8")
    grown = run_sweep(paper, small_grid(paper, state_bits=(6, 10, 12)), out, jobs=1,
                      plots=False)
    assert (grown.total, grown.ran, grown.skipped) == (4, 2, 2)


@pytest.mark.slow
@pytest.mark.multiprocess
def test_parallel_jobs_match_serial(paper, tmp_path: Path) -> None:
    serial = run_sweep(paper, small_grid(paper), tmp_path / "one", jobs=1, plots=False)
    parallel = run_sweep(paper, small_grid(paper), tmp_path / "two", jobs=2, plots=False)
    assert parallel.ran == 3
    assert not parallel.failed
    assert strip_wall(parallel.rows) == strip_wall(serial.rows)
    one = json.loads((tmp_path / "one" / "results.json").read_text("utf-8"))
    two = json.loads((tmp_path / "two" / "results.json").read_text("utf-8"))
    assert one["headline"] == two["headline"]
    assert one["pareto_front"] == two["pareto_front"]


def test_interrupt_keeps_finished_points(paper, tmp_path: Path, monkeypatch, capsys) -> None:
    real = executors.run_point
    calls = []

    def flaky(data: Any, source: str, bus: str) -> dict[str, Any]:
        calls.append(source)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(data, source, bus)

    monkeypatch.setattr(executors, "run_point", flaky)
    out = tmp_path / "cut"
    code = cli(["sweep", "paper", "--out", str(out), "--jobs", "1", "--quantizers",
                "adaptive,float32", "--state-bits", "6,10", "--period", "0.02",
                "--duration", "1", "--no-plots"])
    assert code == 130
    assert "interrupted: kept 1 finished points of 3" in capsys.readouterr().err
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert results["interrupted"] is True
    assert len(results["rows"]) == 1
    assert len(list((out / "points").glob("*.json"))) == 1
    monkeypatch.setattr(executors, "run_point", real)
    finish = run_sweep(paper, small_grid(paper), out, jobs=1, plots=False)
    assert (finish.ran, finish.skipped, finish.interrupted) == (2, 1, False)


@pytest.mark.slow
@pytest.mark.multiprocess
def test_ctrl_c_on_a_process_pool(tmp_path: Path) -> None:
    """A real SIGINT to a sweep with 2 workers: exit 130, finished points kept."""
    out = tmp_path / "sigint"
    # A background job of a non-interactive shell (``cmd &``, nohup) starts with SIGINT
    # ignored, and Python keeps it ignored: give the child what a terminal gives it.
    code = textwrap.dedent(f"""
        import argparse, signal, sys
        signal.signal(signal.SIGINT, signal.default_int_handler)
        from canconsensus.cli import sweep_cmd
        if __name__ == "__main__":
            p = argparse.ArgumentParser(); sub = p.add_subparsers(dest="command")
            sweep_cmd.add_subparser(sub)
            args = p.parse_args(["sweep", "paper", "--out", {str(out)!r}, "--jobs", "2",
                                 "--quantizers", "adaptive", "--state-bits", "4,6,8,10,12",
                                 "--period", "0.01,0.02", "--duration", "4", "--no-plots"])
            sys.exit(args.func(args))
    """)
    script = tmp_path / "run.py"
    script.write_text(code, encoding="utf-8")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not list((out / "points").glob("*.json")):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    kept = list((out / "points").glob("*.json"))
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert results["interrupted"] is True
    assert 1 <= len(kept) == len(results["rows"]) < 10
    assert "Traceback" not in err


@pytest.mark.slow
def test_cli_end_to_end(tmp_path: Path, capsys) -> None:
    out = tmp_path / "cli"
    code = cli(["sweep", "paper", "--out", str(out), "--jobs", "1", "--quantizers",
                "adaptive,float32", "--state-bits", "6", "--period", "0.02", "--duration", "1",
                "--target-error", "10"])
    assert code == 0
    printed = capsys.readouterr()
    assert "Pareto front" in printed.out
    assert "headline: tail position error <= 10 m" in printed.out
    assert "2/2 points" in printed.err
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert results["headline"]["reached"] is True
    assert results["headline"]["ratio"] == pytest.approx(
        results["headline"]["adaptive"]["bits_per_second"]
        / results["headline"]["float32"]["bits_per_second"])
    assert (out / "pareto.png").is_file()


# --------------------------------------------------------------------------- Dask


def test_missing_dask_gives_one_clear_line(paper, tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(CanConsensusError, match=r"pip install 'canconsensus\[dask\]'") as info:
        run_sweep(paper, small_grid(paper), tmp_path / "d", scheduler="tcp://127.0.0.1:1")
    assert "\n" not in str(info.value)


@pytest.mark.multiprocess
@pytest.mark.skipif(not HAVE_DASK, reason="dask.distributed not installed "
                    "(pip install 'canconsensus[dask]')")
@pytest.mark.slow
def test_dask_local_cluster_matches_serial(paper, tmp_path: Path) -> None:
    from distributed import LocalCluster  # optional

    serial = run_sweep(paper, small_grid(paper), tmp_path / "serial", jobs=1, plots=False)
    with LocalCluster(host="127.0.0.1", n_workers=2, threads_per_worker=1,
                      dashboard_address=None, processes=True) as cluster:
        address = cluster.scheduler_address
        assert address.startswith("tcp://127.0.0.1:")
        remote = run_sweep(paper, small_grid(paper), tmp_path / "dask", scheduler=address,
                           plots=False)
    assert remote.ran == 3
    assert not remote.failed
    assert strip_wall(remote.rows) == strip_wall(serial.rows)
    assert len(list((tmp_path / "dask" / "points").glob("*.json"))) == 3


@pytest.mark.slow
def test_unreachable_scheduler_is_one_line(paper, tmp_path: Path, monkeypatch) -> None:
    if not HAVE_DASK:
        pytest.skip("dask.distributed not installed (pip install 'canconsensus[dask]')")
    monkeypatch.setattr(executors, "DASK_CONNECT_TIMEOUT", "1s")
    with pytest.raises(CanConsensusError, match="cannot connect") as info:
        run_sweep(paper, small_grid(paper, duration_s=0.1), tmp_path / "x",
                  scheduler="tcp://127.0.0.1:9")
    assert "\n" not in str(info.value)


def test_default_jobs() -> None:
    assert 1 <= sweep.default_jobs() <= min(2, os.cpu_count() or 1)


def test_headline_falls_back_to_the_tightest_common_error() -> None:
    rows = [row("adaptive", 0.01, 100.0, 1.2e-3, 8), row("adaptive", 0.01, 120.0, 1.1e-3, 12),
            row(FLOAT32, 0.01, 150.0, 1.3e-3, None),
            row("adaptive", 0.02, 50.0, 0.9e-3, 10), row(FLOAT32, 0.02, 70.0, 1.05e-3, None)]
    head = headline(rows, 1e-3)
    assert head["reached"] is False
    tight = head["tightest_common"]
    # h = 0.01: both reach 1.3e-3; h = 0.02: both reach 1.05e-3 (the tightest).
    assert tight["target_error"] == 1.05e-3
    assert tight["control_period_s"] == 0.02
    assert tight["ratio"] == pytest.approx(50 / 70)
    assert "tightest error both reach" in head["message"]
    assert headline(rows, 2e-3)["tightest_common"] is None
