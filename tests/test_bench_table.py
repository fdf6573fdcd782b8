"""docs/benchmarks.md's keys table is what the committed tools/bench.py outputs say."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING

import pytest

if TYPE_CHECKING:
    from conftest import LoadScript

ROOT = Path(__file__).resolve().parents[1]
TOOL = ROOT / "tools" / "bench_table.py"
OUTPUTS = ROOT / "docs" / "bench"


@pytest.fixture(scope="module")
def bench_table(load_script: LoadScript) -> ModuleType:
    return load_script(TOOL)


def _outputs() -> tuple[dict, dict]:
    pure, compiled = (json.loads((OUTPUTS / f"{n}.json").read_text()) for n in ("pure", "compiled"))
    return pure, compiled


def test_the_page_holds_the_table_of_the_committed_outputs(bench_table: ModuleType) -> None:
    page = (ROOT / "docs" / "benchmarks.md").read_text(encoding="utf-8")
    table = bench_table.table(*_outputs())
    assert f"{bench_table.BEGIN}\n{table}{bench_table.END}" in page


def test_every_key_of_the_bench_output_is_in_the_table(bench_table: ModuleType) -> None:
    """A key tools/bench.py prints but the table leaves out is a figure nobody sees."""
    pure, _ = _outputs()
    shown = {k.split(".")[0] for row in bench_table.ROWS for k in row.keys}
    # the p50s ride with the max cells; the rest are the inputs of other rows' figures
    aside = {k for k in pure if k.endswith("_p50_ms")} | {
        "seconds", "replay_frames", "realtime_loadavg", "classic_frame_bits_per_s",
        "sweep_points_per_used_cpu_minute", "sweep_throughput_points", "sweep_throughput_jobs"}
    assert set(pure) - aside <= shown
    assert shown <= set(pure)


def test_cells(bench_table: ModuleType) -> None:
    out = {"a": 36013, "b": 0.000123456, "c_max_ms": 0.5, "c_p50_ms": 0.25,
           "realtime_steal_share": 9.4e-05, "s": {"3": 0.05, "10": 0.25}}
    assert bench_table.cell(out, "a") == "36,013"
    assert bench_table.cell(out, "b") == "0.000123"
    assert bench_table.cell(out, "c_max_ms") == "0.5 (p50 0.25)"
    assert bench_table.cell(out, "realtime_steal_share") == "0.0094%"
    assert bench_table.cell(out, "s") == "0.05 s, 0.25 s"
    with pytest.raises(bench_table.BenchTableError, match=r"no key x\.y"):
        bench_table.cell(out, "x.y")
    with pytest.raises(bench_table.BenchTableError, match=r"'s a is not a number: '1'"):
        bench_table.cell({"a": "1"}, "a")
    with pytest.raises(bench_table.BenchTableError, match=r"'s s\.3 is not a number: None"):
        bench_table.cell({"s": {"3": None}}, "s")


def test_a_bad_output_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    proc = subprocess.run([sys.executable, str(TOOL), str(bad), str(bad)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 1
    assert proc.stderr == "bench_table: the bench output has no key cosim_vs_raw_virtual\n"
    bad.write_text("{")
    proc = subprocess.run([sys.executable, str(TOOL), str(bad), str(bad)],
                          capture_output=True, text=True, check=False)
    assert proc.returncode == 1
    assert proc.stderr.startswith(f"bench_table: {bad}: not a tools/bench.py output: ")
    assert len(proc.stderr.splitlines()) == 1
