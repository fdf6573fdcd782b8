"""The point files ``points/<id>.json``: a finished point is saved at once, and a rerun
resumes from them (a file of another format or another point, or a row without its
parameters and figures, is not a result)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from canconsensus.files import write_json
from canconsensus.studies.sweep.point import (
    COST_KEY,
    ERROR_KEY,
    PARAM_COLUMNS,
    POINT_FORMAT,
    TRAFFIC_COLUMNS,
)

#: What a saved row must hold to be a result: its parameters and the meter's figures
#: (an edited or truncated row is run again rather than put in the results as blanks).
ROW_KEYS = frozenset(PARAM_COLUMNS) | frozenset(TRAFFIC_COLUMNS) | {ERROR_KEY}


def point_path(points_dir: Path, pid: str) -> Path:
    """Where the result of point ``pid`` is saved."""
    return points_dir / f"{pid}.json"


def load_point(path: Path, pid: str) -> dict[str, Any] | None:
    """The saved row of point ``pid``; None when there is none this version can trust."""
    try:
        data = json.loads(path.read_text("utf-8"))
    except (OSError, ValueError):
        return None
    if (not isinstance(data, dict) or data.get("format") != POINT_FORMAT
            or data.get("point_id") != pid or not isinstance(data.get("row"), dict)):
        return None
    row: dict[str, Any] = data["row"]
    if row.get("point_id") != pid or not row.keys() >= ROW_KEYS:
        return None
    cost = row[COST_KEY]
    if isinstance(cost, bool) or not isinstance(cost, int | float):
        return None
    return row


def save_point(points_dir: Path, pid: str, row: dict[str, Any]) -> None:
    """Save a finished point's row, whole (:func:`~canconsensus.files.write_json`)."""
    write_json(point_path(points_dir, pid), {"format": POINT_FORMAT, "point_id": pid, "row": row})
