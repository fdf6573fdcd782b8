"""``canconsensus run [SCENARIO]``: co-simulate over CAN (or ``--reference``: no bus)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from canconsensus.api import STEP_TIMEOUT_ONLY, write_run
from canconsensus.cli.bus_args import add_bus_arguments, bus_config, open_buses
from canconsensus.cli.common import (
    FAULT_FLAGS,
    LOG_FORMATS,
    add_scenario_argument,
    add_scenario_overrides,
    make_out_dir,
    positive_float,
    scenario_from_args,
)
from canconsensus.errors import CanConsensusError
from canconsensus.files import first_missing, remove_empty_tree
from canconsensus.scenario.model import Scenario
from canconsensus.sim.buses import BusConfig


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
    p.add_argument("--keys", type=Path, metavar="FILE",
                   help="SecOC keys of every node (canconsensus keys SCENARIO -o FILE)")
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
    if config.channel is None:
        raise CanConsensusError(
            f"-i {config.interface}: give the bus channel with -c (e.g. -c vcan0)")
    buses = open_buses(config, scenario)
    for bus in {id(b): b for b in buses.values()}.values():
        bus.shutdown()


#: What only a run over a bus has: (attribute, flag) that --reference refuses.
_BUS_ONLY = (
    ("interface", "-i"), ("channel", "-c"), ("bus", "--bus"), ("plant_channel", "--plant-channel"),
    ("log_formats", "--log-format"), ("step_timeout", "--step-timeout"), *FAULT_FLAGS,
    ("keys", "--keys"), ("spoof", "--spoof"), ("replay_attack", "--replay-attack"),
    ("masquerade", "--masquerade"),
)


def run(args: argparse.Namespace) -> int:
    if args.reference:
        given = [flag for attr, flag in _BUS_ONLY if getattr(args, attr, None) not in (None, [])]
        if given:
            raise CanConsensusError(
                f"--reference runs the bus-free loop, which has no bus, logs or faults: "
                f"drop {', '.join(given)}"
            )
        if args.realtime:
            raise CanConsensusError("--realtime paces the bus; the reference loop has none")
    if args.step_timeout is not None and not args.processes and not args.reference:
        raise CanConsensusError(f"--step-timeout: {STEP_TIMEOUT_ONLY % '--processes'}")
    scenario = scenario_from_args(args)
    out: Path = args.out or Path("canconsensus-out") / scenario.name
    created = first_missing(out)  # the top folder this run makes, if it makes one
    make_out_dir(out)
    done = False
    try:
        config = None
        if not args.reference:
            config = bus_config(args)
            check_bus(config, scenario)
        result = write_run(
            scenario, out, config, processes=args.processes, realtime=args.realtime,
            step_timeout=args.step_timeout, log_formats=args.log_formats,
            plots=not args.no_plots, reference_loop=args.reference, keys=args.keys,
        )
        done = True
    finally:
        if created is not None and not done:  # a bad bus or an interrupt: no empty folders
            remove_empty_tree(created)
    summary = result.summary()
    print(headline(summary, None if args.reference else summary, out))
    return 0


def headline(summary: dict[str, Any], traffic: dict[str, Any] | None, out: Path) -> str:
    tags = [summary["mode"]]
    if traffic is not None and traffic.get("fd"):
        tags.append("CAN FD")
    if "secoc_rejected" in summary:
        tags.append("SecOC")
    parts = [f"{summary['scenario']} [{', '.join(tags)}]"]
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
    if "attack_frames_sent" in summary:
        parts.append(f"attack: {summary['attack_frames_sent']} frames sent, "
                     f"{summary['attack_frames_accepted']} accepted, max spread "
                     f"{summary['attack_max_spread_m']:.3g} m")
    rejected = summary.get("secoc_rejected")
    if rejected:
        parts.append(f"SecOC rejected {sum(rejected.values())} frames")
    parts.append(f"final position error {summary['final_position_error']:.3g} m")
    settle = summary.get("settling_time_s")
    parts.append(f"settled at {settle:.2f} s" if settle is not None else "not settled")
    parts.append(f"-> {out}")
    return ", ".join(parts)
