"""``canconsensus node ROLE [ID] SCENARIO``: run one node in this process (one per OS process)."""

from __future__ import annotations

import argparse
import json
import logging
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from canconsensus.cli.bus_args import add_bus_arguments, bus_config, open_buses
from canconsensus.cli.common import LOG_FORMATS, positive_float
from canconsensus.consensus.roles import Role, node_name
from canconsensus.errors import CanConsensusError, NodeTimeoutError
from canconsensus.network.codec import FrameCodec
from canconsensus.network.dbc import build_database
from canconsensus.network.keys import load_run_keys
from canconsensus.scenario.model import Scenario, load_scenario
from canconsensus.sim.lockstep import acceptance_filters, make_node, secoc_keys
from canconsensus.sim.node_runner import run_node, write_node_result
from canconsensus.sim.nodes.logger import LoggerNode

LOG = logging.getLogger(__name__)

ROLES = ("plant", "leader", "follower", "logger", "attacker")
#: Suffixes --log writes (the formats ``run --log-format`` offers and ``replay`` reads).
LOG_SUFFIXES = tuple(f".{fmt}" for fmt in LOG_FORMATS)


def check_output_file(flag: str, path: Path) -> None:
    """A file the node writes at the end must be writable from the start: fail now, not then."""
    if path.is_dir():
        raise CanConsensusError(f"{flag} {path}: is a folder, not a file")
    parent = path.parent
    if parent.exists() and not parent.is_dir():
        raise CanConsensusError(f"{flag} {path}: {parent} is a file, not a folder")
    if not parent.is_dir():
        raise CanConsensusError(f"{flag} {path}: folder {parent} does not exist")


def collect_fault_events(
    folder: Path, scenario: Scenario, timeout: float = 30.0
) -> list[dict[str, Any]]:
    """The fault events of every other node, from the result files they write when done.

    Read after the run, from files: no node reads another's objects while it runs.
    """
    names = [Role.PLANT, Role.LEADER,
             *[node_name(Role.FOLLOWER, i) for i in range(1, scenario.n_followers + 1)]]
    deadline = time.monotonic() + timeout
    events: list[dict[str, Any]] = []
    for name in names:
        path = folder / f"{name}.json"
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        try:
            events += json.loads(path.read_text("utf-8")).get("fault_events", [])
        except (OSError, ValueError):
            LOG.warning("no fault events from %s (%s missing or unreadable)", name, path)
    return events


def wait_for_file(path: Path, timeout: float) -> None:
    """Block until ``path`` exists (a launcher's start signal), at most ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while not path.exists():
        if time.monotonic() > deadline:
            raise NodeTimeoutError(f"--wait-for {path}: not there after {timeout:g} s")
        time.sleep(0.01)


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "node",
        help="run one node (plant, leader, follower ID, logger) on a bus",
        description=(
            "Run one node. Followers take their ID: node follower 2 paper -i socketcan -c vcan0"
        ),
    )
    p.add_argument("role", choices=ROLES)
    p.add_argument("target", nargs="+", metavar="[ID] SCENARIO",
                   help="follower ID (followers only), then the scenario")
    add_bus_arguments(p)
    p.add_argument("--realtime", action="store_true", help="pace SYNC by the wall clock")
    p.add_argument("--log", action="append", type=Path, default=[], metavar="FILE",
                   help="logger only: write every frame to FILE (format by suffix); repeatable")
    p.add_argument("--result", type=Path, help="write the node's result as JSON here")
    p.add_argument("--ready", type=Path, help="create this file once the bus is open")
    p.add_argument("--keys", type=Path, metavar="FILE",
                   help="SecOC key file (canconsensus keys SCENARIO -o FILE)")
    p.add_argument("--wait-for", type=Path, metavar="FILE",
                   help="after --ready, wait until FILE exists before starting (a launcher "
                   "that starts every node at once creates it when all are ready)")
    p.add_argument("--start-timeout", type=positive_float, default=300.0, metavar="S",
                   help="give up if no frame (or no --wait-for file) comes within S seconds "
                   "of the start (default 300: the other nodes may still be starting)")
    p.add_argument("--collect-faults", type=Path, metavar="DIR",
                   help="logger only: after the run, wait for the other nodes' result files "
                   "in DIR and log their injected faults on the MCAP /can/faults channel")
    p.add_argument("--step-timeout", type=positive_float, metavar="S",
                   help="wait this long for a step's frames before going on without them "
                   "(default 2 s; with --realtime half the control period)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    agent: int | None = None
    if args.role == "follower":
        if len(args.target) != 2:
            raise CanConsensusError("node follower: give the follower ID and the scenario")
        try:
            agent = int(args.target[0])
        except ValueError:
            raise CanConsensusError(
                f"node follower: ID must be an integer, got {args.target[0]!r}"
            ) from None
        spec = args.target[1]
    else:
        if len(args.target) != 1:
            raise CanConsensusError(f"node {args.role}: give only the scenario")
        spec = args.target[0]
    scenario = load_scenario(spec)
    if args.log and args.role != "logger":
        raise CanConsensusError(f"node {args.role}: --log is for the logger node only")
    for path in args.log:
        if path.suffix.lower() not in LOG_SUFFIXES:
            raise CanConsensusError(
                f"--log {path}: unknown log format {path.suffix or '(no suffix)'!r}; "
                f"use one of {', '.join(LOG_SUFFIXES)}"
            )
        check_output_file("--log", path)
    for flag, target in (("--result", args.result), ("--ready", args.ready)):
        if target is not None:
            check_output_file(flag, target)
    if args.collect_faults is not None:
        if args.role != "logger":
            raise CanConsensusError(
                f"node {args.role}: --collect-faults is for the logger node only"
            )
        if not args.collect_faults.is_dir():
            raise CanConsensusError(
                f"--collect-faults {args.collect_faults}: not a folder (the other nodes' "
                "--result files are read from it)"
            )
    # one bitrate and one frame format for the bus and the scenario (-b, --fd, can.fd)
    config, scenario = bus_config(args).agreed(scenario)
    if config.channel is None:
        raise CanConsensusError("node: give the bus channel with -c (e.g. -c vcan0)")
    if scenario.plant_io == "separate" and config.plant_channel is None:
        raise CanConsensusError(
            "node: this scenario puts plant I/O on a second bus; give --plant-channel"
        )
    if agent is not None and not 1 <= agent <= scenario.n_followers:
        raise CanConsensusError(
            f"node follower: ID must be in 1..{scenario.n_followers} for this scenario, got {agent}"
        )
    db = build_database(scenario)
    codec = FrameCodec(db, scenario)
    keys: Mapping[str, bytes] | None = None
    if args.keys is not None:
        if args.role in ("logger", "attacker"):
            raise CanConsensusError(f"node {args.role}: --keys is for the nodes that act on "
                                    "frames (the logger only measures; an attacker has none)")
        keys = load_run_keys(args.keys, scenario.graph.n_agents)
    if args.role not in ("logger", "attacker"):
        keys = secoc_keys(scenario, codec, keys)
    filters = (acceptance_filters(args.role, agent, scenario, codec)
               if config.filters_at_open else None)
    buses = open_buses(config, scenario, filters)
    try:
        node = make_node(
            args.role, agent, scenario, codec, buses, realtime=args.realtime,
            log_paths=args.log, dbc_text=str(db.as_dbc_string()),
            # The logger only reads and measures; its log files are written by a process
            # of their own, so that it keeps up with the bus.
            writer_process=True, clock=config.clock(args.realtime), keys=keys,
        )
    except BaseException:
        for bus in {id(b): b for b in buses.values()}.values():
            bus.shutdown()
        raise
    try:
        if args.ready is not None:
            args.ready.touch()
        if args.wait_for is not None:
            wait_for_file(args.wait_for, args.start_timeout)
        timeout = args.step_timeout
        if timeout is None:
            timeout = 0.5 * scenario.control_period_s if args.realtime else 2.0
        result = run_node(node, step_timeout=timeout, start_timeout=args.start_timeout)
        if args.collect_faults is not None and isinstance(node, LoggerNode):
            events = collect_fault_events(args.collect_faults, scenario)
            if events:
                node.record_faults(events)
    finally:
        node.shutdown()
    if args.result is not None:
        write_node_result(args.result, result)
    else:
        brief = {k: v for k, v in result.items() if not isinstance(v, list | dict)}
        print(json.dumps(brief))
    return 0
