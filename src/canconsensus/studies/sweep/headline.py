"""The headline of a sweep: the cheapest adaptive point against the cheapest float32 point
that reach a target error, per control period."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from canconsensus.studies.sweep.grid import FLOAT32
from canconsensus.studies.sweep.point import BACKBONE_KEY, COST_KEY, ERROR_KEY

DEFAULT_TARGET_ERROR = 2.5e-3


def sci(value: Any) -> str:
    """A figure to three significant digits; ``-`` when there is none."""
    return f"{value:.3g}" if isinstance(value, int | float) else "-"


def _cheapest(
    rows: Iterable[tuple[int, Mapping[str, Any]]],
) -> tuple[int, Mapping[str, Any]] | None:
    best = None
    for i, row in rows:
        key = (row[COST_KEY], row[ERROR_KEY], i)
        if best is None or key < best[0]:
            best = (key, (i, row))
    return None if best is None else best[1]


def _brief(row: Mapping[str, Any]) -> dict[str, Any]:
    keys = ("point_id", "quantizer", "input_quantizer", "state_coding", "state_bits",
            "event_triggered", "omega",
            "seed", COST_KEY, BACKBONE_KEY, "plant_io_bits_per_second", ERROR_KEY)
    return {k: row.get(k) for k in keys}


def headline(
    rows: Sequence[Mapping[str, Any]],
    target_error: float = DEFAULT_TARGET_ERROR,
    *,
    fallback: bool = True,
) -> dict[str, Any]:
    """Cheapest adaptive point against the cheapest float32 point reaching ``target_error``.

    For each control period, among the rows whose tail position error is
    at most ``target_error``, take the adaptive row (finite-bit
    differential states, adaptive input quantizer) and the float32 row with
    the fewest bits per second on the wire (ties: smaller error, then grid
    order). ``ratio`` = adaptive bits/s / float32 bits/s (below 1: adaptive
    is cheaper); ``backbone_ratio`` is the same for SYNC + STATE traffic
    alone. The headline period is the one whose adaptive point is cheapest;
    every period is listed under ``by_period``.

    When no period has both, ``tightest_common`` (with ``fallback``) holds
    the same comparison at the tightest error that both kinds reach at one
    period, ``min over h of max(best adaptive error, best float32 error)``.
    """
    valid = [
        (i, r) for i, r in enumerate(rows)
        if all(isinstance(r.get(k), int | float) and math.isfinite(r[k])
               for k in (COST_KEY, ERROR_KEY, "control_period_s"))
    ]
    periods = sorted({float(r["control_period_s"]) for _, r in valid})
    by_period = []
    for h in periods:
        at_h = [(i, r) for i, r in valid if float(r["control_period_s"]) == h]
        reach = [(i, r) for i, r in at_h if r[ERROR_KEY] <= target_error]
        entry: dict[str, Any] = {"control_period_s": h}
        for kind in ("adaptive", FLOAT32):
            all_kind = [r for _, r in at_h if r.get("quantizer") == kind]
            best = _cheapest((i, r) for i, r in reach if r.get("quantizer") == kind)
            entry[kind] = _brief(best[1]) if best else None
            entry[f"{kind}_best_error"] = min((r[ERROR_KEY] for r in all_kind), default=None)
        a, f = entry["adaptive"], entry[FLOAT32]
        if a and f:
            entry["ratio"] = a[COST_KEY] / f[COST_KEY]
            entry["backbone_ratio"] = (
                a[BACKBONE_KEY] / f[BACKBONE_KEY]
                if isinstance(a.get(BACKBONE_KEY), int | float)
                and isinstance(f.get(BACKBONE_KEY), int | float) and f[BACKBONE_KEY] > 0
                else None
            )
        else:
            entry["ratio"] = None
            entry["backbone_ratio"] = None
        by_period.append(entry)
    out: dict[str, Any] = {
        "target_error": target_error, "error": ERROR_KEY, "cost": COST_KEY,
        "reached": False, "control_period_s": None, "adaptive": None, FLOAT32: None,
        "ratio": None, "backbone_ratio": None, "tightest_common": None,
        "by_period": by_period,
    }
    both = [e for e in by_period if e["ratio"] is not None]
    if both:
        best_entry = min(both, key=lambda e: (e["adaptive"][COST_KEY], e["control_period_s"]))
        out.update({k: best_entry[k] for k in
                    ("control_period_s", "adaptive", FLOAT32, "ratio", "backbone_ratio")})
        out["reached"] = True
    elif fallback:
        common = [max(e["adaptive_best_error"], e[f"{FLOAT32}_best_error"]) for e in by_period
                  if e["adaptive_best_error"] is not None
                  and e[f"{FLOAT32}_best_error"] is not None]
        if common:
            tight = headline(rows, min(common), fallback=False)
            out["tightest_common"] = {k: v for k, v in tight.items() if k != "by_period"}
    out["message"] = headline_text(out)
    return out


def _omega(row: Mapping[str, Any]) -> str:
    value = row.get("omega")
    return f", omega {value:g}" if isinstance(value, int | float) else ""


def headline_text(head: Mapping[str, Any]) -> str:
    """One line (or two) saying what the headline found."""
    target = head.get("target_error")
    if head.get("reached"):
        a, f = head["adaptive"], head[FLOAT32]
        text = (
            f"headline: tail position error <= {target:g} m "
            f"at h = {head['control_period_s']:g} s: "
            f"adaptive ({a['state_bits']}-bit states"
            f"{', event-triggered' if a.get('event_triggered') else ''}{_omega(a)}) "
            f"{a[COST_KEY]:,.0f} bit/s vs float32 ({_omega(f).removeprefix(', ')}) "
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
        bests.append(f"h = {e['control_period_s']:g} s: best adaptive {sci(a_err)}, "
                     f"best float32 {sci(f_err)}")
    detail = "; ".join(bests) if bests else "no finished points"
    text = (f"headline: no control period at which both an adaptive and a float32 point reach "
            f"tail position error <= {target:g} m ({detail})")
    tight = head.get("tightest_common")
    if tight and tight.get("reached"):
        text += "\n  tightest error both reach: " + headline_text(tight).removeprefix("headline: ")
    return text
