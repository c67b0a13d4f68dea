"""Diagnostic plots of one evaluation (matplotlib, Agg canvas, no display, no pyplot state).

Every function takes an :class:`~vio.eval.evaluate.EvalResult` and returns a
``matplotlib.figure.Figure``; :func:`render_all` returns PNG bytes by name.
Colours are fixed: ground truth dark grey, estimate blue, errors ``viridis``.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from scipy.spatial.transform import Rotation

from vio.eval.evaluate import EvalResult
from vio.eval.report import PLOT_TITLES

GT_COLOR = "#404040"
EST_COLOR = "#1f77b4"
LOOP_COLOR = "#d62728"
ERR_CMAP = "viridis"
DPI = 110

__all__ = ["PLOT_TITLES", "render_all", "fig_trajectory", "fig_xyz", "fig_rpy", "fig_ate", "fig_error_map", "fig_segments", "fig_rpe", "to_png"]


def _figure(w: float, h: float) -> Figure:
    fig = Figure(figsize=(w, h), dpi=DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _fixed_figure(w: float, h: float, *, left: float = 0.8, right: float = 0.2, bottom: float = 0.6,
                  top: float = 0.4, wspace: float = 0.0, hspace: float = 0.0) -> Figure:
    """A ``w`` x ``h`` inch figure whose margins and gaps are given in inches.

    Fixed margins instead of a layout engine: constrained layout measures every
    text twice and was half the cost of a report. Titles are placed at ``y=1.0``
    for the same reason (matplotlib then skips its search for overlapping labels).
    """
    fig = Figure(figsize=(w, h), dpi=DPI)
    FigureCanvasAgg(fig)
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=wspace, hspace=hspace)
    return fig


def to_png(fig: Figure) -> bytes:
    """PNG bytes of a figure (fast zlib level: the plots are flat colours and compress well anyway)."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=DPI, pil_kwargs={"compress_level": 1})
    return buf.getvalue()


MAX_LINE_POINTS = 5000
"""Lines are drawn through at most this many evenly strided poses (plots stay fast at 100k poses)."""


def _ix(n: int) -> np.ndarray:
    """Strided indices for plotting, always including the last pose."""
    step = max(1, int(np.ceil(n / MAX_LINE_POINTS)))
    idx = np.arange(0, n, step)
    return idx if idx[-1] == n - 1 else np.append(idx, n - 1)


def _t_s(res: EvalResult) -> np.ndarray:
    return (res.gt.t_ns - res.gt.t_ns[0]).astype(np.float64) * 1e-9


def _loop_pairs(res: EvalResult, loops: Sequence[dict] | None) -> list[tuple[int, int]]:
    """Indices into the matched trajectories of each loop closure (nearest matched stamps)."""
    out = []
    t = res.est.t_ns
    for lp in loops or []:
        try:
            q, m = int(lp["query_t_ns"]), int(lp["match_t_ns"])
        except (KeyError, TypeError, ValueError):
            continue
        iq = int(np.clip(np.searchsorted(t, q), 0, len(t) - 1))
        im = int(np.clip(np.searchsorted(t, m), 0, len(t) - 1))
        out.append((iq, im))
    return out


def fig_trajectory(res: EvalResult, loops: Sequence[dict] | None = None) -> Figure:
    """Top view (x-y) and side view (x-z) of the aligned estimate vs the ground truth."""
    fig = _fixed_figure(11, 5, wspace=0.22)
    axes = fig.subplots(1, 2)
    ix = _ix(len(res.gt))
    pg, pe = res.gt.p_W_X[ix], res.est_aligned.p_W_X[ix]
    lp = _loop_pairs(res, loops)
    pe_full = res.est_aligned.p_W_X
    for ax, (a, b), title in zip(axes, [(0, 1), (0, 2)], ["Top view (x-y)", "Side view (x-z)"]):
        ax.plot(pg[:, a], pg[:, b], color=GT_COLOR, lw=1.4, ls="--", label="ground truth")
        ax.plot(pe[:, a], pe[:, b], color=EST_COLOR, lw=1.4, label=f"estimate ({res.alignment.method.value}-aligned)")
        ax.plot(pg[0, a], pg[0, b], "o", color="#2ca02c", ms=7, label="start")
        ax.plot(pg[-1, a], pg[-1, b], "s", color="#ff7f0e", ms=7, label="end")
        for k, (iq, im) in enumerate(lp):
            ax.plot([pe_full[iq, a], pe_full[im, a]], [pe_full[iq, b], pe_full[im, b]], color=LOOP_COLOR, lw=1.0,
                    marker=".", label="loop closure" if k == 0 else None)
        ax.set_xlabel(f"{'xyz'[a]} [m]")
        ax.set_ylabel(f"{'xyz'[b]} [m]")
        ax.set_title(title, y=1.0)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    return fig


def fig_xyz(res: EvalResult) -> Figure:
    """x, y, z over time, estimate vs ground truth."""
    fig = _fixed_figure(10, 6.5, hspace=0.1)
    axes = fig.subplots(3, 1, sharex=True)
    ix = _ix(len(res.gt))
    t = _t_s(res)[ix]
    for k, ax in enumerate(axes):
        ax.plot(t, res.gt.p_W_X[ix, k], color=GT_COLOR, ls="--", lw=1.2, label="ground truth")
        ax.plot(t, res.est_aligned.p_W_X[ix, k], color=EST_COLOR, lw=1.2, label="estimate")
        ax.set_ylabel(f"{'xyz'[k]} [m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title("Position over time (ground-truth world frame)", y=1.0)
    axes[-1].set_xlabel("time since first matched pose [s]")
    return fig


def _rpy_deg(R: np.ndarray) -> np.ndarray:
    ypr = Rotation.from_matrix(R).as_euler("ZYX")  # intrinsic z-y'-x'': yaw, pitch, roll
    return np.degrees(np.unwrap(ypr[:, ::-1], axis=0))


def fig_rpy(res: EvalResult) -> Figure:
    """Roll, pitch, yaw (z-y'-x'' Euler angles, unwrapped) over time."""
    fig = _fixed_figure(10, 6.5, hspace=0.1)
    axes = fig.subplots(3, 1, sharex=True)
    ix = _ix(len(res.gt))
    t = _t_s(res)[ix]
    g, e = _rpy_deg(res.gt.R_W_X[ix]), _rpy_deg(res.est_aligned.R_W_X[ix])
    # put the estimate on the same 360-degree branch as the ground truth at the start
    e = e - 360.0 * np.round((e[0] - g[0]) / 360.0)
    for k, (ax, name) in enumerate(zip(axes, ["roll", "pitch", "yaw"])):
        ax.plot(t, g[:, k], color=GT_COLOR, ls="--", lw=1.2, label="ground truth")
        ax.plot(t, e[:, k], color=EST_COLOR, lw=1.2, label="estimate")
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[0].set_title("Orientation over time (roll-pitch-yaw, z-y'-x'' convention)", y=1.0)
    axes[-1].set_xlabel("time since first matched pose [s]")
    return fig


EVENT_STYLE = {  # kind -> (colour, label): what the run's health record marks on the time plots
    "imu_gap": ("#ff7f0e", "IMU gap (bridged by vision)"),
    "imu_none": ("#bcbd22", "no IMU"),
    "lost": ("#7f7f7f", "tracking lost"),
    "reset": ("#d62728", "smoother reset"),
    "relocalised": ("#2ca02c", "relocalised"),
}


def _mark_events(axes, res: EvalResult, events: Sequence[dict] | None) -> None:
    """Shade spans and draw instants of the run's events (times of the estimate) on time axes."""
    if not events or not len(res.est):
        return
    t0 = int(res.gt.t_ns[0])
    seen: set[str] = set()
    for ev in events:
        color, label = EVENT_STYLE.get(ev.get("kind"), ("#000000", str(ev.get("kind"))))
        a, b = (int(ev["t0_ns"]) - t0) * 1e-9, (int(ev["t1_ns"]) - t0) * 1e-9
        for k, ax in enumerate(axes):
            lab = label if (k == 0 and label not in seen) else None
            if b > a:
                ax.axvspan(a, b, color=color, alpha=0.18, lw=0, label=lab)
            else:
                ax.axvline(a, color=color, lw=1.0, ls="-.", label=lab)
        seen.add(label)


def fig_ate(res: EvalResult, events: Sequence[dict] | None = None) -> Figure:
    """Absolute translation and rotation error over time, with the run's events (gaps, losses,
    resets, relocalisations) marked when given."""
    fig = _fixed_figure(10, 5.5, hspace=0.1)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    ix = _ix(len(res.gt))
    t = _t_s(res)[ix]
    st, sr = res.ate_stats(), res.ate_rot_stats()
    a1.plot(t, res.ate_trans_m[ix], color=EST_COLOR, lw=1.0, label="translation error")
    a1.axhline(st["rmse"], color="#d62728", ls="--", lw=1.0, label=f"rmse {st['rmse']:.3f} m")
    a1.axhline(st["median"], color="#ff7f0e", ls=":", lw=1.0, label=f"median {st['median']:.3f} m")
    a1.set_ylabel("ATE translation [m]")
    a1.set_title(f"Absolute trajectory error ({res.alignment.method.value} alignment)", y=1.0)
    a2.plot(t, res.ate_rot_deg[ix], color="#9467bd", lw=1.0, label="rotation error")
    a2.axhline(sr["rmse"], color="#d62728", ls="--", lw=1.0, label=f"rmse {sr['rmse']:.2f} deg")
    a2.set_ylabel("ATE rotation [deg]")
    a2.set_xlabel("time since first matched pose [s]")
    _mark_events((a1, a2), res, events)
    a1.legend(loc="best", fontsize=8)
    a2.legend(loc="best", fontsize=8)
    for ax in (a1, a2):
        ax.grid(True, alpha=0.3)
        ax.set_ylim(bottom=0)
    return fig


def fig_error_map(res: EvalResult) -> Figure:
    """Top view of the aligned estimate coloured by its translation error."""
    fig = _fixed_figure(7.5, 6, right=0.35)
    ax = fig.subplots()
    ix = _ix(len(res.gt))
    p = res.est_aligned.p_W_X[ix, :2]
    ax.plot(res.gt.p_W_X[ix, 0], res.gt.p_W_X[ix, 1], color=GT_COLOR, ls="--", lw=0.8, alpha=0.6, label="ground truth")
    seg = np.stack([p[:-1], p[1:]], axis=1)
    e_ix = res.ate_trans_m[ix]
    err = 0.5 * (e_ix[:-1] + e_ix[1:])
    lc = LineCollection(seg, cmap=ERR_CMAP, linewidths=2.5)
    lc.set_array(err)
    ax.add_collection(lc)
    cb = fig.colorbar(lc, ax=ax)
    cb.set_label("ATE translation [m]")
    ax.autoscale_view()
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Estimate coloured by translation error (top view)", y=1.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return fig


def _boxes(ax, data: list[np.ndarray], labels: list[str], color: str) -> None:
    keep = [(d, lab) for d, lab in zip(data, labels)]
    bp = ax.boxplot([d if len(d) else [np.nan] for d, _ in keep], tick_labels=[lab for _, lab in keep],
                    patch_artist=True, showfliers=True, widths=0.55,
                    flierprops={"markersize": 2, "alpha": 0.4})
    for box in bp["boxes"]:
        box.set_facecolor(color)
        box.set_alpha(0.55)
    for med in bp["medians"]:
        med.set_color("black")
    ax.grid(True, axis="y", alpha=0.3)


def _box_pair(labels: list[str], trans: list[np.ndarray], rot: list[np.ndarray], xlabel: str,
              trans_label: str, rot_label: str, trans_title: str, rot_title: str) -> Figure:
    """Two box-plot panels (translation, rotation) over the same labelled groups."""
    fig = _fixed_figure(10, 4.2, bottom=0.85, wspace=0.22)
    for ax, data, color, ylabel, title in zip(fig.subplots(1, 2), (trans, rot), (EST_COLOR, "#9467bd"),
                                              (trans_label, rot_label), (trans_title, rot_title)):
        _boxes(ax, data, labels, color)
        ax.set_ylabel(ylabel)
        ax.set_xlabel(xlabel)
        ax.set_title(title, y=1.0)
    return fig


def fig_segments(res: EvalResult) -> Figure:
    """Box plots of the relative errors per sub-trajectory length."""
    labels = [f"{s.length_m:g}\n(n={len(s.i)})" for s in res.segments]
    return _box_pair(labels, [s.trans_pct for s in res.segments], [s.rot_deg_per_m for s in res.segments],
                     "sub-trajectory length [m]", "translation error [% of length]", "rotation error [deg/m]",
                     "Relative translation error", "Relative rotation error")


def fig_rpe(res: EvalResult) -> Figure:
    """Box plots of the RPE of each delta (translation and rotation)."""
    labels = [f"{r.spec.label}\n(n={len(r.i)})".replace(" (all pairs)", "\nall pairs") for r in res.rpe]
    return _box_pair(labels, [r.trans_m for r in res.rpe], [r.rot_deg for r in res.rpe], "delta",
                     "RPE translation [m]", "RPE rotation [deg]",
                     "Relative pose error, translation", "Relative pose error, rotation")


#: Every plot's figure from (result, loops, events), in report order.
_FIGURES = {
    "trajectory": lambda res, loops, events: fig_trajectory(res, loops),
    "error_map": lambda res, loops, events: fig_error_map(res),
    "ate": lambda res, loops, events: fig_ate(res, events),
    "xyz": lambda res, loops, events: fig_xyz(res),
    "rpy": lambda res, loops, events: fig_rpy(res),
    "segments": lambda res, loops, events: fig_segments(res),
    "rpe": lambda res, loops, events: fig_rpe(res),
}
_FORKED: tuple | None = None  # (res, loops, events) handed to a forked drawing process by memory, not pickling


def _draw(names: Sequence[str], res: EvalResult, loops: Sequence[dict] | None,
          events: Sequence[dict] | None) -> dict[str, bytes]:
    return {name: to_png(_FIGURES[name](res, loops, events)) for name in names}


def _draw_forked(names: Sequence[str]) -> dict[str, bytes]:
    assert _FORKED is not None
    return _draw(names, *_FORKED)


def _second_core() -> bool:
    """A forked drawing process is safe and useful: Linux (macOS system libraries are not fork-safe once
    loaded), two CPUs for us, no other threads (a fork copies held locks of other threads and could
    deadlock the child), and not a daemonic pool worker (those may not have children)."""
    import multiprocessing
    import os
    import sys
    import threading

    if not sys.platform.startswith("linux") or not hasattr(os, "sched_getaffinity"):
        return False
    return (len(os.sched_getaffinity(0)) >= 2 and threading.active_count() == 1
            and not multiprocessing.current_process().daemon)


def render_all(res: EvalResult, loops: Sequence[dict] | None = None,
               events: Sequence[dict] | None = None) -> dict[str, bytes]:
    """All plots as PNG bytes, keyed by name (see ``PLOT_TITLES``); ``events`` from the run's
    health record (``vio.health.read_events``) are marked on the error-over-time plot.

    Drawing (Agg text and tick layout) is most of a report's time, so with a second CPU half of the
    figures are drawn in a forked process; the PNG bytes are the same either way."""
    global _FORKED
    names = [n for n in _FIGURES if n != "segments" or res.segments]
    if not _second_core():
        return _draw(names, res, loops, events)
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    mine, theirs = names[0::2], names[1::2]
    _FORKED = (res, loops, events)
    try:
        with ProcessPoolExecutor(1, mp_context=get_context("fork")) as pool:
            job = pool.submit(_draw_forked, theirs)
            out = _draw(mine, res, loops, events)
            out |= job.result()
    finally:
        _FORKED = None
    return {n: out[n] for n in names}
