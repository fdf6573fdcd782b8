"""The results of a sweep: ``results.csv``, ``results.json``, ``pareto.txt`` and
``pareto.png``, its rows in grid order."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from canconsensus.files import replace_text, write_json
from canconsensus.scenario.model import Scenario
from canconsensus.studies.sweep.front import front_indices, front_table, x_costs
from canconsensus.studies.sweep.grid import SweepGrid
from canconsensus.studies.sweep.plot import plot_pareto
from canconsensus.studies.sweep.point import DEFAULT_X, ERROR_KEY, PARAM_COLUMNS
from canconsensus.studies.sweep.secoc_cost import secoc_cost


@dataclass
class SweepOutcome:
    """What a sweep did: every row in grid order, and how each point got there."""

    rows: list[dict[str, Any]]
    total: int
    ran: int
    skipped: int
    failed: list[dict[str, Any]] = field(default_factory=list)
    interrupted: bool = False
    headline: dict[str, Any] = field(default_factory=dict)
    # what SecOC adds, pair by pair (secoc_cost.secoc_cost); None: no point runs SecOC
    secoc_cost: dict[str, Any] | None = None
    out_dir: Path | None = None
    wall_time_s: float = 0.0


def columns(rows: Iterable[Mapping[str, Any]]) -> list[str]:
    """Parameters first, then every other key in order of first appearance."""
    cols = list(PARAM_COLUMNS)
    seen = set(cols)
    for row in rows:
        for key in row:
            if key not in seen:
                seen.add(key)
                cols.append(key)
    return cols


def write_csv(path: Path, rows: Sequence[Mapping[str, Any]]) -> None:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns(rows), lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({k: ("" if v is None else repr(v) if isinstance(v, float) else v)
                         for k, v in row.items()})
    replace_text(path, buf.getvalue())


def write_results(
    out_dir: Path,
    outcome: SweepOutcome,
    *,
    base: Scenario | None = None,
    grid: SweepGrid | None = None,
    plots: bool = True,
    x: str = DEFAULT_X,
) -> None:
    """results.csv, results.json, pareto.txt and (with ``plots``) pareto.png; the front on
    ``x`` (``bits`` or ``bus-load``)."""
    rows = outcome.rows
    cost, _ = x_costs(x)
    write_csv(out_dir / "results.csv", rows)
    front = [rows[i]["point_id"] for i in front_indices(rows, cost)]
    table = front_table(rows, outcome.headline, x=x)
    replace_text(out_dir / "pareto.txt", table)
    write_json(out_dir / "results.json", {
        "scenario": base.name if base else None,
        "scenario_source": base.source if base else None,
        "grid": grid.as_dict() if grid else None,
        "points": outcome.total,
        "ran": outcome.ran,
        "skipped": outcome.skipped,
        "failed": outcome.failed,
        "interrupted": outcome.interrupted,
        "wall_time_s": outcome.wall_time_s,
        "x": x,
        "cost": cost,
        "error": ERROR_KEY,
        "pareto_front": front,
        "headline": outcome.headline,
        "secoc_cost": secoc_cost(rows, outcome.headline),
        "columns": columns(rows),
        "rows": rows,
    })
    if plots and rows:
        plot_pareto(rows, out_dir / "pareto.png",
                    target_error=outcome.headline.get("target_error"), x=x)
