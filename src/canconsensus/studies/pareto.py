"""Pareto fronts of (cost, error) pairs, both to be minimised. Pure math, no I/O.

A point *dominates* another when it is no worse in both figures and strictly
better in at least one. The front is the set of points that no other point
dominates; points with identical figures do not dominate each other, so
all of them stay on the front. Points with a non-finite or missing figure
are never on the front (and dominate nothing).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

__all__ = ["dominates", "pareto_front"]


def _finite(value: float | None) -> bool:
    return value is not None and isinstance(value, int | float) and math.isfinite(value)


def dominates(a: tuple[float, float], b: tuple[float, float]) -> bool:
    """True when ``a`` is no worse than ``b`` in both figures and better in one."""
    return a[0] <= b[0] and a[1] <= b[1] and (a[0] < b[0] or a[1] < b[1])


def pareto_front(points: Sequence[tuple[float | None, float | None]]) -> list[int]:
    """Indices of the non-dominated points, ordered by cost (then error, then index).

    O(n log n): sort by (cost, error) and keep each point whose error is
    below every error seen at a strictly lower cost, or equal to the best
    error at its own cost.
    """
    valid = [i for i, (x, y) in enumerate(points) if _finite(x) and _finite(y)]
    order = sorted(valid, key=lambda i: (float(points[i][0]), float(points[i][1]), i))  # type: ignore[arg-type]
    front: list[int] = []
    best_y = math.inf  # best error over every cost strictly below the current one
    j = 0
    while j < len(order):
        x = float(points[order[j]][0])  # type: ignore[arg-type]
        group = [order[j]]
        j += 1
        while j < len(order) and float(points[order[j]][0]) == x:  # type: ignore[arg-type]
            group.append(order[j])
            j += 1
        y_min = float(points[group[0]][1])  # type: ignore[arg-type]
        if y_min < best_y:
            front.extend(i for i in group if float(points[i][1]) == y_min)  # type: ignore[arg-type]
            best_y = y_min
    return front
