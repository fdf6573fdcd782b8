"""The headline of a sweep: the cheapest adaptive point against the cheapest float32 point
that reach a target error, per control period (and per CAN setup, when the grid has
several: classic or FD, FD's data bitrate, SecOC off or on)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from canconsensus.studies.sweep.grid import FLOAT32, rate_text
from canconsensus.studies.sweep.point import (
    BACKBONE_KEY,
    BACKBONE_LOAD_KEY,
    BUS_LOAD_KEY,
    COST_KEY,
    ERROR_KEY,
    X_AXES,
)

DEFAULT_TARGET_ERROR = 2.5e-3


def sci(value: Any) -> str:
    """A figure to three significant digits; ``-`` when there is none."""
    return f"{value:.3g}" if isinstance(value, int | float) else "-"


def can_setup(row: Mapping[str, Any]) -> tuple[str | None, int | None]:
    """A row's CAN setup: (``can``, its data bitrate); (None, None) for a row without."""
    mode = row.get("can")
    rate = row.get("data_bitrate") if mode == "fd" else None
    return (str(mode) if mode is not None else None,
            int(rate) if isinstance(rate, int | float) else None)


def _setup(row: Mapping[str, Any]) -> tuple[str | None, int | None, bool | None]:
    """A row's CAN setup and whether it runs SecOC (None for a row without the column)."""
    secoc = row.get("secoc")
    return (*can_setup(row), bool(secoc) if secoc is not None else None)


def can_text(mode: str | None, rate: int | None) -> str:
    """``CAN FD (data 2 Mbit/s)``, ``classic CAN``, or ``""`` for no setup."""
    if mode == "fd":
        return f"CAN FD (data {rate_text(rate, ' ')}bit/s)" if rate else "CAN FD"
    return "classic CAN" if mode == "classic" else ""


def _backbone_of(cost: str) -> str:
    return next((b for c, b in X_AXES.values() if c == cost), BACKBONE_KEY)


def _cheapest(
    rows: Iterable[tuple[int, Mapping[str, Any]]], cost: str,
) -> tuple[int, Mapping[str, Any]] | None:
    best = None
    for i, row in rows:
        key = (row[cost], row[ERROR_KEY], i)
        if best is None or key < best[0]:
            best = (key, (i, row))
    return None if best is None else best[1]


def _brief(row: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("point_id", "quantizer", "input_quantizer", "state_coding", "state_bits",
            "event_triggered", "omega", "seed", "can", "data_bitrate", "secoc",
            COST_KEY, BACKBONE_KEY, "plant_io_bits_per_second", BUS_LOAD_KEY,
            BACKBONE_LOAD_KEY, ERROR_KEY)
    return {k: row.get(k) for k in keys}


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def headline(
    rows: Sequence[Mapping[str, Any]],
    target_error: float = DEFAULT_TARGET_ERROR,
    *,
    fallback: bool = True,
    cost: str = COST_KEY,
) -> dict[str, Any]:
    """Cheapest adaptive point against the cheapest float32 point reaching ``target_error``.

    For each control period (and each CAN setup, ``can`` and its data bitrate,
    and SecOC off or on, so that points are compared on the same bus), among the rows whose tail
    position error is at most ``target_error``, take the adaptive row
    (finite-bit differential states, adaptive input quantizer) and the float32
    row with the lowest ``cost``: bits per second on the wire by default, or
    ``bus_load``, the share of time on the wire (ties: smaller error, then grid
    order). ``ratio`` = adaptive cost / float32 cost (below 1: adaptive is
    cheaper); ``backbone_ratio`` is the same for SYNC + STATE traffic alone.
    The headline entry is the one whose adaptive point is cheapest; every entry
    is listed under ``by_period``.

    When no entry has both, ``tightest_common`` (with ``fallback``) holds
    the same comparison at the tightest error that both kinds reach at one
    entry, ``min over entries of max(best adaptive error, best float32 error)``.
    """
    backbone = _backbone_of(cost)
    valid = [
        (i, r) for i, r in enumerate(rows)
        if all(_number(r.get(k)) for k in (cost, ERROR_KEY, "control_period_s"))
    ]
    setups = list(dict.fromkeys(_setup(r) for _, r in valid))
    with_secoc = any(on for _, _, on in setups)  # entries say SecOC only when some run it
    groups = sorted({(float(r["control_period_s"]), setups.index(_setup(r)))
                     for _, r in valid})
    by_period = []
    for h, s in groups:
        at_h = [(i, r) for i, r in valid
                if float(r["control_period_s"]) == h and _setup(r) == setups[s]]
        reach = [(i, r) for i, r in at_h if r[ERROR_KEY] <= target_error]
        entry: dict[str, Any] = {"control_period_s": h}
        mode, rate, on = setups[s]
        if (mode, rate) != (None, None):
            entry["can"], entry["data_bitrate"] = mode, rate
        if with_secoc:
            entry["secoc"] = bool(on)
        for kind in ("adaptive", FLOAT32):
            all_kind = [r for _, r in at_h if r.get("quantizer") == kind]
            best = _cheapest(((i, r) for i, r in reach if r.get("quantizer") == kind), cost)
            entry[kind] = _brief(best[1]) if best else None
            entry[f"{kind}_best_error"] = min((r[ERROR_KEY] for r in all_kind), default=None)
        a, f = entry["adaptive"], entry[FLOAT32]
        if a and f and f[cost] > 0:
            entry["ratio"] = a[cost] / f[cost]
            entry["backbone_ratio"] = (
                a[backbone] / f[backbone]
                if _number(a.get(backbone)) and _number(f.get(backbone)) and f[backbone] > 0
                else None
            )
        else:
            entry["ratio"] = None
            entry["backbone_ratio"] = None
        by_period.append(entry)
    out: dict[str, Any] = {
        "target_error": target_error, "error": ERROR_KEY, "cost": cost,
        "backbone_cost": backbone, "reached": False, "control_period_s": None,
        "can": None, "data_bitrate": None, "secoc": None, "can_setups": len(setups),
        "adaptive": None, FLOAT32: None,
        "ratio": None, "backbone_ratio": None, "tightest_common": None,
        "by_period": by_period,
    }
    both = [e for e in by_period if e["ratio"] is not None]
    if both:
        best_entry = min(both, key=lambda e: (e["adaptive"][cost], e["control_period_s"]))
        out.update({k: best_entry.get(k) for k in
                    ("control_period_s", "can", "data_bitrate", "secoc", "adaptive", FLOAT32,
                     "ratio", "backbone_ratio")})
        out["reached"] = True
    elif fallback:
        common = [max(e["adaptive_best_error"], e[f"{FLOAT32}_best_error"]) for e in by_period
                  if e["adaptive_best_error"] is not None
                  and e[f"{FLOAT32}_best_error"] is not None]
        if common:
            tight = headline(rows, min(common), fallback=False, cost=cost)
            out["tightest_common"] = {k: v for k, v in tight.items() if k != "by_period"}
    out["message"] = headline_text(out)
    return out


def _omega(row: Mapping[str, Any]) -> str:
    value = row.get("omega")
    return f", omega {value:g}" if isinstance(value, int | float) else ""


def _where(entry: Mapping[str, Any], setups: int) -> str:
    """`` on CAN FD (data 2 Mbit/s) with SecOC``: the entry's CAN setup, when it is FD or
    the grid has several (a grid on classic CAN alone says nothing, as before FD)."""
    mode, rate = entry.get("can"), entry.get("data_bitrate")
    text = ""
    if mode == "fd" or (mode is not None and setups > 1):
        text = " on " + can_text(mode, rate)
    if entry.get("secoc"):
        text += " with SecOC"
    elif entry.get("secoc") is False and setups > 1:
        text += " without SecOC"
    return text


def headline_text(head: Mapping[str, Any]) -> str:
    """One line (or two) saying what the headline found."""
    target = head.get("target_error")
    cost = head.get("cost", COST_KEY)
    setups = int(head.get("can_setups") or 1)
    if head.get("reached"):
        a, f = head["adaptive"], head[FLOAT32]
        where = _where(head, setups)
        states = (f"adaptive ({a['state_bits']}-bit states"
                  f"{', event-triggered' if a.get('event_triggered') else ''}{_omega(a)})")
        baseline = f"float32 ({_omega(f).removeprefix(', ')})"
        if cost == BUS_LOAD_KEY:  # time on the wire, not bits
            text = (
                f"headline: tail position error <= {target:g} m "
                f"at h = {head['control_period_s']:g} s{where}: "
                f"{states} bus load {a[cost]:.2%} vs {baseline} {f[cost]:.2%} "
                f"(time on the wire), ratio {head['ratio']:.3f}"
            )
            if head.get("backbone_ratio") is not None:
                text += (f" (backbone SYNC+STATE {a[BACKBONE_LOAD_KEY]:.2%} vs "
                         f"{f[BACKBONE_LOAD_KEY]:.2%}, ratio {head['backbone_ratio']:.3f})")
            return text
        text = (
            f"headline: tail position error <= {target:g} m "
            f"at h = {head['control_period_s']:g} s{where}: "
            f"{states} {a[COST_KEY]:,.0f} bit/s vs {baseline} "
            f"{f[COST_KEY]:,.0f} bit/s on the wire, ratio {head['ratio']:.3f}"
        )
        if head.get("backbone_ratio") is not None:
            text += (f" (backbone SYNC+STATE {a[BACKBONE_KEY]:,.0f} vs {f[BACKBONE_KEY]:,.0f}"
                     f" bit/s, ratio {head['backbone_ratio']:.3f})")
        return text
    periods = head.get("by_period", [])
    missing = [kind for kind in ("adaptive", FLOAT32)
               if periods and all(e.get(f"{kind}_best_error") is None for e in periods)]
    if missing:  # the grid cannot answer the question: say so rather than show blanks
        return (f"headline: none (the grid has no finished {' and no '.join(missing)} point "
                "to compare; add it with --quantizers)")
    bests = []
    for e in periods:
        a_err, f_err = e.get("adaptive_best_error"), e.get(f"{FLOAT32}_best_error")
        bests.append(f"h = {e['control_period_s']:g} s{_where(e, setups)}: "
                     f"best adaptive {sci(a_err)}, best float32 {sci(f_err)}")
    detail = "; ".join(bests) if bests else "no finished points"
    at = "control period" if setups <= 1 else "control period and CAN setup"
    text = (f"headline: no {at} at which both an adaptive and a float32 point reach "
            f"tail position error <= {target:g} m ({detail})")
    tight = head.get("tightest_common")
    if tight and tight.get("reached"):
        text += "\n  tightest error both reach: " + headline_text(tight).removeprefix("headline: ")
    return text
