"""Arguments shared by several subcommands."""

from __future__ import annotations

import argparse

from ..quantizers import QUANTIZER_NAMES
from ..scenario import STATE_CODINGS, Scenario, load_scenario


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not value > 0 or value != value or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def add_scenario_argument(parser: argparse.ArgumentParser, optional: bool = True) -> None:
    parser.add_argument(
        "scenario",
        nargs="?" if optional else None,
        default="paper",
        help="a built-in scenario (paper, single) or a TOML file (default: paper)",
    )


def add_scenario_overrides(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("scenario overrides")
    group.add_argument("--quantizer", choices=QUANTIZER_NAMES, help="input quantizer kind")
    group.add_argument("--no-zoom", action="store_true", help="hold k = k0")
    group.add_argument("--duration", type=positive_float, metavar="S", help="run length (s)")
    group.add_argument(
        "--states", choices=STATE_CODINGS, help="state coding on the wire (exact = wide signals)"
    )
    group.add_argument(
        "--event-triggered", action="store_true",
        help="send a STATE frame only when its innovation is non-zero (plus heartbeats)",
    )


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    if any(
        getattr(args, name, None)
        for name in ("quantizer", "no_zoom", "duration", "states", "event_triggered")
    ):
        scenario = scenario.with_overrides(
            quantizer=args.quantizer,
            zoom=False if args.no_zoom else None,
            duration_s=args.duration,
            state_coding=args.states,
            event_triggered=True if getattr(args, "event_triggered", False) else None,
        )
    return scenario
