"""Arguments shared by several subcommands."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

from canconsensus.consensus.quantizers import QUANTIZER_NAMES
from canconsensus.errors import CanConsensusError, ScenarioError
from canconsensus.scenario.model import STATE_CODINGS, Scenario, error_key, load_scenario

#: The log formats a run writes (``run --log-format``, ``node logger --log``): python-can's
#: writers chosen by suffix, and our MCAP writer.
LOG_FORMATS = ("log", "mcap", "asc", "blf", "csv")


def check_out_dir(out: Path, flag: str = "--out") -> None:
    """An output folder that exists must be a folder (one line naming the flag if not)."""
    if out.exists() and not out.is_dir():
        raise CanConsensusError(f"{flag} {out}: exists and is not a folder")


def make_out_dir(out: Path, flag: str = "--out") -> None:
    """Create the output folder, or one line naming the flag and the path."""
    check_out_dir(out, flag)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CanConsensusError(
            f"{flag} {out}: cannot create the output folder: {exc.strerror or exc}"
        ) from None


def _number(text: str, cast: type[int] | type[float], what: str) -> float:
    try:
        return cast(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not {what}: {text!r}") from None


def positive_float(text: str) -> float:
    value = _number(text, float, "a number")
    if not value > 0 or math.isnan(value) or value == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text!r}")
    return value


def add_scenario_argument(parser: argparse.ArgumentParser, optional: bool = True) -> None:
    parser.add_argument(
        "scenario",
        nargs="?" if optional else None,
        default="paper",
        help="a built-in scenario (paper, single) or a TOML file (default: paper)",
    )


def probability(text: str) -> float:
    value = _number(text, float, "a number")
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"a probability must lie in [0, 1], got {text!r}")
    return value


def non_negative_int(text: str) -> int:
    value = int(_number(text, int, "an integer"))
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def _finite(text: str) -> float:
    """A float that is finite (``nan`` and ``inf`` parse as floats but are no times)."""
    value = float(text)
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def silent_interval(text: str) -> dict[str, Any]:
    """``NODE@START+DURATION``, e.g. ``follower_2@10+1``."""
    node, at, rest = text.partition("@")
    start, plus, duration = rest.partition("+")
    error = f"expected NODE@START+DURATION (e.g. follower_2@10+1), got {text!r}"
    if not (node and at and plus):
        raise argparse.ArgumentTypeError(error)
    try:
        value = {"node": node, "start_s": _finite(start), "duration_s": _finite(duration)}
    except ValueError:
        raise argparse.ArgumentTypeError(error) from None
    return value


def non_negative_float(text: str) -> float:
    value = _number(text, float, "a number")
    if not (value >= 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"must be a finite number >= 0, got {text!r}")
    return value


def babble_interval(text: str) -> dict[str, Any]:
    """``START+DURATION``, e.g. ``10+0.5``."""
    start, plus, duration = text.partition("+")
    error = argparse.ArgumentTypeError(f"expected START+DURATION (e.g. 10+0.5), got {text!r}")
    if not plus:
        raise error
    try:
        return {"start_s": _finite(start), "duration_s": _finite(duration)}
    except ValueError:
        raise error from None


def bus_off_event(text: str) -> dict[str, Any]:
    """``NODE@START``, e.g. ``follower_2@10``."""
    node, at, start = text.partition("@")
    error = argparse.ArgumentTypeError(f"expected NODE@START (e.g. follower_2@10), got {text!r}")
    if not (node and at):
        raise error
    try:
        return {"node": node, "start_s": _finite(start)}
    except ValueError:
        raise error from None


def spoof_attack(text: str) -> dict[str, Any]:
    """``CLASS:NODE@START+DURATION[:STRATEGY]``, e.g. ``CMD:follower_2@10+1``."""
    error = argparse.ArgumentTypeError(
        f"expected CLASS:NODE@START+DURATION[:bias|extreme] (e.g. CMD:follower_2@10+1), "
        f"got {text!r}")
    cls, colon, rest = text.partition(":")
    rest, _, strategy = rest.partition(":")
    if not (cls and colon):
        raise error
    try:
        value = silent_interval(rest)
    except argparse.ArgumentTypeError:
        raise error from None
    value["class"] = cls.upper()
    if strategy:
        value["strategy"] = strategy
    return value


def replay_attack(text: str) -> dict[str, Any]:
    """``START+DURATION@AT``, e.g. ``5+1@12``: frames of [5, 6) s sent again from 12 s."""
    window, at, when = text.partition("@")
    error = argparse.ArgumentTypeError(
        f"expected START+DURATION@AT (e.g. 5+1@12), got {text!r}")
    if not at:
        raise error
    try:
        value = babble_interval(window)
        value["at_s"] = _finite(when)
    except (argparse.ArgumentTypeError, ValueError):
        raise error from None
    return value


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
    group.add_argument("--seed", type=non_negative_int, help="seed of the fault injection")
    faults = parser.add_argument_group("faults and protection")
    faults.add_argument("--loss", type=probability, metavar="P",
                        help="probability that a STATE frame is lost")
    faults.add_argument("--loss-all", type=probability, metavar="P",
                        help="probability that any frame is lost")
    faults.add_argument("--burst", type=positive_int, metavar="N",
                        help="a loss drops N consecutive frames of that source")
    faults.add_argument("--corrupt", type=probability, metavar="P",
                        help="probability of a bit flip in a STATE or CMD data field")
    faults.add_argument("--silent", type=silent_interval, action="append", metavar="NODE@T+D",
                        help="NODE sends no STATE from T for D seconds (e.g. follower_2@10+1)")
    faults.add_argument("--delay", type=non_negative_float, metavar="S",
                        help="timed bus: controllers' frames reach the bus S seconds late")
    faults.add_argument("--jitter", type=non_negative_float, metavar="S",
                        help="timed bus: plus a uniform random latency in [0, S)")
    faults.add_argument("--babble", type=babble_interval, action="append", metavar="T+D",
                        help="timed bus: a node floods ID 0x001 from T for D seconds")
    faults.add_argument("--bus-off", type=bus_off_event, action="append", metavar="NODE@T",
                        help="timed bus: NODE's transmitter goes bus-off at T (ISO 11898)")
    faults.add_argument("--e2e", action="store_true",
                        help="E2E-protect STATE, REFRESH and CMD frames (CRC-8 and alive counter)")
    faults.add_argument("--refresh", type=positive_int, metavar="N",
                        help="send an absolute REFRESH every N steps (recovers lost frames)")
    faults.add_argument("--secoc", action="store_true",
                        help="authenticate every frame (AES-128-CMAC, 24-bit MAC, 8-bit "
                        "freshness; CAN FD frames, which have room for it; needs --keys)")
    attacks = parser.add_argument_group("attacks (a rogue node on the bus)")
    attacks.add_argument("--spoof", type=spoof_attack, action="append",
                         metavar="CLASS:NODE@T+D",
                         help="forge CLASS frames (SYNC, STATE, REFRESH, CMD, SENSOR) under "
                         "NODE's ID from T for D seconds; :extreme for the largest values")
    attacks.add_argument("--replay-attack", type=replay_attack, action="append",
                         metavar="T0+D@T1", help="send the frames of [T0, T0+D) again from T1")
    attacks.add_argument("--masquerade", type=bus_off_event, action="append",
                         metavar="NODE@T",
                         help="timed bus: drive NODE bus-off at T and speak in its place")


def positive_int(text: str) -> int:
    value = int(_number(text, int, "an integer"))
    if value <= 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def _extra(args: argparse.Namespace) -> dict[str, Any]:
    extra: dict[str, Any] = {}

    def put(section: str, key: str, value: Any) -> None:
        extra.setdefault(section, {})[key] = value

    if getattr(args, "seed", None) is not None:
        extra["seed"] = args.seed
    if getattr(args, "loss", None) is not None:
        put("faults", "loss_state", args.loss)
    if getattr(args, "loss_all", None) is not None:
        put("faults", "loss", args.loss_all)
    if getattr(args, "burst", None) is not None:
        put("faults", "burst_length", args.burst)
    if getattr(args, "corrupt", None) is not None:
        put("faults", "corrupt", args.corrupt)
    if getattr(args, "silent", None):
        put("faults", "silent", args.silent)
    if getattr(args, "delay", None) is not None:
        put("faults", "delay_s", args.delay)
    if getattr(args, "jitter", None) is not None:
        put("faults", "jitter_s", args.jitter)
    if getattr(args, "babble", None):
        put("faults", "babble", args.babble)
    if getattr(args, "bus_off", None):
        put("faults", "bus_off", args.bus_off)
    if getattr(args, "e2e", False):
        put("protection", "e2e", True)
    if getattr(args, "refresh", None) is not None:
        put("protection", "refresh_steps", args.refresh)
    if getattr(args, "bitrate", None) is not None:
        put("can", "bitrate", args.bitrate)
    if getattr(args, "secoc", False):
        put("protection", "secoc", {"mac_bits": 24, "freshness_bits": 8})
        put("can", "fd", True)
    if getattr(args, "spoof", None):
        put("attacks", "spoof", args.spoof)
    if getattr(args, "replay_attack", None):
        put("attacks", "replay", args.replay_attack)
    if getattr(args, "masquerade", None):
        put("attacks", "masquerade", args.masquerade)
    return extra


#: The scenario key each override flag sets (attribute of the parsed args, flag, key).
_FLAG_KEYS = (
    ("seed", "--seed", "seed"), ("loss", "--loss", "faults.loss_state"),
    ("loss_all", "--loss-all", "faults.loss"), ("burst", "--burst", "faults.burst_length"),
    ("corrupt", "--corrupt", "faults.corrupt"), ("silent", "--silent", "faults.silent"),
    ("delay", "--delay", "faults.delay_s"), ("jitter", "--jitter", "faults.jitter_s"),
    ("babble", "--babble", "faults.babble"), ("bus_off", "--bus-off", "faults.bus_off"),
    ("refresh", "--refresh", "protection.refresh_steps"), ("bitrate", "--bitrate", "can.bitrate"),
    ("duration", "--duration", "duration_s"), ("quantizer", "--quantizer", "quantizer"),
    # before --states, whose key prefixes it: the first match names the flag
    ("event_triggered", "--event-triggered", "states.event_triggered"),
    ("states", "--states", "states"), ("no_zoom", "--no-zoom", "zoom"),
    ("secoc", "--secoc", "protection.secoc"), ("spoof", "--spoof", "attacks.spoof"),
    ("replay_attack", "--replay-attack", "attacks.replay"),
    ("masquerade", "--masquerade", "attacks.masquerade"),
)


#: The fault flags (attribute, flag): the overrides that set a key of ``[faults]``.
FAULT_FLAGS = tuple((attr, flag) for attr, flag, key in _FLAG_KEYS if key.startswith("faults."))


def _blame_flag(args: argparse.Namespace, source: str, exc: ScenarioError) -> ScenarioError:
    """An error in a key that a flag set names the flag (the user never wrote the key)."""
    found = error_key(exc, source)
    if found is None:
        return exc
    key, why = found
    for attr, flag, sets in _FLAG_KEYS:
        given = getattr(args, attr, None)
        if given is None or given is False or given == []:  # not given (0 is: `-b 0`)
            continue
        if key == sets or key.startswith((f"{sets}.", f"{sets}[")):
            return ScenarioError(f"{flag} (sets {key} of {source}): {why.strip()}")
    return exc


def scenario_from_args(args: argparse.Namespace) -> Scenario:
    scenario = load_scenario(args.scenario)
    extra = _extra(args)
    if extra or any(
        getattr(args, name, None)
        for name in ("quantizer", "no_zoom", "duration", "states", "event_triggered")
    ):
        try:
            scenario = scenario.with_overrides(
                quantizer=getattr(args, "quantizer", None),
                zoom=False if getattr(args, "no_zoom", False) else None,
                duration_s=getattr(args, "duration", None),
                state_coding=getattr(args, "states", None),
                event_triggered=True if getattr(args, "event_triggered", False) else None,
                extra=extra,
            )
        except ScenarioError as exc:
            raise _blame_flag(args, scenario.source, exc) from None
    return scenario
