"""The site-wiring path on a real kernel's SocketCAN: vcan0 (and vcan1).

Every test here needs a kernel with SocketCAN and the links vcan0 and vcan1 up. On a
machine without them they skip; ``tools/vcan_vm.sh .venv/bin/python -m pytest -m
socketcan`` runs them inside a user-mode Linux guest that has them (``.ci/run`` does).
The yardstick is the in-process virtual run: a run on vcan0 must give the same
trajectory, byte for byte, and the same figures.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.network.ids import STATE_BASE, SYNC_ID
from canconsensus.network.socketcan import receive_drops
from canconsensus.scenario.model import load_scenario
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import make_node


def _socketcan_missing() -> str | None:
    hint = ("run them in a guest that has it: "
            "tools/vcan_vm.sh .venv/bin/python -m pytest -m socketcan")
    if not hasattr(socket, "AF_CAN"):
        return f"this Python has no AF_CAN; {hint}"
    try:
        s = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    except OSError as exc:
        return f"this kernel has no SocketCAN ({exc.strerror}); {hint}"
    try:
        for link in ("vcan0", "vcan1"):
            try:
                s.bind((link,))
            except OSError:
                return f"no {link} link (sudo tools/setup_vcan.sh vcan0 vcan1)"
    finally:
        s.close()
    return None


MISSING = _socketcan_missing()
pytestmark = [
    pytest.mark.socketcan,
    pytest.mark.skipif(MISSING is not None, reason=str(MISSING)),
]

needs_canutils = pytest.mark.skipif(
    shutil.which("candump") is None or shutil.which("cansend") is None,
    reason="can-utils (candump, cansend) is not installed: apt-get install can-utils",
)

CLI = [sys.executable, "-m", "canconsensus"]
#: summary.json keys that differ between runs by nature, not by result
RUN_ONLY = {"mode", "files", "wall_time_s", "clock", "kernel_rx_drops", "elapsed_s",
            "period_jitter_s"}
#: the wire and accuracy figures a replay of a capture must give as the live run did
WIRE = ("frames", "wire_bits", "bits_per_second", "payload_bits_per_second",
        "information_bits_per_second", "backbone_bits_per_second", "plant_io_bits_per_second",
        "bus_load", "peak_bus_load", "by_class", "unknown_frames", "malformed_frames",
        "final_position_error", "final_velocity_error", "rms_position_error",
        "max_position_error", "tail_position_error", "settling_time_s")


def _env() -> dict[str, str]:
    # the guest's root is read-only: matplotlib and friends cache under /tmp
    return {**os.environ, "MPLCONFIGDIR": os.environ.get("MPLCONFIGDIR", "/tmp/mpl")}


def cli(
    *args: str | Path, timeout: float = 900, check: bool = True
) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run([*CLI, *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, check=False, env=_env())
    if check:
        assert proc.returncode == 0, proc.stderr
    return proc


def run_folder(out: Path, *args: str | Path) -> tuple[dict[str, Any], bytes]:
    cli("run", *args, "--no-plots", "--out", out)
    return json.loads((out / "summary.json").read_text()), (out / "trajectory.csv").read_bytes()


def same_run(live: dict[str, Any], other: dict[str, Any]) -> None:
    """Every figure equal, but for what names the bus."""
    keys = (set(live) | set(other)) - RUN_ONLY
    diff = {k: (live.get(k), other.get(k)) for k in sorted(keys) if live.get(k) != other.get(k)}
    assert not diff, diff


@pytest.fixture(scope="module")
def virtual_runs(
    tmp_path_factory: pytest.TempPathFactory,
) -> dict[str, tuple[dict[str, Any], bytes]]:
    """The in-process virtual runs the SocketCAN runs are held to, by duration."""
    base = tmp_path_factory.mktemp("virtual")
    return {d: run_folder(base / d, "paper", "--duration", d) for d in ("3", "30")}



@pytest.fixture
def scenario_3s(tmp_path: Path) -> Path:
    path = tmp_path / "paper3.toml"
    path.write_text(load_scenario("paper").with_overrides(duration_s=3.0).to_toml())
    return path


@contextlib.contextmanager
def capture(cmd: list[str], path: Path, settle_s: float = 1.5) -> Iterator[subprocess.Popen[bytes]]:
    """A capture program (candump, python-can's logger) recording while the block runs."""
    with path.open("wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.PIPE, env=_env())
        try:
            time.sleep(settle_s)  # its socket must be bound before the first frame
            assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
            yield proc
        finally:
            if proc.poll() is None:
                time.sleep(settle_s)  # let it read what the kernel holds for it
                proc.send_signal(signal.SIGINT)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            if proc.stderr is not None:
                proc.stderr.close()


def replay_summary(log: Path, out: Path, *extra: str | Path) -> dict[str, Any]:
    cli("replay", log, "--no-plots", "--out", out, *extra)
    return json.loads((out / "summary.json").read_text())


def frames_of(path: Path) -> list[tuple[str, str]]:
    """(ID, data) of every frame in a candump -L / python-can .log file, in order."""
    rows = []
    for line in path.read_text().splitlines():
        if line.strip():
            aid, _, data = line.split()[2].partition("#")
            rows.append((aid, data))
    return rows


# -- the runs: the same trajectory and figures as the virtual bus ----------------------

@pytest.mark.slow
@pytest.mark.parametrize("processes", [False, True], ids=["one-process", "processes"])
def test_paper_on_vcan0_equals_virtual(
    tmp_path: Path, virtual_runs: dict[str, tuple[dict[str, Any], bytes]], processes: bool
) -> None:
    """The issue's own command: canconsensus run paper [--processes] -i socketcan -c vcan0."""
    live, trajectory = virtual_runs["30"]
    flags = ["--processes"] if processes else []
    summary, traj = run_folder(tmp_path / "out", "paper", *flags, "-i", "socketcan", "-c", "vcan0")
    assert traj == trajectory  # byte for byte
    assert summary["mode"] == ("processes/socketcan" if processes else "socketcan")
    assert summary["clock"] == "steps"  # unpaced, stamped by the wall clock: timed by step
    assert summary["kernel_rx_drops"] == 0
    assert summary["frames"] == live["frames"] == 36_013
    same_run(live, summary)


@needs_canutils
def test_separate_plant_io_on_vcan0_and_vcan1(
    tmp_path: Path, virtual_runs: dict[str, tuple[dict[str, Any], bytes]]
) -> None:
    sc = load_scenario("paper").with_overrides(
        duration_s=3.0, extra={"can": {"plant_io": "separate"}}
    )
    toml = tmp_path / "separate.toml"
    toml.write_text(sc.to_toml())
    virtual, vtraj = run_folder(tmp_path / "virtual", toml)
    with capture(["candump", "-L", "vcan0"], tmp_path / "vcan0.log"), \
            capture(["candump", "-L", "vcan1"], tmp_path / "vcan1.log"):
        summary, traj = run_folder(tmp_path / "out", toml, "--processes", "-i", "socketcan",
                                   "-c", "vcan0", "--plant-channel", "vcan1")
    assert traj == vtraj
    same_run(virtual, summary)
    assert summary["kernel_rx_drops"] == 0
    # The backbone carries SYNC and STATE only; the plant I/O stays on its own link.
    backbone = {aid for aid, _ in frames_of(tmp_path / "vcan0.log")}
    plant = {aid for aid, _ in frames_of(tmp_path / "vcan1.log")}
    assert backbone
    assert plant
    assert not backbone & plant
    assert all(0x080 <= int(a, 16) < 0x200 for a in backbone)
    assert all(int(a, 16) >= 0x200 for a in plant)
    per_channel = summary["by_channel"]
    assert per_channel["backbone"]["frames"] == len(frames_of(tmp_path / "vcan0.log"))
    assert per_channel["plant"]["frames"] == len(frames_of(tmp_path / "vcan1.log"))


def test_each_node_started_by_hand(
    tmp_path: Path, scenario_3s: Path, virtual_runs: dict[str, tuple[dict[str, Any], bytes]]
) -> None:
    """Every role as its own ``canconsensus node`` on vcan0, the plant started last and late:
    the others wait for its first SYNC however long their neighbours took to start."""
    live, _ = virtual_runs["3"]
    names = ["logger", "leader", "follower_1", "follower_2", "follower_3"]
    procs = {}
    for name in names:
        role, _, agent = name.partition("_")
        args = [role, *([agent] if agent else []), scenario_3s, "-i", "socketcan", "-c", "vcan0",
                "--result", tmp_path / f"{name}.json", "--ready", tmp_path / f"{name}.ready"]
        if role == "logger":
            args += ["--log", tmp_path / "run.log"]
        procs[name] = subprocess.Popen([*CLI, "node", *map(str, args)], env=_env(),
                                       stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 300
    while not all((tmp_path / f"{n}.ready").exists() for n in names):
        assert time.monotonic() < deadline, "nodes did not open vcan0"
        time.sleep(0.1)
    plant = cli("node", "plant", scenario_3s, "-i", "socketcan", "-c", "vcan0",
                "--result", tmp_path / "plant.json")
    assert plant.returncode == 0
    for name, proc in procs.items():
        _, err = proc.communicate(timeout=300)
        assert proc.returncode == 0, f"{name}: {err.decode()}"
    logger = json.loads((tmp_path / "logger.json").read_text())
    traffic = logger["traffic"]
    for key in WIRE:
        assert traffic[key] == live[key], key
    assert traffic["kernel_rx_drops"] == 0
    assert len(frames_of(tmp_path / "run.log")) == live["frames"]


@needs_canutils
def test_realtime_on_vcan0_reports_period_jitter(tmp_path: Path) -> None:
    """--realtime paces SYNC by the wall clock; summary.json says how evenly (seconds).

    Paced on a busy machine (the guest's one CPU), a node that misses its deadline skips
    a frame, so the frame count is the kernel's, taken by candump on the same link: the
    logger must have recorded every frame the link carried."""
    for flags in ([], ["--processes"]):
        out = tmp_path / ("processes" if flags else "one")
        with capture(["candump", "-L", "vcan0"], tmp_path / f"{out.name}.log"):
            summary, _ = run_folder(out, "paper", *flags, "--realtime", "--duration", "5",
                                    "-i", "socketcan", "-c", "vcan0")
        jitter = summary["period_jitter_s"]
        assert set(jitter) == {"p50", "p99", "max"}
        assert 0 <= jitter["p50"] <= jitter["p99"] <= jitter["max"] < 0.5
        assert summary["clock"] == "timestamps"  # paced: the wall clock is the run's time
        assert summary["frames"] == len(frames_of(tmp_path / f"{out.name}.log"))
        assert summary["frames"] > 0.99 * 6_013  # 5 s of the paper example
        assert summary["kernel_rx_drops"] == 0
        print(f"realtime {'processes' if flags else 'one process'} on vcan0: period jitter "
              f"p50 {1e3 * jitter['p50']:.3f} ms, p99 {1e3 * jitter['p99']:.3f} ms, "
              f"max {1e3 * jitter['max']:.3f} ms; {summary['frames']} frames")


# -- the kernel's own behaviour ---------------------------------------------------------

@needs_canutils
def test_kernel_acceptance_filters_pass_only_the_dbc_receivers_ids() -> None:
    """A node's python-can filters become the kernel's: a frame the DBC does not address to
    the node never reaches its socket, though candump on the same link sees it."""
    sc = load_scenario("paper")
    db = build_database(sc)
    config = BusConfig("socketcan", "vcan0")
    node = make_node("follower", 2, sc, FrameCodec(db, sc), config.open_for(sc))
    try:
        bus = node.buses["backbone"]
        assert sorted(node.wanted_ids) == sorted(
            m.frame_id for m in db.messages if any("FOLLOWER_2" in g.receivers for g in m.signals)
        )
        assert STATE_BASE + 0 not in node.wanted_ids  # the leader talks to 1 and 3 only
        foreign = ["7AB#DEADBEEF", f"{STATE_BASE:03X}#0011223344556677", "1ABCDEF0#01"]
        wanted = f"{SYNC_ID:03X}#000000"
        with capture(["candump", "-L", "vcan0"], Path("/tmp/filters.log"), settle_s=0.5):
            for frame in [*foreign, wanted]:
                subprocess.run(["cansend", "vcan0", frame], check=True)
            got = []
            while (msg := bus.recv(1.0)) is not None:
                got.append(msg)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(SYNC_ID, bytes(3))]
        assert len(frames_of(Path("/tmp/filters.log"))) == 4  # the link carried all four
        assert receive_drops(bus) == 0
    finally:
        node.shutdown()


@pytest.mark.parametrize("processes", [False, True], ids=["one-process", "processes"])
def test_can_fd_and_secoc_on_vcan0_equal_virtual(tmp_path: Path, processes: bool) -> None:
    """CAN FD frames (and SecOC-authenticated ones) through a real kernel's vcan0 (MTU 72):
    the trajectory and every wire figure of the virtual run, FD frames counted exactly."""
    keys = tmp_path / "k.toml"
    cli("keys", "paper", "-o", keys)
    for extra in (["--fd", "--data-bitrate", "2000000"], ["--secoc", "--keys", keys]):
        base = ["paper", "--duration", "2", *extra]
        live, trajectory = run_folder(tmp_path / "virtual", *base)
        flags = ["--processes"] if processes else []
        summary, traj = run_folder(tmp_path / "vcan", *base, *flags, "-i", "socketcan",
                                   "-c", "vcan0")
        assert traj == trajectory
        assert summary["fd"] is True
        assert summary["fd_frames"] == summary["frames"] == live["frames"]
        assert summary["kernel_rx_drops"] == 0
        for key in ("wire_bits", "wire_bits_data", "bus_time_s", "bits_per_second"):
            assert summary[key] == live[key], key
        if "--secoc" in extra:
            assert summary["secoc_rejected"] == {}


@needs_canutils
def test_candump_capture_replays_with_the_live_figures(tmp_path: Path, scenario_3s: Path) -> None:
    with capture(["candump", "-L", "vcan0"], tmp_path / "cap.log"):
        live, _ = run_folder(tmp_path / "out", scenario_3s, "-i", "socketcan", "-c", "vcan0",
                             "--log-format", "log")
    assert len(frames_of(tmp_path / "cap.log")) == live["frames"]
    # candump stamps the wall clock of an unpaced run: the replay times frames by step
    replayed = replay_summary(tmp_path / "cap.log", tmp_path / "r", "--scenario", scenario_3s)
    assert replayed["clock"] == "steps"
    for key in WIRE:
        assert replayed[key] == live[key], key
    # and the logger's own run.log, whose frames are the kernel's too
    own = replay_summary(tmp_path / "out" / "run.log", tmp_path / "r2", "--scenario", scenario_3s)
    for key in WIRE:
        assert own[key] == live[key], key
    assert frames_of(tmp_path / "out" / "run.log") == frames_of(tmp_path / "cap.log")


@needs_canutils
def test_replay_play_onto_vcan0_sends_the_same_frames_in_order(
    tmp_path: Path, scenario_3s: Path
) -> None:
    cli("run", scenario_3s, "--no-plots", "--log-format", "log", "--out", tmp_path / "out")
    log = tmp_path / "out" / "run.log"
    with capture(["candump", "-L", "vcan0"], tmp_path / "again.log"):
        proc = cli("replay", log, "--no-plots", "--play", "-i", "socketcan", "-c", "vcan0",
                   "--speed", "4")
    assert "played 3613 frames" in proc.stdout
    assert frames_of(tmp_path / "again.log") == frames_of(log)
    # played back paced, the capture measures as the run did
    live = json.loads((tmp_path / "out" / "summary.json").read_text())
    again = replay_summary(tmp_path / "again.log", tmp_path / "r", "--scenario", scenario_3s)
    for key in ("frames", "wire_bits", "by_class", "final_position_error", "rms_position_error"):
        assert again[key] == live[key], key


def test_python_can_logger_records_a_run_that_replays_live(
    tmp_path: Path, scenario_3s: Path
) -> None:
    log = tmp_path / "x.log"
    cmd = [sys.executable, "-m", "can.logger", "-i", "socketcan", "-c", "vcan0", "-f", str(log)]
    with capture(cmd, tmp_path / "logger.out", settle_s=3.0):
        live, _ = run_folder(tmp_path / "out", scenario_3s, "-i", "socketcan", "-c", "vcan0")
    replayed = replay_summary(log, tmp_path / "r", "--scenario", scenario_3s)
    for key in WIRE:
        assert replayed[key] == live[key], key


# -- bad input on a real bus: one line, non-zero, no traceback, no hang -----------------

def _one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert proc.returncode != 0
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "Exception ignored" not in proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@contextlib.contextmanager
def link_state(*commands: str) -> Iterator[None]:
    """vcan1 changed for the block (down, another MTU), then put back up as it was."""
    try:
        for command in commands:
            subprocess.run(["ip", "link", "set", "vcan1", *command.split()], check=True)
        yield
    finally:
        subprocess.run(["ip", "link", "set", "vcan1", "down"], check=True)
        subprocess.run(["ip", "link", "set", "vcan1", "mtu", "72"], check=True)
        subprocess.run(["ip", "link", "set", "vcan1", "up"], check=True)


def test_an_interface_that_is_down_is_one_line() -> None:
    with link_state("down"):
        proc = cli("run", "paper", "--duration", "1", "--no-plots", "--out", "/tmp/down",
                   "-i", "socketcan", "-c", "vcan1", check=False, timeout=120)
        _one_line_error(proc, "vcan1", "down")
        node = cli("node", "leader", "paper", "-i", "socketcan", "-c", "vcan1",
                   check=False, timeout=120)
        _one_line_error(node, "vcan1", "down")


def test_a_missing_interface_is_one_line_and_leaves_no_socket_open(tmp_path: Path) -> None:
    proc = cli("run", "paper", "--duration", "1", "--no-plots", "--out", tmp_path / "o",
               "-i", "socketcan", "-c", "nosuch0", check=False, timeout=120)
    _one_line_error(proc, "nosuch0")
    log = tmp_path / "one.log"
    log.write_text("(0.000000) vcan0 123#00\n")
    played = cli("replay", log, "--no-plots", "--play", "-i", "socketcan", "-c", "nosuch0",
                 check=False, timeout=120)
    _one_line_error(played, "--play", "nosuch0")


def test_python_can_socket_closed_when_bind_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    """python-can 4.6.1 leaves its socket open when bind fails; with filterwarnings = error
    an unclosed socket would fail this test as an unraisable ResourceWarning."""
    import gc

    from canconsensus.network import socketcan

    with pytest.raises(can.CanInitializationError, match="nosuch0"):
        BusConfig("socketcan", "nosuch0").open("nosuch0")
    # past our check (a link that vanished in between): python-can's own bind error
    monkeypatch.setattr(socketcan, "check_interface", lambda channel: None)
    with pytest.raises(OSError, match="No such device"):
        BusConfig("socketcan", "nosuch0").open("nosuch0")
    gc.collect()


def test_a_frame_too_long_for_the_links_mtu_is_one_line(tmp_path: Path) -> None:
    """A CAN FD frame played onto a classic link (MTU 16): the kernel refuses it."""
    log = tmp_path / "fd.log"
    log.write_text("(0.000000) vcan0 123#00\n(0.001000) vcan0 124##1" + "11" * 12 + "\n")
    with link_state("down", "mtu 16", "up"):
        proc = cli("replay", log, "--no-plots", "--play", "-i", "socketcan", "-c", "vcan1",
                   "--fd", check=False, timeout=120)
    _one_line_error(proc, "frame 2")
