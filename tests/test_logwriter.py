"""The log writer process: the frames a logger hands it, written by python-can and MCAP."""

from __future__ import annotations

import os
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from canconsensus.errors import CanConsensusError
from canconsensus.network.dbc import build_database
from canconsensus.scenario.model import Scenario
from canconsensus.sim.logwriter import LogWriterProcess
from canconsensus.sim.nodes.base import BACKBONE


def _frames() -> list[can.Message]:
    return [can.Message(arbitration_id=aid, data=bytes(range(n)), is_extended_id=False,
                        timestamp=step * 0.01)
            for step in range(20) for aid, n in ((0x080, 3), (0x100, 6), (0x201, 5))]


def _write(paper: Scenario, paths: list[Path], frames: list[can.Message], *,
           open_at_start: bool) -> None:
    writer = LogWriterProcess(paths, paper.to_toml(), str(build_database(paper).as_dbc_string()),
                              open_at_start=open_at_start)
    writer.wait_ready()
    for msg in frames:
        writer.add(msg, "backbone")
    writer.close()


def _mcap_frames(path: Path) -> list[tuple[str, int, bytes]]:
    with path.open("rb") as fh:
        return [(channel.topic, message.log_time, message.data)
                for _, channel, message in make_reader(fh).iter_messages(log_time_order=False)]


@pytest.mark.multiprocess
def test_files_opened_at_the_start_hold_what_files_opened_at_the_first_frame_do(
    paper: Scenario, tmp_path: Path
) -> None:
    """A paced logger's writer opens its files before the run (``open_at_start``), under a
    staging name until the first frames: the logs are the same, and nothing else is left
    in the folder."""
    logs = {}
    for at_start in (False, True):
        folder = tmp_path / f"at_start_{at_start}"
        folder.mkdir()
        paths = [folder / "run.log", folder / "run.mcap"]
        _write(paper, paths, _frames(), open_at_start=at_start)
        assert sorted(p.name for p in folder.iterdir()) == ["run.log", "run.mcap"]
        logs[at_start] = paths
    assert logs[True][0].read_bytes() == logs[False][0].read_bytes()
    assert _mcap_frames(logs[True][1]) == _mcap_frames(logs[False][1])
    assert len(_mcap_frames(logs[True][1])) >= len(_frames())


@pytest.mark.multiprocess
def test_files_opened_at_the_start_leave_an_earlier_log_alone_when_no_frame_comes(
    paper: Scenario, tmp_path: Path
) -> None:
    """No frame came (a paced `node logger` on a silent bus): the files it was given, an
    earlier capture, are as they were, and its staged files are gone."""
    logs = {tmp_path / "keep.log": b"(0.000000) can0 080#0000 R\n",
            tmp_path / "keep.mcap": b"an earlier capture"}
    for path, data in logs.items():
        path.write_bytes(data)
    _write(paper, list(logs), [], open_at_start=True)
    for path, data in logs.items():
        assert path.read_bytes() == data, path
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.log", "keep.mcap"]


@pytest.mark.multiprocess
def test_a_log_given_as_a_symlink_is_written_where_it_points(
    paper: Scenario, tmp_path: Path
) -> None:
    """Opened at the start, a symlinked log is staged beside its target and replaces the
    target, as a log opened at the first frame writes through the link (rather than the
    link being replaced by a regular file and the target left as it was)."""
    target = tmp_path / "real.log"
    target.write_bytes(b"an earlier capture\n")
    link = tmp_path / "link.log"
    link.symlink_to("real.log")
    _write(paper, [link], _frames(), open_at_start=True)
    assert link.is_symlink()
    direct = tmp_path / "direct"
    direct.mkdir()
    _write(paper, [direct / "real.log"], _frames(), open_at_start=False)
    assert target.read_bytes() == (direct / "real.log").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["direct", "link.log", "real.log"]


def test_only_regular_files_are_staged(tmp_path: Path) -> None:
    """A FIFO or a device given as a log (a live viewer, /dev/null) is opened as it is at
    the first frame, never replaced by a renamed file; a regular file, or none yet, is
    staged."""
    from canconsensus.sim.logwriter import _plan_stages

    fifo = tmp_path / "live.log"
    os.mkfifo(fifo)
    new, old = tmp_path / "new.log", tmp_path / "old.mcap"
    old.write_bytes(b"")
    stages, at_first = _plan_stages([str(fifo), "/dev/null", str(new), str(old)], 123)
    assert at_first == [str(fifo), "/dev/null"]
    assert [(st.stage.name, st.target, st.given) for st in stages] == [
        (".123-opening-new.log", new, str(new)), (".123-opening-old.mcap", old, str(old))]


@pytest.mark.multiprocess
def test_a_folder_made_at_a_log_during_the_run_replaces_no_earlier_log(
    paper: Scenario, tmp_path: Path
) -> None:
    """The staged logs are renamed into place only if all of them can be: a folder made
    meanwhile at one of the paths fails the writer, naming that path (not its staging
    name), and the earlier capture at the other path is as it was."""
    keep = tmp_path / "keep.log"
    keep.write_bytes(b"(0.000000) can0 080#0000 R\n")
    later = tmp_path / "later.mcap"
    writer = LogWriterProcess([keep, later], paper.to_toml(), None, open_at_start=True)
    writer.wait_ready()
    later.mkdir()
    writer.add(_frames()[0], "backbone")
    with pytest.raises(CanConsensusError) as caught:
        writer.close()
    assert str(caught.value) == (
        f"writing the logs failed: IsADirectoryError: [Errno 21] Is a directory: '{later}'")
    assert keep.read_bytes() == b"(0.000000) can0 080#0000 R\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.log", "later.mcap"]


@pytest.mark.parametrize("at_start", [False, True], ids=["unpaced", "paced"])
def test_one_log_file_given_twice_is_refused(tmp_path: Path, paper: Scenario,
                                             at_start: bool) -> None:
    """Two paths of one file (the same twice, or a link to it) would write it twice over:
    refused before anything starts."""
    log = tmp_path / "run.log"
    link = tmp_path / "link.log"
    link.symlink_to(log)
    for paths, said in (([log, log], f"{log}: the same log file given twice"),
                        ([log, link], f"{link}: the same log file given twice (as {log})")):
        with pytest.raises(CanConsensusError) as caught:
            LogWriterProcess(paths, paper.to_toml(), None, open_at_start=at_start)
        assert str(caught.value) == said
    assert sorted(p.name for p in tmp_path.iterdir()) == ["link.log"]


@pytest.mark.multiprocess
def test_a_paced_logger_whose_log_cannot_be_opened_fails_before_the_run(
    paper: Scenario, tmp_path: Path
) -> None:
    """Paced, the writer opens the files before the run: one it cannot open fails the
    logger's start (it used to fail only at the end of the run), and no file is left."""
    from canconsensus.network.codec import FrameCodec
    from canconsensus.sim.lockstep import make_node

    bus = can.Bus(interface="virtual", channel="test-logwriter-cannot-open")
    try:
        with pytest.raises(CanConsensusError) as caught:
            make_node("logger", None, paper, FrameCodec(build_database(paper), paper),
                      {BACKBONE: bus}, realtime=True, writer_process=True,
                      log_paths=[tmp_path / "fine.log", Path("/proc/self/run.mcap")])
    finally:
        bus.shutdown()
    assert str(caught.value) == ("writing the logs failed: FileNotFoundError: [Errno 2] "
                                 "No such file or directory: '/proc/self/run.mcap'")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.multiprocess
def test_ctrl_c_while_a_paced_logger_waits_for_its_writer_ends_the_writer(
    paper: Scenario, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An interrupt while the logger waits for its writer process (which has opened the
    files under staging names by then): the writer ends, nothing waits for it at exit
    (the command used to hang there), and its staged files are gone."""
    import multiprocessing

    from canconsensus.network.codec import FrameCodec
    from canconsensus.sim.lockstep import make_node

    wait_ready = LogWriterProcess.wait_ready

    def interrupted(self: LogWriterProcess, timeout: float = 300.0) -> None:
        wait_ready(self, timeout)  # the files are open, under their staging names
        assert sorted(p.name.split("-", 1)[1] for p in tmp_path.iterdir()) == [
            "opening-run.log", "opening-run.mcap"]
        raise KeyboardInterrupt

    monkeypatch.setattr(LogWriterProcess, "wait_ready", interrupted)
    bus = can.Bus(interface="virtual", channel="test-logwriter-interrupted")
    try:
        with pytest.raises(KeyboardInterrupt):
            make_node("logger", None, paper, FrameCodec(build_database(paper), paper),
                      {BACKBONE: bus}, realtime=True, writer_process=True,
                      log_paths=[tmp_path / "run.log", tmp_path / "run.mcap"])
    finally:
        bus.shutdown()
    assert not [p for p in multiprocessing.active_children()
                if p.name == "canconsensus-log-writer"]
    assert list(tmp_path.iterdir()) == []
