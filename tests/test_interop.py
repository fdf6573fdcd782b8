"""Our logs and DBC in other people's tools: can-utils log2asc and the cantools CLI."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import can
import pytest

from canconsensus.scenario.model import Scenario
from canconsensus.sim.lockstep import run_cosim

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def run_log(tmp_path_factory: pytest.TempPathFactory, paper: Scenario) -> tuple[Path, int]:
    out = tmp_path_factory.mktemp("interop")
    log = out / "run.log"
    _, nodes = run_cosim(paper.with_overrides(duration_s=1.0), log_paths=[log])
    return log, int(nodes["logger"]["traffic"]["frames"])


@pytest.mark.skipif(shutil.which("log2asc") is None, reason="can-utils log2asc not installed")
def test_log2asc_accepts_our_candump_log(run_log: tuple[Path, int], tmp_path: Path) -> None:
    log, frames = run_log
    asc = tmp_path / "run.asc"
    subprocess.run(["log2asc", "-I", str(log), "-O", str(asc), "backbone"], check=True, timeout=60)
    rows = [ln for ln in asc.read_text().splitlines() if re.match(r"\s*\d+\.\d+ 1 ", ln)]
    assert len(rows) == frames
    # python-can reads log2asc's output back: the same IDs in the same order.
    ours = [m.arbitration_id for m in can.LogReader(str(log))]
    theirs = [m.arbitration_id for m in can.ASCReader(str(asc))]
    assert theirs == ours


@pytest.mark.slow
def test_cantools_decode_reads_our_log_with_our_dbc(run_log: tuple[Path, int]) -> None:
    log, frames = run_log
    with log.open("rb") as stdin:
        proc = subprocess.run(
            [sys.executable, "-m", "cantools", "decode", str(ROOT / "dbc" / "gwcf.dbc")],
            stdin=stdin, capture_output=True, timeout=120, check=True,
        )
    text = proc.stdout.decode()
    decoded = re.findall(
        r"^(SYNC|STATE_\d|REFRESH_\d|CMD_\d|SENSOR_\d)\($", text, flags=re.MULTILINE
    )
    assert len(decoded) == frames
    assert "Unknown frame" not in text
    assert "SENSOR_0_VEL: 1.0 m/s" in text
