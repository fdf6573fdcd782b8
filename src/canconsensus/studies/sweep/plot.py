"""The Pareto plot of a sweep: ``pareto.png``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from canconsensus.studies.sweep.front import cost_and_error, fmt_bits, front_rows
from canconsensus.studies.sweep.grid import FLOAT32, SWEEP_KINDS
from canconsensus.studies.sweep.point import BACKBONE_KEY, COST_KEY

_VARIED_LABELS = {"omega": "omega", "followers": "N followers", "loss": "STATE loss",
                  "seed": "seed"}


def _point_label(row: Mapping[str, Any], varied: Sequence[str]) -> str:
    parts = [fmt_bits(row)]
    for key in varied:
        value = row.get(key)
        prefix = {"omega": "ω", "followers": "N", "loss": "p", "seed": "s"}[key]
        parts.append(f"{prefix}{value:g}" if isinstance(value, int | float) else f"{prefix}?")
    return " ".join(parts)


_COLOURS = {
    "adaptive": "tab:blue", "dynamic-uniform": "tab:orange", "logarithmic": "tab:green",
    "uniform": "tab:purple", "hysteresis": "tab:brown", FLOAT32: "black",
}
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")


def plot_pareto(
    rows: Sequence[Mapping[str, Any]], path: Path, *, target_error: float | None = None
) -> Path:
    """Bits/s on the wire against tail position error, log axes, the front joined.

    Left: every bit on the wire; right: the backbone (SYNC + STATE) alone.
    One colour per quantizer (float32 in black), one marker per control
    period; each point is labelled with its state codeword width.
    """
    import matplotlib.pyplot as plt  # plotting only (plots sets the Agg backend)
    from matplotlib.lines import Line2D

    from canconsensus.report.plots import save_figure

    periods = sorted({float(r["control_period_s"]) for r in rows
                      if isinstance(r.get("control_period_s"), int | float)})
    marker_of = {h: _MARKERS[i % len(_MARKERS)] for i, h in enumerate(periods)}
    kinds = [k for k in SWEEP_KINDS if any(r.get("quantizer") == k for r in rows)]
    varied = [k for k in _VARIED_LABELS if len({r.get(k) for r in rows}) > 1]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    for ax, cost, title in ((axes[0], COST_KEY, "all traffic on the wire"),
                            (axes[1], BACKBONE_KEY, "backbone only (SYNC + STATE)")):
        plotted = False
        for row in rows:
            x, y = cost_and_error(row, cost)
            if x is None or y is None or x <= 0 or y <= 0:
                continue
            kind = row.get("quantizer")
            ax.scatter(x, y, color=_COLOURS.get(str(kind), "grey"),
                       marker=marker_of.get(float(row.get("control_period_s") or 0), "o"),
                       s=46, zorder=3, alpha=0.85,
                       edgecolors="none" if kind != FLOAT32 else "white")
            ax.annotate(_point_label(row, varied), (x, y), textcoords="offset points",
                        xytext=(4, 4),
                        fontsize=7, color=_COLOURS.get(str(kind), "grey"))
            plotted = True
        front = [(x, y) for x, y in (cost_and_error(r, cost) for r in front_rows(rows, cost))
                 if x and y and x > 0 and y > 0]
        if front:
            fx, fy = zip(*front, strict=True)
            ax.step(fx, fy, where="post", color="tab:red", lw=1.2, alpha=0.8, zorder=2)
            ax.plot(fx, fy, ls="none", marker="o", ms=11, mfc="none", mec="tab:red", zorder=4)
        if target_error:
            ax.axhline(target_error, color="grey", ls=":", lw=1)
        if plotted:
            ax.set_xscale("log")
            ax.set_yscale("log")
        ax.set(xlabel=f"{cost.replace('_', ' ')} (bit/s)", title=title)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("tail position error, last 10% (m)")
    handles = [Line2D([], [], ls="none", marker="o", color=_COLOURS.get(k, "grey"), label=k)
               for k in kinds]
    handles += [Line2D([], [], ls="none", marker=marker_of[h], color="grey", label=f"h = {h:g} s")
                for h in periods]
    handles.append(Line2D([], [], color="tab:red", marker="o", mfc="none", label="Pareto front"))
    if target_error:
        handles.append(Line2D([], [], color="grey", ls=":", label=f"target {target_error:g} m"))
    # beside the plots, where it hides no point
    axes[1].legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                   borderaxespad=0.0)
    bits_label = "state codeword bits" + (
        " (+et: event-triggered)" if any(r.get("event_triggered") for r in rows) else "")
    what = ", ".join([bits_label] + [_VARIED_LABELS[k] for k in varied])
    fig.suptitle(f"Bandwidth vs consensus accuracy (labels: {what})")
    return save_figure(fig, path)
