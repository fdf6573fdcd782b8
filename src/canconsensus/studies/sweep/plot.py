"""The Pareto plot of a sweep: ``pareto.png``."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from canconsensus.studies.sweep.front import (
    cost_and_error,
    fmt_bits,
    front_rows,
    has_fd,
    has_secoc,
    x_costs,
)
from canconsensus.studies.sweep.grid import FLOAT32, SWEEP_KINDS, rate_text
from canconsensus.studies.sweep.point import DEFAULT_X
from canconsensus.studies.sweep.secoc_cost import secoc_pairs

_VARIED_LABELS = {"omega": "omega", "followers": "N followers", "loss": "STATE loss",
                  "seed": "seed", "data_bitrate": "FD data bitrate"}
_PREFIXES = {"omega": "ω", "followers": "N", "loss": "p", "seed": "s", "data_bitrate": "fd"}


def _point_label(row: Mapping[str, Any], varied: Sequence[str], secoc: bool = False) -> str:
    parts = [fmt_bits(row) + ("+sec" if secoc and row.get("secoc") else "")]
    for key in varied:
        value = row.get(key)
        prefix = _PREFIXES[key]
        if key == "data_bitrate":  # FD points only; the marker shows classic ones
            if isinstance(value, int | float):
                parts.append(f"{prefix}{rate_text(value)}")
            continue
        parts.append(f"{prefix}{value:g}" if isinstance(value, int | float) else f"{prefix}?")
    return " ".join(parts)


_COLOURS = {
    "adaptive": "tab:blue", "dynamic-uniform": "tab:orange", "logarithmic": "tab:green",
    "uniform": "tab:purple", "hysteresis": "tab:brown", FLOAT32: "black",
}
_MARKERS = ("o", "s", "^", "D", "v", "P", "X", "*")
#: SecOC points: a ring in this colour around the point, joined to the twin without SecOC.
_SECOC_COLOUR = "darkgoldenrod"
#: The x axes' labels: the whole wire's panel, then the backbone's.
_X_LABELS = {
    "bits": ("bits per second on the wire (bit/s)", "backbone bits per second (bit/s)"),
    "bus-load": ("bus load: time on the wire over the run (%)",
                 "backbone bus load: SYNC + STATE time on the wire (%)"),
}


def plot_pareto(
    rows: Sequence[Mapping[str, Any]], path: Path, *, target_error: float | None = None,
    x: str = DEFAULT_X,
) -> Path:
    """A cost against tail position error, log axes, the front (on that cost) joined.

    ``x`` is ``bits`` (bits per second on the wire) or ``bus-load`` (the share
    of time on the wire, in %: with CAN FD's two bitrates bits alone no longer
    give time). Left: all the traffic; right: the backbone (SYNC + STATE)
    alone. One colour per quantizer (float32 in black), one marker per
    control period; when the grid has both classic CAN and CAN FD points, the
    FD points are hollow. SecOC points have a gold ring, and a dashed gold line
    joins each to its twin without SecOC: the cost of authentication at (in an
    attack-free run) the same accuracy. Each point is labelled with its state
    codeword width (``+sec``: SecOC, when the grid has points without it too).
    """
    import matplotlib.pyplot as plt  # plotting only (plots sets the Agg backend)
    from matplotlib.lines import Line2D
    from matplotlib.ticker import Formatter, FuncFormatter, LogFormatterSciNotation

    class ShortLog(Formatter):
        """Log-axis labels where matplotlib puts them, but short (120k, not 1.2 x 10^5):
        with SecOC or FD a bits axis often spans less than a decade, and then every
        minor tick gets a label."""

        def __init__(self, minor: bool) -> None:
            self.inner = LogFormatterSciNotation(labelOnlyBase=not minor)

        def set_axis(self, axis: Any) -> None:
            super().set_axis(axis)
            self.inner.set_axis(axis)

        def set_locs(self, locs: Any) -> None:
            super().set_locs(locs)
            self.inner.set_locs(locs)

        def __call__(self, x: float, pos: int | None = None) -> str:
            return rate_text(x) if x > 0 and self.inner(x, pos) else ""

    from canconsensus.report.plots import save_figure

    costs = x_costs(x)
    scale = 100.0 if x == "bus-load" else 1.0  # bus load in %
    periods = sorted({float(r["control_period_s"]) for r in rows
                      if isinstance(r.get("control_period_s"), int | float)})
    marker_of = {h: _MARKERS[i % len(_MARKERS)] for i, h in enumerate(periods)}
    kinds = [k for k in SWEEP_KINDS if any(r.get("quantizer") == k for r in rows)]
    varied = [k for k in _VARIED_LABELS if len({r.get(k) for r in rows}) > 1]
    mixed = has_fd(rows) and any(r.get("can") != "fd" for r in rows)
    secoc = has_secoc(rows)
    secoc_mixed = secoc and not all(r.get("secoc") for r in rows)
    pairs = secoc_pairs(rows) if secoc else []
    fig, axes = plt.subplots(1, 2, figsize=(12, 5), sharey=True)
    panels = zip(axes, costs, _X_LABELS[x],
                 ("all traffic on the wire", "backbone only (SYNC + STATE)"), strict=True)
    for ax, cost, xlabel, title in panels:
        plotted = False
        labels: dict[tuple[float, float], tuple[list[str], str]] = {}  # one per position
        for row in rows:
            px, py = cost_and_error(row, cost)
            if px is None or py is None or px <= 0 or py <= 0:
                continue
            kind = row.get("quantizer")
            colour = _COLOURS.get(str(kind), "grey")
            hollow = mixed and row.get("can") == "fd"
            edge = colour if hollow else ("white" if kind == FLOAT32 else "none")
            marker = marker_of.get(float(row.get("control_period_s") or 0), "o")
            ax.scatter(px * scale, py, marker=marker,
                       s=46, zorder=3, alpha=0.85, facecolors="none" if hollow else colour,
                       edgecolors=edge, linewidths=1.4 if hollow else 1.0)
            if row.get("secoc"):  # a ring, wider than the Pareto front's
                ax.scatter(px * scale, py, marker=marker, s=230, zorder=3, facecolors="none",
                           edgecolors=_SECOC_COLOUR, linewidths=1.6)
            # points at one spot (FD at two data bitrates, on bits) share one label
            texts, _ = labels.setdefault((px * scale, py), ([], colour))
            if (text := _point_label(row, varied, secoc_mixed)) not in texts:
                texts.append(text)
            plotted = True
        for off, on in pairs:  # what authentication adds, off -> on
            (ox, oy), (nx, ny) = cost_and_error(rows[off], cost), cost_and_error(rows[on], cost)
            if (ox is not None and oy is not None and nx is not None and ny is not None
                    and min(ox, oy, nx, ny) > 0):
                ax.annotate("", (nx * scale, ny), (ox * scale, oy), zorder=2,
                            arrowprops={"arrowstyle": "->", "color": _SECOC_COLOUR,
                                        "ls": "--", "lw": 1.0, "shrinkA": 4, "shrinkB": 8})
        for (lx, ly), (texts, colour) in labels.items():
            ax.annotate(", ".join(texts), (lx, ly), textcoords="offset points", xytext=(4, 4),
                        fontsize=7, color=colour)
        front = [(fx * scale, fy) for fx, fy in
                 (cost_and_error(r, cost) for r in front_rows(rows, cost))
                 if fx and fy and fx > 0 and fy > 0]
        if front:
            fxs, fys = zip(*front, strict=True)
            ax.step(fxs, fys, where="post", color="tab:red", lw=1.2, alpha=0.8, zorder=2)
            ax.plot(fxs, fys, ls="none", marker="o", ms=11, mfc="none", mec="tab:red", zorder=4)
        if target_error:
            ax.axhline(target_error, color="grey", ls=":", lw=1)
        if plotted:
            ax.set_xscale("log")
            ax.set_yscale("log")
            if x == "bus-load":  # 5 %, not 5 x 10^0: a load spans a decade or two at most
                plain = FuncFormatter(lambda v, _pos: f"{v:g}")
                ax.xaxis.set_major_formatter(plain)
                ax.xaxis.set_minor_formatter(plain)
            else:
                ax.xaxis.set_major_formatter(ShortLog(minor=False))
                ax.xaxis.set_minor_formatter(ShortLog(minor=True))
        ax.set(xlabel=xlabel, title=title)
        ax.grid(alpha=0.3, which="both")
    axes[0].set_ylabel("tail position error, last 10% (m)")
    handles = [Line2D([], [], ls="none", marker="o", color=_COLOURS.get(k, "grey"), label=k)
               for k in kinds]
    handles += [Line2D([], [], ls="none", marker=marker_of[h], color="grey", label=f"h = {h:g} s")
                for h in periods]
    if mixed:
        handles += [Line2D([], [], ls="none", marker="o", color="grey", label="classic CAN"),
                    Line2D([], [], ls="none", marker="o", mfc="none", mec="grey", mew=1.4,
                           label="CAN FD (hollow)")]
    if secoc:
        handles.append(Line2D([], [], ls="none", marker="o", ms=13, mfc="none",
                              mec=_SECOC_COLOUR, mew=1.6, label="SecOC (gold ring)"))
    if pairs:
        handles.append(Line2D([], [], color=_SECOC_COLOUR, ls="--", lw=1.0,
                              label="SecOC cost: off -> on"))
    handles.append(Line2D([], [], color="tab:red", marker="o", mfc="none", label="Pareto front"))
    if target_error:
        handles.append(Line2D([], [], color="grey", ls=":", label=f"target {target_error:g} m"))
    # beside the plots, where it hides no point
    axes[1].legend(handles=handles, fontsize=8, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                   borderaxespad=0.0)
    bits_label = "state codeword bits" + (
        " (+et: event-triggered)" if any(r.get("event_triggered") for r in rows) else "") + (
        " (+sec: SecOC)" if secoc_mixed else "")
    what = ", ".join([bits_label] + [_VARIED_LABELS[k] for k in varied])
    cost_name = "Bus time" if x == "bus-load" else "Bandwidth"
    fig.suptitle(f"{cost_name} vs consensus accuracy (labels: {what})")
    return save_figure(fig, path)
