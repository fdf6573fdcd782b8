"""The point files ``points/<id>.json``: a finished point is saved at once, and a rerun
resumes from them (a file of another format or another point is not a result)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from canconsensus.files import write_json
from canconsensus.studies.sweep.point import POINT_FORMAT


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
    return data["row"]


def save_point(points_dir: Path, pid: str, row: dict[str, Any]) -> None:
    """Save a finished point's row, whole (:func:`~canconsensus.files.write_json`)."""
    write_json(point_path(points_dir, pid), {"format": POINT_FORMAT, "point_id": pid, "row": row})
