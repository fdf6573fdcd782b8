"""The distributed control law of eq. 13. Pure math.

``u_i = -sum_j a_ij (x1_i - x1_j) - sum_j a_ij (x2_i - x2_j)``

The reference loop and the follower nodes both call :func:`consensus_input`
with the same operands in the same order, so they agree to the last bit.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["consensus_input"]


def consensus_input(
    x1_i: float, x2_i: float, neighbours: Iterable[tuple[float, float, float]]
) -> float:
    """Eq. 13 for one follower; ``neighbours`` yields ``(a_ij, x1_j, x2_j)`` in ascending j."""
    s1 = 0.0
    s2 = 0.0
    for a_ij, x1_j, x2_j in neighbours:
        s1 += a_ij * (x1_i - x1_j)
        s2 += a_ij * (x2_i - x2_j)
    return -s1 - s2
