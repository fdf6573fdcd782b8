"""PNG plots in the manner of the paper's Figs. 4-9, plus bus traffic plots."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.figure import SubplotParams

from canconsensus.consensus.trajectory import Trajectory
from canconsensus.report.figure_files import (
    MEASURED_FIGURE_FILES,
    TRAFFIC_FIGURE_FILES,
    TRAJECTORY_FIGURE_FILES,
)

__all__ = [
    "TRAJECTORY_FIGURES", "Sheet", "plot_bus_traffic", "plot_measured", "plot_trajectory",
    "save_figure",
]

#: The size of every figure of a run, in inches, and its pixels per inch in the PNG.
FIGURE_SIZE = (6, 3.2)
FIGURE_DPI = 110


def save_figure(fig: plt.Figure, path: Path) -> Path:
    """Lay out, write under a temporary name, rename into place, close."""
    _write(fig, path)
    plt.close(fig)
    return path


def _write(fig: plt.Figure, path: Path) -> None:
    """Lay out, write under a temporary name, rename into place."""
    fig.tight_layout()
    # tight_layout() leaves a placeholder layout engine behind, and savefig() draws a
    # figure that has one an extra time (text and ticks, without pixels) before the real
    # draw: about a fifth of the figure's cost, for the same pixels. The layout is done.
    fig.set_layout_engine(None)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=FIGURE_DPI)
    tmp.replace(path)


class Sheet:
    """One figure of :data:`FIGURE_SIZE` with one axes, drawn on again for each PNG.

    A new matplotlib figure is about a sixth of a PNG's cost: the figure and
    its axes, then a tick object (five artists, each styled from rcParams) for every tick
    on each axis. A sheet makes them once and clears its axes for the next PNG: the
    lines, collections, texts and legend go, and the labels, title, grid, colour cycle,
    data limits and margins return to a new figure's. Each PNG is byte for byte the one a
    new figure draws (``tests/test_plots.py``). Use it as a context manager, or
    :meth:`close` it.

    The sheet's figure has the PNG's resolution (:data:`FIGURE_DPI`), so that the layout
    and the PNG are measured by one renderer, which also keeps the text it has measured
    from one PNG to the next (tick labels, most of all): a tenth of the figures' time.
    """

    def __init__(self) -> None:
        self._figure: plt.Figure | None = None
        self._axes: plt.Axes | None = None

    def __enter__(self) -> Sheet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def axes(self) -> plt.Axes:
        """The axes, as a new figure's."""
        if self._figure is None or self._axes is None:
            self._figure, self._axes = plt.subplots(figsize=FIGURE_SIZE, dpi=FIGURE_DPI)
            return self._axes
        ax = self._axes
        for artist in [*ax.lines, *ax.collections, *ax.patches, *ax.texts, *ax.images]:
            artist.remove()
        legend = ax.get_legend()
        if legend is not None:
            legend.remove()
        ax.set(title="", xlabel="", ylabel="")
        ax.grid(False)
        ax.set_prop_cycle(None)  # the colours start again at the cycle's first
        ax.relim()  # no data: the next artists set the limits, as on a new axes
        ax.set_autoscale_on(True)
        # tight_layout() starts from the margins it finds, and the tick count it sees
        # depends on them: start from a new figure's (rcParams')
        new = SubplotParams()
        self._figure.subplots_adjust(left=new.left, right=new.right, bottom=new.bottom,
                                     top=new.top, wspace=new.wspace, hspace=new.hspace)
        return ax

    def save(self, path: Path) -> Path:
        """Lay the figure out and write it to ``path`` (through a temporary name)."""
        if self._figure is None:
            raise ValueError("nothing drawn on this sheet yet")
        _write(self._figure, path)
        return path

    def close(self) -> None:
        if self._figure is not None:
            plt.close(self._figure)
            self._figure = self._axes = None


def _zoom_k(ax: plt.Axes, traj: Trajectory, title: str) -> None:
    ax.step(traj.t, traj.k, where="post")
    ax.set(xlabel="t (s)", ylabel="k", title=f"Zooming variable k {title}".strip())
    ax.grid(alpha=0.3)


def _quantization_error(ax: plt.Axes, traj: Trajectory, title: str) -> None:
    for i in range(1, traj.agents):
        ax.plot(traj.t, traj.qu[:, i] - traj.u[:, i], lw=0.8, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="q(u) - u", title="Quantization error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _against_leader(ax: plt.Axes, t: np.ndarray, values: np.ndarray, ylabel: str,
                    title: str, *, error: bool) -> None:
    """Each follower's trace (``values`` by agent, the leader first; ``error``: minus the
    leader's), the leader's dashed."""
    if not error:
        ax.plot(t, values[:, 0], "k--", lw=1, label="leader")
    for i in range(1, values.shape[1]):
        ax.plot(t, values[:, i] - values[:, 0] if error else values[:, i], lw=1,
                label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def _speeds(ax: plt.Axes, traj: Trajectory, title: str) -> None:
    _against_leader(ax, traj.t, traj.x2, "x2 (m/s)", "Speeds of the hanging points",
                    error=False)


def _speed_errors(ax: plt.Axes, traj: Trajectory, title: str) -> None:
    _against_leader(ax, traj.t, traj.x2, "x2_i - x2_0 (m/s)",
                    "Speed errors against the leader", error=True)


def _position_errors(ax: plt.Axes, traj: Trajectory, title: str) -> None:
    _against_leader(ax, traj.t, traj.x1, "x1_i - x1_0 (m)",
                    "Position errors against the leader", error=True)


def _positions(ax: plt.Axes, traj: Trajectory, title: str) -> None:
    _against_leader(ax, traj.t, traj.x1, "x1 (m)", "Positions of the hanging points",
                    error=False)


#: The trajectory's figures (Figs. 4-9 analogues) by file name, in the order drawn.
TRAJECTORY_FIGURES: dict[str, Callable[[plt.Axes, Trajectory, str], None]] = dict(zip(
    TRAJECTORY_FIGURE_FILES,
    (_zoom_k, _quantization_error, _speeds, _speed_errors, _position_errors, _positions),
    strict=True,
))


def _page(sheet: Sheet | None) -> contextlib.AbstractContextManager[Sheet]:
    """``sheet``, left open for its owner, or a new sheet that the ``with`` block closes."""
    return contextlib.nullcontext(sheet) if sheet is not None else Sheet()


def plot_trajectory(
    traj: Trajectory, out_dir: Path, title: str = "", only: Sequence[str] | None = None,
    sheet: Sheet | None = None,
) -> list[Path]:
    """Figs. 4-9 analogues: zoom k, quantization error, speeds, errors, positions
    (``only``: these file names of :data:`TRAJECTORY_FIGURES`), drawn on ``sheet`` (by
    default one of their own)."""
    names = TRAJECTORY_FIGURES if only is None else only
    with _page(sheet) as page:
        paths = []
        for name in names:
            TRAJECTORY_FIGURES[name](page.axes(), traj, title)
            paths.append(page.save(out_dir / name))
        return paths


def plot_bus_traffic(
    window_s: float,
    bits_by_class: Mapping[str, Sequence[float]],
    bitrate: float,
    out_dir: Path,
    bits_by_bus: Mapping[str, Sequence[float]] | None = None,
    sheet: Sheet | None = None,
) -> list[Path]:
    """Bits per second over time by message class, and the bus load: of each bus, given
    ``bits_by_bus`` of more than one (bits per window, as ``bits_by_class``), else of all
    the frames. Drawn on ``sheet`` (by default one of their own)."""
    with _page(sheet) as page:
        return _draw_bus_traffic(page, window_s, bits_by_class, bitrate, out_dir, bits_by_bus)


def _draw_bus_traffic(
    page: Sheet,
    window_s: float,
    bits_by_class: Mapping[str, Sequence[float]],
    bitrate: float,
    out_dir: Path,
    bits_by_bus: Mapping[str, Sequence[float]] | None,
) -> list[Path]:
    paths = []
    ax = page.axes()
    total = None
    for name, bits in bits_by_class.items():
        arr = np.asarray(bits, dtype=float)
        t = np.arange(len(arr)) * window_s
        ax.step(t, arr / window_s, where="post", lw=1, label=name)
        total = arr if total is None else total + arr
    ax.set(
        xlabel="t (s)", ylabel="wire bits/s", title=f"Bits on the wire per {window_s:g} s window"
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    bits_file, load_file = TRAFFIC_FIGURE_FILES
    paths.append(page.save(out_dir / bits_file))
    if total is not None:
        ax = page.axes()
        if bits_by_bus is not None and len(bits_by_bus) > 1:  # each bus has its bitrate
            for name, bits in bits_by_bus.items():
                arr = np.asarray(bits, dtype=float)
                ax.step(np.arange(len(arr)) * window_s, 100 * arr / (window_s * bitrate),
                        where="post", lw=1, label=name)
            ax.legend(fontsize=7)
            title = f"Load of each bus at {bitrate:g} bit/s"
        else:
            t = np.arange(len(total)) * window_s
            ax.step(t, 100 * total / (window_s * bitrate), where="post", lw=1)
            title = f"Bus load at {bitrate:g} bit/s"
        ax.set(xlabel="t (s)", ylabel="bus load (%)", title=title)
        ax.grid(alpha=0.3)
        paths.append(page.save(out_dir / load_file))
    return paths


def plot_measured(
    t: np.ndarray, x1: np.ndarray, x2: np.ndarray, out_dir: Path,
    only: Sequence[str] | None = None, sheet: Sheet | None = None,
) -> list[Path]:
    """A replay's figures of what its SENSOR frames measured (``t``, and ``x1``, ``x2`` by
    agent, the leader first): the followers' position errors against the leader and the
    speeds (``only``: these file names of :data:`MEASURED_FIGURE_FILES`), drawn on
    ``sheet`` (by default one of their own)."""
    errors, speeds = MEASURED_FIGURE_FILES
    figures = {
        errors: (x1, "x1_i - x1_0 (m)", "Measured position errors against the leader", True),
        speeds: (x2, "x2 (m/s)", "Measured speeds of the hanging points", False),
    }
    with _page(sheet) as page:
        paths = []
        for name in MEASURED_FIGURE_FILES if only is None else only:
            values, ylabel, title, error = figures[name]
            _against_leader(page.axes(), t, values, ylabel, f"{title} (replay)", error=error)
            paths.append(page.save(out_dir / name))
        return paths

