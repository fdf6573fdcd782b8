"""Review fixes of ``canconsensus sweep``: real runs and real files in tmp_path."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.cli.main import main
from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.scenario.model import load_scenario
from canconsensus.studies import sweep
from canconsensus.studies.pareto import dominates
from canconsensus.studies.sweep import (
    FLOAT32,
    SweepPoint,
    build_grid,
    load_study,
    point_id,
    point_scenario,
    run_sweep,
)

# One adaptive and one float32 point of 1 s at h = 0.02 s (50 steps each).
TINY = {"quantizers": ("adaptive", FLOAT32), "state_bits": (8,), "periods": (0.02,),
        "duration_s": 1.0}


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")


# --------------------------------------------------------------------------- unswept axes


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


# --------------------------------------------------------------------------- study files


@pytest.mark.parametrize(("text", "message"), [
    ("[sweep]\nstate_bits = []\n", r"study.toml: sweep.state_bits: needs at least one value"),
    ("[sweep]\nseeds = []\n", r"study.toml: sweep.seeds: needs at least one value"),
    ("[sweep]\nstate_bits = [1]\n", r"study.toml: sweep.state_bits: must hold integers in 2..32"),
    ("[sweep]\nstate_bits = [40]\n", r"study.toml: sweep.state_bits: must hold integers in 2..32"),
    ("[sweep]\nfollowers = [0]\n", r"study.toml: sweep.followers: must hold integers in 1..120"),
    ("[sweep]\nseeds = [-1]\n", r"study.toml: sweep.seeds: must hold non-negative integers"),
    ("[sweep]\nperiod = [0.01]\nperiods = [0.02]\n",
     r"study.toml: sweep.periods: the same axis as sweep.period"),
])
def test_bad_study_values_are_one_line_naming_the_file(tmp_path: Path, text: str,
                                                        message: str) -> None:
    study = tmp_path / "study.toml"
    study.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError, match=message) as info:
        load_study(study)
    assert "\n" not in str(info.value)


def test_bad_study_through_the_cli_is_one_line_and_no_folder(tmp_path: Path, capsys) -> None:
    study = tmp_path / "study.toml"
    study.write_text("[sweep]\nstate_bits = [1]\n", encoding="utf-8")
    out = tmp_path / "never"
    assert main(["sweep", "--study", str(study), "--out", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    assert "study.toml: sweep.state_bits" in err[0]
    assert not out.exists()


def test_study_file_with_a_byte_order_mark(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_bytes(b"\xef\xbb\xbf[sweep]\nstate_bits = [4, 8]\n")  # as Windows editors save
    assert load_study(study)["state_bits"] == (4, 8)


# --------------------------------------------------------------------------- rows vs run


def _flat(summary: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in summary.items():
        if key in ("by_class", "by_channel", "logs", "files", "wall_time_s", "quantizer"):
            continue
        if isinstance(value, dict):
            for sub, v in value.items():
                out[sub if sub.startswith(f"{key}_") else f"{key}_{sub}"] = v
        else:
            out[key] = value
    return out


def test_rows_match_summary_json_of_a_run_of_the_same_point(paper, tmp_path: Path,
                                                           capsys) -> None:
    outcome = run_sweep(paper, build_grid(paper, TINY), tmp_path / "sweep", jobs=1, plots=False)
    assert [r["quantizer"] for r in outcome.rows] == ["adaptive", FLOAT32]
    for row, kind in zip(outcome.rows, ("adaptive", FLOAT32), strict=True):
        point = SweepPoint(kind, 8 if kind != FLOAT32 else None, 0.02, duration_s=1.0)
        scenario = point_scenario(paper, point)
        toml = tmp_path / f"{kind}.toml"
        toml.write_text(scenario.to_toml(), encoding="utf-8")
        run_dir = tmp_path / f"run-{kind}"
        assert main(["run", str(toml), "--out", str(run_dir), "--no-plots",
                     "--log-format", "log"]) == 0
        summary = json.loads((run_dir / "summary.json").read_text("utf-8"))
        for key, value in _flat(summary).items():
            assert key in row, key
            if isinstance(value, float) and isinstance(row[key], float):
                assert row[key] == pytest.approx(value, rel=1e-12), key
            else:
                assert row[key] == value, key
        assert row["input_quantizer"] == summary["quantizer"]
        for cls, figures in summary["by_class"].items():
            assert row[f"{cls.lower()}_bits_per_second"] == pytest.approx(
                figures["bits_per_second"])
        # Bits per codeword, states and input apart.
        assert row["input_bits"] == summary["quantizer_bits"] == 12
        if kind == FLOAT32:
            assert row["state_bits"] is None
            assert row["velocity_bits"] is None
        else:
            assert row["state_bits"] == row["velocity_bits"] == 8
    capsys.readouterr()


# --------------------------------------------------------------------------- resume


def test_a_changed_grid_reuses_no_point_of_the_old_one(paper, tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    first = run_sweep(paper, build_grid(paper, {**TINY, "duration_s": 0.5}), out, jobs=1,
                      plots=False)
    assert (first.ran, first.skipped) == (2, 0)
    longer = run_sweep(paper, build_grid(paper, TINY), out, jobs=1, plots=False)
    assert (longer.ran, longer.skipped) == (2, 0)  # another duration: other points
    assert {r["duration_s"] for r in longer.rows} == {1.0}
    assert len(list((out / "points").glob("*.json"))) == 4  # the old ones are kept...
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert [r["point_id"] for r in results["rows"]] == [r["point_id"] for r in longer.rows]
    # ...and a point file whose content is another point's is not taken for this one.
    a, f = (out / "points" / f"{r['point_id']}.json" for r in longer.rows)
    a.write_text(f.read_text("utf-8"), encoding="utf-8")
    again = run_sweep(paper, build_grid(paper, TINY), out, jobs=1, plots=False)
    assert (again.ran, again.skipped) == (1, 1)
    assert [r["quantizer"] for r in again.rows] == ["adaptive", FLOAT32]


def test_scheduler_errors_make_no_folder_and_a_finished_sweep_needs_no_cluster(
        paper, tmp_path: Path, monkeypatch) -> None:
    grid = build_grid(paper, {**TINY, "duration_s": 0.5})
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    with pytest.raises(CanConsensusError, match=r"pip install 'canconsensus\[dask\]'"):
        run_sweep(paper, grid, tmp_path / "d", scheduler="tcp://127.0.0.1:9")
    assert not (tmp_path / "d").exists()
    done = tmp_path / "done"
    run_sweep(paper, grid, done, jobs=1, plots=False)
    again = run_sweep(paper, grid, done, scheduler="tcp://127.0.0.1:9", plots=False)
    assert (again.ran, again.skipped, again.failed) == (0, 2, [])


# --------------------------------------------------------------------------- the front table


def _row(i: int, bps: float | None, err: float | None) -> dict[str, Any]:
    return {"point_id": f"p{i}", "quantizer": "adaptive", "state_bits": 8,
            "control_period_s": 0.01, "omega": 0.84, "seed": 0, "bits_per_second": bps,
            "backbone_bits_per_second": bps, "plant_io_bits_per_second": 0.0,
            sweep.ERROR_KEY: err, "rms_position_error": err}


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from([1.0, 2.0, 3.0, None]),
                          st.sampled_from([0.1, 0.2, 0.3, math.nan, None])), max_size=12))
def test_front_table_lists_exactly_the_non_dominated_points(pts) -> None:
    rows = [_row(i, x, y) for i, (x, y) in enumerate(pts)]
    ok = [i for i, (x, y) in enumerate(pts)
          if x is not None and y is not None and math.isfinite(y)]
    expected = {f"p{i}" for i in ok
                if not any(dominates(pts[j], pts[i]) for j in ok)}  # type: ignore[arg-type]
    table = sweep.front_table(rows).splitlines()
    listed = {line.split()[-1] for line in table[2:] if line.strip()}
    assert listed == expected
    assert table[0].endswith(f"{len(expected)} of {len(rows)} points")


# --------------------------------------------------------------------------- run order


def test_points_run_longest_first_and_rows_keep_grid_order(paper, tmp_path, monkeypatch):
    """More steps and periodic points go first (a pool then does not end on a long
    one); the results keep the grid's order whatever order the points ran in."""
    ran: list[tuple[float, bool]] = []
    real = sweep.run_point

    def recording(data, source):
        scenario = sweep.Scenario.from_dict(data, source)
        ran.append((scenario.control_period_s, scenario.event_triggered))
        return real(data, source)

    monkeypatch.setattr(sweep, "run_point", recording)
    grid = build_grid(paper, {"quantizers": ("adaptive",), "state_bits": (8,),
                              "periods": (0.02, 0.01), "duration_s": 0.4,
                              "event_triggered": (True, False)})
    outcome = run_sweep(paper, grid, tmp_path / "s", jobs=1, plots=False)
    assert ran == [(0.01, False), (0.01, True), (0.02, False), (0.02, True)]
    grid_order = [(p.control_period_s, p.event_triggered) for p in grid.points()]
    assert grid_order != ran
    assert [(row["control_period_s"], row["event_triggered"]) for row in outcome.rows] == (
        grid_order)
