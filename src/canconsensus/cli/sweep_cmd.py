"""``canconsensus sweep [SCENARIO]``: a bandwidth-versus-accuracy grid, every point over CAN."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from canconsensus.cli.common import check_out_dir, positive_float, probability
from canconsensus.studies.sweep import (
    CAN_MODES,
    DATA_BITRATE_RANGE,
    DEFAULT_BUS,
    DEFAULT_TARGET_ERROR,
    DEFAULT_X,
    SWEEP_BUSES,
    SWEEP_KINDS,
    X_AXES,
    build_grid,
    front_table,
    load_base,
    load_study,
    run_sweep,
)

T = TypeVar("T")


def _list_of(convert: Callable[[str], T], what: str) -> Callable[[str], tuple[T, ...]]:
    def parse(text: str) -> tuple[T, ...]:
        items = [item.strip() for item in text.split(",") if item.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"expected a comma-separated list of {what}")
        return tuple(convert(item) for item in items)

    return parse


def _kind(text: str) -> str:
    if text not in SWEEP_KINDS:
        raise argparse.ArgumentTypeError(
            f"unknown quantizer {text!r}; choose from {', '.join(SWEEP_KINDS)}"
        )
    return text


def _int_at_least(lo: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {value}")
        return value

    return parse


def _can_mode(text: str) -> str:
    value = text.lower()
    if value not in CAN_MODES:
        raise argparse.ArgumentTypeError(
            f"unknown CAN mode {text!r}; choose from {', '.join(CAN_MODES)}")
    return value


def _data_bitrate(text: str) -> int:
    lo, hi = DATA_BITRATE_RANGE
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer bitrate (bit/s): {text!r}") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"must be in {lo}..{hi} bit/s, got {value}")
    return value


def _switch(text: str) -> bool:
    value = text.lower()
    if value in ("on", "true", "yes", "1"):
        return True
    if value in ("off", "false", "no", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "sweep",
        help="sweep quantizers, state bits and rates; bits/s on the wire vs consensus error",
        description="Run a grid of co-simulations over CAN (one full run per point) and write "
        "results.csv, results.json, pareto.png and pareto.txt to --out. Lists are "
        "comma-separated. Without any axis flag (or study axis) the default grid runs: "
        "adaptive at 4, 8 and 12-bit states, periodic and event-triggered, and float32, each "
        "at h and 2h (14 points); with one, every axis not given keeps the scenario's own "
        "value. "
        "Finished points are kept in OUT/points/ and skipped by a rerun; Ctrl-C keeps them "
        "and writes the results so far (exit 130).",
    )
    p.add_argument("scenario", nargs="?", default=None,
                   help="a built-in scenario (paper, single) or a TOML file "
                   "(default: the study file's, else paper)")
    p.add_argument("--out", type=Path, help="output folder (default: canconsensus-out/sweep-NAME)")
    p.add_argument("--jobs", type=_int_at_least(1), metavar="N",
                   help="worker processes on this machine (default: min(2, cores))")
    p.add_argument("--study", type=Path, metavar="FILE",
                   help="a TOML study file with a [sweep] table of lists (flags override it)")
    p.add_argument("--scheduler", metavar="URL",
                   help="run the points on an existing Dask cluster, e.g. tcp://127.0.0.1:8786 "
                   "(needs pip install 'canconsensus[dask]')")
    p.add_argument("--target-error", type=positive_float, metavar="E",
                   help="tail position error (m, max over the last 10%% of a run) for the headline "
                   f"(default {DEFAULT_TARGET_ERROR:g})")
    p.add_argument("--no-plots", action="store_true", help="skip pareto.png")
    p.add_argument("--bus", choices=SWEEP_BUSES, default=DEFAULT_BUS,
                   help="run each point on the timed bus at the scenario's bitrate (default: "
                        "it models arbitration and the bitrate) or on python-can's virtual "
                        "bus")
    p.add_argument("--x", choices=tuple(X_AXES), default=None, dest="x_axis",
                   help="the Pareto front's and plot's x axis: bits (bits per second on the "
                   "wire, the default) or bus-load (the share of time on the wire: with CAN "
                   "FD's two bitrates bits alone no longer give time)")
    g = p.add_argument_group("axes")
    g.add_argument("--quantizers", type=_list_of(_kind, "quantizer kinds"), metavar="LIST",
                   help=f"from {', '.join(SWEEP_KINDS)} (float32: 32-bit float states with "
                   "the scenario's input quantizer)")
    g.add_argument("--state-bits", type=_list_of(_int_at_least(2), "integers"), metavar="LIST",
                   help="state codeword widths (position and velocity); steps scale as "
                   "step * 2**(scenario_bits - bits) to keep the range")
    g.add_argument("--period", type=_list_of(positive_float, "numbers"), metavar="LIST",
                   help="control periods h (s)")
    g.add_argument("--seeds", type=_list_of(_int_at_least(0), "integers"), metavar="LIST",
                   help="scenario seeds")
    g.add_argument("--omega", type=_list_of(positive_float, "numbers"), metavar="LIST",
                   help="input quantizer uniform steps omega")
    g.add_argument("--input-bits", type=_list_of(_int_at_least(2), "integers"), metavar="LIST",
                   help="input (CMD) codeword widths: each runs the finest omega whose codebook "
                   "fits (uniform, dynamic-uniform and adaptive quantizers; not with --omega)")
    g.add_argument("--followers", type=_list_of(_int_at_least(1), "integers"), metavar="LIST",
                   help="numbers of followers (the paper's graph, generalised: leader to 1 "
                   "and N, i <-> i+1)")
    g.add_argument("--event-triggered", type=_list_of(_switch, "on/off values"), metavar="LIST",
                   help="event-triggered STATE transmission: off, on or off,on "
                   "(float32 points are always periodic)")
    g.add_argument("--loss", type=_list_of(probability, "probabilities"), metavar="LIST",
                   help="probabilities that a STATE frame is lost (as run --loss; drawn "
                   "from the seed)")
    g.add_argument("--can", type=_list_of(_can_mode, "CAN modes"), metavar="LIST",
                   help="classic, fd or classic,fd: classic CAN or CAN FD frames (the same "
                   "codewords; FD frames carry a data phase at --data-bitrate)")
    g.add_argument("--data-bitrate", type=_list_of(_data_bitrate, "bitrates"), metavar="LIST",
                   help="CAN FD data-phase bitrates (bit/s), e.g. 2000000,5000000; FD points "
                   "only (classic points run once)")
    g.add_argument("--secoc", type=_list_of(_switch, "on/off values"), metavar="LIST",
                   help="SecOC: off, on or off,on. On authenticates every frame (a 24-bit MAC "
                   "and 8-bit freshness, as run --secoc, or the scenario's own) and so runs "
                   "CAN FD; without --can on a classic scenario every point runs FD, so that "
                   "each on point has its off twin. Keys are drawn from each point's seed "
                   "(study keys, not secret). The cost is printed after the front")
    g.add_argument("--duration", type=positive_float, metavar="S", help="run length (s)")
    p.set_defaults(func=run)


_AXES = (("quantizers", "quantizers"), ("state_bits", "state_bits"), ("period", "periods"),
         ("seeds", "seeds"), ("omega", "omegas"), ("input_bits", "input_bits"),
         ("followers", "followers"),
         ("event_triggered", "event_triggered"), ("loss", "loss"),
         ("can", "can"), ("data_bitrate", "data_bitrate"), ("secoc", "secoc"),
         ("duration", "duration_s"))


def run(args: argparse.Namespace) -> int:
    study: dict[str, Any] = load_study(args.study) if args.study else {}
    base = load_base(args.scenario, study)
    axes = {k: v for k, v in study.items() if k not in ("scenario", "target_error", "x")}
    for flag, name in _AXES:
        value = getattr(args, flag, None)
        if value is not None:
            axes[name] = value
    grid = build_grid(base, axes)
    target = args.target_error or study.get("target_error") or DEFAULT_TARGET_ERROR
    x_axis = args.x_axis or study.get("x") or DEFAULT_X
    out: Path = args.out or Path("canconsensus-out") / f"sweep-{base.name}"
    check_out_dir(out)  # run_sweep makes it, once the points are valid
    if args.scheduler:
        where = f"on {args.scheduler}"
    else:
        where = f"with {args.jobs} job(s)" if args.jobs else "with the default jobs"
    # run_sweep checks every point and reaches the cluster before it makes the folder
    # or prints this: a bad point or no cluster is the one line on stderr.
    outcome = run_sweep(
        base, grid, out, jobs=args.jobs, scheduler=args.scheduler, target_error=target,
        progress=sys.stderr, plots=not args.no_plots, bus=args.bus, x=x_axis,
        banner=(f"sweep: {base.name}: {len(grid.points())} grid entries on the {args.bus} bus "
                f"{where} -> {out}"),
    )
    print(front_table(outcome.rows, outcome.headline, x=x_axis), end="")
    print(f"{outcome.total} points: {outcome.ran} ran, {outcome.skipped} resumed, "
          f"{len(outcome.failed)} failed, wall time {outcome.wall_time_s:.1f} s -> {out}")
    for failure in outcome.failed:
        print(f"sweep: point {failure['point_id']} failed: {failure['error']}", file=sys.stderr)
    if outcome.interrupted:
        print(f"sweep: interrupted: kept {len(outcome.rows)} finished points of "
              f"{outcome.total} in {out / 'points'}; rerun to finish", file=sys.stderr)
        return 130
    return 1 if outcome.failed else 0
