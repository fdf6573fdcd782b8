"""The communication digraph: leader 0, followers 1..N (paper sections 2.1 and 3).

An edge ``(j, i)`` means agent ``i`` receives agent ``j``'s state, so
``a_ij = 1`` (paper: ``a_ij > 0  <=>  (j, i) in E``). Pure math, no I/O.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import cast

import numpy as np
import numpy.typing as npt

from canconsensus.errors import GraphError

__all__ = ["CommunicationGraph"]


@dataclass(frozen=True)
class CommunicationGraph:
    """A validated digraph over agents ``0..n_followers`` (0 is the leader)."""

    n_followers: int
    edges: tuple[tuple[int, int, float], ...]  # (source j, destination i, weight a_ij)
    _in: tuple[tuple[tuple[int, float], ...], ...] = field(repr=False, compare=False, default=())

    @classmethod
    def from_edges(
        cls, n_followers: int, edges: Iterable[Sequence[float]]
    ) -> CommunicationGraph:
        """Build from ``[source, destination]`` or ``[source, destination, weight]`` rows."""
        if not isinstance(n_followers, int) or n_followers < 1:
            raise GraphError(f"followers: need at least one follower, got {n_followers!r}")
        seen: dict[tuple[int, int], float] = {}
        for row in edges:
            if len(row) not in (2, 3):
                raise GraphError(f"edge {list(row)!r}: expected [source, destination(, weight)]")
            j, i = row[0], row[1]
            w = float(row[2]) if len(row) == 3 else 1.0
            for node in (j, i):
                if (
                    not isinstance(node, int)
                    or isinstance(node, bool)
                    or not 0 <= node <= n_followers
                ):
                    raise GraphError(
                        f"edge {list(row)!r}: node {node!r} does not exist "
                        f"(nodes are 0..{n_followers})"
                    )
            if i == j:
                raise GraphError(f"edge {list(row)!r}: self-loop on node {i}")
            if i == 0:
                raise GraphError(
                    f"edge {list(row)!r}: the leader (node 0) runs open loop and takes no input"
                )
            if not (w > 0 and np.isfinite(w)):
                raise GraphError(f"edge {list(row)!r}: weight must be a finite number > 0")
            if (j, i) in seen:
                raise GraphError(f"edge {list(row)!r}: listed twice")
            seen[(cast(int, j), cast(int, i))] = w  # both checked to be ints above
        ordered = tuple(sorted((j, i, w) for (j, i), w in seen.items()))
        unreachable = cls._unreachable(n_followers, ordered)
        if unreachable:
            names = ", ".join(str(i) for i in unreachable)
            raise GraphError(f"followers {names} cannot be reached from the leader (node 0)")
        incoming: list[list[tuple[int, float]]] = [[] for _ in range(n_followers + 1)]
        for j, i, w in ordered:
            incoming[i].append((j, w))
        return cls(
            n_followers,
            ordered,
            tuple(tuple(sorted(lst)) for lst in incoming),
        )

    @staticmethod
    def _unreachable(n: int, edges: Sequence[tuple[int, int, float]]) -> list[int]:
        out: list[list[int]] = [[] for _ in range(n + 1)]
        for j, i, _ in edges:
            out[j].append(i)
        reached = {0}
        queue = deque([0])
        while queue:
            for nxt in out[queue.popleft()]:
                if nxt not in reached:
                    reached.add(nxt)
                    queue.append(nxt)
        return [i for i in range(1, n + 1) if i not in reached]

    @property
    def n_agents(self) -> int:
        return self.n_followers + 1

    def in_neighbours(self, i: int) -> tuple[tuple[int, float], ...]:
        """``(j, a_ij)`` for every agent that ``i`` listens to, in ascending ``j``."""
        return self._in[i]

    def out_neighbours(self, j: int) -> tuple[int, ...]:
        """Agents that receive ``j``'s state."""
        return tuple(i for src, i, _ in self.edges if src == j)

    def adjacency(self) -> npt.NDArray[np.float64]:
        """``A = [a_ij]``, (N+1) x (N+1)."""
        a = np.zeros((self.n_agents, self.n_agents))
        for j, i, w in self.edges:
            a[i, j] = w
        return a

    def laplacian(self) -> npt.NDArray[np.float64]:
        """``L = Delta - A`` over all agents (the leader's row is zero)."""
        a = self.adjacency()
        return np.diag(a.sum(axis=1)) - a

    def lbar(self) -> npt.NDArray[np.float64]:
        """``Lbar = T L T^+``; with the leader's row zero it is L's follower block."""
        return self.laplacian()[1:, 1:].copy()
