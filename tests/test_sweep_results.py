"""Tests for the rows and the front table of a sweep (canconsensus.studies.sweep.results and
.front): a row holds the figures of a run of the same point; the table lists the front."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from canconsensus.cli.main import main
from canconsensus.scenario.model import load_scenario
from canconsensus.studies import sweep
from canconsensus.studies.pareto import dominates
from canconsensus.studies.sweep import FLOAT32, SweepPoint, build_grid, point_scenario, run_sweep

# One adaptive and one float32 point of 1 s at h = 0.02 s (50 steps each).
TINY = {"quantizers": ("adaptive", FLOAT32), "state_bits": (8,), "periods": (0.02,),
        "duration_s": 1.0}


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")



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


@pytest.mark.slow
@pytest.mark.parametrize("bus", ["timed", "virtual"])
def test_rows_match_summary_json_of_a_run_of_the_same_point(paper, tmp_path: Path, capsys,
                                                           bus: str) -> None:
    outcome = run_sweep(paper, build_grid(paper, TINY), tmp_path / "sweep", jobs=1, plots=False,
                        bus=bus)
    assert [r["quantizer"] for r in outcome.rows] == ["adaptive", FLOAT32]
    for row, kind in zip(outcome.rows, ("adaptive", FLOAT32), strict=True):
        point = SweepPoint(kind, 8 if kind != FLOAT32 else None, 0.02, duration_s=1.0)
        scenario = point_scenario(paper, point)
        toml = tmp_path / f"{kind}.toml"
        toml.write_text(scenario.to_toml(), encoding="utf-8")
        run_dir = tmp_path / f"run-{kind}"
        assert main(["run", str(toml), "--out", str(run_dir), "--no-plots",
                     "--log-format", "log", "--bus", bus]) == 0
        summary = json.loads((run_dir / "summary.json").read_text("utf-8"))
        for key, value in _flat(summary).items():
            assert key in row, key
            if isinstance(value, float) and isinstance(row[key], float):
                assert row[key] == pytest.approx(value, rel=1e-12), key
            else:
                assert row[key] == value, key
        assert row["input_quantizer"] == summary["quantizer"]
        assert row["bus"] == bus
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


@pytest.mark.slow
def test_timed_and_virtual_sweeps_agree_where_no_frame_is_late(paper, tmp_path: Path) -> None:
    """The sweep runs on the timed bus by default. Where every frame fits in its period
    (no overrun, no queueing past a deadline) its rows are the virtual bus's, figure for
    figure, but for the bus, the point's id and the timed bus's own queue figures."""
    rows = {bus: run_sweep(paper, build_grid(paper, TINY), tmp_path / bus, jobs=1,
                           plots=False, bus=bus).rows for bus in ("timed", "virtual")}
    own = {"bus", "point_id", "wall_time_s", "mode"}
    for timed, virtual in zip(rows["timed"], rows["virtual"], strict=True):
        assert timed["overruns"] == 0
        assert (timed["bus"], virtual["bus"]) == ("timed", "virtual")
        assert timed["point_id"] != virtual["point_id"]  # the bus is part of the point
        differ = {key for key, value in virtual.items()
                  if key not in own and timed[key] != value}
        # The timed bus stamps a frame when its last bit is on the wire, not at the start
        # of its step: a step's frames can then straddle the edge of a 100 ms window.
        assert differ <= {"peak_bus_load"}, differ
        assert timed["peak_bus_load"] == pytest.approx(virtual["peak_bus_load"], rel=0.05)
