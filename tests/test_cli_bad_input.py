"""Bad input from outside: one line on stderr naming the input, a non-zero exit, no traceback,
no wait, and nothing already written lost."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from canconsensus.cli.main import main
from canconsensus.scenario.model import load_scenario

if TYPE_CHECKING:
    from conftest import MainLine, OneLine

PAPER = Path(__file__).resolve().parents[1] / "src/canconsensus/scenario/builtin/paper.toml"


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "canconsensus", *args],
        capture_output=True, text=True, timeout=timeout, check=False,
    )


def scenario_with(tmp_path: Path, section: str, key: str, value: str) -> Path:
    """paper.toml with ``section.key = value`` (raw TOML) set or added."""
    lines = PAPER.read_text("utf-8").splitlines()
    out: list[str] = []
    current, done = "", False
    for line in lines:
        if line.startswith("["):
            if current == section and not done:
                out.append(f"{key} = {value}")
                done = True
            current = line.strip("[] ")
        if current == section and line.split("=")[0].strip() == key:
            if not done:
                out.append(f"{key} = {value}")
                done = True
            continue
        out.append(line)
    if not done:
        if current != section:
            out.append(f"[{section}]")
        out.append(f"{key} = {value}")
    path = tmp_path / "bad.toml"
    path.write_text("\n".join(out) + "\n", encoding="utf-8")
    return path


@pytest.mark.parametrize(
    ("section", "key", "value", "expected"),
    [
        # design_zoom overflowed or divided by zero: a traceback before
        ("zoom", "theta", "1e308", "zoom: no design"),
        ("zoom", "eps", "1e308", "zoom: no design"),
        # an unhashable node name: TypeError traceback before
        ("faults", "silent", '[{node = ["leader"], start_s = 1, duration_s = 1}]',
         "faults.silent[0].node"),
        ("faults", "bus_off", '[{node = ["plant"], start_s = 1}]', "faults.bus_off[0].node"),
        # non-finite fault times: silently accepted before
        ("faults", "silent", '[{node = "leader", start_s = 1, duration_s = nan}]',
         "faults.silent[0].duration_s: must be a finite number"),
        ("faults", "silent", '[{node = "leader", start_s = inf, duration_s = 1}]',
         "faults.silent[0].start_s: must be a finite number"),
        ("faults", "babble", "[{start_s = 1, duration_s = inf}]",
         "faults.babble[0].duration_s: must be a finite number"),
        ("faults", "bus_off", '[{node = "plant", start_s = nan}]',
         "faults.bus_off[0].start_s: must be a finite number"),
        # no frame would ever reach the bus: the run exited 0 with empty figures before
        ("faults", "delay_s", "1e308", "faults.delay_s: delay_s + jitter_s must be shorter"),
        ("faults", "jitter_s", "30.0", "faults.jitter_s: delay_s + jitter_s must be shorter"),
        # a boolean taken for a number before
        ("quantizer", "d", "true", "quantizer.d: must be a number"),
        # "object of type 'int' has no len()" and a silently cut edge before
        ("graph", "edges", "[1, 2]", "graph.edges: each edge must be a [source, destination]"),
        ("graph", "edges", "[[0, 1, 2]]", "graph.edges: each edge must be a [source, destination]"),
        # the name is the default output folder: ../ would write outside canconsensus-out
        ("", "name", '"../elsewhere"', "name: must be a plain name"),
        # a control character in the output folder's name: accepted before
        ("", "name", '"a\\u0001b"', "name: must be a plain name"),
        # OverflowError traceback in the run before; 3000 m saturates the 32-bit SENSOR field
        ("initial", "leader_position", "1e308", "sensor.position_resolution"),
        ("initial", "leader_position", "3000.0", "sensor.position_resolution"),
        ("initial", "velocities", "[10.0, 1.0, 1.0]", "sensor.velocity_resolution"),
        # a DBC cantools cannot read back, after the whole run, before
        ("sensor", "position_resolution", "1e308", "sensor.position_resolution: too coarse"),
        ("sensor", "position_resolution", "1e-300", "sensor.position_resolution"),
    ],
)
def test_bad_scenario_value_is_one_line(
    tmp_path: Path, main_line: MainLine,
    section: str, key: str, value: str, expected: str,
) -> None:
    path = scenario_with(tmp_path, section, key, value)
    code, line = main_line("design", str(path))
    assert code == 1
    assert str(path) in line
    assert expected in line


def test_states_error_names_the_file_once(
    tmp_path: Path, main_line: MainLine
) -> None:
    path = scenario_with(tmp_path, "states", "position_bits", "1")
    code, line = main_line("design", str(path))
    assert code == 1
    assert line.count(str(path)) == 1, line
    assert "states.position_bits: must be an integer in 2..32, got 1" in line


def test_design_without_zoom_names_the_file(
    tmp_path: Path, main_line: MainLine
) -> None:
    path = scenario_with(tmp_path, "quantizer", "omega", '"derived"')
    path.write_text(path.read_text().replace("enabled = true", "enabled = false"))
    assert load_scenario(path).zoom_enabled is False  # the scenario itself is fine
    code, line = main_line("design", str(path))
    assert code == 1
    assert f"{path}: zoom: M: range too small" in line


def test_babble_is_cut_at_the_end_of_the_run(tmp_path: Path) -> None:
    # Frames are queued at once: a babble of 1e300 s took for ever, or overflowed.
    path = scenario_with(tmp_path, "faults", "babble", "[{start_s = 0.2, duration_s = 1e300}]")
    scenario = load_scenario(path).with_overrides(duration_s=0.5)
    (fault,) = scenario.faults.bus
    assert fault.start_s == 0.2
    assert fault.duration_s == pytest.approx(0.3)


def test_scenario_folder_is_named_as_a_folder(
    tmp_path: Path, main_line: MainLine
) -> None:
    code, line = main_line("design", str(tmp_path))
    assert code == 1
    assert f"{tmp_path}: is a folder, not a scenario file" in line


@pytest.mark.slow
def test_a_scenario_from_a_fifo_or_process_substitution_is_read(tmp_path: Path) -> None:
    """A scenario on a FIFO, or the shell's <(...) (a /dev/fd path), is read as cat reads
    it: the same design as from the file."""
    text = load_scenario("paper").to_toml()
    (tmp_path / "paper.toml").write_text(text, "utf-8")
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)

    def design(spec: str) -> str:
        done = subprocess.run(
            ["bash", "-c", f'"$0" -m canconsensus design {spec}', sys.executable],
            capture_output=True, text=True, timeout=120, check=False, cwd=tmp_path)
        assert done.returncode == 0, done.stderr
        assert not done.stderr
        return done.stdout

    from_file = design("paper.toml")
    assert "Lyapunov design" in from_file
    assert design('<(cat paper.toml)') == from_file
    writer = subprocess.Popen(["bash", "-c", "cat paper.toml > fifo.toml"], cwd=tmp_path)
    assert design("fifo.toml") == from_file
    assert writer.wait(30) == 0


@pytest.mark.slow
def test_a_reader_that_stops_early_is_no_error(tmp_path: Path) -> None:
    """`canconsensus design paper | head -1`: no error line, the exit status of SIGPIPE.
    The reader here (true) has closed its end long before the interpreter has started."""
    done = subprocess.run(
        ["bash", "-c", '"$0" -m canconsensus design paper | true; '
         'echo "${PIPESTATUS[0]}" >&2', sys.executable],
        capture_output=True, text=True, timeout=120, check=False, cwd=tmp_path)
    assert done.stderr.strip() == "141", done.stderr


def test_a_fifo_as_log_is_named(tmp_path: Path, main_line: MainLine) -> None:
    fifo = tmp_path / "run.log"
    os.mkfifo(fifo)
    code, line = main_line("replay", str(fifo))
    assert code == 1
    assert f"{fifo}: not a regular file (a FIFO or a device); give a log file" in line


@pytest.mark.parametrize(
    ("args", "expected"),
    [
        (["run", "single", "--silent", "leader@nan+1"], "argument --silent"),
        (["run", "single", "--babble", "inf+1"], "argument --babble"),
        (["run", "single", "--bus-off", "leader@nan"], "argument --bus-off"),
        (["run", "--duration", "-3"], "argument --duration"),
        (["replay", "x.log", "--speed", "0"], "argument --speed"),
        # so slow that the frames' wall-clock times overflow what the OS can sleep to
        (["replay", "x.log", "--speed", "1e-300"], "argument --speed: must be in 1e-06..1e+06"),
        (["run", "-i", "nosuch"], "argument -i/--interface"),
        (["sweep", "--jobs", "0"], "argument --jobs"),
        # the same rule said two ways before ("must be >= 0" for -3, "must be > 0" for 0)
        (["run", "--burst", "-3"], "argument --burst: must be > 0, got '-3'"),
        (["run", "--burst", "0"], "argument --burst: must be > 0, got '0'"),
        ([], "COMMAND"),
    ],
)
def test_usage_error_is_one_line(
    main_line: MainLine, args: list[str], expected: str
) -> None:
    code, line = main_line(*args)
    assert code == 2
    assert expected in line


def test_a_hardware_bus_without_a_channel_asks_for_c(tmp_path: Path,
                                                      main_line: MainLine) -> None:
    """-i socketcan without -c named an interface 'None' (and told to create it)."""
    code, line = main_line("run", "paper", "-i", "socketcan", "--duration", "0.2",
                           "--out", str(tmp_path / "out"))
    assert code == 1
    assert line.endswith("-i socketcan: give the bus channel with -c (e.g. -c vcan0)"), line


@pytest.mark.parametrize(("args", "expected"), [
    (["--step-timeout", "1"], "--step-timeout: only with --processes, whose nodes wait"),
    (["--plant-channel", "vcan1"], "--plant-channel vcan1: paper.toml puts every frame on one "
     "bus (can.plant_io = 'shared'); set can.plant_io = 'separate' for a second"),
    (["--processes", "--plant-channel", "vcan1"], "--plant-channel vcan1: paper.toml puts"),
])
@pytest.mark.slow
def test_a_flag_that_does_nothing_here_is_refused(
    tmp_path: Path, main_line: MainLine, args: list[str], expected: str
) -> None:
    """A flag this run would ignore is an error, not silence: the user meant something."""
    code, line = main_line("run", "paper", *args, "--out", str(tmp_path / "out"))
    assert code == 1
    assert expected in line, line
    assert not (tmp_path / "out").exists()


def test_run_out_is_a_file(tmp_path: Path, main_line: MainLine) -> None:
    blocker = tmp_path / "summary.json"
    blocker.write_text("keep me")
    code, line = main_line("run", "single", "--duration", "0.5", "--no-plots",
                           "--out", str(blocker))
    assert code == 1
    assert f"--out {blocker}: exists and is not a folder" in line
    assert blocker.read_text() == "keep me"


def test_failed_run_keeps_the_previous_logs(
    tmp_path: Path, main_line: MainLine, monkeypatch: pytest.MonkeyPatch
) -> None:
    from canconsensus import api
    from canconsensus.errors import CanConsensusError

    out = tmp_path / "out"
    out.mkdir()
    (out / "run.log").write_text("(0.0) vcan0 080#000000 R\n")
    (out / "run.mcap").write_bytes(b"previous")
    seen: list[Path] = []

    def failing_run(*args: Any, log_paths: Any = (), **kwargs: Any) -> Any:
        for path in log_paths:  # the logger has begun writing when the run fails
            seen.append(Path(path))
            Path(path).write_text("half a log")
        raise CanConsensusError("the bus went away")

    monkeypatch.setattr(api, "run_cosim", failing_run)  # what `run` calls, via write_run
    code, line = main_line("run", "single", "--duration", "0.5", "--no-plots",
                           "--out", str(out))
    assert code == 1
    assert "the bus went away" in line
    assert seen
    assert all(p.parent == out and p.name not in ("run.log", "run.mcap") for p in seen)
    assert (out / "run.log").read_text() == "(0.0) vcan0 080#000000 R\n"
    assert (out / "run.mcap").read_bytes() == b"previous"
    assert sorted(p.name for p in out.iterdir()) == ["run.log", "run.mcap"]


@pytest.mark.slow
def test_a_rerun_leaves_one_runs_files(tmp_path: Path) -> None:
    """A run with plots and two logs, then one with --no-plots and a CSV log into the same
    folder: the folder then describes the second run only (the first one's PNGs and logs
    would have sat beside a summary they do not belong to). What no run of ours listed in
    its summary.json stays, even under a name a run might write."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "speeds.png").write_bytes(b"a user's own plot")  # before any run: not ours
    (out / "notes.txt").write_text("mine", encoding="utf-8")
    first = cli("run", "single", "--duration", "0.5", "--no-plots", "--out", str(out))
    assert first.returncode == 0, first.stderr
    assert (out / "speeds.png").read_bytes() == b"a user's own plot"  # no earlier run's
    second = cli("run", "single", "--duration", "0.5", "--out", str(out))
    assert second.returncode == 0, second.stderr
    files = json.loads((out / "summary.json").read_text("utf-8"))["files"]
    assert sorted(p.name for p in out.iterdir()) == sorted([*files, "notes.txt"])
    assert len([f for f in files if f.endswith(".png")]) == 8
    third = cli("run", "single", "--duration", "0.5", "--no-plots", "--log-format", "csv",
                "--out", str(out))
    assert third.returncode == 0, third.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "notes.txt", "run.csv", "summary.json", "trajectory.csv"]
    assert json.loads((out / "summary.json").read_text("utf-8"))["files"] == [
        "run.csv", "summary.json", "trajectory.csv"]


@pytest.mark.slow
def test_run_writes_logs_under_their_names(tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = cli("run", "single", "--duration", "0.5", "--no-plots", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "run.log", "run.mcap", "summary.json", "trajectory.csv"
    ]
    assert (out / "run.log").stat().st_size > 0


def test_run_bad_bus_names_the_bus(tmp_path: Path, main_line: MainLine) -> None:
    code, line = main_line("run", "single", "--duration", "0.5", "--no-plots",
                           "--out", str(tmp_path), "-i", "socketcan", "-c", "nosuch0")
    assert code == 1
    assert "-i socketcan -c nosuch0: cannot open the bus" in line
    assert not list(tmp_path.iterdir())


# On a kernel with SocketCAN too (tools/vcan_vm.sh): a socket left open fails it there.
@pytest.mark.socketcan
def test_run_bus_missing_a_backend_argument_is_one_line(
    tmp_path: Path, main_line: MainLine
) -> None:
    """python-can passes a backend's TypeError on (socketcand needs host and port)."""
    code, line = main_line("run", "single", "--duration", "0.5", "--no-plots",
                           "--out", str(tmp_path), "-i", "socketcand", "-c", "can0")
    assert code == 1
    assert "-i socketcand -c can0: cannot open the bus" in line
    assert "host" in line
    assert not list(tmp_path.iterdir())


def test_derived_omega_from_rho_for_a_uniform_quantizer(
    tmp_path: Path, main_line: MainLine
) -> None:
    """A KeyError traceback before: "derived" read delta, and the scenario gave rho."""
    text = PAPER.read_text("utf-8")
    assert 'kind = "adaptive"' in text
    assert "delta = " in text
    text = text.replace('kind = "adaptive"', 'kind = "uniform"')
    text = "\n".join("rho = 0.6" if line.startswith("delta = ") else
                     'omega = "derived"' if line.startswith("omega = ") else line
                     for line in text.splitlines())
    path = tmp_path / "rho.toml"
    path.write_text(text, encoding="utf-8")
    code, line = main_line("design", str(path))
    assert code == 1
    # past the quantizer (rho read, omega derived from it): the zoom design is what fails,
    # as for the paper's own omega above 0.8
    assert line.startswith(f"canconsensus design: error: {path}: zoom: M: range too small")


@pytest.mark.slow
def test_a_library_warning_does_not_add_a_line(
    tmp_path: Path, one_line: OneLine
) -> None:
    """python-can's TRC reader warned "Failed to parse message ''" above our one line."""
    empty = tmp_path / "empty.trc"
    empty.write_text("\n", encoding="utf-8")
    proc = cli("replay", str(empty))
    assert proc.returncode == 1
    assert one_line(proc.stderr).endswith(f"{empty}: no CAN frames could be read")
    verbose = cli("-v", "replay", str(empty))
    assert "TRCReader" in verbose.stderr  # -v still shows it


def test_an_unexpected_error_is_still_one_line(
    main_line: MainLine, monkeypatch: pytest.MonkeyPatch
) -> None:
    from canconsensus.cli import design_cmd

    def broken(args: Any) -> int:
        raise RuntimeError("something we did not foresee\nsecond line")

    monkeypatch.setattr(design_cmd, "run", broken)
    code, line = main_line("design", "paper")
    assert code == 1
    assert line == ("canconsensus design: internal error: RuntimeError: something we did not "
                    "foresee (a bug; --debug shows the traceback)")
    with pytest.raises(RuntimeError):
        main(["--debug", "design", "paper"])


@pytest.mark.parametrize("target", ["folder", "missing/x.dbc"])
def test_dbc_output_errors(
    tmp_path: Path, main_line: MainLine, target: str
) -> None:
    (tmp_path / "folder").mkdir()
    out = tmp_path / target
    code, line = main_line("dbc", "paper", "-o", str(out))
    assert code == 1
    assert f"-o {out}" in line
    assert not list(tmp_path.rglob("*.tmp"))


@pytest.mark.slow
def test_dbc_output_through_a_link_or_into_a_fifo(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Rename-into-place put a regular file where a symlink, a FIFO or a device was (as
    root, ``-o /dev/full`` replaced the device node). A link's target is replaced, the
    link stays; a FIFO is written into, as a shell redirection would."""
    import os
    import threading

    from canconsensus.network.dbc import dbc_text

    expected = dbc_text(load_scenario("single"))
    target, link = tmp_path / "target.dbc", tmp_path / "link.dbc"
    target.write_text("old", encoding="utf-8")
    link.symlink_to(target.name)
    assert main(["dbc", "single", "-o", str(link)]) == 0
    assert link.is_symlink()
    assert target.read_bytes() == expected.encode("utf-8")

    fifo = tmp_path / "fifo.dbc"
    os.mkfifo(fifo)
    got: list[bytes] = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_bytes()), daemon=True)
    reader.start()
    assert main(["dbc", "single", "-o", str(fifo)]) == 0
    reader.join(30)
    assert got == [expected.encode("utf-8")]
    assert fifo.is_fifo()
    assert not list(tmp_path.glob("*.tmp"))
    capsys.readouterr()

    # -o /dev/stdout >> file: /dev/stdout leads to the file; renaming over it lost what
    # the file held before
    combined = tmp_path / "combined.txt"
    combined.write_text("kept\n", encoding="utf-8")
    with combined.open("a", encoding="utf-8") as out:
        proc = subprocess.run([sys.executable, "-m", "canconsensus", "dbc", "single", "-o",
                               "/dev/stdout"], stdout=out, stderr=subprocess.PIPE, text=True,
                              timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr
    assert combined.read_bytes() == b"kept\n" + expected.encode("utf-8")


@pytest.mark.parametrize(
    ("extra", "expected"),
    [
        (["--log", "{tmp}/run.xyz"], "--log {tmp}/run.xyz: unknown log format '.xyz'"),
        (["--log", "{tmp}/missing/run.log"], "--log {tmp}/missing/run.log: folder"),
        (["--result", "{tmp}/missing/r.json"], "--result {tmp}/missing/r.json: folder"),
        (["--result", "{tmp}"], "--result {tmp}: is a folder"),
        (["--collect-faults", "{tmp}/missing"], "--collect-faults {tmp}/missing: not a folder"),
        # "folder afile does not exist" before, for a file that does
        (["--log", "{tmp}/afile/x.log"], "--log {tmp}/afile/x.log: {tmp}/afile is a file"),
    ],
)
def test_node_output_files_checked_first(
    tmp_path: Path, main_line: MainLine, extra: list[str], expected: str
) -> None:
    (tmp_path / "afile").write_text("", encoding="utf-8")
    started = time.monotonic()
    args = [a.format(tmp=tmp_path) for a in extra]
    code, line = main_line("node", "logger", "single", "-c", "lonely", *args)
    assert code == 1
    assert expected.format(tmp=tmp_path) in line
    assert time.monotonic() - started < 10  # not after waiting for frames that never come


# On a kernel with SocketCAN too (tools/vcan_vm.sh): a socket left open fails it there.
@pytest.mark.socketcan
def test_node_bad_bus_names_the_bus(main_line: MainLine) -> None:
    code, line = main_line("node", "plant", "single", "-i", "socketcan", "-c", "nosuch0")
    assert code == 1
    assert "-i socketcan -c nosuch0: cannot open the bus" in line


# On a kernel with SocketCAN too (tools/vcan_vm.sh): a socket left open fails it there.
@pytest.mark.socketcan
@pytest.mark.slow
def test_replay_damaged_mcap_is_one_line(one_line: OneLine, tmp_path: Path) -> None:
    # McapReader's own warning came on top of the error line before.
    path = tmp_path / "cut.mcap"
    path.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 40)
    proc = cli("replay", str(path), "--no-plots")
    assert proc.returncode == 1
    line = one_line(proc.stderr)
    assert f"{path}: no CAN frames could be read" in line


def test_replay_folder_is_named_as_a_folder(
    tmp_path: Path, main_line: MainLine
) -> None:
    folder = tmp_path / "capture.log"
    folder.mkdir()
    code, line = main_line("replay", str(folder), "--no-plots")
    assert code == 1
    assert f"{folder}: is a folder, not a log file" in line


def test_sweep_out_is_a_file(tmp_path: Path, main_line: MainLine) -> None:
    blocker = tmp_path / "results"
    blocker.write_text("keep me")
    code, line = main_line("sweep", "single", "--state-bits", "12", "--duration", "0.5",
                           "--no-plots", "--out", str(blocker))
    assert code == 1  # and no "sweep: ... grid entries" line first
    assert f"--out {blocker}: exists and is not a folder" in line
    assert blocker.read_text() == "keep me"


def test_sweep_bad_point_before_any_output(
    tmp_path: Path, main_line: MainLine
) -> None:
    study = tmp_path / "study.toml"
    # Each value is fine alone; the point (a period longer than the run) is not.
    study.write_text("[sweep]\nscenario = \"single\"\nperiod = [1.0]\nduration = 0.5\n")
    out = tmp_path / "out"
    code, line = main_line("sweep", "--study", str(study), "--out", str(out))
    assert code == 1
    assert "control_period_s: longer than duration_s" in line
    assert not out.exists()


def test_sweep_empty_study_axis_names_the_study(
    tmp_path: Path, main_line: MainLine
) -> None:
    study = tmp_path / "study.toml"
    study.write_text("[sweep]\nstate_bits = []\n")
    code, line = main_line("sweep", "--study", str(study), "--out", str(tmp_path / "o"))
    assert code == 1
    assert f"{study}: sweep.state_bits: needs at least one value" in line


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        (["--bus", "timed", "--delay", "1e308"],
         "--delay (sets faults.delay_s of paper.toml): delay_s + jitter_s must be shorter"),
        (["--bus", "timed", "-b", "7"],
         "--bitrate (sets can.bitrate of paper.toml): must be an integer in 1000..1000000"),
        # 0 == False: a 0 given was taken for a flag left off, and paper.toml blamed
        (["-b", "0"],
         "--bitrate (sets can.bitrate of paper.toml): must be an integer in 1000..1000000"),
        (["--silent", "nobody@1+1"], "--silent (sets faults.silent[0].node of paper.toml)"),
        # named --states before, whose key prefixes states.event_triggered
        (["--event-triggered", "--states", "float32"],
         "--event-triggered (sets states.event_triggered of paper.toml): needs differential"),
    ],
)
def test_override_errors_name_the_flag(
    tmp_path: Path, main_line: MainLine, flags: list[str], expected: str
) -> None:
    code, line = main_line("run", *flags, "--no-plots", "--out", str(tmp_path / "o"))
    assert code == 1
    assert expected in line


@pytest.mark.parametrize(
    ("flags", "expected"),
    [
        # accepted and ignored before: the reference loop has no bus and injects no faults
        (["--reference", "--loss", "0.5"], "--reference runs the bus-free loop"),
        (["--reference", "--bus", "timed", "--log-format", "blf"], "drop --bus, --log-format"),
        # -i won silently before
        (["-i", "virtual", "--bus", "timed"], "-i virtual and --bus timed name two buses"),
    ],
)
def test_flags_that_contradict_each_other(
    tmp_path: Path, main_line: MainLine, flags: list[str], expected: str
) -> None:
    out = tmp_path / "o"
    code, line = main_line("run", "single", *flags, "--duration", "0.5", "--no-plots",
                           "--out", str(out))
    assert code == 1
    assert expected in line
    assert not out.exists()


def test_sweep_input_bits_beyond_any_codebook_is_one_line(
    tmp_path: Path, main_line: MainLine
) -> None:
    # it built a 2**31-level codebook before and was killed for memory
    code, line = main_line("sweep", "paper", "--input-bits", "30", "--duration", "0.5",
                           "--out", str(tmp_path / "sw"))
    assert code == 1
    assert "input_bits: at most 21 bits" in line
    assert not (tmp_path / "sw").exists()


def _spawned_children(pid: int) -> list[int]:
    """The children of ``pid`` that multiprocessing spawned (Linux /proc; none elsewhere)."""
    found = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            for child in (task / "children").read_text().split():
                cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
                if b"spawn_main" in cmdline:
                    found.append(int(child))
    except OSError:
        pass
    return found


@pytest.mark.slow
@pytest.mark.parametrize(("earlier_run", "plots"), [(False, False), (True, False), (True, True)])
def test_ctrl_c_during_a_run_is_one_line_and_loses_nothing(one_line: OneLine, tmp_path: Path,
                                                           earlier_run: bool,
                                                           plots: bool) -> None:
    """SIGINT to the whole process group (what a terminal's Ctrl-C sends): the log writer
    child and the plot worker (spawned, still importing matplotlib when the log begins) no
    longer die with tracebacks of their own; the run says it was interrupted, exits 130,
    takes away its partial logs, and leaves an earlier run's files alone (or no folder of
    its own)."""
    import os
    import signal
    import textwrap

    out = tmp_path / "out"
    if earlier_run:
        out.mkdir()
        (out / "summary.json").write_text("{}\n", encoding="utf-8")
    # The run is long (300 s simulated), so that the interrupt comes mid-run even when the
    # log writer process, whose partial log the test waits for, is slow to start on a busy
    # machine (with 20 s the run could finish first, and exit 0).
    # A background job of a non-interactive shell starts with SIGINT ignored, and Python
    # keeps it ignored: give the child what a terminal gives it.
    script = tmp_path / "run.py"
    flags = [] if plots else ["--no-plots"]
    script.write_text(textwrap.dedent(f"""
        import signal, sys
        from canconsensus.cli.main import main
        if __name__ == "__main__":  # not in the spawned children, which re-run this file
            signal.signal(signal.SIGINT, signal.default_int_handler)
            sys.exit(main(["run", "paper", "--duration", "300", *{flags!r},
                           "--out", {str(out)!r}]))
    """), encoding="utf-8")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    partial = out / "run.partial.mcap"
    deadline = time.monotonic() + 60
    if plots:  # the interrupt while the plot worker, the second spawned child, imports
        while time.monotonic() < deadline and len(_spawned_children(proc.pid)) < 2:
            time.sleep(0.01)
        time.sleep(0.1)
    else:
        while time.monotonic() < deadline and not (partial.exists() and partial.stat().st_size):
            time.sleep(0.05)
        assert partial.exists(), "the run never started writing its log"
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert one_line(err) == "canconsensus: interrupted"
    if earlier_run:
        assert sorted(p.name for p in out.iterdir()) == ["summary.json"]
        assert (out / "summary.json").read_text("utf-8") == "{}\n"
    else:
        assert not out.exists()


def test_a_full_disk_at_the_trajectory_names_it_and_keeps_the_earlier_run(
    main_line: MainLine, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """No space left while trajectory.csv is written: one line naming the file (in the
    run's staging folder inside --out), nothing of the new run left behind, the earlier
    run's files untouched."""
    import errno

    from canconsensus.consensus.trajectory import Trajectory

    out = tmp_path / "out"
    args = ("run", "paper", "--duration", "0.2", "--no-plots", "--out", str(out))
    assert main(list(args)) == 0
    before = (out / "trajectory.csv").read_bytes()

    def full(self: Trajectory, path: Path) -> None:
        path.write_text("t,k\n", encoding="utf-8")  # a start, then the disk is full
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Trajectory, "write_csv", full)
    code, line = main_line(*args[:3], "0.3", *args[4:])
    assert code == 1
    assert line.endswith("trajectory.csv: cannot write: No space left on device"), line
    assert str(out) in line
    assert sorted(p.name for p in out.iterdir()) == ["run.log", "run.mcap", "summary.json",
                                                     "trajectory.csv"]
    assert (out / "trajectory.csv").read_bytes() == before


@pytest.mark.parametrize("command", [
    ("run", "{deep}", "--out", "{out}"), ("design", "{deep}"),
    ("sweep", "--study", "{deep}", "--out", "{out}"),
    ("run", "paper", "--secoc", "--keys", "{deep}", "--out", "{out}"),
])
def test_a_toml_file_nested_too_deeply_is_one_line(
    main_line: MainLine, tmp_path: Path, command: tuple[str, ...]
) -> None:
    """tomllib parses nested arrays by recursion: 5,000 of them are a RecursionError,
    which is bad input, not an internal error."""
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 5000 + "]" * 5000 + "\n", encoding="utf-8")
    code, line = main_line(*(a.format(deep=deep, out=tmp_path / "out") for a in command))
    assert code == 1
    assert line.endswith(f"{deep}: not valid TOML: nested too deeply"), line


@pytest.mark.slow
def test_a_node_gives_up_after_its_start_timeout(main_line: MainLine) -> None:
    """--start-timeout S: no first frame within S seconds (here 1, below the 30 s idle
    timeout, which used to win) is one line, exit 1."""
    code, line = main_line("node", "leader", "paper", "-i", "virtual", "-c",
                           "start-timeout-test", "--start-timeout", "1")
    assert code == 1
    assert line.endswith("leader: no first frame for 1 s"), line


@pytest.mark.parametrize("paced", [(), ("--realtime",)], ids=["unpaced", "paced"])
@pytest.mark.slow
def test_a_logger_that_never_hears_a_frame_leaves_its_log_files_alone(
    main_line: MainLine, tmp_path: Path, paced: tuple[str, ...]
) -> None:
    """`node logger --log FILE` on a silent bus gives up after --start-timeout; the files it
    was given, an earlier capture, are as they were (not emptied at its start).
    Paced, its writer opens the files before the run, under staging names: gone too."""
    logs = {tmp_path / "keep.log": b"(0.000000) can0 080#0000 R\n",
            tmp_path / "keep.mcap": b"an earlier capture"}
    for path, data in logs.items():
        path.write_bytes(data)
    code, line = main_line("node", "logger", "paper", "-i", "virtual", "-c", "silent-logger",
                           "--start-timeout", "1", *paced,
                           *[a for p in logs for a in ("--log", str(p))])
    assert code == 1
    assert line.endswith("logger: no first frame for 1 s"), line
    for path, data in logs.items():
        assert path.read_bytes() == data, path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.log", "keep.mcap"]


def test_a_paced_logger_that_cannot_open_a_log_names_the_path_it_was_given(
    main_line: MainLine, tmp_path: Path
) -> None:
    """Paced, the writer opens its files before the run, under staging names. One it cannot
    open is one line naming the `--log` path (it used to name the hidden staging file), exit
    1; the other log given, an earlier capture, is as it was, and no staged file is left."""
    keep = tmp_path / "keep.log"
    keep.write_bytes(b"(0.000000) can0 080#0000 R\n")
    missing = Path("/proc/self/run.mcap")  # the folder exists; no file can be made in it
    code, line = main_line("node", "logger", "paper", "-i", "virtual", "-c", "unopenable-log",
                           "--start-timeout", "1", "--realtime",
                           "--log", str(keep), "--log", str(missing))
    assert code == 1
    assert line.endswith(f"No such file or directory: '{missing}'"), line
    assert "opening" not in line, line
    assert keep.read_bytes() == b"(0.000000) can0 080#0000 R\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.log"]


def test_ctrl_c_while_the_command_still_imports_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """The ``canconsensus`` command spends most of a second importing before main() can
    catch a Ctrl-C; one that comes then is the same line and status as later (it used to
    be a traceback from the middle of some import)."""
    import importlib.abc

    from canconsensus.cli import entry

    class Interrupted(importlib.abc.MetaPathFinder):
        def find_spec(self, name: str, *_: object) -> None:
            if name == "canconsensus.cli.main":
                raise KeyboardInterrupt

    monkeypatch.delitem(sys.modules, "canconsensus.cli.main")
    monkeypatch.setattr(sys, "meta_path", [Interrupted(), *sys.meta_path])
    assert entry() == 130
    assert capsys.readouterr().err == "canconsensus: interrupted\n"


@pytest.mark.slow
def test_ctrl_c_while_the_run_folder_is_written_keeps_the_earlier_run_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """An interrupt after the new trajectory.csv is written, while the figures are drawn:
    the folder still holds the earlier run, every file of it, byte for byte (it used to
    hold the new trajectory and figures beside the old summary and logs)."""
    from canconsensus.api import STAGING
    from canconsensus.report.plot_pool import PlotPool

    out = tmp_path / "out"
    assert main(["run", "paper", "--duration", "0.3", "--out", str(out)]) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}

    def interrupted(self: PlotPool) -> list[Path]:
        raise KeyboardInterrupt

    monkeypatch.setattr(PlotPool, "paths", interrupted)
    assert main(["run", "paper", "--duration", "0.5", "--out", str(out)]) == 130
    assert capsys.readouterr().err.strip().splitlines()[-1] == "canconsensus: interrupted"
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not (out / STAGING).exists()
