#!/usr/bin/env python3
"""canconsensus benchmarks: ratios measured side by side in one run, printed as JSON.

    python tools/bench.py            # everything (several minutes on 2 cores)
    python tools/bench.py --quick    # fewer repeats, a 100k-frame log instead of 1M
    python tools/bench.py --only cosim_vs_raw_virtual scaling

Every figure is a ratio of medians over repeats measured in this run (ours
against a baseline on the same machine at the same time, the two run in
turn), because these machines are shared and absolute timings drift.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import os
import random
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np

from canconsensus.network.codec import SentFrame
from canconsensus.network.ids import message_class
from canconsensus.scenario.model import Scenario, load_scenario, with_followers
from canconsensus.sim.buses import BusConfig
from canconsensus.sim.lockstep import run_cosim
from canconsensus.sim.reference import run_reference

ROOT = Path(__file__).resolve().parents[1]


def median_time(fn: Callable[[], Any], repeats: int) -> float:
    return median_times([fn], repeats)[0]


def median_times(fns: Sequence[Callable[[], Any]], repeats: int) -> list[float]:
    """Median wall time of each function, run in turn (a, b, a, b, ...) so that a noisy
    neighbour on a shared machine slows both sides of a ratio alike. Each starts after a
    full garbage collection: the garbage a run before it left would otherwise be collected
    inside whichever measurement crosses the collector's threshold (a cold 20,000-frame
    FD length loop took 0.13 s or 0.19 s by that alone)."""
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(repeats):
        for fn, out in zip(fns, times, strict=True):
            gc.collect()
            t0 = time.perf_counter()
            fn()
            out.append(time.perf_counter() - t0)
    return [statistics.median(t) for t in times]


def _sender_index(arbitration_id: int, n_agents: int) -> int:
    """Which of the run's buses sent a frame: 0 plant, 1 + i the controller of agent i."""
    kind = message_class(arbitration_id)
    if kind in ("SYNC", "SENSOR"):
        return 0
    return 1 + (arbitration_id & 0x7F)  # STATE 0x100+i, REFRESH 0x180+i, CMD 0x200+i


def record_schedule(scenario: Scenario) -> list[tuple[int, can.Message]]:
    channel = "bench-schedule"
    spy = can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
    try:
        run_cosim(scenario, bus=BusConfig(channel=channel))
        frames = []
        while (msg := spy.recv(0)) is not None:
            frames.append(msg)
    finally:
        spy.shutdown()
    n_agents = scenario.graph.n_agents
    return [
        (_sender_index(m.arbitration_id, n_agents),
         can.Message(arbitration_id=m.arbitration_id, data=bytes(m.data), is_extended_id=False,
                     timestamp=m.timestamp))
        for m in frames
    ]


@functools.cache
def paper_schedule() -> list[tuple[int, can.Message]]:
    """The paper example's frames, recorded once per bench run (two sections replay them)."""
    return record_schedule(load_scenario("paper"))


def _carry(buses: list[can.BusABC], schedule: list[tuple[int, can.Message]],
           settle: Callable[[], Any]) -> None:
    """Send each frame from its bus, let the bus deliver it, take it off every bus."""
    try:
        for src, msg in schedule:
            buses[src].send(msg)
            settle()
            for bus in buses:
                while bus.recv(0) is not None:
                    pass
    finally:
        for bus in buses:
            bus.shutdown()


def _virtual_buses(channel: str, n_buses: int) -> list[can.BusABC]:
    return [can.Bus(interface="virtual", channel=channel, preserve_timestamps=True)
            for _ in range(n_buses)]


def raw_virtual(schedule: list[tuple[int, can.Message]], n_buses: int) -> None:
    """The same frames over the same number of virtual buses, no codec, no control."""
    buses = _virtual_buses("bench-raw", n_buses)
    _carry(buses, schedule, lambda: None)  # the virtual bus delivers inside send()


def as_sent(schedule: list[tuple[int, can.Message]]) -> list[tuple[int, can.Message]]:
    """The schedule's frames as the co-simulation sends them: :class:`~canconsensus.network.
    codec.SentFrame`, which python-can's virtual bus copies more cheaply than the plain
    ``can.Message`` that :func:`raw_virtual` sends, as python-can's users build them."""
    return [(src, SentFrame(arbitration_id=m.arbitration_id, data=m.data, is_extended_id=False,
                            timestamp=m.timestamp)) for src, m in schedule]


def raw_virtual_exact(schedule: list[tuple[int, can.Message]], n_buses: int) -> None:
    """:func:`raw_virtual` taking each copy exactly once: no ``recv(0)`` that finds nothing.

    A reader cannot know that a bus is empty without asking, so :func:`raw_virtual`
    drains each bus until ``recv(0)`` gives None (6 empty polls per frame; the
    co-simulation's lockstep makes 1). This one knows the virtual bus put one copy on
    each other bus: the least work python-can's virtual bus can do for the schedule.
    """
    buses = _virtual_buses("bench-raw-exact", n_buses)
    others = [[b for j, b in enumerate(buses) if j != i] for i in range(n_buses)]
    try:
        for src, msg in schedule:
            buses[src].send(msg)
            for bus in others[src]:
                if bus.recv(0) is None:  # cannot happen on the virtual bus; be sure
                    raise RuntimeError("raw_virtual_exact: a copy did not arrive")
    finally:
        for bus in buses:
            bus.shutdown()


def raw_timed(schedule: list[tuple[int, can.Message]], n_buses: int, bitrate: int) -> None:
    """:func:`raw_virtual` on our timed bus: each frame sent, carried to every bus, taken."""
    from canconsensus.plugins.timedbus import get_segment

    channel = "bench-raw-timed"
    buses = [can.Bus(interface="timed", channel=channel, bitrate=bitrate, clock="virtual")
             for _ in range(n_buses)]
    segment = get_segment(channel)

    def deliver() -> None:
        while segment.advance():
            pass

    _carry(buses, schedule, deliver)


def codec_floor(schedule: list[tuple[int, can.Message]], scenario: Scenario) -> None:
    """Each frame of the schedule decoded once through the DBC codec and built again from
    its values (signals packed, E2E CRC, a ``can.Message``): the frame work no node design on
    python-can and the DBC can skip. No control, no plant, no metering, no lockstep."""
    from canconsensus.network.codec import FrameCodec
    from canconsensus.network.dbc import build_database

    codec = FrameCodec(build_database(scenario), scenario)
    for _, msg in schedule:
        aid = msg.arbitration_id
        data = bytes(msg.data)
        decoded = codec._decode(codec._by_id[aid], aid, data)  # uncached, as a first receiver
        if decoded is None or decoded.crc_ok is False:
            raise RuntimeError(f"codec_floor: frame 0x{aid:03X} does not decode")
        rebuilt = codec._frame(aid, dict(decoded.values), msg.timestamp)
        if bytes(rebuilt.data) != data:
            raise RuntimeError(f"codec_floor: frame 0x{aid:03X} does not encode back")


def bench_cosim(repeats: int) -> dict[str, Any]:
    paper = load_scenario("paper")
    schedule = paper_schedule()
    n_buses = paper.graph.n_agents + 2  # plant, every controller, logger
    sent = as_sent(schedule)
    t_cosim, t_raw, t_exact, t_sent, t_ref = median_times(
        [lambda: run_cosim(paper), lambda: raw_virtual(schedule, n_buses),
         lambda: raw_virtual_exact(schedule, n_buses), lambda: raw_virtual(sent, n_buses),
         lambda: run_reference(paper)], repeats)
    return {
        "cosim_vs_raw_virtual": t_cosim / t_raw,
        # against the leanest baseline: each copy taken once, no empty poll
        "cosim_vs_raw_virtual_exact": t_cosim / t_exact,
        # against the frames sent as the co-simulation sends them (SentFrame, which the
        # virtual bus copies more cheaply): what the nodes cost beyond python-can's share
        "cosim_vs_raw_virtual_sent": t_cosim / t_sent,
        "cosim_vs_reference": t_cosim / t_ref,
        "realtime_factor": paper.duration_s / t_cosim,
        "frames": len(schedule),
        "seconds": {"cosim": t_cosim, "raw_virtual": t_raw, "raw_virtual_exact": t_exact,
                    "raw_virtual_sent": t_sent, "reference": t_ref},
    }


def write_log(path: Path, frames: Sequence[can.Message], **kwargs: Any) -> None:
    """``frames`` through ``can.Logger(path, **kwargs)``, as the log writer process writes."""
    logger = can.Logger(str(path), **kwargs)
    try:
        for msg in frames:
            logger.on_message_received(msg)
    finally:
        logger.stop()


def read_mcap(path: Path, *, mcaps_own: bool = False) -> list[can.Message]:
    """The frames of an MCAP log through our reader (``mcaps_own``: through mcap's own stream
    and chunk readers beneath it, as before the faster ones)."""
    from canconsensus.plugins.mcap_log import McapReader

    reader = McapReader(path)
    reader._fast_records = not mcaps_own
    return list(reader)


def bench_logging(repeats: int) -> dict[str, Any]:
    """The run with its two logs against the run without; then the MCAP writer against
    python-can's candump writer, and the MCAP reader against the same reader on mcap's own
    record readers, on the paper run's frames."""
    from canconsensus.network.dbc import build_database

    paper = load_scenario("paper")
    with tempfile.TemporaryDirectory() as tmp:
        logs = [Path(tmp) / "run.log", Path(tmp) / "run.mcap"]
        t_logged, t_bare = median_times(
            [lambda: run_cosim(paper, log_paths=logs), lambda: run_cosim(paper)], repeats)
        frames = list(can.LogReader(str(logs[0])))
        db = build_database(paper)
        t_mcap, t_candump = median_times(
            [lambda: write_log(Path(tmp) / "w.mcap", frames, database=db),
             lambda: write_log(Path(tmp) / "w.log", frames)], repeats)
        t_read, t_read_mcaps = median_times(
            [lambda: read_mcap(logs[1]), lambda: read_mcap(logs[1], mcaps_own=True)], repeats)
    return {"logging_overhead": t_logged / t_bare,
            # our MCAP writer (a frame and its decoded signals) / python-can's candump writer
            "mcap_write_vs_candump_write": t_mcap / t_candump,
            # our MCAP reader / the same on mcap's own stream and chunk readers
            "mcap_read_vs_mcap_readers": t_read / t_read_mcaps,
            "seconds": {"with_log_and_mcap": t_logged, "without_logs": t_bare,
                        "mcap_write": t_mcap, "candump_write": t_candump,
                        "mcap_read": t_read, "mcap_read_mcaps_readers": t_read_mcaps}}


def bench_scaling(repeats: int) -> dict[str, Any]:
    base = load_scenario("paper").with_overrides(zoom=False, duration_s=2.0)
    sizes = [3, 10, 30, 60]
    timed = BusConfig("timed", bitrate=1_000_000)  # the fastest classic CAN segment
    cost: dict[int, float] = {}
    cost_timed: dict[int, float] = {}
    for n in sizes:
        s = with_followers(base, n)
        t_virtual, t_timed = median_times(
            [lambda s=s: run_cosim(s), lambda s=s: run_cosim(s, bus=timed)], repeats)
        cost[n], cost_timed[n] = t_virtual / s.duration_s, t_timed / s.duration_s

    def exponent(c: dict[int, float]) -> float:
        return float(np.polyfit(np.log(sizes), np.log([c[n] for n in sizes]), 1)[0])

    return {"scaling": {"seconds_per_simulated_second": {str(n): c for n, c in cost.items()},
                        "fitted_exponent": exponent(cost),
                        # the timed bus filters on delivery: a frame reaches its receivers only
                        "timed_seconds_per_simulated_second": {
                            str(n): c for n, c in cost_timed.items()},
                        "timed_fitted_exponent": exponent(cost_timed),
                        "timed_bitrate": timed.bitrate}}


def bench_sweep(repeats: int) -> dict[str, Any]:
    from canconsensus.studies.sweep import SweepGrid, run_sweep

    base = load_scenario("paper")
    # 16 points of the paper example (30 s each): the adaptive quantizer at 8 state
    # widths, periodic and event-triggered.
    grid = SweepGrid(quantizers=("adaptive",), state_bits=(5, 6, 7, 8, 9, 10, 11, 12),
                     periods=(base.control_period_s,), event_triggered=(False, True))

    busy: dict[int, list[float]] = {1: [], 2: []}  # the points' own wall times, summed

    def sweep(jobs: int) -> None:
        with tempfile.TemporaryDirectory() as tmp:
            outcome = run_sweep(base, grid, Path(tmp), jobs=jobs, progress=None, plots=False)
            busy[jobs].append(sum(float(row["wall_time_s"]) for row in outcome.rows))

    t1, t2 = median_times([lambda: sweep(1), lambda: sweep(2)], max(1, repeats // 2))
    spins = [[], []]
    for _ in range(repeats):
        for processes, out in ((1, spins[0]), (2, spins[1])):
            out.append(_spin_in_processes(processes))
    c1, c2 = statistics.median(spins[0]), statistics.median(spins[1])
    w1, w2 = median_times([lambda: _cosims_in_processes(1), lambda: _cosims_in_processes(2)],
                          max(1, repeats // 2))
    return {"sweep_parallel_efficiency": t1 / (2 * t2),
            # How well the pool kept both workers busy: the points' own times over
            # 2 x the wall time (1.0: no scheduling or start-up loss at all) ...
            "sweep_pool_utilisation": statistics.median(busy[2]) / (2 * t2),
            # ... and what the machine itself gives: the same pure-Python loop in 1 and
            # in 2 processes at once (shared machines often give less than 2 cores' worth).
            "machine_parallel_efficiency": c1 / c2,
            # ... and for this very work: one paper co-simulation alone against two at once
            # (the most a 2-job sweep can get here; the points cannot share a core better).
            "workload_parallel_efficiency": w1 / w2,
            "seconds": {"jobs1": t1, "jobs2": t2, "spin1": c1, "spin2": c2,
                        "one_cosim": w1, "two_cosims": w2}}


def _spin(n: int) -> int:
    x = 0
    for i in range(n):
        x += i
    return x


def _paper_cosim(_: int) -> None:
    run_cosim(load_scenario("paper"))


def _in_processes(work: Callable[[int], Any], arg: int, warm: int, processes: int) -> float:
    """Wall time of ``work(arg)`` in each of ``processes`` started processes, once each has
    run ``work(warm)`` (started, imports done)."""
    import multiprocessing as mp

    with mp.get_context("spawn").Pool(processes) as pool:
        pool.map(work, [warm] * processes, chunksize=1)  # started and warm
        t0 = time.perf_counter()
        pool.map(work, [arg] * processes, chunksize=1)
        return time.perf_counter() - t0


def _spin_in_processes(processes: int) -> float:
    """A fixed pure-Python loop in each of ``processes`` processes: it shares nothing."""
    return _in_processes(_spin, 10_000_000, 1, processes)


def _cosims_in_processes(processes: int) -> float:
    """One paper co-simulation in each of ``processes`` processes: the sweep's own work,
    which shares caches and memory where a spin loop shares nothing."""
    return _in_processes(_paper_cosim, 0, 0, processes)


def bench_replay(frames: int, repeats: int) -> dict[str, Any]:
    from canconsensus.studies.replay import replay

    paper = load_scenario("paper")
    with tempfile.TemporaryDirectory() as tmp:
        one = Path(tmp) / "one.log"
        run_cosim(paper, log_paths=[one])
        lines = one.read_text().splitlines()
        big = Path(tmp) / "big.log"
        with big.open("w") as fh:
            written = 0
            while written < frames:
                chunk = lines[: frames - written]
                fh.write("\n".join(chunk) + "\n")
                written += len(chunk)
        dbc = ROOT / "dbc" / "gwcf.dbc"

        def ours() -> None:
            replay(big, scenario="paper", plots=False)

        def theirs() -> None:
            with big.open("rb") as stdin:
                subprocess.run([sys.executable, "-m", "cantools", "decode", str(dbc)],
                               stdin=stdin, stdout=subprocess.DEVNULL, check=True)

        t_ours, t_theirs = median_times([ours, theirs], repeats)
    return {"replay_vs_cantools_decode": t_theirs / t_ours, "replay_frames": frames,
            "seconds": {"replay": t_ours, "cantools_decode": t_theirs}}


def bench_timed(repeats: int) -> dict[str, Any]:
    paper = load_scenario("paper")
    schedule = paper_schedule()
    n_buses = paper.graph.n_agents + 2
    t_virtual, t_timed, t_raw_virtual, t_raw_timed, t_codec = median_times(
        [lambda: run_cosim(paper),
         lambda: run_cosim(paper, bus=BusConfig("timed", bitrate=paper.bitrate)),
         lambda: raw_virtual(schedule, n_buses),
         lambda: raw_timed(schedule, n_buses, paper.bitrate),
         lambda: codec_floor(schedule, paper)], repeats)
    return {"timed_vs_virtual": t_timed / t_virtual,
            # the least any timed run can cost against the same virtual run: the bus
            # model carrying the frames, plus each frame decoded once and built once
            "timed_floor_vs_virtual": (t_raw_timed + t_codec) / t_virtual,
            # the target of the two above, free of the virtual bus's own speed: the timed
            # run over its floor (2 or less: within twice the floor)
            "timed_vs_timed_floor": t_timed / (t_raw_timed + t_codec),
            "timed_realtime_factor": paper.duration_s / t_timed,
            # the bus models alone: the paper's frames over the same buses, no nodes
            "timed_bus_vs_virtual_bus": t_raw_timed / t_raw_virtual,
            # what of the timed co-simulation is not the bus: nodes, codec, lockstep
            "timed_nodes_share": (t_timed - t_raw_timed) / t_timed,
            "seconds": {"timed": t_timed, "virtual": t_virtual,
                        "raw_timed_bus": t_raw_timed, "raw_virtual_bus": t_raw_virtual,
                        "codec_floor": t_codec}}


def _fd_lengths(frames: list[can.Message]) -> None:
    from canconsensus.network.wire import message_frame_bits

    for msg in frames:
        message_frame_bits(msg)


def _classic_lengths(frames: list[can.Message]) -> None:
    from canconsensus.network.wire import frame_bits

    for msg in frames:  # the plain bit-by-bit path of classic frames (no memo)
        frame_bits(msg.arbitration_id, bytes(msg.data), msg.is_extended_id)


def bench_fd(repeats: int) -> dict[str, Any]:
    """CAN FD: exact two-phase lengths per second, and the timed FD co-simulation."""
    paper = load_scenario("paper")
    fd = paper.with_overrides(extra={"can": {"fd": True, "data_bitrate": 2_000_000}})
    rng = random.Random(1)
    # 20,000 frames of every FD length, new payloads (no memo can help), BRS on
    sizes = (0, 8, 12, 16, 32, 64)
    fd_frames = [can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False,
                             data=rng.randbytes(sizes[k % len(sizes)]), is_fd=True,
                             bitrate_switch=True) for k in range(20_000)]
    classic = [can.Message(arbitration_id=rng.randrange(0x800), is_extended_id=False,
                           data=rng.randbytes(8)) for _ in range(20_000)]
    timed = BusConfig("timed", bitrate=500_000)
    t_fd, t_classic, t_fd_run, t_classic_run = median_times(
        [lambda: _fd_lengths(fd_frames), lambda: _classic_lengths(classic),
         lambda: run_cosim(fd, bus=timed), lambda: run_cosim(paper, bus=timed)], repeats)
    return {"fd_frame_bits_per_s": len(fd_frames) / t_fd,
            "classic_frame_bits_per_s": len(classic) / t_classic,
            "fd_vs_classic_frame_bits": (len(fd_frames) / t_fd) / (len(classic) / t_classic),
            # the paper scenario on the timed bus, FD (500k/2M) over classic (500k)
            "timed_fd_vs_timed_classic": t_fd_run / t_classic_run,
            "seconds": {"fd_lengths": t_fd, "classic_lengths": t_classic,
                        "timed_fd_run": t_fd_run, "timed_classic_run": t_classic_run}}


def bench_secoc(repeats: int) -> dict[str, Any]:
    """The SecOC co-simulation against the same FD run without it (virtual bus)."""
    from canconsensus.consensus.roles import sending_nodes
    from canconsensus.network.keys import generate_keys

    fd = load_scenario("paper").with_overrides(extra={"can": {"fd": True}})
    secoc = fd.with_overrides(extra={"protection": {"secoc": {"mac_bits": 24,
                                                              "freshness_bits": 8}}})
    nodes = sending_nodes(fd.graph.n_agents)
    keys = generate_keys(nodes, random.Random(1).randbytes).keys_for(nodes)
    t_plain, t_secoc = median_times(
        [lambda: run_cosim(fd), lambda: run_cosim(secoc, keys=keys)], repeats)
    return {"secoc_overhead": t_secoc / t_plain,
            "seconds": {"fd": t_plain, "fd_secoc": t_secoc}}


def _canconsensus(*args: str) -> None:
    """One ``canconsensus`` command in a process of its own (this interpreter's, so the
    installed package), stdout discarded; a failure raises with the command's last words."""
    proc = subprocess.run([sys.executable, "-m", "canconsensus", *args], check=False,
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if proc.returncode != 0:
        tail = " | ".join(proc.stderr.strip().splitlines()[-3:])
        raise RuntimeError(f"canconsensus {' '.join(args)}: exit {proc.returncode}: {tail}")


def _children_cpu_seconds() -> float | None:
    """User + system CPU seconds of this process's children that have ended and been
    waited for, and of theirs (the log writer, the plot workers and their forks, which
    each command waits for); None off Unix."""
    try:
        import resource
    except ImportError:  # not on Unix
        return None
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def bench_command(repeats: int) -> dict[str, Any]:
    """The whole ``canconsensus run`` command (start-up, run, logs, plots, run folder) from
    the shell against the co-simulation alone in this process, on each bus.

    Beside each ratio, its floor on this machine: the CPU seconds of the command's whole
    process tree spread over every CPU this process may use, over the same co-simulation
    time. No scheduling of the same work can take the command's wall time below that;
    a ratio at its floor can fall only with less work.
    """
    paper = load_scenario("paper")
    timed = BusConfig("timed", bitrate=paper.bitrate)  # 500,000: the paper's own bitrate
    cpu: dict[str, list[float]] = {"virtual": [], "timed": []}
    with tempfile.TemporaryDirectory() as tmp:
        runs = iter(range(1_000_000))

        def command(*extra: str) -> None:  # a fresh run folder each time
            before = _children_cpu_seconds()
            _canconsensus("run", "paper", *extra, "--out", str(Path(tmp) / str(next(runs))))
            after = _children_cpu_seconds()
            if before is not None and after is not None:
                cpu["timed" if extra else "virtual"].append(after - before)

        t_cmd, t_cosim, t_cmd_timed, t_cosim_timed = median_times(
            [command, lambda: run_cosim(paper),
             lambda: command("--bus", "timed", "--bitrate", str(timed.bitrate)),
             lambda: run_cosim(paper, bus=timed)], repeats)
    out: dict[str, Any] = {"command_overhead": t_cmd / t_cosim,
                           "command_overhead_timed": t_cmd_timed / t_cosim_timed}
    seconds: dict[str, Any] = {"command": t_cmd, "cosim": t_cosim,
                               "command_timed": t_cmd_timed, "cosim_timed": t_cosim_timed}
    if cpu["virtual"] and cpu["timed"]:
        cpus = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (
            os.cpu_count() or 1)
        cpu_cmd, cpu_cmd_timed = (statistics.median(cpu[bus]) for bus in ("virtual", "timed"))
        out["command_overhead_floor"] = cpu_cmd / cpus / t_cosim
        out["command_overhead_timed_floor"] = cpu_cmd_timed / cpus / t_cosim_timed
        seconds.update({"command_cpu": cpu_cmd, "command_timed_cpu": cpu_cmd_timed,
                        "cpus": cpus})
    out["seconds"] = seconds
    return out


REALTIME_DURATION_S = 5.0


def _realtime_jitter(flags: Sequence[str], tmp: Path, index: int) -> dict[str, float]:
    """``canconsensus run paper --realtime --duration 5 --no-plots FLAGS``: summary.json's
    SYNC period jitter, in ms, and its ``frames_late`` (frames that came after their
    period's end: what the pacing of the other nodes costs the plant and each other)."""
    out = tmp / f"realtime-{index}"
    _canconsensus("run", "paper", "--realtime", "--duration", f"{REALTIME_DURATION_S:g}",
                  "--no-plots", *flags, "--out", str(out))
    summary = json.loads((out / "summary.json").read_text("utf-8"))
    jitter = summary["period_jitter_s"]
    return {**{key: 1e3 * float(jitter[key]) for key in ("p50", "p99", "max")},
            "frames_late": float(summary["frames_late"])}


#: The paced runs: key prefix and the flags of each.
REALTIME_RUNS: dict[str, tuple[str, ...]] = {
    "realtime_jitter": (),
    "realtime_jitter_processes": ("--processes",),
    "realtime_jitter_timed": ("--bus", "timed"),
    "realtime_jitter_timed_processes": ("--bus", "timed", "--processes"),
}


def _bare_pacing_jitter() -> dict[str, float]:
    """The machine's own pacing floor: the plant's :func:`~canconsensus.sim.nodes.plant.
    wait_until` at h = 10 ms for as long as a paced run, alone (no run, no bus, no other
    process of ours), in ms. Pacing cannot beat this: a period late here was taken by the
    machine (another task, or the hypervisor running another guest on this core)."""
    from canconsensus.sim.assemble import jitter_summary
    from canconsensus.sim.nodes.plant import wait_until

    period = load_scenario("paper").control_period_s
    t0 = time.perf_counter()
    wall = []
    for n in range(round(REALTIME_DURATION_S / period) + 1):
        wait_until(t0 + n * period)
        wall.append(time.perf_counter() - t0)
    jitter = jitter_summary(wall, period)
    return {key: 1e3 * float(jitter[key]) for key in ("p50", "p99", "max")}


def _cpu_ticks() -> tuple[int, int] | None:
    """(stolen, all) CPU ticks of this machine since boot, from /proc/stat (None off
    Linux): stolen ticks are those the hypervisor gave another guest while this one had
    work to run."""
    try:
        fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
        ticks = [int(f) for f in fields[1:9]]  # user nice system idle iowait irq softirq steal
    except (OSError, ValueError):
        return None
    return (ticks[7], sum(ticks)) if len(ticks) == 8 else None


def _steal_share(before: tuple[int, int], after: tuple[int, int]) -> float:
    """The share of CPU ticks stolen between two :func:`_cpu_ticks` readings."""
    total = after[1] - before[1]
    return (after[0] - before[0]) / total if total else 0.0


def bench_realtime(repeats: int) -> dict[str, Any]:
    """Real-time pacing (h = 10 ms): the SYNC period jitter |actual period - h| of a 5 s
    paced run, in one process and with ``--processes``, on the virtual and on the timed
    bus, in turn; medians over repeats of each run's p50, p99 and max. Not a ratio: it is
    the wall clock, so the figures are this machine's at this moment. Beside them, the
    machine's own floor, measured before each round of runs (``realtime_jitter_bare``:
    the plant's sleep-and-spin alone), the load average before each run, and the share of
    CPU time the hypervisor took over all of them (``realtime_steal_share``, Linux) and
    over each (under ``seconds``): a late period in a run with nothing stolen is ours."""
    names = ("realtime_jitter_bare", *REALTIME_RUNS)
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in names}
    steal: dict[str, list[float]] = {name: [] for name in names}  # each run's share
    load: list[float] = []
    ticks_before = _cpu_ticks()
    with tempfile.TemporaryDirectory() as tmp:
        index = 0
        for _ in range(repeats):
            for name in names:
                load.append(os.getloadavg()[0])
                before = _cpu_ticks()
                if name == "realtime_jitter_bare":
                    runs[name].append(_bare_pacing_jitter())
                else:
                    runs[name].append(_realtime_jitter(REALTIME_RUNS[name], Path(tmp), index))
                    index += 1
                after = _cpu_ticks()
                if before is not None and after is not None:
                    steal[name].append(_steal_share(before, after))
    ticks_after = _cpu_ticks()
    out: dict[str, Any] = {}
    for prefix, figures in runs.items():
        for key in ("p50", "p99", "max"):
            out[f"{prefix}_{key}_ms"] = statistics.median(r[key] for r in figures)
        if prefix in REALTIME_RUNS:  # realtime_frames_late, realtime_frames_late_processes, ...
            out[prefix.replace("realtime_jitter", "realtime_frames_late")] = statistics.median(
                r["frames_late"] for r in figures)
    out["realtime_loadavg"] = statistics.median(load)
    if ticks_before is not None and ticks_after is not None:
        out["realtime_steal_share"] = _steal_share(ticks_before, ticks_after)
    out["seconds"] = {"runs_ms": runs, "loadavg_1min": load, "steal_share": steal}
    return out


def _tree_cpu_seconds(pid: int, seen: dict[int, float]) -> None:
    """Record the CPU seconds (user + system) of ``pid`` and of every process below it, as
    /proc has them now (Linux), into ``seen`` by pid."""
    tick = os.sysconf("SC_CLK_TCK")
    stack = [pid]
    while stack:
        p = stack.pop()
        try:
            stat = Path(f"/proc/{p}/stat").read_text()
            fields = stat[stat.rindex(")") + 2:].split()
            seen[p] = (int(fields[11]) + int(fields[12])) / tick  # utime + stime
            for task in Path(f"/proc/{p}/task").iterdir():
                stack.extend(int(c) for c in (task / "children").read_text().split())
        except (OSError, ValueError):
            continue  # gone meanwhile: its last reading stays


def _timed_command(args: Sequence[str]) -> tuple[float, float | None]:
    """(wall seconds, CPU seconds of its whole process tree or None off Linux) of one
    ``canconsensus`` command. The tree is read from /proc every 50 ms, each process's last
    reading kept: a process loses at most its last 50 ms (pool workers live the whole run)."""
    seen: dict[int, float] = {}
    linux = Path("/proc/self/stat").exists()
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "canconsensus", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    stop = threading.Event()

    def watch() -> None:
        while not stop.wait(0.05):
            _tree_cpu_seconds(proc.pid, seen)

    watcher = threading.Thread(target=watch, daemon=True)
    if linux:
        watcher.start()
    _, err = proc.communicate()
    wall = time.perf_counter() - t0
    stop.set()
    if linux:
        watcher.join()
    if proc.returncode != 0:
        tail = " | ".join(err.strip().splitlines()[-3:])
        raise RuntimeError(f"canconsensus {' '.join(args)}: exit {proc.returncode}: {tail}")
    return wall, (sum(seen.values()) if linux else None)


def _quick_sweep_axes(grid: Any) -> tuple[str, ...]:
    """``--quick``: axis flags that give exactly the default grid's first 4 points (its own
    order: its first quantizer (adaptive) at its first state width (4 bits), periodic and
    event-triggered, at h and 2h)."""
    from canconsensus.studies.sweep.grid import SweepGrid

    subset = SweepGrid(quantizers=grid.quantizers[:1], state_bits=grid.state_bits[:1],
                       periods=grid.periods, seeds=grid.seeds,
                       event_triggered=grid.event_triggered)
    if subset.points() != grid.points()[:4]:
        raise RuntimeError("bench: the quick sweep is no longer the default grid's first 4")
    onoff = ",".join("on" if e else "off" for e in grid.event_triggered)
    return ("--quantizers", grid.quantizers[0], "--state-bits", str(grid.state_bits[0]),
            "--event-triggered", onoff, "--period", ",".join(f"{h:g}" for h in grid.periods),
            "--seeds", ",".join(str(seed) for seed in grid.seeds))


def bench_sweep_throughput(repeats: int, quick: bool = False) -> dict[str, Any]:
    """``canconsensus sweep paper`` on its default grid (14 points of 30 s; with ``quick``
    the grid's first 4) at the default jobs, from the shell: points per CPU-minute."""
    from canconsensus.studies.sweep.executors import default_jobs
    from canconsensus.studies.sweep.grid import default_grid

    base = load_scenario("paper")
    grid = default_grid(base)
    points = grid.points()
    axes: tuple[str, ...] = ()
    if quick:
        points = points[:4]
        axes = _quick_sweep_axes(grid)
    jobs = default_jobs()
    walls: list[float] = []
    cpus: list[float] = []
    with tempfile.TemporaryDirectory() as tmp:
        for index in range(max(1, repeats // 2)):
            out = Path(tmp) / f"sweep-{index}"  # a fresh folder: no point is skipped
            wall, cpu = _timed_command(["sweep", "paper", *axes, "--jobs", str(jobs),
                                        "--no-plots", "--out", str(out)])
            results = json.loads((out / "results.json").read_text("utf-8"))
            if len(results["rows"]) != len(points) or results["failed"]:
                raise RuntimeError(f"sweep: {len(results['rows'])} of {len(points)} points "
                                   f"done, failed: {results['failed']}")
            walls.append(wall)
            if cpu is not None:
                cpus.append(cpu)
    wall = statistics.median(walls)
    return {
        # points per CPU-minute the sweep had: its wall time x its jobs (cores it held)
        "sweep_points_per_cpu_minute": len(points) / (wall * jobs / 60.0),
        # ... and per CPU-minute it used: its process tree's user + system time
        "sweep_points_per_used_cpu_minute": (
            len(points) / (statistics.median(cpus) / 60.0) if cpus else None),
        "sweep_throughput_points": len(points),
        "sweep_throughput_jobs": jobs,
        "seconds": {"wall": wall, "cpu": statistics.median(cpus) if cpus else None},
    }


SECTIONS: dict[str, Callable[..., dict[str, Any]]] = {
    "cosim_vs_raw_virtual": bench_cosim,
    "logging_overhead": bench_logging,
    "scaling": bench_scaling,
    "sweep_parallel_efficiency": bench_sweep,
    "replay_vs_cantools_decode": bench_replay,
    "timed_vs_virtual": bench_timed,
    "command_overhead": bench_command,
    "realtime_jitter": bench_realtime,
    "sweep_points_per_cpu_minute": bench_sweep_throughput,
    "fd_frame_bits_per_s": bench_fd,
    "secoc_overhead": bench_secoc,
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer repeats, smaller log")
    parser.add_argument("--only", nargs="+", choices=sorted(SECTIONS), help="run these only")
    parser.add_argument("--repeats", type=int, default=None,
                        help="runs of each side of a ratio (default 3; 1 with --quick)")
    args = parser.parse_args()
    repeats = args.repeats if args.repeats is not None else (1 if args.quick else 3)
    if repeats < 1:
        parser.error("--repeats: give at least 1")
    out: dict[str, Any] = {}
    for name in args.only or SECTIONS:
        fn = SECTIONS[name]
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        if fn is bench_replay:
            result = fn(100_000 if args.quick else 1_000_000, 1)
        elif fn is bench_sweep_throughput:
            result = fn(repeats, quick=args.quick)
        else:
            result = fn(repeats)
        seconds = result.pop("seconds", None)
        out.update(result)
        if seconds is not None:
            out.setdefault("seconds", {})[name] = seconds
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
