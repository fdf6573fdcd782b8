"""The zoom schedule (Liberzon): zoom out while saturated, then zoom in every psi seconds.

Pure math. The zoom epoch ``beta`` is an integer and ``k = k0 * pi**beta``;
every node turns the announced beta into k with :meth:`ZoomSchedule.k`, so
all of them use the very same float.

* zoom-in: at ``t = psi, 2 psi, ...`` (counted from the end of the last
  zoom-out) beta grows by one, so k shrinks by the factor pi < 1;
* zoom-out: after a step in which any quantizer saturated, beta falls by
  ``zoom_out_steps`` (k grows by ``pi**-zoom_out_steps``) and the zoom-in
  clock restarts;
* beta is held within ``[beta_min, beta_max]`` (what the CAN signal holds).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

from canconsensus.errors import ParameterError

__all__ = ["HOLD", "ZOOM_IN", "ZOOM_OUT", "ZoomSchedule"]

HOLD = 0
ZOOM_IN = 1
ZOOM_OUT = -1


@lru_cache(maxsize=4096)
def _k(k0: float, pi: float, beta: int) -> float:
    return k0 * pi**beta


@dataclass
class ZoomSchedule:
    k0: float
    pi: float
    psi: float
    period: float
    enabled: bool = True
    zoom_out_steps: int = 1
    beta_min: int = -128
    beta_max: int = 127
    beta: int = field(default=0, init=False)
    phase: int = field(default=HOLD, init=False)
    _next_in: float = field(default=0.0, init=False, repr=False)
    # k by beta: every frame a node reads or writes needs one (k0 and pi never change)
    _k_of: dict[int, float] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not self.k0 > 0:
            raise ParameterError(f"k0: must be > 0, got {self.k0!r}")
        if self.enabled and not 0 < self.pi < 1:
            raise ParameterError(f"pi: zooming in needs 0 < pi < 1, got {self.pi!r}")
        if self.enabled and not self.psi > 0:
            raise ParameterError(f"psi: must be > 0, got {self.psi!r}")
        # Set here too: compiled (mypyc), a dataclass's init=False fields get no default.
        self.beta = 0
        self.phase = HOLD
        self._next_in = self.psi
        self._k_of = {}

    def k(self, beta: int | None = None) -> float:
        b = self.beta if beta is None else beta
        k = self._k_of.get(b)
        if k is None:
            k = self._k_of[b] = _k(self.k0, self.pi, b)
        return k

    def advance(self, step: int, saturated: bool) -> int:
        """Decide beta for ``step`` (>= 1) given whether step - 1 saturated; returns beta."""
        self.phase = HOLD
        if not self.enabled:
            return self.beta
        t = step * self.period
        if saturated:
            if self.beta > self.beta_min:
                self.beta = max(self.beta_min, self.beta - self.zoom_out_steps)
                self.phase = ZOOM_OUT
            self._next_in = t + self.psi
        elif t >= self._next_in:
            self._next_in += self.psi
            if self.beta < self.beta_max:
                self.beta += 1
                self.phase = ZOOM_IN
        return self.beta
