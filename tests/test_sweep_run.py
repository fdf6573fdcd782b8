"""Tests for running a sweep (canconsensus.studies.sweep.run, .storage, .executors): resume,
scheduler errors, and the order points run in; real runs and real files in tmp_path."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from canconsensus.errors import CanConsensusError
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.studies.sweep import FLOAT32, build_grid, executors, run_sweep

# One adaptive and one float32 point of 1 s at h = 0.02 s (50 steps each).
TINY = {"quantizers": ("adaptive", FLOAT32), "state_bits": (8,), "periods": (0.02,),
        "duration_s": 1.0}


@pytest.fixture(scope="module")
def paper():
    return load_scenario("paper")



# --------------------------------------------------------------------------- resume


def _without_wall(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


def test_an_edited_point_file_is_run_again(paper, tmp_path: Path) -> None:
    """A point file whose row lost its figures (edited by hand, or another tool's) is not
    a result: the rerun runs that point again and the results hold its real row."""
    out = tmp_path / "sweep"
    first = run_sweep(paper, build_grid(paper, TINY), out, jobs=1, plots=False)
    files = sorted((out / "points").glob("*.json"))
    edits = [{}, {"point_id": files[1].stem, "bits_per_second": 1.0}]
    for path, row in zip(files, edits, strict=True):
        saved = json.loads(path.read_text("utf-8"))
        path.write_text(json.dumps({**saved, "row": row}), "utf-8")
    again = run_sweep(paper, build_grid(paper, TINY), out, jobs=1, plots=False)
    assert (again.ran, again.skipped) == (2, 0)
    assert _without_wall(again.rows) == _without_wall(first.rows)
    # and a saved row whose cost is not a number
    saved = json.loads(files[0].read_text("utf-8"))
    saved["row"]["bits_per_second"] = "fast"
    files[0].write_text(json.dumps(saved), "utf-8")
    third = run_sweep(paper, build_grid(paper, TINY), out, jobs=1, plots=False)
    assert (third.ran, third.skipped) == (1, 1)
    assert _without_wall(third.rows) == _without_wall(first.rows)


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



# --------------------------------------------------------------------------- run order


def test_points_run_longest_first_and_rows_keep_grid_order(paper, tmp_path, monkeypatch):
    """More steps and periodic points go first (a pool then does not end on a long
    one); the results keep the grid's order whatever order the points ran in."""
    ran: list[tuple[float, bool]] = []
    real = executors.run_point

    def recording(data, source, bus):
        scenario = Scenario.from_dict(data, source)
        ran.append((scenario.control_period_s, scenario.event_triggered))
        return real(data, source, bus)

    monkeypatch.setattr(executors, "run_point", recording)
    grid = build_grid(paper, {"quantizers": ("adaptive",), "state_bits": (8,),
                              "periods": (0.02, 0.01), "duration_s": 0.4,
                              "event_triggered": (True, False)})
    outcome = run_sweep(paper, grid, tmp_path / "s", jobs=1, plots=False)
    assert ran == [(0.01, False), (0.01, True), (0.02, False), (0.02, True)]
    grid_order = [(p.control_period_s, p.event_triggered) for p in grid.points()]
    assert grid_order != ran
    assert [(row["control_period_s"], row["event_triggered"]) for row in outcome.rows] == (
        grid_order)


# ------------------------------------------------------ a Ctrl-C while a point is filed


@pytest.mark.parametrize("jobs", [1, 2], ids=["serial", "pool"])
def test_a_ctrl_c_while_a_point_is_filed_keeps_it_whole(
    paper: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, jobs: int
) -> None:
    """The Ctrl-C comes while the first finished point is written to points/: the sweep
    ends as interrupted, and that point is kept, in points/ and in results.json alike.
    (Before: serially, the Ctrl-C escaped and results.json was never written; with a
    pool, results.json listed a row whose point file was never written.)"""
    from canconsensus.studies.sweep import run as sweep_run

    real_save = sweep_run.save_point
    calls: list[str] = []

    def save_then_interrupted(points_dir: Path, pid: str, row: dict) -> None:
        calls.append(pid)
        if len(calls) == 1:
            raise KeyboardInterrupt
        real_save(points_dir, pid, row)

    monkeypatch.setattr(sweep_run, "save_point", save_then_interrupted)
    out = tmp_path / "sweep"
    outcome = run_sweep(paper, build_grid(paper, TINY), out, jobs=jobs, plots=False)
    assert outcome.interrupted
    kept = sorted(p.stem for p in (out / "points").glob("*.json"))
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert results["interrupted"] is True
    assert sorted(row["point_id"] for row in results["rows"]) == kept
    assert calls[0] in kept  # the point whose filing was cut short is kept
    assert not list((out / "points").glob("*.tmp"))
