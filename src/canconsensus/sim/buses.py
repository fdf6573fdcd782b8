"""How a node's buses are opened: a python-can interface and one or two channels.

:class:`BusConfig` is the one place where a run's bus is chosen; it also says how the
logger must time the frames that bus delivers (:meth:`BusConfig.clock`).
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can

from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.network import socketcan
from canconsensus.network.traffic import Clock
from canconsensus.scenario.model import Scenario, error_key
from canconsensus.sim.nodes.base import BACKBONE, PLANT_BUS

if TYPE_CHECKING:
    from can.typechecking import CanFilter

__all__ = ["BusConfig"]

_run_ids = itertools.count()


#: The bus options (python-can's flags) that set a key of the scenario's ``[can]``.
_BUS_OPTIONS = {"bitrate": "-b/--bitrate", "fd": "--fd", "data_bitrate": "--data-bitrate"}


def _blame_bus_option(
    source: str, overrides: dict[str, Any], exc: ScenarioError
) -> ScenarioError:
    """A bad value that a bus option put in the scenario names the option, with its value
    (the user never wrote ``can.data_bitrate`` in the scenario)."""
    found = error_key(exc, source)
    if found is None:
        return exc
    section, _, key = found[0].partition(".")
    if section != "can" or key not in overrides or key not in _BUS_OPTIONS:
        return exc
    value = "" if overrides[key] is True else f" {overrides[key]}"
    return ScenarioError(f"{_BUS_OPTIONS[key]}{value} (sets can.{key} of {source}):{found[1]}")


@dataclass
class BusConfig:
    """How to open a node's buses: a python-can interface and one or two channels."""

    interface: str = "virtual"
    channel: str | None = None
    plant_channel: str | None = None
    bitrate: int | None = None
    kwargs: dict[str, Any] = field(default_factory=dict)

    def agreed(self, scenario: Scenario) -> tuple[BusConfig, Scenario]:
        """The bus and the scenario with one bitrate: the bus's if it names one (the
        scenario's ``can.bitrate`` follows it, so the meter measures against it), else
        the scenario's (the timed bus runs at it). Hardware and OS buses get a bitrate
        only where one is named: a site's wiring sets its own."""
        if self.plant_channel is not None and scenario.plant_io != "separate":
            raise CanConsensusError(
                f"--plant-channel {self.plant_channel}: {scenario.source} puts every frame on "
                "one bus (can.plant_io = 'shared'); set can.plant_io = 'separate' for a second")
        kwargs = dict(self.kwargs)
        can_overrides: dict[str, Any] = {}
        if self.bitrate is not None and self.bitrate != scenario.bitrate:
            can_overrides["bitrate"] = self.bitrate
        # CAN FD: python-can's --fd and --data-bitrate set the scenario's can.fd and
        # can.data_bitrate, and every bus opens FD-capable at the scenario's data bitrate.
        if kwargs.pop("fd", False):
            can_overrides["fd"] = True
        data_bitrate = kwargs.pop("data_bitrate", None)
        if data_bitrate is not None:
            if not (can_overrides.get("fd") or scenario.fd):
                raise CanConsensusError(
                    f"--data-bitrate {data_bitrate}: needs CAN FD (--fd or can.fd = true)")
            can_overrides["data_bitrate"] = data_bitrate
        if can_overrides:
            try:
                scenario = scenario.with_overrides(extra={"can": can_overrides})
            except ScenarioError as exc:
                raise _blame_bus_option(scenario.source, can_overrides, exc) from None
        if scenario.fd:
            kwargs["fd"] = True
            kwargs["data_bitrate"] = scenario.data_bitrate
        bitrate = self.bitrate
        if bitrate is None and self.interface == "timed":
            bitrate = scenario.bitrate
        return BusConfig(self.interface, self.channel, self.plant_channel, bitrate,
                         kwargs), scenario

    def resolved(self, scenario: Scenario) -> BusConfig:
        """Fill in channel names (unique per run for the in-process virtual bus)."""
        channel = self.channel
        if channel is None:
            channel = f"canconsensus-{os.getpid()}-{next(_run_ids)}"
        plant_channel = self.plant_channel
        if scenario.plant_io == "separate" and plant_channel is None:
            plant_channel = f"{channel}-plant"
        return BusConfig(self.interface, channel, plant_channel, self.bitrate, dict(self.kwargs))

    @property
    def filters_at_open(self) -> bool:
        """Whether a node's acceptance filters must be given when its bus opens: a
        python-can-remote server filters what it forwards to a client only by the filters
        of the client's bus request (``set_filters`` later filters nothing: the remote
        bus's own ``recv`` skips python-can's filtering, so every frame crosses the socket
        and the node drops what it does not want, most of its time spent taking them)."""
        return self.interface == "remote"

    def open(
        self, channel: str | None, *, virtual_time: bool = True,
        filters: Sequence[CanFilter] | None = None,
    ) -> can.BusABC:
        """A python-can bus on ``channel`` (None: the interface's default channel).

        ``virtual_time``: frames on the virtual bus keep the timestamps their senders
        gave them (a node's step time) instead of the time of sending.

        ``filters``: the acceptance filters of the node that will own the bus
        (:meth:`Node.acceptance_filters <canconsensus.sim.nodes.base.Node.acceptance_filters>`),
        for an interface that takes them only at opening (:attr:`filters_at_open`); every
        other interface gets them from :meth:`Node.install_filters`, and ignores these.
        """
        kwargs: dict[str, Any] = dict(self.kwargs)
        if filters is not None and self.filters_at_open:
            kwargs["can_filters"] = list(filters)
        if self.interface == "timed":
            kwargs.setdefault("clock", "virtual")  # the lockstep driver owns the segment's time
        if virtual_time and self.interface in ("virtual", "hub", "remote"):
            # Virtual time: frames keep the step time their sender stamped (the hub
            # carries it as given; a remote server hands this on to its virtual bus).
            kwargs.setdefault("preserve_timestamps", True)
        if self.bitrate is not None:
            kwargs["bitrate"] = self.bitrate
        if self.interface != "socketcan":
            return can.Bus(interface=self.interface, channel=channel, **kwargs)
        socketcan.check_interface(channel or "")
        try:
            bus = can.Bus(interface=self.interface, channel=channel, **kwargs)
        except OSError as exc:
            socketcan.close_half_open(exc)
            raise
        # A node that falls behind a burst must not lose frames in the kernel.
        socketcan.enlarge_receive_buffer(bus)
        return bus

    def clock(self, realtime: bool) -> Clock:
        """How the logger times frames on these buses.

        The virtual bus (and the hub, and a python-can-remote server hosting a virtual
        bus) keeps the step time each sender stamped, and the timed bus stamps its own
        virtual time; a bus that stamps the wall clock (SocketCAN and every hardware
        interface) tells the run's time only when SYNC is paced by the wall clock
        (``realtime``). Otherwise each frame is timed by the step it follows, as the
        virtual bus would have stamped it.
        """
        if realtime or self.interface in ("virtual", "hub", "remote", "timed"):
            return Clock.TIMESTAMPS
        return Clock.STEPS

    def open_for(
        self, scenario: Scenario, filters: Sequence[CanFilter] | None = None
    ) -> dict[str, can.BusABC]:
        """A node's buses: the backbone, and the plant I/O bus if the scenario has one
        (``filters``: as :meth:`open`)."""
        buses = {BACKBONE: self.open(str(self.channel), filters=filters)}
        if scenario.plant_io == "separate":
            buses[PLANT_BUS] = self.open(str(self.plant_channel), filters=filters)
        return buses
