"""Consensus accuracy figures of a run. Pure math (numpy).

Computed from what the SENSOR frames say of every hanging point (the
leader's included), so that a replay of the log gives the same figures as
the live run.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["consensus_metrics", "spread"]

Array = npt.NDArray[np.float64]


def consensus_metrics(
    t: Array,
    x1: Array,
    x2: Array,
    *,
    tolerance: float = 0.01,
    u: Array | None = None,
    qu: Array | None = None,
) -> dict[str, Any]:
    """Accuracy figures; ``x1``, ``x2`` are (steps, agents) with the leader in column 0.

    * ``final_position_error`` / ``final_velocity_error``: max over followers
      of ``|x1_i - x1_0|`` / ``|x2_i - x2_0|`` at the last step;
    * ``rms_position_error``: RMS over every step and follower;
    * ``max_position_error``: max over every step and follower;
    * ``settling_time_s``: the first time after which every position error
      stays below ``tolerance`` (None if it never settles);
    * ``tail_position_error``: max over followers and over the last 10% of
      the run of ``|x1_i - x1_0|``: the final error without the luck of one
      sample (what sweeps rank points by);
    * ``max_quantization_error``: max over time and followers of ``|q(u) - u|``.
    """
    t = np.asarray(t, dtype=float)
    e1 = np.abs(np.asarray(x1)[:, 1:] - np.asarray(x1)[:, :1])
    e2 = np.abs(np.asarray(x2)[:, 1:] - np.asarray(x2)[:, :1])
    worst = e1.max(axis=1)
    above = np.nonzero(worst >= tolerance)[0]
    if above.size == 0:
        settling: float | None = float(t[0])
    elif above[-1] == len(t) - 1:
        settling = None
    else:
        settling = float(t[above[-1] + 1])
    out: dict[str, Any] = {
        "final_position_error": float(e1[-1].max()),
        "final_velocity_error": float(e2[-1].max()),
        "rms_position_error": float(np.sqrt(np.mean(e1**2))),
        "max_position_error": float(e1.max()),
        "tail_position_error": float(worst[-max(1, len(worst) // 10):].max()),
        "settling_time_s": settling,
        "settling_tolerance": tolerance,
    }
    if u is not None and qu is not None:
        out["max_quantization_error"] = float(
            np.max(np.abs(np.asarray(qu)[:, 1:] - np.asarray(u)[:, 1:]))
        )
    return out


def spread(values: Sequence[float] | np.ndarray) -> dict[str, float]:
    """The median, 99th percentile and maximum of some (non-empty) timing errors."""
    x = np.asarray(values, dtype=float)
    return {
        "p50": float(np.percentile(x, 50)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }
