"""Play a traffic log back onto a python-can bus with its original timing (like canplayer)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from canconsensus.consensus.metrics import spread
from canconsensus.errors import CanConsensusError, ParameterError
from canconsensus.studies.logs import read_log

__all__ = ["play"]

_SPIN_S = 0.001  # busy-wait the last millisecond before a frame is due


def play(path: str | Path, bus: can.BusABC, *, speed: float = 1.0) -> dict[str, Any]:
    """Send a log's frames on ``bus`` with their original relative timing (like canplayer).

    ``speed`` scales time (2.0 plays twice as fast). Returns the frame count,
    the wall time, the timing error |actual send time - scheduled| as p50,
    p99 and max in seconds, and the damage of the log, if any. Error frames
    are not sent (a bus cannot transmit them) and are counted as skipped.
    """
    if not (isinstance(speed, int | float) and speed > 0 and math.isfinite(speed)):
        raise ParameterError(f"speed: must be a finite number > 0, got {speed!r}")
    stream = read_log(path)
    clock = time.perf_counter
    errors: list[float] = []
    skipped = 0
    first_ts: float | None = None
    start = 0.0
    send = bus.send
    for msg in stream:
        if msg.is_error_frame:
            skipped += 1
            continue
        if first_ts is None:
            first_ts = float(msg.timestamp)
            start = clock()
        due = start + (float(msg.timestamp) - first_ts) / speed
        now = clock()
        if due - now > _SPIN_S:
            time.sleep(due - now - _SPIN_S)
        while (now := clock()) < due:
            pass
        errors.append(abs(now - due))
        try:
            send(msg)
        except can.CanError as exc:
            raise CanConsensusError(f"play: sending frame {len(errors)} failed: {exc}") from None
    wall = clock() - start if first_ts is not None else 0.0
    err = np.asarray(errors) if errors else np.zeros(1)
    damage = stream.damage
    return {
        "frames": len(errors),
        "skipped": skipped,
        "speed": float(speed),
        "wall_s": wall,
        "timing_error_s": spread(err),
        "damaged": damage is not None,
        "damage": damage.as_dict() if damage is not None else None,
    }
