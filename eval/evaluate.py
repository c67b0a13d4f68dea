"""The evaluation pipeline: associate, align, ATE, RPE, segments (pure, no I/O).

``evaluate(gt, est, config)`` returns an :class:`EvalResult` holding every
number and array the reports need. Ground truth and estimate are
:class:`vio.types.Trajectory` objects; nothing here reads files or plots.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from vio.errors import EvalError
from vio.eval.align import MIN_POSITION_SPREAD_M, AlignmentResult, align
from vio.eval.config import Alignment, EvalConfig, RpeSpec
from vio.eval.metrics import ate_errors, pose_differences, relative_errors, rpe_pairs, stats
from vio.eval.segments import SegmentErrors, lengths_from_percent, segment_errors
from vio.trajectory import associate
from vio.types import Trajectory
from vio.warnings import warn


@dataclass(frozen=True)
class Association:
    """Which poses were matched.

    Attributes:
        i_gt, j_est: (M,) indices into the full ground truth / estimate.
        max_diff_s: tolerance [s]; offset_s: added to the estimate's stamps [s].
        n_gt, n_est: total poses of each input.
        gt_range_ns, est_range_ns: (first, last) timestamps [ns] of each input (estimate without offset).
    """

    i_gt: np.ndarray
    j_est: np.ndarray
    max_diff_s: float
    offset_s: float
    n_gt: int
    n_est: int
    gt_range_ns: tuple[int, int]
    est_range_ns: tuple[int, int]

    @property
    def pairs(self) -> int:
        return len(self.i_gt)


@dataclass(frozen=True)
class RpeResult:
    """RPE of one spec: pairs (i, j) into the matched trajectories and their errors [m], [deg]."""

    spec: RpeSpec
    i: np.ndarray
    j: np.ndarray
    trans_m: np.ndarray
    rot_deg: np.ndarray


@dataclass(frozen=True)
class EvalResult:
    """Everything one evaluation computed.

    Attributes:
        config: the effective configuration.
        association: the matching.
        alignment: the alignment applied to the estimate.
        gt: matched ground truth (world W_gt).
        est: matched estimate, unaligned (its own world).
        est_aligned: matched estimate in W_gt.
        ate_trans_m: (M,) per-pose translation error [m].
        ate_rot_deg: (M,) per-pose rotation error [deg].
        ate_dp_m: (M, 3) ``p_est - p_gt`` in W_gt [m].
        rpe: one result per RPE spec.
        segments: one result per sub-trajectory length.
        warnings: the warnings raised (also logged).
    """

    config: EvalConfig
    association: Association
    alignment: AlignmentResult
    gt: Trajectory
    est: Trajectory
    est_aligned: Trajectory
    ate_trans_m: np.ndarray
    ate_rot_deg: np.ndarray
    ate_dp_m: np.ndarray
    rpe: list[RpeResult]
    segments: list[SegmentErrors]
    warnings: list[str] = field(default_factory=list)

    def ate_stats(self) -> dict[str, float] | None:
        return stats(self.ate_trans_m)

    def ate_rot_stats(self) -> dict[str, float] | None:
        return stats(self.ate_rot_deg)


def _fmt_range(r: tuple[int, int]) -> str:
    return f"[{r[0] * 1e-9:.3f}, {r[1] * 1e-9:.3f}] s"


def _check_overlap(gt: Trajectory, est: Trajectory, cfg: EvalConfig) -> None:
    if len(gt) == 0 or len(est) == 0:
        which = "ground truth" if len(gt) == 0 else "estimate"
        raise EvalError(f"the {which} has no poses")
    off = int(round(cfg.t_offset_s * 1e9))
    tol = int(round(cfg.t_max_diff_s * 1e9))
    g0, g1 = int(gt.t_ns[0]), int(gt.t_ns[-1])
    e0, e1 = int(est.t_ns[0]) + off, int(est.t_ns[-1]) + off
    if e1 < g0 - tol or e0 > g1 + tol:
        hint = "check the time units of both files (seconds vs nanoseconds) or pass --t-offset"
        small, big = sorted((max(abs(g0), abs(g1)), max(abs(e0), abs(e1))))
        ratio = big / max(small, 1)
        if 1e8 < ratio < 1e10:
            hint = "the magnitudes differ by ~1e9 (a unit mix-up: nanoseconds vs seconds?); " + hint
        elif small < 10**14:  # under ~1 day in ns: relative times vs absolute ones
            hint = ("one trajectory starts near 0 s (relative times, or KITTI without --times) and the other "
                    "uses absolute times; pass --times or --t-offset")
        raise EvalError(
            f"time ranges do not overlap: ground truth {_fmt_range((g0, g1))}, "
            f"estimate {_fmt_range((e0, e1))}"
            + (f" (after --t-offset {cfg.t_offset_s:g} s)" if off else "")
            + f"; {hint}"
        )


def associate_trajectories(gt: Trajectory, est: Trajectory, cfg: EvalConfig) -> Association:
    """Match poses by nearest timestamps (evo ``associate_trajectories``) and check the overlap."""
    _check_overlap(gt, est, cfg)
    i, j = associate(gt, est, max_diff_ns=int(round(cfg.t_max_diff_s * 1e9)), offset_ns=int(round(cfg.t_offset_s * 1e9)))
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    assoc = Association(
        i, j, cfg.t_max_diff_s, cfg.t_offset_s, len(gt), len(est),
        (int(gt.t_ns[0]), int(gt.t_ns[-1])), (int(est.t_ns[0]), int(est.t_ns[-1])),
    )
    if assoc.pairs < cfg.min_pairs:
        raise EvalError(
            f"only {assoc.pairs} poses matched within {cfg.t_max_diff_s:g} s (need {cfg.min_pairs}); "
            f"ground truth {_fmt_range(assoc.gt_range_ns)} ({len(gt)} poses), estimate "
            f"{_fmt_range(assoc.est_range_ns)} ({len(est)} poses); try a larger --t-max-diff or a --t-offset"
        )
    return assoc


def evaluate(gt: Trajectory, est: Trajectory, config: EvalConfig | None = None,
             alignment: AlignmentResult | None = None) -> EvalResult:
    """Associate, align and compute ATE, RPE and segment errors.

    Args:
        gt: ground-truth poses T_Wgt_B (any rate).
        est: estimated poses T_West_B (any rate).
        config: settings (defaults: posyaw, 10 ms, RPE 1 m and 1 s, segments 7..35 m).
        alignment: applied as-is instead of fitting one (nothing is fitted on ``est``): e.g. the
            alignment of a mapping run, for a run localised in its map (:func:`alignment_of`).
    Raises:
        EvalError: no overlap, too few matches, degenerate alignment.
    """
    cfg = config or EvalConfig()
    warnings: list[str] = []

    def _warn(msg: str) -> None:
        warnings.append(msg)
        warn(msg)

    assoc = associate_trajectories(gt, est, cfg)
    ratio = assoc.pairs / min(len(gt), len(est))
    if ratio < cfg.min_match_ratio:
        _warn(
            f"only {assoc.pairs} of {min(len(gt), len(est))} poses ({100 * ratio:.0f} %) matched within "
            f"{cfg.t_max_diff_s:g} s; check --t-max-diff, --t-offset and the rates of both files"
        )
    g = gt.subset(assoc.i_gt)
    e = est.subset(assoc.j_est)

    n_align = None
    if cfg.align_first_s is not None and cfg.align is not Alignment.NONE:
        t_rel = (g.t_ns - g.t_ns[0]).astype(np.float64) * 1e-9
        n_align = int(np.count_nonzero(t_rel <= cfg.align_first_s))
    if alignment is None:
        alignment = align(g, e, cfg.align, n_align)
    if alignment.from_orientations:
        _warn(f"{cfg.align.value} alignment: the ground-truth positions barely move (RMS spread under "
              f"{MIN_POSITION_SPREAD_M * 100:g} cm), so the rotation was aligned on the orientations instead")
    ea = alignment.apply(e)

    diffs = pose_differences(g, ea)
    trans, rot, dp = ate_errors(g, ea, diffs)
    rpes = []
    for spec in cfg.rpe:
        i, j = rpe_pairs(g if cfg.pairs_from_reference else ea, spec, cfg.rel_delta_tol)
        if len(i) == 0:
            _warn(f"RPE: delta {spec.label} gives no pose pair in this trajectory; its RPE is n/a (try a smaller --delta)")
            rt = rr = np.zeros(0)
        else:
            rt, rr = relative_errors(g, ea, i, j, diffs)
        rpes.append(RpeResult(spec, i, j, rt, rr))

    lengths = cfg.segments_m
    if cfg.segments_pct is not None:
        lengths = lengths_from_percent(g.path_length_m(), cfg.segments_pct)
    segs = segment_errors(g, ea, lengths, cfg.segment_tol, diffs)
    empty = [s.length_m for s in segs if len(s.i) == 0]
    if empty:
        _warn(
            f"no sub-trajectory of length {', '.join(f'{x:g}' for x in empty)} m in a "
            f"{g.path_length_m():.1f} m ground-truth path; those segment errors are n/a"
        )

    path = g.path_length_m()
    rot_rmse = float(np.sqrt(np.mean(rot**2)))
    trans_rmse = float(np.sqrt(np.mean(trans**2)))
    if rot_rmse > 90.0 and (path <= 0 or trans_rmse < 0.1 * path):
        _warn(
            f"rotation ATE is {rot_rmse:.1f} deg while translation ATE is only {trans_rmse:.3f} m: likely a "
            "frame or quaternion-order mix-up (body vs camera frame, wxyz vs xyzw)"
        )
    return EvalResult(cfg, assoc, alignment, g, e, ea, trans, rot, dp, rpes, segs, warnings)


def alignment_of(gt: Trajectory, est: Trajectory, config: EvalConfig | None = None) -> AlignmentResult:
    """The alignment :func:`evaluate` fits of ``est`` onto ``gt`` (``config.align``, association, first-s)."""
    return evaluate(gt, est, config).alignment
