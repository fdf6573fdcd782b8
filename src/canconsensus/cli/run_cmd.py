"""``canconsensus run [SCENARIO]``: co-simulate over CAN (or ``--reference``: no bus)."""

from __future__ import annotations

import argparse
import contextlib
import time
from pathlib import Path
from typing import Any

from ..cosim import BusConfig, jitter_summary, run_cosim
from ..errors import CanConsensusError
from ..outputs import previous_run_files, remove_stale_outputs, write_run_outputs
from ..processes import run_processes
from ..reference import run_reference
from ..scenario import Scenario
from .bus_args import add_bus_arguments, bus_config, open_buses
from .common import (
    FAULT_FLAGS,
    LOG_FORMATS,
    add_scenario_argument,
    add_scenario_overrides,
    make_out_dir,
    positive_float,
    scenario_from_args,
)


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "run",
        help="run a scenario: CAN co-simulation (default) or the bus-free reference",
        description="Co-simulate a scenario over python-can (virtual bus by default) and write "
        "summary.json, trajectory.csv, plots and logs of every frame to --out.",
    )
    add_scenario_argument(p)
    add_scenario_overrides(p)
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--reference", action="store_true", help="the bus-free reference loop")
    mode.add_argument("--processes", action="store_true", help="one OS process per node")
    p.add_argument("--out", type=Path, help="output folder (default: canconsensus-out/SCENARIO)")
    p.add_argument("--realtime", action="store_true",
                   help="pace SYNC by the wall clock at the control period")
    p.add_argument("--log-format", action="append", choices=LOG_FORMATS, dest="log_formats",
                   help="log formats to write as run.<format> (default: log and mcap)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--step-timeout", type=positive_float, metavar="S",
                   help="with --processes: how long a node waits for a step's frames before "
                   "it counts them lost (default 2 s; half a period with --realtime)")
    add_bus_arguments(p)
    p.set_defaults(func=run)


def check_bus(config: BusConfig, scenario: Scenario) -> None:
    """Open and close a hardware or OS bus once, so that a bad -i/-c fails naming them.

    The in-process buses (virtual, timed) cannot fail to open and are not probed.
    """
    if config.interface in ("virtual", "timed"):
        return
    buses = open_buses(config, scenario)
    for bus in {id(b): b for b in buses.values()}.values():
        bus.shutdown()


#: What only a run over a bus has: (attribute, flag) that --reference refuses.
_BUS_ONLY = (
    ("interface", "-i"), ("channel", "-c"), ("bus", "--bus"), ("plant_channel", "--plant-channel"),
    ("log_formats", "--log-format"), ("step_timeout", "--step-timeout"), *FAULT_FLAGS,
)


def run(args: argparse.Namespace) -> int:
    if args.reference:
        given = [flag for attr, flag in _BUS_ONLY if getattr(args, attr, None) not in (None, [])]
        if given:
            raise CanConsensusError(
                f"--reference runs the bus-free loop, which has no bus, logs or faults: "
                f"drop {', '.join(given)}"
            )
    scenario = scenario_from_args(args)
    out: Path = args.out or Path("canconsensus-out") / scenario.name
    created = _first_missing(out)  # the top folder this run makes, if it makes one
    make_out_dir(out)
    started = time.perf_counter()
    partials: list[Path] = []
    done = False
    try:
        code = _run(args, scenario, out, started, partials)
        done = True
        return code
    finally:
        # Logs are written under a partial name and renamed when the run is done; a run
        # that fails leaves the previous run's logs alone and takes its partial ones away.
        for partial in partials:
            with contextlib.suppress(OSError):
                partial.unlink(missing_ok=True)
        if created is not None and not done:  # folders this run made and never filled
            _remove_empty_tree(created)


def _first_missing(path: Path) -> Path | None:
    """The outermost folder of ``path`` that does not exist yet (None: it exists)."""
    missing = None
    for folder in (path, *path.parents):
        if folder.exists():
            break
        missing = folder
    return missing


def _remove_empty_tree(top: Path) -> None:
    """Remove ``top`` and the folders under it, deepest first, as far as they are empty."""
    folders = sorted((p for p in top.rglob("*") if p.is_dir() and not p.is_symlink()),
                     key=lambda p: len(p.parts), reverse=True)
    for folder in [*folders, top]:
        with contextlib.suppress(OSError):
            folder.rmdir()  # only if empty


def partial_name(path: Path) -> Path:
    """Where a log is written until the run is done (the suffix picks the format)."""
    return path.with_name(f"{path.stem}.partial{path.suffix}")


def _run(
    args: argparse.Namespace, scenario: Scenario, out: Path, started: float,
    partials: list[Path],
) -> int:
    extra: dict[str, Any] = {}
    log_paths: list[Path] = []
    traffic_plots: list[Path] = []
    if args.reference:
        if args.realtime:
            raise CanConsensusError("--realtime paces the bus; the reference loop has none")
        result = run_reference(scenario)
        headline_traffic = None
    else:
        formats = args.log_formats or ["log", "mcap"]
        log_paths = [out / f"run.{fmt}" for fmt in dict.fromkeys(formats)]
        for path in log_paths:
            if path.is_dir():
                raise CanConsensusError(f"{path}: is a folder; the run writes its log there")
        partials.extend(partial_name(path) for path in log_paths)
        config = bus_config(args)
        if args.processes and config.interface == "timed":
            raise CanConsensusError("the timed bus lives in one process; drop --processes")
        check_bus(config, scenario)
        if args.processes:
            result, nodes = run_processes(
                scenario, out, bus=config, realtime=args.realtime, log_paths=partials,
                step_timeout=args.step_timeout,
            )
        else:
            result, nodes = run_cosim(
                scenario, bus=config, realtime=args.realtime, log_paths=partials
            )
        traffic = nodes["logger"]["traffic"]
        headline_traffic = traffic
        extra.update(traffic)
        extra["logs"] = [p.name for p in log_paths]
        if args.realtime and "sync_wall" in nodes["plant"]:
            extra["period_jitter_s"] = jitter_summary(
                nodes["plant"]["sync_wall"], scenario.control_period_s
            )
        if not args.no_plots:
            from ..plots import plot_bus_traffic

            traffic_plots = plot_bus_traffic(
                0.1, nodes["logger"]["windowed_bits"], traffic["bitrate"], out
            )
    extra["wall_time_s"] = time.perf_counter() - started
    previous = previous_run_files(out)
    written: list[Path] = list(traffic_plots)
    summary = write_run_outputs(
        result, out, extra, plots=not args.no_plots, written=written,
        also=[p.name for p in [*traffic_plots, *log_paths]],
    )
    for final, partial in zip(log_paths, partials, strict=True):
        if partial.exists():
            written.append(partial.replace(final))
    remove_stale_outputs(out, previous, written)
    print(headline(summary, headline_traffic, out))
    return 0


def headline(summary: dict[str, Any], traffic: dict[str, Any] | None, out: Path) -> str:
    parts = [f"{summary['scenario']} [{summary['mode']}]"]
    if traffic is not None:
        parts.append(f"{traffic['bits_per_second']:,.0f} bit/s on the wire")
        parts.append(
            f"bus load {100 * traffic['bus_load']:.1f}% "
            f"(peak {100 * traffic['peak_bus_load']:.1f}%)"
        )
    if summary.get("frames_dropped") or summary.get("frames_corrupted") or summary.get(
        "frames_silenced"
    ):
        parts.append(
            f"{summary['frames_dropped']} lost, {summary['frames_corrupted']} corrupted "
            f"({summary['corruptions_detected']} detected), {summary['frames_silenced']} silenced"
        )
    timing = summary.get("timing")
    if timing:  # the timed bus: how long frames queued, and steps that did not fit
        kind, worst = max(timing["delay_s"].items(), key=lambda item: item[1]["max"])
        parts.append(f"queue delay max {1e3 * worst['max']:.2f} ms ({kind}), "
                     f"{summary['overruns']} overruns")
    elif summary.get("overruns"):
        parts.append(f"{summary['overruns']} overruns")
    parts.append(f"final position error {summary['final_position_error']:.3g} m")
    settle = summary.get("settling_time_s")
    parts.append(f"settled at {settle:.2f} s" if settle is not None else "not settled")
    parts.append(f"-> {out}")
    return ", ".join(parts)
