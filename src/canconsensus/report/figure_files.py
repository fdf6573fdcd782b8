"""The file names of a run's and a replay's figures, in the order they are drawn.

:mod:`canconsensus.report.plots` draws them (and imports matplotlib, about a second);
this module names them for code that must not import it, such as the plot pool, which
hands each figure to a worker of its own.
"""

from __future__ import annotations

__all__ = ["MEASURED_FIGURE_FILES", "TRAFFIC_FIGURE_FILES", "TRAJECTORY_FIGURE_FILES"]

#: The trajectory's figures (the paper's Figs. 4-9 analogues).
TRAJECTORY_FIGURE_FILES: tuple[str, ...] = (
    "zoom_k.png",
    "quantization_error.png",
    "speeds.png",
    "speed_errors.png",
    "position_errors.png",
    "positions.png",
)

#: The bus traffic figures: bits per second by message class, the bus load.
TRAFFIC_FIGURE_FILES: tuple[str, ...] = ("bits_per_second.png", "bus_load.png")

#: A replay's figures of the trajectory its SENSOR frames measured.
MEASURED_FIGURE_FILES: tuple[str, ...] = ("position_errors.png", "speeds.png")
