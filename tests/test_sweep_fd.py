"""Tests for the sweep's CAN axes (``can``: classic or fd, ``data_bitrate``) and its bus-load
x axis: FD points keep the codewords, so their trajectories are the classic point's; they
cost more bits on the wire but less time on it."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from canconsensus.cli.main import main
from canconsensus.errors import CanConsensusError, ParameterError, ScenarioError
from canconsensus.studies import sweep
from canconsensus.studies.sweep import (
    FLOAT32,
    SweepGrid,
    build_grid,
    headline,
    load_study,
    point_scenario,
    run_sweep,
)
from canconsensus.studies.sweep.front import front_indices, front_table

if TYPE_CHECKING:
    from conftest import MainLine

M2, M5 = 2_000_000, 5_000_000
# Adaptive (8-bit states) and float32, each on classic CAN and on FD at 2 and 5 Mbit/s:
# 6 points of 0.5 s at h = 0.02 s (25 steps each).
FD_AXES: dict[str, Any] = {"quantizers": ("adaptive", FLOAT32), "state_bits": (8,),
                           "periods": (0.02,), "duration_s": 0.5, "can": ("classic", "fd"),
                           "data_bitrate": (M2, M5)}
# What the CAN setup may change in a row: the wire's figures, never the consensus.
TRAFFIC = {"point_id", "can", "data_bitrate", "fd", "fd_frames", "wall_time_s",
           "bits_per_second", "backbone_bits_per_second", "plant_io_bits_per_second",
           "sync_bits_per_second", "state_bits_per_second", "cmd_bits_per_second",
           "sensor_bits_per_second", "wire_bits", "wire_bits_nominal", "wire_bits_data",
           "bus_time_s", "bus_load", "backbone_bus_load", "peak_bus_load",
           "timing_delay_s", "timing_utilisation"}


@pytest.fixture(scope="module")
def fd_sweep(paper, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("fd") / "sweep"
    outcome = run_sweep(paper, build_grid(paper, FD_AXES), out, jobs=1, x="bus-load",
                        target_error=5.0)  # 0.5 s: nothing settles yet
    return out, outcome


# --------------------------------------------------------------------------- the grid


def test_classic_points_are_not_repeated_per_data_bitrate(paper) -> None:
    grid = build_grid(paper, {**FD_AXES, "state_bits": (6, 8)})
    points = grid.points()
    # adaptive at 6 and 8 bits, float32 once: 3 combos, each 1 classic + 2 fd points
    assert len(points) == 9
    assert [(p.can, p.data_bitrate) for p in points[:3]] == [
        ("classic", None), ("fd", M2), ("fd", M5)]
    assert sum(p.can == "classic" for p in points) == 3
    assert points[1].label() == "adaptive 6b h=0.02 fd data=2Mbit/s seed=0"
    ids = [sweep.point_id(point_scenario(paper, p)) for p in points[:3]]
    assert ids[0].startswith("adaptive-6b-h0.02-")
    assert "-fd" not in ids[0]
    assert ids[1].startswith("adaptive-6b-h0.02-fd2M-")
    assert ids[2].startswith("adaptive-6b-h0.02-fd5M-")
    fd5 = point_scenario(paper, points[2])
    assert (fd5.fd, fd5.data_bitrate) == (True, M5)
    assert point_scenario(paper, points[0]).fd is False
    assert grid.as_dict()["can"] == ["classic", "fd"]
    assert grid.as_dict()["data_bitrate"] == [M2, M5]


def test_the_default_grid_stays_classic(paper) -> None:
    grid = build_grid(paper)
    assert grid.can == (None,)
    assert grid.data_bitrate == (None,)
    assert len(grid.points()) == 14
    assert not any(point_scenario(paper, p).fd for p in grid.points())


def test_a_data_bitrate_needs_fd_points(paper) -> None:
    with pytest.raises(CanConsensusError, match="data_bitrate: needs CAN FD points"):
        build_grid(paper, {"data_bitrate": (M2,)})
    with pytest.raises(CanConsensusError, match="data_bitrate: needs CAN FD points"):
        build_grid(paper, {"can": ("classic",), "data_bitrate": (M2,)})
    fd_base = paper.with_overrides(extra={"can": {"fd": True}})
    grid = build_grid(fd_base, {"data_bitrate": (M5,)})  # the scenario's own FD
    assert point_scenario(fd_base, grid.points()[0]).data_bitrate == M5
    no_brs = paper.with_overrides(extra={"can": {"brs": False}})
    with pytest.raises(CanConsensusError, match=r"can\.brs = false"):
        build_grid(no_brs, {"can": ("fd",), "data_bitrate": (M2, M5)})
    with pytest.raises(CanConsensusError, match="can: unknown mode 'flexray'"):
        SweepGrid(quantizers=("adaptive",), state_bits=(8,), periods=(0.01,),
                  can=("flexray",))
    with pytest.raises(CanConsensusError, match=r"data_bitrate: must hold integers in 1000\.\."):
        SweepGrid(quantizers=("adaptive",), state_bits=(8,), periods=(0.01,), can=("fd",),
                  data_bitrate=(10,))
    # below the nominal bitrate with BRS: the scenario says so, naming the point
    point = build_grid(paper, {"can": ("fd",), "data_bitrate": (250_000,)}).points()[0]
    with pytest.raises(ScenarioError, match=r"sweep point .* fd data=250kbit/s .*data_bitrate"):
        point_scenario(paper, point)


# --------------------------------------------------------------------------- the rows


@pytest.mark.slow
def test_fd_keeps_the_trajectory_and_trades_bits_for_time(fd_sweep) -> None:
    _, outcome = fd_sweep
    rows = outcome.rows
    assert outcome.total == 6
    assert not outcome.failed
    assert [(r["quantizer"], r["can"], r["data_bitrate"]) for r in rows] == [
        ("adaptive", "classic", None), ("adaptive", "fd", M2), ("adaptive", "fd", M5),
        (FLOAT32, "classic", None), (FLOAT32, "fd", M2), (FLOAT32, "fd", M5)]
    for classic, fd2, fd5 in (rows[:3], rows[3:]):
        for fd in (fd2, fd5):
            assert fd["overruns"] == 0  # no frame late: the same steps, the same states
            differ = {k for k, v in classic.items() if k not in TRAFFIC and fd[k] != v}
            assert not differ, differ
            assert fd[sweep.ERROR_KEY] == classic[sweep.ERROR_KEY]
            assert fd["rms_position_error"] == classic["rms_position_error"]
            assert fd["frames"] == classic["frames"] == fd["fd_frames"]
            # FD frames are longer (a 17-bit CRC, stuff-bit count, the FDF/BRS/ESI bits) ...
            assert fd["wire_bits"] > classic["wire_bits"]
            assert fd["bits_per_second"] > classic["bits_per_second"]
            # ... but their data phases go faster
            assert fd["bus_time_s"] < classic["bus_time_s"]
            assert fd["bus_load"] < classic["bus_load"]
            assert fd["backbone_bus_load"] < classic["backbone_bus_load"]
            assert fd["wire_bits_nominal"] + fd["wire_bits_data"] == fd["wire_bits"]
            assert fd["bus_time_s"] == pytest.approx(
                fd["wire_bits_nominal"] / fd["bitrate"]
                + fd["wire_bits_data"] / fd["data_bitrate"])
        # the data bitrate changes the time, not the bits
        assert fd2["wire_bits"] == fd5["wire_bits"]
        assert fd5["bus_time_s"] < fd2["bus_time_s"]
        assert classic["fd"] is False
        assert classic["fd_frames"] == 0
        assert classic["wire_bits_data"] == 0
        assert classic["wire_bits_nominal"] == classic["wire_bits"]
        assert classic["bus_time_s"] == pytest.approx(classic["wire_bits"] / classic["bitrate"])
    for r in rows:  # the bus load is time on the wire over the run
        assert r["bus_load"] == pytest.approx(r["bus_time_s"] / r["wire_duration_s"])
        assert 0 < r["backbone_bus_load"] < r["bus_load"]


@pytest.mark.slow
def test_results_carry_the_can_columns_and_the_bus_load_front(fd_sweep) -> None:
    out, outcome = fd_sweep
    with (out / "results.csv").open(encoding="utf-8") as f:
        table = list(csv.DictReader(f))
    header = list(table[0])
    for col in ("can", "data_bitrate", "bus_time_s", "wire_bits_nominal", "wire_bits_data",
                "wire_duration_s", "bus_load", "backbone_bus_load"):
        assert col in header, col
    assert header.index("can") < header.index("duration_s")  # a parameter
    assert [r["can"] for r in table] == ["classic", "fd", "fd"] * 2
    assert [r["data_bitrate"] for r in table] == ["", str(M2), str(M5)] * 2
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert (results["x"], results["cost"]) == ("bus-load", "bus_load")
    assert results["grid"]["can"] == ["classic", "fd"]
    rows = outcome.rows
    assert results["pareto_front"] == [rows[i]["point_id"] for i in front_indices(rows,
                                                                                  "bus_load")]
    # Same errors: on time the fastest FD points dominate, on bits the classic ones.
    assert {rows[i]["data_bitrate"] for i in front_indices(rows, "bus_load")} == {M5}
    assert {rows[i]["can"] for i in front_indices(rows, "bits_per_second")} == {"classic"}
    text = (out / "pareto.txt").read_text("utf-8")
    assert text.startswith("Pareto front: bus_load (time on the wire over the run)")
    assert " fd 5M " in text
    assert front_table(rows).startswith("Pareto front: bits_per_second (total, on the wire)")
    png = (out / "pareto.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    assert len(png) > 10_000


@pytest.mark.slow
def test_the_headline_says_bus_load_and_compares_on_one_can_setup(fd_sweep) -> None:
    _, outcome = fd_sweep
    head = outcome.headline
    assert head["cost"] == "bus_load"
    assert head["backbone_cost"] == "backbone_bus_load"
    assert head["reached"] is True
    # cheapest in time: both on FD at 5 Mbit/s, like for like
    assert (head["can"], head["data_bitrate"]) == ("fd", M5)
    assert head["adaptive"]["data_bitrate"] == head[FLOAT32]["data_bitrate"] == M5
    assert head["ratio"] == pytest.approx(
        head["adaptive"]["bus_load"] / head[FLOAT32]["bus_load"])
    assert "on CAN FD (data 5 Mbit/s)" in head["message"]
    assert "bus load" in head["message"]
    assert "(time on the wire)" in head["message"]
    assert len(head["by_period"]) == 3  # h = 0.02 s on classic, fd 2M and fd 5M
    bits = headline(outcome.rows, 5.0)
    assert (bits["cost"], bits["can"]) == ("bits_per_second", "classic")
    assert "on classic CAN" in bits["message"]
    assert "bit/s on the wire" in bits["message"]
    with pytest.raises(ParameterError, match="x axis 'time'"):
        front_table(outcome.rows, x="time")


@pytest.mark.slow
def test_classic_only_rows_keep_the_old_headline(fd_sweep) -> None:
    _, outcome = fd_sweep
    classic = [r for r in outcome.rows if r["can"] == "classic"]
    message = headline(classic, 5.0)["message"]
    assert " on " not in message.split(":")[1]  # "at h = 0.02 s: adaptive ..."
    assert "bit/s on the wire, ratio" in message


# --------------------------------------------------------------------------- CLI and study


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--can", "classic,flexray"], "argument --can: unknown CAN mode 'flexray'"),
        (["--can", ","], "argument --can: expected a comma-separated list of CAN modes"),
        (["--data-bitrate", "2M"], "argument --data-bitrate: not an integer bitrate"),
        (["--data-bitrate", "2000000,10"], "argument --data-bitrate: must be in 1000..15000000"),
        (["--x", "time"], "argument --x: invalid choice: 'time'"),
    ],
)
def test_bad_flags_are_one_line(
    main_line: MainLine, tmp_path: Path, args: list[str], expected: str
) -> None:
    code, line = main_line("sweep", "paper", "--out", str(tmp_path / "o"), *args)
    assert code == 2
    assert expected in line
    assert not (tmp_path / "o").exists()


def test_data_bitrate_without_fd_is_one_line(main_line: MainLine, tmp_path: Path) -> None:
    code, line = main_line("sweep", "paper", "--data-bitrate", "2000000",
                           "--out", str(tmp_path / "o"))
    assert code == 1
    assert "data_bitrate: needs CAN FD points" in line
    assert not (tmp_path / "o").exists()


def test_flags_parse() -> None:
    from canconsensus.cli.main import build_parser

    args = build_parser().parse_args(["sweep", "--can", "classic,FD", "--data-bitrate",
                                      "2000000, 5000000", "--x", "bus-load"])
    assert args.can == ("classic", "fd")
    assert args.data_bitrate == (M2, M5)
    assert args.x_axis == "bus-load"
    assert build_parser().parse_args(["sweep"]).x_axis is None  # the study's, else bits


def test_study_file_with_can_axes(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text('[sweep]\ncan = ["classic", "fd"]\ndata_bitrate = [2000000, 5000000]\n'
                     'x = "bus-load"\n', encoding="utf-8")
    assert load_study(study) == {"can": ("classic", "fd"), "data_bitrate": (M2, M5),
                                 "x": "bus-load"}
    single = tmp_path / "single.toml"
    single.write_text('[sweep]\ncan = "fd"\ndata_bitrate = 5000000\n', encoding="utf-8")
    assert load_study(single) == {"can": ("fd",), "data_bitrate": (M5,)}
    for body, message in (
        ('can = ["ttcan"]', "sweep.can: must hold 'classic' or 'fd', got 'ttcan'"),
        ("data_bitrate = [2.5e6]", "sweep.data_bitrate: must hold integers in 1000..15000000"),
        ("data_bitrate = [true]", "sweep.data_bitrate: must hold integers"),
        ('x = "bytes"', "sweep.x: must be one of bits, bus-load, got 'bytes'"),
    ):
        bad = tmp_path / "bad.toml"
        bad.write_text(f"[sweep]\n{body}\n", encoding="utf-8")
        with pytest.raises(ScenarioError, match=f"bad.toml: {message}"):
            load_study(bad)


@pytest.mark.slow
def test_cli_study_with_can_axes_end_to_end(tmp_path: Path, capsys) -> None:
    study = tmp_path / "study.toml"
    study.write_text('[sweep]\nscenario = "paper"\nquantizers = ["adaptive"]\n'
                     'state_bits = [8]\nperiod = 0.02\nduration = 0.5\n'
                     'can = ["classic", "fd"]\ndata_bitrate = [2000000, 5000000]\n'
                     'x = "bus-load"\n', encoding="utf-8")
    out = tmp_path / "sweep"
    assert main(["sweep", "--study", str(study), "--out", str(out), "--jobs", "1",
                 "--no-plots"]) == 0
    printed = capsys.readouterr()
    assert "3 grid entries" in printed.err
    assert printed.out.startswith("Pareto front: bus_load")
    assert "3 points: 3 ran" in printed.out
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert [r["data_bitrate"] for r in results["rows"]] == [None, M2, M5]
    assert results["x"] == "bus-load"
    # the flag overrides the study's x
    assert main(["sweep", "--study", str(study), "--out", str(out), "--x", "bits",
                 "--no-plots"]) == 0
    printed = capsys.readouterr()
    assert printed.out.startswith("Pareto front: bits_per_second")
    assert "3 resumed" in printed.out
    assert all(math.isfinite(r["bus_load"]) for r in results["rows"])
