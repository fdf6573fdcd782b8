"""The GWCF hanging-point plant (paper eq. 8). Pure math.

``F_i - mu_i N_i - m_i g = m_i x_i''``. The controller's quantized command
``q(u_i)`` is an acceleration; the motor pull is
``F_i = m_i (q(u_i) + g) + mu_i N_i``, limited to ``[0, F_max]`` (a hoist
pulls, it cannot push). The command is piecewise constant over a control
period, so zero-order-hold integration is exact:
``x1 += h x2 + h^2 a / 2``, ``x2 += h a``.

Defaults describe one hanging point of a typical attached climbing frame
on a 7.5 t electric hoist: 3 t of frame and load per point, a guide-rail
normal force of 2 kN with a sliding friction coefficient of 0.15, and a
hoist limit of 75 kN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from canconsensus.errors import ParameterError

__all__ = ["HangingPoint", "zoh_step"]


@dataclass(frozen=True)
class HangingPoint:
    mass: float = 3000.0  # m_i, kg
    friction: float = 0.15  # mu_i
    normal_force: float = 2000.0  # N_i, newton
    g: float = 9.81  # m/s^2
    force_max: float = 75_000.0  # F_max, newton

    def __post_init__(self) -> None:
        for name in ("mass", "normal_force", "g", "force_max"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ParameterError(f"{name}: must be a finite number > 0, got {value!r}")
        if not (math.isfinite(self.friction) and self.friction >= 0):
            raise ParameterError(f"friction: must be >= 0, got {self.friction!r}")
        if self.hold_force > self.force_max:
            raise ParameterError(
                f"force_max: {self.force_max:.6g} N cannot even hold the point "
                f"({self.hold_force:.6g} N)"
            )

    @property
    def hold_force(self) -> float:
        return self.mass * self.g + self.friction * self.normal_force

    def force(self, command: float) -> float:
        """Motor pull for acceleration command ``command`` (before the limit)."""
        return self.mass * (command + self.g) + self.friction * self.normal_force

    def acceleration(self, command: float) -> tuple[float, float, bool]:
        """``(acceleration, force, limited)`` for a command, after the force limit.

        Within the limits eq. 8 gives back the command exactly, so it is
        returned as is (no round-off from multiplying and dividing by m).
        """
        f = self.force(command)
        if 0.0 <= f <= self.force_max:
            return command, f, False
        f = min(max(f, 0.0), self.force_max)
        return (f - self.friction * self.normal_force - self.mass * self.g) / self.mass, f, True


def zoh_step(x1: float, x2: float, acceleration: float, h: float) -> tuple[float, float]:
    """Exact zero-order-hold step of the double integrator over ``h`` seconds."""
    return x1 + h * x2 + 0.5 * h * h * acceleration, x2 + h * acceleration
