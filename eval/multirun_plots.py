"""Box plots across runs and variants (matplotlib Agg canvas, no pyplot state), one PNG per metric.

Each figure groups the boxes by sequence; within a group one box per variant
(over its successful runs' values), each run drawn as a dot on its box. A
variant keeps its colour in every figure (``tab10`` in plan order, ``tab20``
beyond ten variants).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Patch

from vio.eval.multirun import MetricInfo, RunOutcome, sequences_of, variants_of
from vio.eval.plots import DPI, to_png


def variant_colors(variants: Sequence[str]) -> dict[str, tuple[float, float, float, float]]:
    """A fixed colour per variant, by its position in ``variants``."""
    from matplotlib import colormaps

    cmap = colormaps["tab10" if len(variants) <= 10 else "tab20"]
    return {v: cmap(k % cmap.N) for k, v in enumerate(variants)}


def fig_box(outcomes: Sequence[RunOutcome], metric: MetricInfo, variants: Sequence[str] | None = None) -> Figure | None:
    """Box plot of ``metric`` per sequence x variant; None when no run has a value."""
    ok = [o for o in outcomes if o.ok and o.value(metric.key) is not None]
    if not ok:
        return None
    variants = list(variants) if variants is not None else variants_of(outcomes)
    seqs = sequences_of(outcomes)
    colors = variant_colors(variants)
    nv = len(variants)
    width = 0.8 / nv
    fig = Figure(figsize=(max(6.0, 1.2 + 0.45 * nv * len(seqs)), 4.5), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    for i, seq in enumerate(seqs):
        for k, var in enumerate(variants):
            vals = np.array([o.value(metric.key) for o in ok if o.sequence == seq and o.variant == var], dtype=float)
            if vals.size == 0:
                continue
            x = i - 0.4 + width * (k + 0.5)
            bp = ax.boxplot([vals], positions=[x], widths=width * 0.8, patch_artist=True, showfliers=False,
                            medianprops={"color": "black"})
            for box in bp["boxes"]:
                box.set_facecolor(colors[var])
                box.set_alpha(0.6)
            # runs as dots, spread deterministically across the box width
            offs = np.linspace(-0.25, 0.25, vals.size) * width if vals.size > 1 else np.zeros(1)
            ax.scatter(x + offs, vals, s=12, color=colors[var], edgecolors="black", linewidths=0.4, zorder=3)
    ax.set_xticks(range(len(seqs)), seqs, rotation=20 if len(seqs) > 3 else 0, ha="right" if len(seqs) > 3 else "center")
    ax.set_xlim(-0.6, len(seqs) - 0.4)
    ax.set_ylabel(f"{metric.label} [{metric.unit}]")
    better = "lower" if metric.lower_is_better else "higher"
    ax.set_title(f"{metric.label} over runs ({better} is better)")
    ax.grid(True, axis="y", alpha=0.3)
    ax.legend(handles=[Patch(facecolor=colors[v], alpha=0.6, label=v) for v in variants], loc="best", fontsize=8)
    return fig


def render_boxes(outcomes: Sequence[RunOutcome], metrics: Sequence[MetricInfo],
                 variants: Sequence[str] | None = None) -> dict[str, bytes]:
    """PNG bytes per metric key (metrics without any value are left out)."""
    out = {}
    for m in metrics:
        fig = fig_box(outcomes, m, variants)
        if fig is not None:
            out[m.key] = to_png(fig)
    return out
