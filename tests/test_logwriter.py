"""The log writer process: the frames a logger hands it, written by python-can and MCAP."""

from __future__ import annotations

from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from canconsensus.network.dbc import build_database
from canconsensus.scenario.model import Scenario
from canconsensus.sim.logwriter import LogWriterProcess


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
