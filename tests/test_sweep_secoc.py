"""Tests for the sweep's ``secoc`` axis: SecOC points run CAN FD with study keys drawn from
their seed; each is paired with its twin without SecOC, whose trajectory it keeps (nothing
is rejected in an attack-free run) at the authenticator's wire cost, which the secoc cost
line reports."""

from __future__ import annotations

import csv
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from canconsensus.cli.main import build_parser, main
from canconsensus.consensus.roles import sending_nodes
from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.studies import sweep
from canconsensus.studies.sweep import (
    FLOAT32,
    SweepGrid,
    SweepPoint,
    build_grid,
    load_study,
    point_scenario,
    run_sweep,
    secoc_cost,
    secoc_cost_text,
)
from canconsensus.studies.sweep.front import front_table
from canconsensus.studies.sweep.point import study_keys
from canconsensus.studies.sweep.secoc_cost import ACCURACY_KEYS, secoc_pairs

if TYPE_CHECKING:
    from conftest import MainLine

# Adaptive (8-bit states) and float32 on CAN FD, each without and with SecOC: 4 points of
# 0.5 s at h = 0.02 s (25 steps each). The virtual bus: every frame arrives at once, so
# a longer frame is never late and the pairs' trajectories are equal by construction
# (test_secoc_on_the_timed_bus checks the default bus).
SECOC_AXES: dict[str, Any] = {"quantizers": ("adaptive", FLOAT32), "state_bits": (8,),
                              "periods": (0.02,), "duration_s": 0.5, "can": ("fd",),
                              "secoc": (False, True)}
BUS = "virtual"
# What SecOC may change in a row: its own parameters and the wire's figures.
WIRE = {"point_id", "secoc", "secoc_mac_bits", "secoc_freshness_bits", "secoc_rejected",
        "wall_time_s", "bits_per_second", "backbone_bits_per_second",
        "plant_io_bits_per_second", "sync_bits_per_second", "state_bits_per_second",
        "cmd_bits_per_second", "sensor_bits_per_second", "payload_bits_per_second",
        "information_bits_per_second", "wire_bits", "wire_bits_nominal", "wire_bits_data",
        "bus_time_s", "bus_load", "backbone_bus_load", "peak_bus_load", "timing_delay_s",
        "timing_utilisation"}
AUTHENTICATOR_BITS = 24 + 8


@pytest.fixture(scope="module")
def secoc_sweep(paper, tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("secoc") / "sweep"
    outcome = run_sweep(paper, build_grid(paper, SECOC_AXES), out, jobs=1, bus=BUS,
                        target_error=5.0)  # 0.5 s: nothing settles yet
    return out, outcome


def strip_wall(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: v for k, v in r.items() if k != "wall_time_s"} for r in rows]


# --------------------------------------------------------------------------- the grid


def test_secoc_points_run_fd_and_there_is_no_classic_secoc_point(paper) -> None:
    grid = build_grid(paper, {"quantizers": ("adaptive",), "state_bits": (8,),
                              "periods": (0.02,), "can": ("classic", "fd"),
                              "secoc": (False, True)})
    points = grid.points()
    assert [(p.can, p.secoc) for p in points] == [("classic", False), ("fd", False),
                                                  ("fd", True)]
    assert points[2].label() == "adaptive 8b h=0.02 fd secoc seed=0"
    assert points[1].label() == "adaptive 8b h=0.02 fd no-secoc seed=0"
    classic, fd, on = (point_scenario(paper, p) for p in points)
    assert (classic.fd, classic.secoc) == (False, None)
    assert (fd.fd, fd.secoc) == (True, None)
    assert on.fd is True
    assert (on.secoc.mac_bits, on.secoc.freshness_bits) == (24, 8)
    ids = [sweep.point_id(s) for s in (classic, fd, on)]
    assert ids[0].startswith("adaptive-8b-h0.02-")
    assert ids[1].startswith("adaptive-8b-h0.02-fd2M-")
    assert "secoc" not in ids[1]
    assert ids[2].startswith("adaptive-8b-h0.02-fd2M-secoc-")
    # the off point is the point without the axis: the same scenario, the same id
    plain = build_grid(paper, {"quantizers": ("adaptive",), "state_bits": (8,),
                               "periods": (0.02,), "can": ("fd",)}).points()[0]
    assert sweep.point_id(point_scenario(paper, plain)) == ids[1]
    assert grid.as_dict()["secoc"] == [False, True]


def test_secoc_without_a_can_axis_runs_every_point_on_fd(paper) -> None:
    grid = build_grid(paper, {"quantizers": ("adaptive",), "secoc": (False, True)})
    assert grid.can == ("fd",)  # the off points too: like for like
    scenarios = [point_scenario(paper, p) for p in grid.points()]
    assert [(s.fd, s.secoc is not None) for s in scenarios] == [(True, False), (True, True)]
    # secoc on alone, on a classic scenario: FD
    only = build_grid(paper, {"secoc": (True,)}).points()
    assert [point_scenario(paper, p).fd for p in only] == [True]
    # an FD scenario keeps its own CAN setup (no can axis added)
    fd_base = paper.with_overrides(extra={"can": {"fd": True}})
    assert build_grid(fd_base, {"secoc": (False, True)}).can == (None,)
    # SecOC and a data bitrate: the on point is FD, so the rate applies
    rated = build_grid(paper, {"secoc": (True,), "data_bitrate": (5_000_000,)}).points()
    assert point_scenario(paper, rated[0]).data_bitrate == 5_000_000
    # the default grid has no secoc axis
    assert build_grid(paper).secoc == (None,)
    assert all(point_scenario(paper, p).secoc is None for p in build_grid(paper).points())


def test_secoc_on_with_classic_can_only_is_an_error(paper) -> None:
    with pytest.raises(CanConsensusError, match="secoc: SecOC points run CAN FD"):
        build_grid(paper, {"can": ("classic",), "secoc": (True,)})
    with pytest.raises(CanConsensusError, match="secoc: SecOC points run CAN FD"):
        SweepGrid(quantizers=("adaptive",), state_bits=(8,), periods=(0.01,),
                  can=("classic",), secoc=(False, True))
    with pytest.raises(CanConsensusError, match="secoc: must hold true or false"):
        SweepGrid(quantizers=("adaptive",), state_bits=(8,), periods=(0.01,),
                  secoc=("on",))  # type: ignore[arg-type]
    with pytest.raises(CanConsensusError, match="secoc: needs at least one value"):
        SweepGrid(quantizers=("adaptive",), state_bits=(8,), periods=(0.01,), secoc=())
    point = SweepPoint("adaptive", 8, 0.01, can="classic", secoc=True)
    with pytest.raises(CanConsensusError, match=r"sweep point .* secoc .*SecOC needs CAN FD"):
        point_scenario(paper, point)
    # secoc off with classic CAN is fine: it is the plain classic point
    off = point_scenario(paper, SweepPoint("adaptive", 8, 0.01, can="classic", secoc=False))
    assert (off.fd, off.secoc) == (False, None)


def test_an_on_point_keeps_the_scenarios_own_secoc_widths(paper) -> None:
    own = paper.with_overrides(extra={"can": {"fd": True},
                                      "protection": {"secoc": {"mac_bits": 32,
                                                               "freshness_bits": 8}}})
    grid = build_grid(own, {"secoc": (False, True)})
    off, on = (point_scenario(own, p) for p in grid.points())
    assert off.secoc is None
    assert (on.secoc.mac_bits, on.secoc.freshness_bits) == (32, 8)
    # not swept: the scenario's own SecOC, keys and all
    as_is = point_scenario(own, build_grid(own, {"quantizers": ("adaptive",)}).points()[0])
    assert as_is.secoc is not None
    assert study_keys(as_is) is not None


def test_study_keys_come_from_the_seed(paper) -> None:
    on = point_scenario(paper, SweepPoint("adaptive", 8, 0.02, can="fd", secoc=True))
    keys = study_keys(on)
    assert keys is not None
    assert list(keys) == sending_nodes(on.graph.n_agents)
    assert all(len(k) == 16 for k in keys.values())
    assert len(set(keys.values())) == len(keys)
    assert study_keys(on) == keys  # the same every time ...
    # ... in every process and on every machine (random.Random hashes a str seed with
    # SHA-512): pinned, since the wire bits depend on them
    assert keys["plant"].hex() == _PLANT_KEY_SEED_0
    other = point_scenario(paper, SweepPoint("adaptive", 8, 0.02, seed=1, can="fd",
                                             secoc=True))
    assert study_keys(other) != keys
    assert study_keys(point_scenario(paper, SweepPoint("adaptive", 8, 0.02))) is None


# random.Random("canconsensus-sweep-keys-0").randbytes(16): the plant's key at seed 0
_PLANT_KEY_SEED_0 = "4336b26b76ab098af3a16477a97aac89"


# --------------------------------------------------------------------------- the cost


def _row(pid: str, secoc: bool, bits: float, load: float, err: float = 1.0,
         **over: Any) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(sweep.point.PARAM_COLUMNS)
    row.update({"point_id": pid, "quantizer": "adaptive", "state_bits": 12,
                "control_period_s": 0.01, "seed": 0, "can": "fd", "data_bitrate": 2_000_000,
                "bus": "timed", "secoc": secoc, "secoc_mac_bits": 24 if secoc else None,
                "secoc_freshness_bits": 8 if secoc else None,
                "bits_per_second": bits, "bus_load": load, "frames": 100,
                "wire_bits": bits, "secoc_rejected": 0 if secoc else None,
                **dict.fromkeys(ACCURACY_KEYS, err)})
    row.update(over)
    return row


def test_the_cost_line_from_rows() -> None:
    rows = [_row("a", False, 100_000, 0.10), _row("b", True, 125_000, 0.11),
            _row("c", False, 50_000, 0.05, control_period_s=0.02),
            _row("d", True, 60_000, 0.06, err=2.0, control_period_s=0.02),
            _row("e", True, 70_000, 0.07, state_bits=4)]  # no twin
    assert secoc_pairs(rows) == [(0, 1), (2, 3)]
    cost = secoc_cost(rows)
    assert cost is not None
    first, second = cost["pairs"]
    assert (first["off"], first["on"]) == ("a", "b")
    assert first["bits_per_second_added"] == 25_000
    assert first["bits_per_second_added_share"] == pytest.approx(0.25)
    assert first["bus_load_added"] == pytest.approx(0.01)
    assert first["bus_load_added_share"] == pytest.approx(0.10)
    assert first["wire_bits_per_frame_added"] == pytest.approx(250.0)
    assert first["same_accuracy"] is True
    assert second["same_accuracy"] is False
    assert cost["same_accuracy"] is False
    assert cost["headline"] == first
    assert cost["range"]["bits_per_second_added"] == [10_000, 25_000]
    assert cost["message"] == secoc_cost_text(cost)
    assert cost["message"] == (
        "secoc cost: authenticating every frame (24-bit MAC, 8-bit freshness) costs "
        "25,000 bit/s (+25.0%) and +10.0% bus time (bus load 10.00% -> 11.00%) at the same "
        "accuracy (adaptive 12-bit states, h = 0.01 s, CAN FD (data 2 Mbit/s))\n"
        "  over 2 pairs (1 at the same accuracy): 10,000..25,000 bit/s (+20.0%..+25.0%), "
        "+10.0%..+20.0% bus time")
    # the headline's adaptive point picks its pair
    head = {"adaptive": {"point_id": "c", "quantizer": "adaptive", "state_bits": 12},
            "control_period_s": 0.02}
    chosen = secoc_cost(rows, head)["headline"]  # type: ignore[index]
    assert chosen["off"] == "c"
    assert "but the accuracy differs (tail position error 1 m without, 2 m with SecOC)" in (
        secoc_cost_text(secoc_cost(rows, head)) or "")
    # ... or the pair of its design on FD when it runs classic CAN
    classic_head = {"adaptive": {"point_id": "x", "quantizer": "adaptive", "state_bits": 12,
                                 "event_triggered": None, "omega": None, "seed": 0},
                    "control_period_s": 0.01}
    assert secoc_cost(rows, classic_head)["headline"]["off"] == "a"  # type: ignore[index]
    # no SecOC row: no cost; SecOC rows without twins: say so
    assert secoc_cost(rows[::2][:2]) is None
    assert secoc_cost_text(None) is None
    lonely = secoc_cost([rows[4]])
    assert lonely is not None
    assert lonely["pairs"] == []
    assert lonely["message"].startswith("secoc cost: none (no SecOC point has a twin")


@pytest.mark.slow
def test_a_pair_keeps_the_trajectory_and_adds_the_authenticator(secoc_sweep) -> None:
    _, outcome = secoc_sweep
    rows = outcome.rows
    assert outcome.total == 4
    assert not outcome.failed
    assert [(r["quantizer"], r["can"], r["secoc"]) for r in rows] == [
        ("adaptive", "fd", False), ("adaptive", "fd", True),
        (FLOAT32, "fd", False), (FLOAT32, "fd", True)]
    assert secoc_pairs(rows) == [(0, 1), (2, 3)]
    for off, on in (rows[:2], rows[2:]):
        assert on["secoc_rejected"] == 0  # nothing to reject in an attack-free run
        assert off["secoc_rejected"] is None
        assert not any(k.startswith("secoc_rejected_") for k in on)  # no status counted
        assert (on["secoc_mac_bits"], on["secoc_freshness_bits"]) == (24, 8)
        assert off["secoc_mac_bits"] is None
        assert on["point_id"].split("-secoc-")[0] == off["point_id"].rsplit("-", 1)[0]
        differ = {k for k, v in off.items() if k not in WIRE and on[k] != v}
        assert not differ, differ
        for key in ACCURACY_KEYS:
            assert on[key] == off[key], key
        assert on["frames"] == off["frames"] == on["fd_frames"]
        # every frame carries 32 more bits, or more: its payload pads up to the next FD
        # length, the stuff bits vary with the MAC
        added = (on["wire_bits"] - off["wire_bits"]) / on["frames"]
        assert added >= AUTHENTICATOR_BITS
        # the DBC's signals: the payload's, then the freshness value's and the MAC's
        assert on["information_bits_per_second"] - off["information_bits_per_second"] == (
            pytest.approx(AUTHENTICATOR_BITS * on["frames"] / on["wire_duration_s"]))
        assert (on["payload_bits_per_second"] - off["payload_bits_per_second"]
                >= on["information_bits_per_second"] - off["information_bits_per_second"])
        assert on["bits_per_second"] > off["bits_per_second"]
        assert on["bus_time_s"] > off["bus_time_s"]
        assert on["bus_load"] > off["bus_load"]


@pytest.mark.slow
def test_the_cost_line_matches_the_rows(secoc_sweep) -> None:
    out, outcome = secoc_sweep
    rows = outcome.rows
    cost = outcome.secoc_cost
    assert cost == secoc_cost(rows, outcome.headline)
    assert cost is not None
    assert cost["same_accuracy"] is True
    for pair, (off, on) in zip(cost["pairs"], (rows[:2], rows[2:]), strict=True):
        assert (pair["off"], pair["on"]) == (off["point_id"], on["point_id"])
        assert pair["bits_per_second_added"] == on["bits_per_second"] - off["bits_per_second"]
        assert pair["bits_per_second_added_share"] == pytest.approx(
            on["bits_per_second"] / off["bits_per_second"] - 1)
        assert pair["bus_load_added"] == on["bus_load"] - off["bus_load"]
        assert pair["bus_load_added_share"] == pytest.approx(on["bus_load"] / off["bus_load"] - 1)
        assert pair["wire_bits_per_frame_added"] == pytest.approx(
            (on["wire_bits"] - off["wire_bits"]) / on["frames"])
        assert pair["secoc_rejected"] == 0
    # the headline's adaptive point (cheapest: without SecOC) picks the adaptive pair
    assert outcome.headline["adaptive"]["point_id"] == rows[0]["point_id"]
    head = cost["headline"]
    assert head == cost["pairs"][0]
    off, on = rows[:2]
    message = cost["message"]
    assert message.startswith("secoc cost: authenticating every frame (24-bit MAC, 8-bit "
                              "freshness) costs "
                              f"{on['bits_per_second'] - off['bits_per_second']:,.0f} bit/s "
                              f"({on['bits_per_second'] / off['bits_per_second'] - 1:+.1%}) "
                              f"and {on['bus_load'] / off['bus_load'] - 1:+.1%} bus time "
                              f"(bus load {off['bus_load']:.2%} -> {on['bus_load']:.2%}) at "
                              "the same accuracy (adaptive 8-bit states, h = 0.02 s, CAN FD "
                              "(data 2 Mbit/s))")
    assert "over 2 pairs (2 at the same accuracy)" in message
    # in results.json, pareto.txt and the CLI's table (after the headline)
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert results["secoc_cost"] == json.loads(json.dumps(cost))
    assert results["grid"]["secoc"] == [False, True]
    text = (out / "pareto.txt").read_text("utf-8")
    assert text == front_table(rows, outcome.headline)
    lines = text.splitlines()
    assert lines.index(message.splitlines()[0]) == next(
        i for i, line in enumerate(lines) if line.startswith("headline:")) + 1
    assert " secoc " in lines[1]  # the table's column
    # the headline compares like with like: with SecOC and without are separate entries
    assert [e.get("secoc") for e in outcome.headline["by_period"]] == [False, True]
    assert "without SecOC" in outcome.headline["message"]


@pytest.mark.slow
def test_results_carry_the_secoc_columns(secoc_sweep) -> None:
    out, _ = secoc_sweep
    with (out / "results.csv").open(encoding="utf-8") as f:
        table = list(csv.DictReader(f))
    header = list(table[0])
    for col in ("secoc", "secoc_mac_bits", "secoc_freshness_bits", "secoc_rejected"):
        assert col in header, col
    assert header.index("secoc") < header.index("duration_s")  # a parameter
    assert [r["secoc"] for r in table] == ["False", "True"] * 2
    assert [r["secoc_rejected"] for r in table] == ["", "0"] * 2
    assert [r["secoc_mac_bits"] for r in table] == ["", "24"] * 2


@pytest.mark.slow
def test_same_grid_twice_gives_the_same_rows(paper, secoc_sweep, tmp_path: Path) -> None:
    _, first = secoc_sweep
    again = run_sweep(paper, build_grid(paper, SECOC_AXES), tmp_path / "again", jobs=2,
                      bus=BUS, target_error=5.0, plots=False)
    assert again.ran == 4  # run again, not resumed
    assert strip_wall(again.rows) == strip_wall(first.rows)
    assert again.secoc_cost == first.secoc_cost


@pytest.mark.slow
def test_the_plot_shows_the_secoc_points(secoc_sweep, tmp_path: Path) -> None:
    out, outcome = secoc_sweep
    png = (out / "pareto.png").read_bytes()
    assert png.startswith(b"\x89PNG")
    assert len(png) > 10_000
    # the rings and the off -> on arrows draw something a plot without them lacks
    plain = [dict(r, secoc=False) for r in outcome.rows]
    sweep.plot_pareto(plain, tmp_path / "plain.png", target_error=5.0)
    assert (tmp_path / "plain.png").read_bytes() != png


@pytest.mark.slow
def test_secoc_on_the_timed_bus(paper, tmp_path: Path) -> None:
    """The default bus: SecOC's longer frames still fit the period, so nothing is late
    and the pair keeps its trajectory there too."""
    axes = {**SECOC_AXES, "quantizers": ("adaptive",)}
    outcome = run_sweep(paper, build_grid(paper, axes), tmp_path / "timed", jobs=1,
                        plots=False, target_error=5.0)
    assert not outcome.failed, outcome.failed
    off, on = outcome.rows
    assert (off["bus"], on["bus"]) == ("timed", "timed")
    assert on["overruns"] == off["overruns"] == 0
    for key in ACCURACY_KEYS:
        assert on[key] == off[key], key
    assert on["secoc_rejected"] == 0
    assert (on["wire_bits"] - off["wire_bits"]) / on["frames"] >= AUTHENTICATOR_BITS
    assert outcome.secoc_cost is not None
    assert outcome.secoc_cost["same_accuracy"] is True


# --------------------------------------------------------------------------- CLI and study


def test_the_flag_parses() -> None:
    args = build_parser().parse_args(["sweep", "--secoc", "off, ON"])
    assert args.secoc == (False, True)
    assert build_parser().parse_args(["sweep", "--secoc", "on"]).secoc == (True,)
    assert build_parser().parse_args(["sweep"]).secoc is None


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["--secoc", "maybe"], "argument --secoc: expected on or off, got 'maybe'"),
        (["--secoc", ","], "argument --secoc: expected a comma-separated list of on/off"),
    ],
)
def test_bad_flags_are_one_line(
    main_line: MainLine, tmp_path: Path, args: list[str], expected: str
) -> None:
    code, line = main_line("sweep", "paper", "--out", str(tmp_path / "o"), *args)
    assert code == 2
    assert expected in line
    assert not (tmp_path / "o").exists()


def test_secoc_on_classic_can_is_one_line(main_line: MainLine, tmp_path: Path) -> None:
    code, line = main_line("sweep", "paper", "--can", "classic", "--secoc", "off,on",
                           "--out", str(tmp_path / "o"))
    assert code == 1
    assert "secoc: SecOC points run CAN FD" in line
    assert "add fd" in line
    assert not (tmp_path / "o").exists()


def test_study_file_with_a_secoc_axis(tmp_path: Path) -> None:
    study = tmp_path / "study.toml"
    study.write_text("[sweep]\nsecoc = [false, true]\n", encoding="utf-8")
    assert load_study(study) == {"secoc": (False, True)}
    single = tmp_path / "single.toml"
    single.write_text("[sweep]\nsecoc = true\n", encoding="utf-8")
    assert load_study(single) == {"secoc": (True,)}
    bad = tmp_path / "bad.toml"
    bad.write_text('[sweep]\nsecoc = ["on"]\n', encoding="utf-8")
    with pytest.raises(ScenarioError, match=re.escape(
            "bad.toml: sweep.secoc: must hold true or false, got 'on'")):
        load_study(bad)


@pytest.mark.slow
def test_cli_prints_the_cost_after_the_front(tmp_path: Path, capsys) -> None:
    out = tmp_path / "sweep"
    assert main(["sweep", "paper", "--quantizers", "adaptive", "--state-bits", "8",
                 "--period", "0.02", "--duration", "0.5", "--secoc", "off,on", "--bus", BUS,
                 "--jobs", "1", "--target-error", "5", "--out", str(out), "--no-plots"]) == 0
    printed = capsys.readouterr()
    assert "2 grid entries" in printed.err
    lines = printed.out.splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("secoc cost: "))
    assert lines[at - 1].startswith("headline: ")
    assert "at the same accuracy (adaptive 8-bit states, h = 0.02 s, CAN FD (data 2 Mbit/s))" \
        in lines[at]
    assert lines[at + 1].startswith("2 points: 2 ran")
    results = json.loads((out / "results.json").read_text("utf-8"))
    assert results["grid"]["can"] == ["fd"]  # the off point on FD too
    assert [r["secoc"] for r in results["rows"]] == [False, True]
