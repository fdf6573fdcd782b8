"""The Pareto front of a sweep's rows (bits per second against tail position error), and
its text table."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from canconsensus.studies.pareto import pareto_front
from canconsensus.studies.sweep.headline import headline_text, sci
from canconsensus.studies.sweep.point import BACKBONE_KEY, COST_KEY, ERROR_KEY


def cost_and_error(
    row: Mapping[str, Any], cost: str = COST_KEY
) -> tuple[float | None, float | None]:
    """A row's (cost, tail position error), each None when it is not a number."""
    x, y = row.get(cost), row.get(ERROR_KEY)
    return (x if isinstance(x, int | float) else None, y if isinstance(y, int | float) else None)


def front_indices(rows: Sequence[Mapping[str, Any]], cost: str = COST_KEY) -> list[int]:
    """The indices of the rows on the front, cheapest first."""
    return pareto_front([cost_and_error(r, cost) for r in rows])


def front_rows(rows: Sequence[Mapping[str, Any]], cost: str = COST_KEY) -> list[Mapping[str, Any]]:
    """The rows on the (cost, tail position error) Pareto front, cheapest first."""
    return [rows[i] for i in front_indices(rows, cost)]


def fmt_bits(row: Mapping[str, Any]) -> str:
    """The state codeword width; +et when event-triggered."""
    bits = "f32" if row.get("state_bits") is None else str(row["state_bits"])
    return bits + ("+et" if row.get("event_triggered") else "")


def front_table(rows: Sequence[Mapping[str, Any]], head: Mapping[str, Any] | None = None) -> str:
    """The Pareto front as a text table (plus the headline), as printed and saved."""
    header = ("quantizer", "bits", "h (s)", "omega", "seed", "wire bit/s", "backbone",
              "plant I/O", "tail err (m)", "rms err (m)", "point")
    lines = [f"Pareto front: {COST_KEY} (total, on the wire) vs {ERROR_KEY}, "
             f"{len(front_rows(rows))} of {len(rows)} points"]
    table = [header]
    for r in front_rows(rows):
        table.append((
            str(r.get("quantizer")), fmt_bits(r), f"{r.get('control_period_s'):g}",
            f"{r.get('omega'):g}" if isinstance(r.get("omega"), int | float) else "",
            str(r.get("seed")), _num(r.get(COST_KEY)), _num(r.get(BACKBONE_KEY)),
            _num(r.get("plant_io_bits_per_second")), sci(r.get(ERROR_KEY)),
            sci(r.get("rms_position_error")), str(r.get("point_id")),
        ))
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        lines.append("  ".join(cell.rjust(w) if 5 <= i <= 9 else cell.ljust(w)
                               for i, (cell, w) in enumerate(zip(row, widths, strict=True)))
                     .rstrip())
    if head:
        lines.append("")
        lines.append(headline_text(head))
    return "\n".join(lines) + "\n"


def _num(value: Any) -> str:
    return f"{value:,.0f}" if isinstance(value, int | float) else "-"
