#!/usr/bin/env python3
"""The keys table of docs/benchmarks.md, from two outputs of tools/bench.py.

    python tools/bench.py > docs/bench/pure.json                  # editable install
    .venv-compiled/bin/python tools/bench.py > docs/bench/compiled.json
    python tools/bench_table.py docs/bench/pure.json docs/bench/compiled.json

prints the markdown table that docs/benchmarks.md holds between its ``<!-- keys -->``
markers (``--write`` puts it there), so that the page shows exactly what the committed
outputs say.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, NamedTuple

ROOT = Path(__file__).resolve().parents[1]
PAGE = ROOT / "docs" / "benchmarks.md"
BEGIN, END = "<!-- keys -->", "<!-- /keys -->"


class Row(NamedTuple):
    keys: tuple[str, ...]
    what: str
    target: str = ""


PERF = "performance.md"
ROWS = (
    Row(("cosim_vs_raw_virtual",), "the paper co-simulation / the same frames over the same 6 "
        "virtual buses, no codec or control", "<= 1.2"),
    Row(("cosim_vs_raw_virtual_exact",), "the same against the leanest baseline: each copy "
        "taken off its bus exactly once"),
    Row(("cosim_vs_raw_virtual_sent",), "the same against the frames sent as the co-simulation "
        f"sends them (`SentFrame`; see [the baselines]({PERF}#the-baselines)): the nodes' cost "
        "beyond python-can's"),
    Row(("cosim_vs_reference",), "co-simulation / the bus-free reference loop"),
    Row(("realtime_factor",), "simulated seconds per wall second, paper example, virtual bus"),
    Row(("frames",), "frames of the paper example"),
    Row(("logging_overhead",), "the co-simulation with `run.log` and `run.mcap` / without logs",
        "<= 1.2"),
    Row(("mcap_write_vs_candump_write",), "the paper run's frames written by our MCAP writer "
        "(each frame and its decoded signals) / by python-can's candump writer"),
    Row(("mcap_read_vs_mcap_readers",), "the same frames read back by our MCAP reader / by the "
        "same reader on mcap's own stream and chunk readers"),
    Row(("command_overhead",), "the whole `canconsensus run paper --out DIR` process (logs and "
        "plots) / the co-simulation alone, virtual bus", "<= 1.5"),
    Row(("command_overhead_timed",), "the same on the timed bus at 500 kbit/s", "<= 1.5"),
    Row(("command_overhead_floor", "command_overhead_timed_floor"), "the least each could be on "
        "this machine: the command's CPU seconds (its process and every helper) over the CPUs, "
        f"/ the same co-simulation time ([what a whole command costs]({PERF}"
        "#what-a-whole-command-costs))"),
    Row(("realtime_jitter_p99_ms", "realtime_jitter_max_ms"), "`run paper --realtime "
        "--duration 5`: SYNC period jitter, one process", "<= 0.5, <= 1"),
    Row(("realtime_jitter_processes_p99_ms", "realtime_jitter_processes_max_ms"),
        "the same with `--processes`", "<= 0.5, <= 1"),
    Row(("realtime_jitter_timed_p99_ms", "realtime_jitter_timed_max_ms"),
        "the same on the timed bus (`--bus timed`), one process"),
    Row(("realtime_jitter_timed_processes_p99_ms", "realtime_jitter_timed_processes_max_ms"),
        "the timed bus with `--processes` (one wall-clock segment in the loopback hub)"),
    Row(("realtime_frames_late", "realtime_frames_late_processes", "realtime_frames_late_timed",
         "realtime_frames_late_timed_processes"), "frames that came after their step had "
        "closed, in those four runs (summed over the nodes)"),
    Row(("realtime_jitter_bare_p99_ms", "realtime_jitter_bare_max_ms"), "the machine's own "
        "floor, before the paced runs: the plant's sleep-and-spin (`wait_until`) alone at "
        f"h = 10 ms for 5 s, no run, no bus ([the machine's floor]({PERF}"
        "#real-time-pacing-and-the-machines-floor))"),
    Row(("realtime_steal_share",), "the share of this machine's CPU time that its hypervisor "
        "gave other guests while the paced runs went on (`/proc/stat`'s steal)"),
    Row(("sweep_parallel_efficiency",), "a 16-point sweep of the 30 s paper example: 1 job / "
        f"(2 x 2 jobs) ([what bounds it]({PERF}#the-sweeps-parallel-efficiency))", ">= 0.9"),
    Row(("sweep_pool_utilisation",), "the points' own run times over twice the 2-job sweep's "
        "wall time"),
    Row(("machine_parallel_efficiency",), "a pure-Python loop in 1 process / in 2 at once"),
    Row(("workload_parallel_efficiency",), "one paper co-simulation alone / two at once, in "
        "fresh processes: the host's own ceiling"),
    Row(("sweep_points_per_cpu_minute",), "default-grid points (timed bus) finished per "
        "CPU-minute, 2 jobs"),
    Row(("scaling.seconds_per_simulated_second",), "cost per simulated second for N = 3, 10, "
        "30, 60 followers (2 s runs, no zoom), virtual bus"),
    Row(("scaling.fitted_exponent",), "the exponent of a power law fitted to those"),
    Row(("scaling.timed_seconds_per_simulated_second", "scaling.timed_fitted_exponent"),
        "the same on the timed bus at 1 Mbit/s; its exponent"),
    Row(("replay_vs_cantools_decode",), "`cantools decode` / our replay, on a candump log of "
        "`replay_frames` frames", ">= 1.5"),
    Row(("timed_vs_virtual",), "the paper co-simulation on the timed bus / on the virtual bus",
        "<= 0.2"),
    Row(("timed_vs_timed_floor",), "the timed run / its floor (`timed_floor_vs_virtual`'s two "
        "parts): the timed target, free of the virtual bus's speed", "<= 2"),
    Row(("timed_realtime_factor",), "simulated seconds per wall second on the timed bus"),
    Row(("timed_floor_vs_virtual",), "the least a timed run can cost against the same virtual "
        "run: the timed bus carrying the paper's frames plus each frame decoded once and built "
        "again through the DBC codec"),
    Row(("timed_bus_vs_virtual_bus",), "the bus models alone: the paper's frames over 6 timed "
        "buses / over 6 virtual buses"),
    Row(("timed_nodes_share",), "what of the timed co-simulation is not the bus: (timed run - "
        "timed bus alone) / timed run"),
    Row(("fd_frame_bits_per_s",), "exact two-phase CAN FD lengths computed per second (new "
        "payloads of 0 to 64 bytes, BRS)"),
    Row(("fd_vs_classic_frame_bits",), "that over classic lengths per second (8-byte frames, "
        "bit-by-bit `frame_bits`), same run"),
    Row(("timed_fd_vs_timed_classic",), "the paper co-simulation on the timed bus, CAN FD "
        "500k/2M / classic 500k"),
    Row(("secoc_overhead",), "the paper co-simulation with SecOC (FD) / the same FD run without "
        "it, virtual bus"),
)


class BenchTableError(ValueError):
    """An output of tools/bench.py that lacks a key of the table, or a page without markers."""


def number(value: float) -> str:
    """Three significant figures, thousands separated from 10,000 up."""
    if value != 0 and abs(value) >= 10_000:
        return f"{round(value):,}"
    return f"{value:.3g}"


def lookup(out: dict[str, Any], key: str) -> Any:
    value: Any = out
    for part in key.split("."):
        if not isinstance(value, dict) or part not in value:
            raise BenchTableError(f"the bench output has no key {key}")
        value = value[part]
    return value


def figure(value: Any, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise BenchTableError(f"the bench output's {key} is not a number: {value!r}")
    return value


def cell(out: dict[str, Any], key: str) -> str:
    value = lookup(out, key)
    if isinstance(value, dict):
        return ", ".join(f"{number(figure(v, f'{key}.{k}'))} s" for k, v in value.items())
    value = figure(value, key)
    if key == "realtime_steal_share":
        return f"{100 * value:.2g}%"
    p50 = key.removesuffix("_max_ms") + "_p50_ms"
    if key.endswith("_max_ms") and p50 in out:
        return f"{number(value)} (p50 {number(figure(out[p50], p50))})"
    return number(value)


def table(pure: dict[str, Any], compiled: dict[str, Any]) -> str:
    lines = ["| key | what | target | pure Python | compiled |", "| --- | --- | --- | --- | --- |"]
    for row in ROWS:
        names = ", ".join(f"`{k}`" for k in row.keys)
        sides = ["; ".join(cell(out, k) for k in row.keys) for out in (pure, compiled)]
        lines.append(f"| {names} | {row.what} | {row.target} | {sides[0]} | {sides[1]} |")
    return "\n".join(lines) + "\n"


def write(page: Path, text: str) -> None:
    doc = page.read_text(encoding="utf-8")
    if BEGIN not in doc or END not in doc:
        raise BenchTableError(f"{page}: no {BEGIN} ... {END} markers")
    head, rest = doc.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    page.write_text(f"{head}{BEGIN}\n{text}{END}{tail}", encoding="utf-8")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pure", type=Path, help="tools/bench.py output, pure-Python install")
    parser.add_argument("compiled", type=Path, help="tools/bench.py output, compiled install")
    parser.add_argument("--write", action="store_true", help=f"put the table into {PAGE.name}")
    args = parser.parse_args()
    try:
        outs = []
        for path in (args.pure, args.compiled):
            try:
                outs.append(json.loads(path.read_text(encoding="utf-8")))
            except json.JSONDecodeError as exc:
                raise BenchTableError(f"{path}: not a tools/bench.py output: {exc}") from exc
        text = table(*outs)
        if args.write:
            write(PAGE, text)
        else:
            sys.stdout.write(text)
    except (OSError, BenchTableError) as exc:
        print(f"bench_table: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
