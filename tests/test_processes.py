"""One OS process per node, over a python-can interface that crosses processes on loopback."""

from __future__ import annotations

import contextlib
import json
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

import can
import pytest

from canconsensus.scenario.model import Scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim
from canconsensus.sim.processes import run_processes
from canconsensus.sim.reference import run_reference

if TYPE_CHECKING:
    from can.typechecking import CanFilter

pytestmark = pytest.mark.multiprocess


def _has_vcan0() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "this Python has no AF_CAN (SocketCAN) support"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return (f"this kernel has no SocketCAN ({exc.strerror}); run them in a guest "
                "that has it: tools/vcan_vm.sh .venv/bin/python -m pytest -m socketcan")
    try:
        s.bind(("vcan0",))
    except OSError:
        return "no vcan0 link (run: sudo tools/setup_vcan.sh vcan0)"
    finally:
        s.close()
    return None


VCAN_MISSING = _has_vcan0()


@pytest.mark.slow
def test_processes_over_loopback_equal_reference(tmp_path: Path, paper: Scenario) -> None:
    scenario = paper.with_overrides(duration_s=2.0)
    result, nodes = run_processes(scenario, tmp_path, log_paths=[tmp_path / "run.log"])
    assert result.mode == "processes/hub"
    assert result.trajectory.equal(run_reference(scenario).trajectory)
    assert set(nodes) == {"plant", "leader", "follower_1", "follower_2", "follower_3", "logger"}
    traffic = nodes["logger"]["traffic"]
    live = run_cosim(scenario)[1]["logger"]["traffic"]
    for key in ("frames", "wire_bits", "bits_per_second", "final_position_error"):
        assert traffic[key] == live[key], key
    assert (tmp_path / "run.log").stat().st_size > 0


@pytest.mark.slow
def test_cli_processes_writes_outputs(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "canconsensus", "run", "single", "--processes", "--duration", "1",
         "--no-plots", "--out", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mode"] == "processes/hub"
    assert summary["frames"] > 0
    assert (out / "trajectory.csv").exists()
    # nodes/ (each node's result and stderr) is the run's: listed, and taken away by a
    # later run into the folder that does not write it; a user's own folder stays
    assert "nodes" in summary["files"]
    assert (out / "nodes" / "plant.json").is_file()
    (out / "mine").mkdir()
    again = subprocess.run(
        [sys.executable, "-m", "canconsensus", "run", "single", "--duration", "1",
         "--no-plots", "--out", str(out)],
        capture_output=True, text=True, timeout=300, check=False,
    )
    assert again.returncode == 0, again.stderr
    assert not (out / "nodes").exists()
    assert (out / "mine").is_dir()
    assert "nodes" not in json.loads((out / "summary.json").read_text())["files"]


@pytest.mark.socketcan
@pytest.mark.skipif(VCAN_MISSING is not None, reason=str(VCAN_MISSING))
def test_vcan0_in_process_equals_reference(paper: Scenario) -> None:
    scenario = paper.with_overrides(duration_s=1.0)
    result, _ = run_cosim(scenario, bus=BusConfig("socketcan", "vcan0"))
    assert result.trajectory.equal(run_reference(scenario).trajectory)


@pytest.mark.socketcan
@pytest.mark.skipif(VCAN_MISSING is not None, reason=str(VCAN_MISSING))
def test_vcan0_processes_equal_reference(tmp_path: Path, paper: Scenario) -> None:
    scenario = paper.with_overrides(duration_s=1.0)
    result, _ = run_processes(scenario, tmp_path, bus=BusConfig("socketcan", "vcan0"))
    assert result.trajectory.equal(run_reference(scenario).trajectory)


@pytest.mark.slow
def test_processes_log_injected_faults_in_mcap(tmp_path: Path, paper: Scenario) -> None:
    from mcap.reader import make_reader

    scenario = paper.with_overrides(duration_s=0.5, extra={"seed": 1,
                                                           "faults": {"loss_state": 0.1}})
    log = tmp_path / "run.mcap"
    # A lost frame costs a wait of step_timeout: keep it short for the test.
    result, _ = run_processes(scenario, tmp_path, log_paths=[log], step_timeout=0.25)
    assert result.counters["frames_dropped"] > 0
    with log.open("rb") as fh:
        lost = sum(1 for _, _, m in make_reader(fh).iter_messages(topics=["/can/faults"])
                   if json.loads(m.data)["kind"] == "lost")
    assert lost == result.counters["frames_dropped"]


@contextlib.contextmanager
def _remote_server(channel: str) -> Iterator[str]:
    """A python-can-remote server on 127.0.0.1 hosting a virtual bus, as a user may run one
    (``-i remote -c ws://...``); its URL."""
    pytest.importorskip("can_remote")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "can_remote", "-H", "127.0.0.1", "-p",
                             str(port), "-i", "virtual", "-c", channel],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 30
        while True:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            assert proc.poll() is None, "python-can-remote exited"
            assert time.monotonic() < deadline, "python-can-remote did not start"
            time.sleep(0.05)
        yield f"ws://127.0.0.1:{port}/"
    finally:
        proc.terminate()
        proc.wait(10)


def _follower_filters(paper: Scenario) -> list[CanFilter]:
    from canconsensus.network.codec import FrameCodec
    from canconsensus.network.dbc import build_database
    from canconsensus.network.ids import CMD_BASE, SENSOR_BASE, SYNC_ID
    from canconsensus.sim.lockstep import acceptance_filters

    codec = FrameCodec(build_database(paper), paper)
    assert acceptance_filters("logger", None, paper, codec) is None  # it records everything
    filters = acceptance_filters("follower", 1, paper, codec)
    assert filters is not None
    wanted = {f["can_id"] for f in filters}
    assert {SYNC_ID, SENSOR_BASE + 1} <= wanted
    assert not {CMD_BASE + 1, CMD_BASE + 2, SENSOR_BASE + 2} & wanted
    return filters


def _frames_a_follower_gets(plant: can.BusABC, follower: can.BusABC) -> list[int]:
    from canconsensus.network.ids import CMD_BASE, SENSOR_BASE, SYNC_ID

    for aid in (CMD_BASE + 2, SENSOR_BASE + 2, SYNC_ID, SENSOR_BASE + 1):
        plant.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
    got = []
    while (msg := follower.recv(1.0)) is not None:
        got.append(msg.arbitration_id)
    return got


@pytest.mark.slow
def test_remote_server_forwards_a_node_only_the_frames_it_listens_to(paper: Scenario) -> None:
    """python-can-remote filters on its server only by the bus request's filters: a node's
    remote bus opens with its acceptance filters, so what it ignores never crosses the
    socket (as SocketCAN's kernel filters keep it out of the process)."""
    from canconsensus.network.ids import SENSOR_BASE, SYNC_ID
    from canconsensus.sim.nodes.base import BACKBONE

    filters = _follower_filters(paper)
    with _remote_server("test-remote-filters") as url:
        config = BusConfig("remote", url)
        assert config.filters_at_open
        follower = config.open_for(paper, filters)[BACKBONE]
        plant = config.open(url)
        try:
            got = _frames_a_follower_gets(plant, follower)
        finally:
            follower.shutdown()
            plant.shutdown()
    assert got == [SYNC_ID, SENSOR_BASE + 1]


@pytest.mark.slow
def test_the_hub_forwards_a_node_only_the_frames_it_listens_to(paper: Scenario) -> None:
    """The hub takes a node's filters from Node.install_filters (set_filters), as SocketCAN
    and the timed bus do, and applies them itself: what a node ignores never crosses its
    socket."""
    from canconsensus.network.ids import SENSOR_BASE, SYNC_ID
    from canconsensus.plugins.hub import HubBus
    from canconsensus.sim.nodes.base import BACKBONE
    from canconsensus.sim.processes import hub_server

    filters = _follower_filters(paper)
    with hub_server() as address:
        config = BusConfig("hub", f"{address}/test-hub-filters")
        assert not config.filters_at_open
        follower = config.open_for(paper)[BACKBONE]
        plant = config.open(config.channel)
        try:
            assert isinstance(follower, HubBus)
            assert type(follower)._apply_filters is not can.BusABC._apply_filters
            follower.set_filters(filters)
            got = _frames_a_follower_gets(plant, follower)
            # the hub filtered them: the marker came, and python-can filters nothing more
            assert follower._pending_filters == 0
        finally:
            follower.shutdown()
            plant.shutdown()
    assert got == [SYNC_ID, SENSOR_BASE + 1]
