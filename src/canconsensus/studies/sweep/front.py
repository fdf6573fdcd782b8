"""The Pareto front of a sweep's rows (a cost on the x axis, bits per second or bus load,
against tail position error), and its text table (with the headline and, when points run
SecOC, what authentication costs)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from canconsensus.errors import ParameterError
from canconsensus.studies.pareto import pareto_front
from canconsensus.studies.sweep.grid import rate_text
from canconsensus.studies.sweep.headline import headline_text, sci
from canconsensus.studies.sweep.point import (
    BACKBONE_KEY,
    BUS_LOAD_KEY,
    COST_KEY,
    DEFAULT_X,
    ERROR_KEY,
    X_AXES,
)
from canconsensus.studies.sweep.secoc_cost import secoc_cost, secoc_cost_text


def x_costs(x: str = DEFAULT_X) -> tuple[str, str]:
    """The row keys of an x axis (:data:`~canconsensus.studies.sweep.point.X_AXES`):
    the whole wire's cost and the backbone's."""
    if x not in X_AXES:
        raise ParameterError(f"x axis {x!r}: choose from {', '.join(X_AXES)}")
    return X_AXES[x]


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


def fmt_can(row: Mapping[str, Any]) -> str:
    """``classic``, or ``fd`` and its data bitrate (``fd 2M``)."""
    if row.get("can") != "fd":
        return str(row.get("can") or "-")
    rate = row.get("data_bitrate")
    return f"fd {rate_text(rate)}" if isinstance(rate, int | float) else "fd"


def has_fd(rows: Sequence[Mapping[str, Any]]) -> bool:
    return any(r.get("can") == "fd" for r in rows)


def has_secoc(rows: Sequence[Mapping[str, Any]]) -> bool:
    """Whether a row runs SecOC (every frame authenticated)."""
    return any(r.get("secoc") for r in rows)


def front_table(rows: Sequence[Mapping[str, Any]], head: Mapping[str, Any] | None = None,
                x: str = DEFAULT_X) -> str:
    """The Pareto front on ``x`` as a text table (plus the headline), as printed and saved.

    The ``can`` column is there when a row runs CAN FD, the ``secoc`` column and the
    cost of SecOC (:func:`~canconsensus.studies.sweep.secoc_cost.secoc_cost_text`, after
    the headline) when a row runs SecOC.
    """
    cost, _ = x_costs(x)
    fd = has_fd(rows)
    secoc = has_secoc(rows)
    header = ("quantizer", "bits", "h (s)", "omega", "seed", *(("can",) if fd else ()),
              *(("secoc",) if secoc else ()),
              "wire bit/s", "backbone", "plant I/O", "bus load", "tail err (m)", "rms err (m)",
              "point")
    first_num = header.index("wire bit/s")
    front = front_rows(rows, cost)
    title = "(total, on the wire)" if x == "bits" else "(time on the wire over the run)"
    lines = [f"Pareto front: {cost} {title} vs {ERROR_KEY}, {len(front)} of {len(rows)} points"]
    table = [header]
    for r in front:
        table.append((
            str(r.get("quantizer")), fmt_bits(r), f"{r.get('control_period_s'):g}",
            f"{r.get('omega'):g}" if isinstance(r.get("omega"), int | float) else "",
            str(r.get("seed")), *((fmt_can(r),) if fd else ()),
            *(("on" if r.get("secoc") else "off",) if secoc else ()), _num(r.get(COST_KEY)),
            _num(r.get(BACKBONE_KEY)), _num(r.get("plant_io_bits_per_second")),
            _percent(r.get(BUS_LOAD_KEY)), sci(r.get(ERROR_KEY)),
            sci(r.get("rms_position_error")), str(r.get("point_id")),
        ))
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        lines.append("  ".join(cell.rjust(w) if first_num <= i < len(header) - 1
                               else cell.ljust(w)
                               for i, (cell, w) in enumerate(zip(row, widths, strict=True)))
                     .rstrip())
    if head:
        lines.append("")
        lines.append(headline_text(head))
    if secoc:
        text = secoc_cost_text(secoc_cost(rows, head))
        if text:
            lines.append(text)
    return "\n".join(lines) + "\n"


def _num(value: Any) -> str:
    return f"{value:,.0f}" if isinstance(value, int | float) else "-"


def _percent(value: Any) -> str:
    return f"{value:.2%}" if isinstance(value, int | float) else "-"
