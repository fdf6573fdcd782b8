"""PNG plots in the manner of the paper's Figs. 4-9, plus bus traffic plots."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window
import matplotlib.pyplot as plt
import numpy as np

from canconsensus.consensus.trajectory import Trajectory
from canconsensus.report.figure_files import TRAFFIC_FIGURE_FILES, TRAJECTORY_FIGURE_FILES

__all__ = ["TRAJECTORY_FIGURES", "plot_bus_traffic", "plot_trajectory", "save_figure"]


def save_figure(fig: plt.Figure, path: Path) -> Path:
    """Lay out, write under a temporary name, rename into place, close."""
    fig.tight_layout()
    # tight_layout() leaves a placeholder layout engine behind, and savefig() draws a
    # figure that has one an extra time (text and ticks, without pixels) before the real
    # draw: about a fifth of the figure's cost, for the same pixels. The layout is done.
    fig.set_layout_engine(None)
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def _new_axes() -> tuple[plt.Figure, plt.Axes]:
    fig, ax = plt.subplots(figsize=(6, 3.2))
    return fig, ax


def _zoom_k(traj: Trajectory, title: str) -> plt.Figure:
    fig, ax = _new_axes()
    ax.step(traj.t, traj.k, where="post")
    ax.set(xlabel="t (s)", ylabel="k", title=f"Zooming variable k {title}".strip())
    ax.grid(alpha=0.3)
    return fig


def _quantization_error(traj: Trajectory, title: str) -> plt.Figure:
    fig, ax = _new_axes()
    for i in range(1, traj.agents):
        ax.plot(traj.t, traj.qu[:, i] - traj.u[:, i], lw=0.8, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="q(u) - u", title="Quantization error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def _against_leader(traj: Trajectory, values: np.ndarray, ylabel: str, title: str,
                    *, error: bool) -> plt.Figure:
    """Each follower's trace (``error``: minus the leader's), the leader's dashed."""
    fig, ax = _new_axes()
    if not error:
        ax.plot(traj.t, values[:, 0], "k--", lw=1, label="leader")
    for i in range(1, traj.agents):
        ax.plot(traj.t, values[:, i] - values[:, 0] if error else values[:, i], lw=1,
                label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return fig


def _speeds(traj: Trajectory, title: str) -> plt.Figure:
    return _against_leader(traj, traj.x2, "x2 (m/s)", "Speeds of the hanging points",
                           error=False)


def _speed_errors(traj: Trajectory, title: str) -> plt.Figure:
    return _against_leader(traj, traj.x2, "x2_i - x2_0 (m/s)",
                           "Speed errors against the leader", error=True)


def _position_errors(traj: Trajectory, title: str) -> plt.Figure:
    return _against_leader(traj, traj.x1, "x1_i - x1_0 (m)",
                           "Position errors against the leader", error=True)


def _positions(traj: Trajectory, title: str) -> plt.Figure:
    return _against_leader(traj, traj.x1, "x1 (m)", "Positions of the hanging points",
                           error=False)


#: The trajectory's figures (Figs. 4-9 analogues) by file name, in the order drawn.
TRAJECTORY_FIGURES: dict[str, Callable[[Trajectory, str], plt.Figure]] = dict(zip(
    TRAJECTORY_FIGURE_FILES,
    (_zoom_k, _quantization_error, _speeds, _speed_errors, _position_errors, _positions),
    strict=True,
))


def plot_trajectory(
    traj: Trajectory, out_dir: Path, title: str = "", only: Sequence[str] | None = None
) -> list[Path]:
    """Figs. 4-9 analogues: zoom k, quantization error, speeds, errors, positions
    (``only``: these file names of :data:`TRAJECTORY_FIGURES`)."""
    names = TRAJECTORY_FIGURES if only is None else only
    return [save_figure(TRAJECTORY_FIGURES[name](traj, title), out_dir / name)
            for name in names]


def plot_bus_traffic(
    window_s: float,
    bits_by_class: Mapping[str, Sequence[float]],
    bitrate: float,
    out_dir: Path,
    bits_by_bus: Mapping[str, Sequence[float]] | None = None,
) -> list[Path]:
    """Bits per second over time by message class, and the bus load: of each bus, given
    ``bits_by_bus`` of more than one (bits per window, as ``bits_by_class``), else of all
    the frames."""
    paths = []
    fig, ax = plt.subplots(figsize=(6, 3.2))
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
    paths.append(save_figure(fig, out_dir / bits_file))
    if total is not None:
        fig, ax = plt.subplots(figsize=(6, 3.2))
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
        paths.append(save_figure(fig, out_dir / load_file))
    return paths
