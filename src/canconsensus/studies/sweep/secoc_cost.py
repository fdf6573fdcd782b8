"""What authentication costs: each SecOC point against its twin without SecOC.

A sweep with ``secoc`` off and on runs, for every other choice of the axes, a point
without SecOC and one whose every frame carries a MAC and a freshness value after its
payload (``[protection] secoc``; CAN FD). The two run the same codewords, so in an
attack-free run (SecOC rejects nothing) their trajectories, and so their accuracy, are
the same: what differs is the wire. :func:`secoc_cost` pairs the rows and gives, for
each pair, the bits per second and the bus time (``bus_load``, the share of time on the
wire) that authentication adds, absolute and relative; :func:`secoc_cost_text` is the
line the CLI prints after the front.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from canconsensus.studies.sweep.grid import FLOAT32
from canconsensus.studies.sweep.headline import can_text, sci
from canconsensus.studies.sweep.point import BUS_LOAD_KEY, COST_KEY, ERROR_KEY, PARAM_COLUMNS

#: The parameters in which the two points of a pair may differ.
_SECOC_PARAMS = frozenset({"point_id", "secoc", "secoc_mac_bits", "secoc_freshness_bits"})
#: The parameters that must be equal in a pair: every other one (the bus included).
PAIR_KEYS = tuple(c for c in PARAM_COLUMNS if c not in _SECOC_PARAMS)
#: The figures of accuracy a pair compares: equal when SecOC changes nothing but the wire.
ACCURACY_KEYS = (ERROR_KEY, "rms_position_error", "final_position_error",
                 "max_position_error", "final_velocity_error")


#: What makes a design apart from the CAN setup: the headline's point and a pair's.
_DESIGN_KEYS = ("quantizer", "state_bits", "event_triggered", "omega", "seed")


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def secoc_pairs(rows: Sequence[Mapping[str, Any]]) -> list[tuple[int, int]]:
    """(off, on) row indices: each SecOC row and the first row without SecOC that is
    identical in every other parameter (:data:`PAIR_KEYS`), in grid order."""
    off: dict[tuple[Any, ...], int] = {}
    for i, row in enumerate(rows):
        if row.get("secoc") is False:
            off.setdefault(tuple(row.get(k) for k in PAIR_KEYS), i)
    pairs = []
    for i, row in enumerate(rows):
        twin = off.get(tuple(row.get(k) for k in PAIR_KEYS)) if row.get("secoc") else None
        if twin is not None:
            pairs.append((twin, i))
    return pairs


def _share(added: float, of: Any) -> float | None:
    return added / of if _number(of) and of > 0 else None


def _per_frame(row: Mapping[str, Any]) -> float | None:
    bits, frames = row.get("wire_bits"), row.get("frames")
    if isinstance(bits, bool) or isinstance(frames, bool):
        return None
    if not isinstance(bits, int | float) or not isinstance(frames, int | float) or frames <= 0:
        return None
    return bits / frames


def _pair(off: Mapping[str, Any], on: Mapping[str, Any]) -> dict[str, Any] | None:
    if not all(_number(r.get(k)) for r in (off, on) for k in (COST_KEY, BUS_LOAD_KEY)):
        return None  # a point without its figures (cannot happen for a finished point)
    bits = on[COST_KEY] - off[COST_KEY]
    load = on[BUS_LOAD_KEY] - off[BUS_LOAD_KEY]
    off_frame, on_frame = _per_frame(off), _per_frame(on)
    same = all(off.get(k) == on.get(k) for k in ACCURACY_KEYS if k in off or k in on)
    return {
        "off": off.get("point_id"), "on": on.get("point_id"),
        **{k: off.get(k) for k in ("quantizer", "state_bits", "event_triggered",
                                   "control_period_s", "omega", "followers", "loss", "seed",
                                   "can", "data_bitrate", "bus")},
        "secoc_mac_bits": on.get("secoc_mac_bits"),
        "secoc_freshness_bits": on.get("secoc_freshness_bits"),
        "bits_per_second_off": off[COST_KEY], "bits_per_second_on": on[COST_KEY],
        "bits_per_second_added": bits, "bits_per_second_added_share": _share(bits, off[COST_KEY]),
        "bus_load_off": off[BUS_LOAD_KEY], "bus_load_on": on[BUS_LOAD_KEY],
        "bus_load_added": load, "bus_load_added_share": _share(load, off[BUS_LOAD_KEY]),
        "frames_off": off.get("frames"), "frames_on": on.get("frames"),
        # stuff bits vary with the MACs: at least the authenticator's bits a frame, often
        # more (an FD payload pads up to the next data length, and longer frames get
        # a longer CRC)
        "wire_bits_per_frame_added": (on_frame - off_frame if off_frame is not None
                                      and on_frame is not None else None),
        "same_accuracy": same,
        f"{ERROR_KEY}_off": off.get(ERROR_KEY), f"{ERROR_KEY}_on": on.get(ERROR_KEY),
        "secoc_rejected": on.get("secoc_rejected"),
    }


def secoc_cost(
    rows: Sequence[Mapping[str, Any]], head: Mapping[str, Any] | None = None
) -> dict[str, Any] | None:
    """The cost of SecOC in a sweep's rows; None when no row runs SecOC.

    ``pairs`` holds every (off, on) pair (:func:`secoc_pairs`) with the bits per
    second and the bus load (share of time on the wire) that SecOC adds, absolute and
    as a share of the off point's (``*_added_share``), and whether the two reach the
    same accuracy (:data:`ACCURACY_KEYS` equal). ``headline`` is one pair: the one of
    the headline's adaptive point (``head``, or its ``tightest_common`` when the target
    is not reached) if it is in one; else the first of the
    same design (quantizer, state bits, events, omega, seed and control period) on
    another CAN setup (the headline's point may run classic CAN, which has no SecOC
    twin); else the first pair with the same accuracy, else the first. ``range``
    spans every pair. ``message`` is :func:`secoc_cost_text`.
    """
    if not any(r.get("secoc") for r in rows):
        return None
    pairs = [p for p in (_pair(rows[a], rows[b]) for a, b in secoc_pairs(rows)) if p]
    chosen = None
    head = head or {}
    if not head.get("reached") and (head.get("tightest_common") or {}).get("reached"):
        head = head["tightest_common"]  # the comparison the headline falls back to
    adaptive = head.get("adaptive") or {}
    if adaptive.get("point_id") is not None:
        chosen = next((p for p in pairs if adaptive["point_id"] in (p["off"], p["on"])), None)
    if chosen is None and adaptive:
        design = {**{k: adaptive.get(k) for k in _DESIGN_KEYS},
                  "control_period_s": head.get("control_period_s")}
        chosen = next((p for p in pairs if p["same_accuracy"]
                       and all(p.get(k) == v for k, v in design.items())), None)
    if chosen is None:
        chosen = next((p for p in pairs if p["same_accuracy"]), pairs[0] if pairs else None)
    span: dict[str, Any] | None = None
    if pairs:
        span = {}
        for key in ("bits_per_second_added", "bits_per_second_added_share",
                    "bus_load_added", "bus_load_added_share", "wire_bits_per_frame_added"):
            values = [p[key] for p in pairs if _number(p[key])]
            span[key] = [min(values), max(values)] if values else None
    out: dict[str, Any] = {
        "pairs": pairs, "headline": chosen, "range": span,
        "same_accuracy": all(p["same_accuracy"] for p in pairs) if pairs else None,
    }
    out["message"] = secoc_cost_text(out)
    return out


def _design(pair: Mapping[str, Any]) -> str:
    """``adaptive 12-bit states, h = 0.01 s, CAN FD (data 2 Mbit/s)``."""
    if pair.get("quantizer") == FLOAT32:
        states = "float32 states"
    elif pair.get("state_bits") is None:
        states = f"{pair.get('quantizer')}"
    else:
        states = f"{pair.get('quantizer')} {pair['state_bits']}-bit states"
    parts = [states + (", event-triggered" if pair.get("event_triggered") else "")]
    parts.append(f"h = {pair.get('control_period_s'):g} s")
    if _number(pair.get("loss")) and pair["loss"] > 0:
        parts.append(f"STATE loss {pair['loss']:g}")
    setup = can_text(pair.get("can"), pair.get("data_bitrate"))
    if setup:
        parts.append(setup)
    return ", ".join(parts)


def _pct(value: Any, signed: bool = True) -> str:
    if not _number(value):
        return "-"
    return f"{value:+.1%}" if signed else f"{value:.2%}"


def secoc_cost_text(cost: Mapping[str, Any] | None) -> str | None:
    """The line (or two) of :func:`secoc_cost`: "secoc cost: authenticating every frame
    (24-bit MAC, 8-bit freshness) costs X bit/s (+Y%) and +Z% bus time ... at the same
    accuracy (the pair's design)"; None without SecOC rows."""
    if cost is None:
        return None
    pair = cost.get("headline")
    if pair is None:
        return ("secoc cost: none (no SecOC point has a twin without SecOC that is the same "
                "in every other parameter; sweep --secoc off,on)")
    mac, fresh = pair.get("secoc_mac_bits"), pair.get("secoc_freshness_bits")
    what = f" ({mac}-bit MAC, {fresh}-bit freshness)" if mac is not None else ""
    if pair["same_accuracy"]:
        accuracy = "at the same accuracy"
    else:
        accuracy = (f"but the accuracy differs (tail position error "
                    f"{sci(pair[f'{ERROR_KEY}_off'])} m without, "
                    f"{sci(pair[f'{ERROR_KEY}_on'])} m with SecOC)")
    text = (f"secoc cost: authenticating every frame{what} costs "
            f"{pair['bits_per_second_added']:,.0f} bit/s "
            f"({_pct(pair['bits_per_second_added_share'])}) and "
            f"{_pct(pair['bus_load_added_share'])} bus time (bus load "
            f"{_pct(pair['bus_load_off'], False)} -> {_pct(pair['bus_load_on'], False)}) "
            f"{accuracy} ({_design(pair)})")
    pairs = cost.get("pairs") or []
    span = cost.get("range") or {}
    if len(pairs) > 1 and span.get("bits_per_second_added"):
        lo, hi = span["bits_per_second_added"]
        share = span.get("bits_per_second_added_share") or [None, None]
        load = span.get("bus_load_added_share") or [None, None]
        same = sum(1 for p in pairs if p["same_accuracy"])
        text += (f"\n  over {len(pairs)} pairs ({same} at the same accuracy): "
                 f"{lo:,.0f}..{hi:,.0f} bit/s ({_pct(share[0])}..{_pct(share[1])}), "
                 f"{_pct(load[0])}..{_pct(load[1])} bus time")
    return text
