"""PNG figures of the paper's experiments with matplotlib (an optional extra: ``pip install
'separ-jax[plot]'``).

matplotlib is imported inside the drawing functions only, and through its object API (a
``Figure`` on an Agg canvas: no pyplot, no global backend switch), so the package and every
experiment work without it: :func:`missing` then says why no PNG was written. Our series are
solid lines with dots; published baselines (``../shared/anchors``) dashed, each labelled with
its source.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Optional, Sequence

INSTALL_HINT = "pip install 'separ-jax[plot]'"
PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]
ANCHOR_PALETTE = ["#555555", "#8c8c8c", "#b07aa1", "#9c755f", "#76b7b2", "#edc948", "#59a14f", "#4e79a7"]


@dataclasses.dataclass
class Series:
    """One line: ``x`` and ``y`` (same length; ``None`` in ``y`` leaves a gap), its legend
    ``label``, and whether it is ours (solid) or a published ``anchor`` (dashed)."""

    label: str
    x: Sequence[float]
    y: Sequence[Optional[float]]
    anchor: bool = False


@dataclasses.dataclass
class Panel:
    """One axes: title, axis labels, its series, log scales, the x ticks to show (or None),
    a horizontal reference line ``hline`` (e.g. 1.0 on a ratio plot) and fixed y limits ``ylim``
    (``(low, high)``, either may be None)."""

    title: str
    xlabel: str
    ylabel: str
    series: list[Series]
    logx: bool = False
    logy: bool = False
    xticks: Optional[Sequence[float]] = None
    hline: Optional[float] = None
    ylim: Optional[tuple] = None


def missing() -> Optional[str]:
    """``None`` when matplotlib imports, else the one-line reason a PNG cannot be drawn."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return f"matplotlib is not installed: the PNG needs {INSTALL_HINT}"
    return None


def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: str) -> None:
    directory = os.path.dirname(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    tmp = os.path.join(directory, f".tmp-{os.getpid()}-{os.path.basename(path)}")
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _draw_panel(ax, panel: Panel) -> None:
    ours = anchors = 0
    for s in panel.series:
        pts = [(x, y) for x, y in zip(s.x, s.y) if y is not None]
        if not pts:
            continue
        xs, ys = zip(*pts)
        if s.anchor:
            ax.plot(xs, ys, linestyle="--", marker="x", markersize=4, linewidth=1.2,
                    color=ANCHOR_PALETTE[anchors % len(ANCHOR_PALETTE)], label=s.label)
            anchors += 1
        else:
            ax.plot(xs, ys, linestyle="-", marker="o", markersize=4, linewidth=1.8,
                    color=PALETTE[ours % len(PALETTE)], label=s.label)
            ours += 1
    if panel.hline is not None:
        ax.axhline(panel.hline, color="#999999", linewidth=0.8, linestyle=":")
    if panel.logx:
        ax.set_xscale("log", base=2)
    if panel.logy:
        ax.set_yscale("log")
    if panel.ylim is not None:
        ax.set_ylim(*panel.ylim)
    if panel.xticks:
        ax.set_xticks(list(panel.xticks))
        ax.set_xticklabels([f"{t:g}" for t in panel.xticks])
        if panel.logx:
            ax.minorticks_off()
    ax.set_title(panel.title, fontsize=9)
    ax.set_xlabel(panel.xlabel, fontsize=8)
    ax.set_ylabel(panel.ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, linewidth=0.3, alpha=0.5)
    if ours or anchors:
        ax.legend(fontsize=5.5, loc="upper center", bbox_to_anchor=(0.5, -0.2), ncol=1, frameon=False)


def line_plot(path: str, panels: list[Panel], title: str, ncols: int = 2) -> Optional[str]:
    """Draws ``panels`` (row-major, ``ncols`` per row) to the PNG ``path`` (written atomically).

    Returns ``None`` when written, else the reason (matplotlib missing, nothing to draw).
    """
    reason = missing()
    if reason:
        return reason
    if not panels:
        return "nothing to plot"
    ncols = max(1, min(ncols, len(panels)))
    nrows = (len(panels) + ncols - 1) // ncols
    legend_rows = max(len(p.series) for p in panels)
    fig = _figure(4.2 * ncols, (3.0 + 0.11 * legend_rows) * nrows + 0.4)
    for i, panel in enumerate(panels):
        _draw_panel(fig.add_subplot(nrows, ncols, i + 1), panel)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    _save(fig, path)
    return None


def bar_plot(path: str, groups: Sequence[str], bars: dict[str, Sequence[Optional[float]]], title: str,
             ylabel: str, hline: Optional[float] = None) -> Optional[str]:
    """Grouped bars: one group per entry of ``groups`` (x), one bar per key of ``bars`` whose
    values follow ``groups`` (``None`` = no bar). Returns ``None`` when written, else the reason."""
    reason = missing()
    if reason:
        return reason
    if not groups or not bars:
        return "nothing to plot"
    outside = len(bars) > 6  # many series: the legend beside the axes, not over the bars
    fig = _figure(max(4.5, 1.6 * len(groups) + 2) + (3.2 if outside else 0), 3.6)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / len(bars)
    for k, (label, values) in enumerate(bars.items()):
        xs = [i - 0.4 + width * (k + 0.5) for i in range(len(groups))]
        pts = [(x, v) for x, v in zip(xs, values) if v is not None]
        if pts:
            ax.bar([p[0] for p in pts], [p[1] for p in pts], width=width * 0.95, label=label,
                   color=PALETTE[k % len(PALETTE)])
    if hline is not None:
        ax.axhline(hline, color="#777777", linewidth=0.8, linestyle="--")
    ax.set_xticks(list(range(len(groups))))
    ax.set_xticklabels(list(groups), fontsize=8)
    ax.set_ylabel(ylabel, fontsize=8)
    ax.tick_params(labelsize=7)
    ax.grid(True, axis="y", linewidth=0.3, alpha=0.5)
    if outside:
        ax.legend(fontsize=7, frameon=False, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    else:
        ax.legend(fontsize=7, frameon=False)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    _save(fig, path)
    return None
