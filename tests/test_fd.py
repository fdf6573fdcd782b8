"""CAN FD end to end: the scenario and flags, the DBC, the frames on the virtual and the
timed bus, the wire figures, the logs and their replay, and foreign FD captures."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import can
import canmatrix.formats
import cantools
import pytest

from canconsensus.cli.main import main
from canconsensus.errors import CanConsensusError, DbcError, ScenarioError
from canconsensus.network.dbc import build_database, load_database
from canconsensus.network.wire import message_frame_bits
from canconsensus.scenario.model import load_scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim
from canconsensus.sim.reference import run_reference
from canconsensus.studies.replay import replay

DATA = Path(__file__).parent / "data"
PYTHON_CAN_FD = DATA / "python_can_fd"  # python-can's own FD test logs (its LICENSE there)
FD_KEYS = ("fd", "data_bitrate", "wire_bits", "wire_bits_nominal", "wire_bits_data",
           "bus_time_s", "bus_load", "peak_bus_load")


@pytest.fixture(scope="module")
def short_fd() -> Any:
    return load_scenario("paper").with_overrides(
        duration_s=2.0, extra={"can": {"fd": True, "data_bitrate": 2_000_000}})


def read_all(path: Path) -> list[can.Message]:
    with can.LogReader(str(path)) as reader:
        return list(reader)


def run_folder(tmp_path: Path, *args: str) -> dict[str, Any]:
    assert main(["run", "paper", "--duration", "2", "--no-plots", "--out", str(tmp_path),
                 *args]) == 0
    return dict(json.loads((tmp_path / "summary.json").read_text("utf-8")))


# --------------------------------------------------------------------- scenario and DBC


def test_the_can_section_and_its_checks() -> None:
    s = load_scenario("paper")
    assert (s.fd, s.data_bitrate, s.brs) == (False, 2_000_000, True)
    with pytest.raises(ScenarioError, match=r"can\.fd: must be true or false"):
        s.with_overrides(extra={"can": {"fd": "yes"}})
    with pytest.raises(ScenarioError, match=r"can\.data_bitrate: must be >= can\.bitrate"):
        s.with_overrides(extra={"can": {"fd": True, "data_bitrate": 250_000}})
    with pytest.raises(ScenarioError, match=r"can\.data_bitrate: must be an integer"):
        s.with_overrides(extra={"can": {"data_bitrate": 99_000_000}})


def test_the_fd_dbc_reads_as_fd_in_cantools_and_canmatrix(short_fd: Any, tmp_path: Path) -> None:
    path = tmp_path / "fd.dbc"
    path.write_text(build_database(short_fd).as_dbc_string(), encoding="utf-8")
    text = path.read_text("utf-8")
    assert 'BA_ "BusType" "CAN FD";' in text
    assert "VFrameFormat" in text
    db = cantools.database.load_file(str(path))
    assert db.messages
    assert all(m.is_fd for m in db.messages)
    (matrix,) = canmatrix.formats.loadp(str(path)).values()
    assert len(matrix.frames) == len(db.messages)
    assert all(frame.is_fd for frame in matrix.frames)
    # the classic scenario's DBC stays classic, and a DBC of the other kind is refused
    classic = load_scenario("paper").with_overrides(duration_s=2.0)
    assert not any(m.is_fd for m in build_database(classic).messages)
    with pytest.raises(DbcError, match="SYNC is a CAN FD frame; the scenario runs classic CAN"):
        load_database(path, classic)
    assert load_database(path, short_fd) is not None


def test_data_bitrate_without_fd_is_one_clear_error() -> None:
    with pytest.raises(CanConsensusError, match="--data-bitrate 2000000: needs CAN FD"):
        BusConfig(kwargs={"data_bitrate": 2_000_000}).agreed(load_scenario("paper"))


@pytest.mark.parametrize(("argv", "line"), [
    (["--fd", "--data-bitrate", "100000"],
     "--data-bitrate 100000 (sets can.data_bitrate of paper.toml): must be >= can.bitrate"),
    (["--fd", "--data-bitrate", "0"],
     "--data-bitrate 0 (sets can.data_bitrate of paper.toml): must be an integer in"),
])
@pytest.mark.slow
def test_a_bad_data_bitrate_flag_names_the_flag(
    argv: list[str], line: str, tmp_path: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    """The user typed --data-bitrate, not can.data_bitrate: the one line names the flag."""
    assert main(["run", "paper", *argv, "--out", str(tmp_path / "o")]) != 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1, err
    assert line in err
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------ live runs


@pytest.mark.parametrize("bus", ["virtual", "timed"])
def test_fd_run_sends_fd_frames_and_measures_both_phases(short_fd: Any, bus: str) -> None:
    config = BusConfig(bus, bitrate=500_000) if bus == "timed" else BusConfig()
    sim, nodes = run_cosim(short_fd, bus=config)
    traffic = nodes["logger"]["traffic"]
    assert traffic["fd"] is True
    assert traffic["fd_frames"] == traffic["frames"]
    assert traffic["data_bitrate"] == 2_000_000
    assert traffic["wire_bits"] == traffic["wire_bits_nominal"] + traffic["wire_bits_data"]
    assert traffic["wire_bits_data"] > traffic["wire_bits_nominal"] > 0
    expected_time = (traffic["wire_bits_nominal"] / 500_000
                     + traffic["wire_bits_data"] / 2_000_000)
    assert traffic["bus_time_s"] == pytest.approx(expected_time, rel=1e-12)
    assert traffic["bus_load"] == pytest.approx(
        traffic["bus_time_s"] / traffic["wire_duration_s"], rel=1e-12)
    for figures in [*traffic["by_class"].values(), *traffic["by_channel"].values()]:
        assert figures["wire_bits"] == figures["wire_bits_nominal"] + figures["wire_bits_data"]
        assert figures["bus_time_s"] > 0
    # same codewords, so the reference's trajectory, bit for bit (no frame is late)
    ref = run_reference(short_fd)
    assert sim.trajectory.x1.tobytes() == ref.trajectory.x1.tobytes()
    assert sim.trajectory.x2.tobytes() == ref.trajectory.x2.tobytes()


def test_fd_is_faster_on_the_wire_than_classic_for_the_same_frames(short_fd: Any) -> None:
    classic = load_scenario("paper").with_overrides(duration_s=2.0)
    fd = run_cosim(short_fd)[1]["logger"]["traffic"]
    cl = run_cosim(classic)[1]["logger"]["traffic"]
    assert fd["frames"] == cl["frames"]
    assert cl["wire_bits_data"] == 0
    assert cl["bus_time_s"] == pytest.approx(
        cl["wire_bits"] / 500_000)
    # FD frames carry more bits (a longer header and CRC) but take less time
    assert fd["wire_bits"] > cl["wire_bits"]
    assert fd["bus_time_s"] < cl["bus_time_s"]


def test_run_fd_on_the_timed_bus_and_replay_its_logs(tmp_path: Path) -> None:
    live = run_folder(tmp_path / "run", "--bus", "timed", "--bitrate", "500000", "--fd",
                      "--data-bitrate", "2000000")
    assert live["fd"] is True
    assert live["bus_load"] == live["bus_time_s"] / live["wire_duration_s"]
    lines = (tmp_path / "run" / "run.log").read_text("utf-8").splitlines()
    assert lines
    assert all("##1" in line for line in lines)
    scenario = load_scenario("paper").with_overrides(duration_s=2.0,
                                                      extra={"can": {"fd": True}})
    for name in ("run.log", "run.mcap"):  # the MCAP log holds its scenario; candump none
        got = replay(tmp_path / "run" / name, scenario=scenario if name == "run.log" else None)
        for key in (*FD_KEYS, "frames", "bits_per_second", "by_class",
                    "final_position_error"):
            if key == "peak_bus_load":
                continue  # the timed bus stamps frames at their ends; logs keep that
            assert got[key] == live[key], (name, key)


@pytest.mark.parametrize("fmt", ["asc", "blf", "csv"])
@pytest.mark.slow
def test_fd_frames_survive_every_log_format(tmp_path: Path, fmt: str) -> None:
    live = run_folder(tmp_path / "run", "--fd", "--log-format", fmt)
    frames = read_all(tmp_path / "run" / f"run.{fmt}")
    assert len(frames) == live["frames"]
    if fmt != "csv":  # python-can's CSV format has no FD flags
        assert all(m.is_fd and m.bitrate_switch for m in frames)
        got = replay(tmp_path / "run" / f"run.{fmt}", scenario=load_scenario("paper")
                     .with_overrides(duration_s=2.0, extra={"can": {"fd": True}}))
        assert got["wire_bits_data"] == live["wire_bits_data"]
        assert got["bus_time_s"] == live["bus_time_s"]


# --------------------------------------------------------------------- foreign logs


@pytest.mark.parametrize("name", sorted(p.name for p in PYTHON_CAN_FD.glob("test_*")))
def test_python_cans_fd_test_logs_replay_with_every_frame_counted(name: str) -> None:
    path = PYTHON_CAN_FD / name
    frames = read_all(path)
    got = replay(path)
    assert got["frames"] == len(frames)
    assert got["malformed_frames"] == 0
    assert got["wire_bits"] > 0
    assert got["unknown_frames"] + sum(
        c["frames"] for k, c in got["by_class"].items() if k != "OTHER") == len(frames)
    fd = [m for m in frames if m.is_fd and not m.is_remote_frame]
    assert got["fd_frames"] == len(fd)
    if any(m.bitrate_switch for m in fd):
        assert got["wire_bits_data"] > 0


def test_a_wide_id_marked_standard_counts_as_the_extended_frame_it_must_be() -> None:
    """python-can's BLF FD test logs hold ID 0x4444444 marked standard: on the wire such
    an ID exists only as an extended frame, and is measured as one."""
    msg = read_all(PYTHON_CAN_FD / "test_CanFdMessage.blf")[0]
    assert not msg.is_extended_id
    assert msg.arbitration_id > 0x7FF
    got = replay(PYTHON_CAN_FD / "test_CanFdMessage.blf")
    wide = can.Message(arbitration_id=msg.arbitration_id, is_extended_id=True, data=msg.data,
                       is_fd=True, bitrate_switch=msg.bitrate_switch,
                       error_state_indicator=msg.error_state_indicator)
    assert got["wire_bits"] == 2 * message_frame_bits(wide).total
    assert not math.isnan(got["bus_time_s"])


@pytest.mark.multiprocess
@pytest.mark.slow
def test_fd_with_one_process_per_node_equals_the_one_process_run(tmp_path: Path) -> None:
    """--fd reaches every node process (the scenario file they read says so)."""
    one = run_folder(tmp_path / "one", "--fd")
    many = run_folder(tmp_path / "many", "--fd", "--processes")
    assert many["fd"] is True
    assert many["fd_frames"] == many["frames"] == one["frames"]
    for key in ("wire_bits", "wire_bits_data", "bus_time_s", "final_position_error"):
        assert many[key] == one[key], key
