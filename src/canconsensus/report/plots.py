"""PNG plots in the manner of the paper's Figs. 4-9, plus bus traffic plots."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only, never a window
import matplotlib.pyplot as plt
import numpy as np

from canconsensus.consensus.trajectory import Trajectory

__all__ = ["plot_bus_traffic", "plot_trajectory", "save_figure"]


def save_figure(fig: plt.Figure, path: Path) -> Path:
    """Lay out, write under a temporary name, rename into place, close."""
    fig.tight_layout()
    tmp = path.with_name(path.name + ".tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    tmp.replace(path)
    return path


def plot_trajectory(traj: Trajectory, out_dir: Path, title: str = "") -> list[Path]:
    """Figs. 4-9 analogues: zoom k, quantization error, speeds, errors, positions."""
    t = traj.t
    followers = range(1, traj.agents)
    paths = []

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.step(t, traj.k, where="post")
    ax.set(xlabel="t (s)", ylabel="k", title=f"Zooming variable k {title}".strip())
    ax.grid(alpha=0.3)
    paths.append(save_figure(fig, out_dir / "zoom_k.png"))

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i in followers:
        ax.plot(t, traj.qu[:, i] - traj.u[:, i], lw=0.8, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="q(u) - u", title="Quantization error")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "quantization_error.png"))

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(t, traj.x2[:, 0], "k--", lw=1, label="leader")
    for i in followers:
        ax.plot(t, traj.x2[:, i], lw=1, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="x2 (m/s)", title="Speeds of the hanging points")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "speeds.png"))

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i in followers:
        ax.plot(t, traj.x2[:, i] - traj.x2[:, 0], lw=1, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="x2_i - x2_0 (m/s)", title="Speed errors against the leader")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "speed_errors.png"))

    fig, ax = plt.subplots(figsize=(6, 3.2))
    for i in followers:
        ax.plot(t, traj.x1[:, i] - traj.x1[:, 0], lw=1, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="x1_i - x1_0 (m)", title="Position errors against the leader")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "position_errors.png"))

    fig, ax = plt.subplots(figsize=(6, 3.2))
    ax.plot(t, traj.x1[:, 0], "k--", lw=1, label="leader")
    for i in followers:
        ax.plot(t, traj.x1[:, i], lw=1, label=f"follower {i}")
    ax.set(xlabel="t (s)", ylabel="x1 (m)", title="Positions of the hanging points")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    paths.append(save_figure(fig, out_dir / "positions.png"))
    return paths


def plot_bus_traffic(
    window_s: float,
    bits_by_class: Mapping[str, Sequence[float]],
    bitrate: float,
    out_dir: Path,
) -> list[Path]:
    """Bits per second over time by message class, and the bus load."""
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
    paths.append(save_figure(fig, out_dir / "bits_per_second.png"))
    if total is not None:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        t = np.arange(len(total)) * window_s
        ax.step(t, 100 * total / (window_s * bitrate), where="post", lw=1)
        ax.set(xlabel="t (s)", ylabel="bus load (%)", title=f"Bus load at {bitrate:g} bit/s")
        ax.grid(alpha=0.3)
        paths.append(save_figure(fig, out_dir / "bus_load.png"))
    return paths
