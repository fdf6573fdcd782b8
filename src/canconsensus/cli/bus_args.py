"""python-can's own bus flags (``-i``, ``-c``, ``-b``, ...) turned into a :class:`BusConfig`."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from typing import TYPE_CHECKING

import can
import can.cli

from canconsensus.errors import CanConsensusError, first_line
from canconsensus.scenario.model import Scenario
from canconsensus.sim.buses import BusConfig

if TYPE_CHECKING:
    from can.typechecking import CanFilter


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    can.cli.add_bus_arguments(parser)
    parser.add_argument(
        "--bus",
        choices=("virtual", "timed"),
        help="in-process bus: python-can's virtual bus (default) or our timed bus, which "
        "models bitrate, arbitration and delays in virtual time (same as -i timed)",
    )
    parser.add_argument(
        "--plant-channel",
        metavar="CHANNEL",
        help="second channel for plant I/O when the scenario sets can.plant_io = 'separate'",
    )


def bus_config(args: argparse.Namespace) -> BusConfig:
    kwargs = dict(getattr(args, "bus_kwargs", {}) or {})
    for name in ("fd", "data_bitrate", "timing"):
        if name in args:
            kwargs[name] = getattr(args, name)
    given, bus = getattr(args, "interface", None), getattr(args, "bus", None)
    if given is not None and bus is not None and given != bus:
        raise CanConsensusError(f"-i {given} and --bus {bus} name two buses: give one")
    interface = given or bus or "virtual"
    return BusConfig(
        interface=interface,
        channel=getattr(args, "channel", None),
        plant_channel=getattr(args, "plant_channel", None),
        bitrate=getattr(args, "bitrate", None),
        kwargs=kwargs,
    )


def open_buses(
    config: BusConfig, scenario: Scenario, filters: Sequence[CanFilter] | None = None
) -> dict[str, can.BusABC]:
    """:meth:`BusConfig.open_for`, with a bus that will not open as one line naming -i/-c."""
    try:
        return config.open_for(scenario, filters)
    except (OSError, can.CanError, ValueError, TypeError) as exc:
        raise _open_error(config, config.channel, exc) from None


def open_bus(config: BusConfig, what: str = "") -> can.BusABC:
    """One bus on ``config.channel`` (python-can's default channel if None); one line if it
    will not open. ``what`` names the use in that line (e.g. ``--play: ``)."""
    try:
        return config.open(config.channel, virtual_time=False)
    except (OSError, can.CanError, ValueError, TypeError) as exc:
        raise _open_error(config, config.channel, exc, what) from None


def _open_error(
    config: BusConfig, channel: str | None, exc: BaseException, what: str = ""
) -> CanConsensusError:
    # TypeError: a python-can backend called without an argument it needs
    # (socketcand without host and port), which python-can passes on as is.
    why = first_line(exc)
    where = f" -c {channel}" if channel is not None else ""
    return CanConsensusError(f"{what}-i {config.interface}{where}: cannot open the bus: {why}")
