"""A run's trajectory: every step's zoom and every agent's state and input."""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

__all__ = ["Trajectory"]

Array = npt.NDArray[np.float64]


@dataclass
class Trajectory:
    """Rows are steps 0..n; agent columns start with the leader (0).

    ``x1``/``x2`` are the plant's true states at the start of the step; ``m1``/``m2``
    what the SENSOR frames said of them; ``u`` the unquantized eq. 13 input and
    ``qu`` the quantized command applied over the step (0 for the leader).
    ``phase`` is the zoom phase decided at that step: -1 out, 0 hold, +1 in.
    """

    t: Array
    k: Array
    beta: npt.NDArray[np.int64]
    phase: npt.NDArray[np.int64]
    x1: Array
    x2: Array
    m1: Array
    m2: Array
    u: Array
    qu: Array

    @classmethod
    def empty(cls, steps: int, agents: int) -> Trajectory:
        z = np.zeros
        return cls(
            t=z(steps), k=z(steps), beta=z(steps, dtype=np.int64), phase=z(steps, dtype=np.int64),
            x1=z((steps, agents)), x2=z((steps, agents)), m1=z((steps, agents)),
            m2=z((steps, agents)), u=z((steps, agents)), qu=z((steps, agents)),
        )

    @property
    def agents(self) -> int:
        return int(self.x1.shape[1])

    def _float_columns(self) -> list[tuple[str, Array]]:
        """trajectory.csv's float columns by name, in its order (beta and zoom_phase,
        integers, follow them)."""
        columns = [("t", self.t), ("k", self.k)]
        for i in range(self.agents):
            columns += [(f"x1_{i}", self.x1[:, i]), (f"x2_{i}", self.x2[:, i]),
                        (f"u_{i}", self.u[:, i]), (f"qu_{i}", self.qu[:, i])]
        return columns

    def header(self) -> list[str]:
        return [*(name for name, _ in self._float_columns()), "beta", "zoom_phase"]

    def write_csv(self, path: Path) -> None:
        """Write with ``repr`` floats, so reading back gives the very same numbers.

        Column by column: ``tolist()`` takes a column's numbers off its array at once,
        where taking each off as a NumPy scalar cost a third of the writing (the paper
        run's 54,000 numbers); ``float()`` of each gives the same ``repr`` as before.
        """
        text = [list(map(float.__repr__, map(float, column.tolist())))
                for _, column in self._float_columns()]
        with path.open("w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(self.header())
            w.writerows(zip(*text, self.beta.tolist(), self.phase.tolist(), strict=True))

    def equal(self, other: Trajectory) -> bool:
        """Bit-for-bit equality of every recorded array."""
        return all(
            np.array_equal(getattr(self, name), getattr(other, name))
            for name in ("t", "k", "beta", "phase", "x1", "x2", "m1", "m2", "u", "qu")
        )
