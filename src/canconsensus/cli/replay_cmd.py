"""``canconsensus replay FILE``: decode and measure a traffic log, optionally play it back."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import can
import can.cli

from canconsensus.cli.bus_args import bus_config, open_bus
from canconsensus.cli.common import positive_float
from canconsensus.files import write_json
from canconsensus.studies.replay import LOG_SUFFIXES, UNKNOWN, play, replay

#: --speed's range: slower than a millionth, a second of traffic is past a week and the
#: frames' wall-clock times overflow what the OS can sleep to; faster than a million, the
#: whole log goes out as fast as the bus takes it anyway.
MIN_SPEED, MAX_SPEED = 1e-6, 1e6


def _speed(text: str) -> float:
    value = positive_float(text)
    if not MIN_SPEED <= value <= MAX_SPEED:
        raise argparse.ArgumentTypeError(
            f"must be in {MIN_SPEED:g}..{MAX_SPEED:g}, got {text!r}")
    return value


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "replay",
        help="decode, measure and plot a traffic log, or play it back onto a bus",
        description="Read a traffic log (" + ", ".join(LOG_SUFFIXES) + "), decode every frame "
        "through the DBC and report bits on the wire, bus load and the consensus accuracy of "
        "the SENSOR frames, exactly as the live logger node measures a run. A damaged log "
        "gives the figures of the frames before the damage and says where it is. --dbc may be "
        "any DBC (a site's): it adds the wire figures per message and per sender, and one "
        "without our messages gives those alone. -b/--bitrate and --data-bitrate give the "
        "bus the log was captured on (default: the scenario's). With --play the frames are "
        "sent on a python-can bus (default: virtual) with their original timing.",
    )
    p.add_argument("file", type=Path, metavar="FILE", help="the log to replay")
    p.add_argument("--dbc", type=Path, metavar="DBC",
                   help="DBC to decode with, any DBC: also prints the wire figures per sender "
                   "and message (default: the log's attached network.dbc, else the "
                   "scenario's own)")
    p.add_argument("--scenario", metavar="SCENARIO",
                   help="built-in scenario or TOML file, for logs without an attached "
                   "scenario.toml (default: paper)")
    p.add_argument("--out", type=Path, metavar="DIR", help="write summary.json and plots here")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--play", action="store_true",
                   help="also send the frames on the bus given by the bus arguments")
    p.add_argument("--speed", type=_speed, default=1.0, metavar="X",
                   help=f"playback speed factor (2 = twice as fast; default 1), "
                   f"{MIN_SPEED:g} to {MAX_SPEED:g}")
    can.cli.add_bus_arguments(p)
    p.set_defaults(func=run, interface="virtual")


def _percent(x: Any) -> str:
    return f"{100 * x:.1f} %" if isinstance(x, float) and math.isfinite(x) else "n/a"


def headline(summary: dict[str, Any]) -> str:
    """One line: frames, bits/s, bus load, final error, unknown frames, damage."""
    bps = summary.get("bits_per_second")
    rate = f"{bps:,.0f} bit/s" if isinstance(bps, float) and math.isfinite(bps) else "n/a bit/s"
    parts = [
        f"{summary['source']}: {summary['frames']} frames, {rate} on the wire, "
        f"bus load {_percent(summary.get('bus_load'))} "
        f"(peak {_percent(summary.get('peak_bus_load'))})"
    ]
    if "final_position_error" in summary:
        parts.append(
            f"final error {summary['final_position_error']:.4g} m, "
            f"{summary['final_velocity_error']:.4g} m/s"
        )
    elif summary.get("foreign_dbc"):
        parts.append("none of our messages in the DBC, no accuracy figures")
    else:
        parts.append("no SENSOR frames, no accuracy figures")
    if summary.get("scenario_assumed"):
        parts.append(f"measured as scenario {summary['scenario']!r} (the log names none; "
                     "--scenario gives the run's own)")
    if summary.get("unknown_frames"):
        parts.append(f"{summary['unknown_frames']} frames unknown to the DBC")
    if summary.get("malformed_frames"):
        parts.append(f"{summary['malformed_frames']} malformed frames")
    if summary.get("timestamps_backwards"):
        parts.append(f"WARNING: {summary['timestamps_backwards']} frames stamped earlier than "
                     "the frame before them (figures unreliable)")
    if summary.get("damage_note"):
        parts.append(f"DAMAGED: {summary['damage_note']}")
    return "; ".join(parts)


def _rate(x: Any) -> str:
    return f"{x:,.0f}" if isinstance(x, float) and math.isfinite(x) else "n/a"


def _table(rows: list[tuple[str, ...]]) -> list[str]:
    """Rows of cells: the first column left-aligned, the numbers right-aligned, the
    last (a list of names) left-aligned."""
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    out = []
    for row in rows:
        cells = [row[0].ljust(widths[0]), *(c.rjust(w) for c, w in zip(
            row[1:-1], widths[1:-1], strict=True)), row[-1]]
        out.append("  " + "  ".join(cells).rstrip())
    return out


def breakdown_lines(summary: dict[str, Any]) -> list[str]:
    """The wire figures per sender and per DBC message (those on the bus), as two tables."""
    by_message: dict[str, dict[str, Any]] = summary.get("by_message") or {}
    by_sender: dict[str, dict[str, Any]] = summary.get("by_sender") or {}
    if not by_message:
        return []
    senders: list[tuple[str, ...]] = [("sender", "frames", "bit/s", "bus load", "messages")]
    senders += [
        (name, str(r["frames"]), _rate(r["bits_per_second"]), _percent(r["bus_load"]),
         "" if r["messages"] == [name]  # a bucket: (unknown), (error frames)
         else ", ".join(m for m in r["messages"] if by_message[m]["frames"]))
        for name, r in by_sender.items() if r["frames"]
    ]
    messages: list[tuple[str, ...]] = [("message", "ID", "frames", "bit/s", "bus load", "sender")]
    for name, r in by_message.items():
        if not r["frames"]:
            continue
        if name == UNKNOWN:
            ids = summary.get("unknown_frame_ids") or []
            frame_id = f"{len(ids)} ID{'s' if len(ids) != 1 else ''}"
        elif r["frame_id"] is None:
            frame_id = ""
        else:
            width = 8 if r["extended"] else 3
            frame_id = f"0x{r['frame_id']:0{width}X}"
        messages.append((name, frame_id, str(r["frames"]), _rate(r["bits_per_second"]),
                         _percent(r["bus_load"]), ", ".join(r["senders"])))
    lines = [f"by sender ({summary['dbc_source']}):", *_table(senders),
             "by message:", *_table(messages)]
    silent = sum(1 for r in by_message.values()
                 if r["frame_id"] is not None and not r["frames"])
    if silent:
        lines.append(f"  ({silent} of the DBC's messages not in the log)")
    return lines


def run(args: argparse.Namespace) -> int:
    summary = replay(
        args.file,
        dbc=args.dbc,
        scenario=args.scenario,
        out_dir=args.out,
        plots=not args.no_plots,
        bitrate=getattr(args, "bitrate", None),
        data_bitrate=getattr(args, "data_bitrate", None),
    )
    print(headline(summary))
    lines = breakdown_lines(summary) if args.dbc is not None else []
    if lines:  # only for a DBC given: without one the line above is all, as scripts expect
        print("\n".join(lines))
    if not args.play:
        return 0
    bus = open_bus(bus_config(args), "--play: ")
    span = float(summary.get("log_span_s") or 0.0)
    # Say up front how long the play-back takes: at --speed 1e-9 a 5 s log is 160 years.
    print(f"playing {summary['frames']} frames, {span:.6g} s of traffic at speed "
          f"{args.speed:g}: {span / args.speed:.6g} s (Ctrl-C stops)", flush=True)
    try:
        played = play(args.file, bus, speed=args.speed)
    finally:
        bus.shutdown()
    t = played["timing_error_s"]
    print(
        f"played {played['frames']} frames in {played['wall_s']:.3f} s at speed "
        f"{played['speed']:g} on {getattr(args, 'interface', '?')}: timing error "
        f"p50 {1e6 * t['p50']:.0f} us, p99 {1e6 * t['p99']:.0f} us, max {1e6 * t['max']:.0f} us"
    )
    if args.out is not None:
        summary["play"] = played
        write_json(args.out / "summary.json", summary)
    return 0
