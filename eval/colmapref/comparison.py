"""A trajectory against a COLMAP reference: ATE through :func:`vio.eval.evaluate` on cam0 poses.

Both sides are compared as cam0 poses (frame ``C0``): a monocular model's lever arm to the
body is not metric, so body poses would carry a scale error of their own. Monocular models
are aligned with Sim(3), metric stereo-rig models with SE(3).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from vio.errors import EvalError, VioError
from vio.eval.config import Alignment, EvalConfig
from vio.eval.evaluate import associate_trajectories, evaluate
from vio.trajectory import associate
from vio.types import Trajectory


@dataclass(frozen=True)
class ReferenceComparison:
    """ATE of one trajectory against a reference, on cam0 poses at common timestamps.

    Attributes:
        label: row name, e.g. ``"COLMAP vs GT"``.
        alignment: alignment used (``sim3`` for monocular SfM, ``se3`` for a metric model).
        pairs: matched poses.
        scale: Sim(3) scale of the alignment (1 for SE(3)).
        ate_m: translation ATE statistics [m] (rmse, mean, median, std, min, max).
        ate_rot_deg: rotation ATE statistics [deg].
    """

    label: str
    alignment: str
    pairs: int
    scale: float
    ate_m: dict[str, float]
    ate_rot_deg: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return {"label": self.label, "alignment": self.alignment, "pairs": self.pairs, "scale": self.scale,
                "ate_m": self.ate_m, "ate_rot_deg": self.ate_rot_deg}


def motion_span_m(traj: Trajectory) -> float:
    """Largest distance of a position from the mean position [trajectory units]."""
    if len(traj) == 0:
        return 0.0
    return float(np.linalg.norm(traj.p_W_X - traj.p_W_X.mean(axis=0), axis=1).max())


def association_tolerance_ns(traj: Trajectory) -> int:
    """Association tolerance for ``traj`` [ns]: half its median sampling interval, within [1, 10] ms."""
    if len(traj) < 2:
        return 10_000_000
    half = int(np.median(np.diff(traj.t_ns)) // 2)
    return int(min(10_000_000, max(1_000_000, half)))


def compare_to_reference(
    reference: Trajectory,
    estimate: Trajectory,
    label: str,
    with_scale: bool,
    max_diff_ns: int = 1_000_000,
    min_pairs: int = 3,
    min_span_m: float = 0.05,
) -> ReferenceComparison:
    """Align ``estimate`` onto ``reference`` (Sim(3) or SE(3), Umeyama) and compute the ATE.

    Both trajectories must describe the same moving frame (use cam0). The reference should
    be metric, since the ATE is in its units.

    Args:
        reference: (N) poses, the metric reference (GT or VIO), frame C0.
        estimate: (M) poses to check, frame C0.
        label: row name.
        with_scale: Sim(3) if True, else SE(3).
        max_diff_ns: association tolerance [ns].
        min_pairs: fewer matched poses is an error.
        min_span_m: a reference moving less than this [m] over the matched poses is an error
            (a static trajectory has no well-defined alignment).
    """
    if reference.frame != estimate.frame:
        raise VioError(f"colmap: comparing frame {estimate.frame!r} with frame {reference.frame!r}")
    method = Alignment.SIM3 if with_scale else Alignment.SE3
    cfg = EvalConfig(align=method, t_max_diff_s=max_diff_ns * 1e-9, rpe=(), segments_m=(), min_pairs=min_pairs)
    try:
        matched = associate_trajectories(reference, estimate, cfg)
    except EvalError as err:
        raise EvalError(f"colmap: {label}: {err}") from None
    # Checked before aligning: a static reference would otherwise be aligned on its orientations.
    span = motion_span_m(reference.subset(matched.i_gt))
    if span < min_span_m:
        raise EvalError(
            f"colmap: {label}: the reference moves only {span:.4f} m (< {min_span_m} m) over the matched poses: "
            "a static trajectory has no well-defined alignment"
        )
    res = evaluate(reference, estimate, cfg)
    return ReferenceComparison(label, method.value, res.association.pairs, float(res.alignment.scale),
                               res.ate_stats() or {}, res.ate_rot_stats() or {})


def metric_scale(reference: Trajectory, camera_trajectory: Trajectory, max_diff_ns: int = 1_000_000) -> float:
    """Sim(3) scale that brings a monocular model's cam0 trajectory to the reference's metres."""
    return compare_to_reference(reference, camera_trajectory, "scale", with_scale=True, max_diff_ns=max_diff_ns).scale


@dataclass(frozen=True)
class ReferenceChecks:
    """The comparisons of a reconstruction with the trajectories at hand.

    Attributes:
        rows: the comparisons that could be made.
        skipped: one reason per comparison that could not (e.g. a static trajectory).
        gt_motion_span_m: ground-truth cam0 motion span over the registered stamps [m] (None without GT).
    """

    rows: list[ReferenceComparison]
    skipped: list[str]
    gt_motion_span_m: float | None


def check_reference(camera_trajectory: Trajectory, metric: bool, T_B_C0: np.ndarray,
                    gt: Trajectory | None, vio: Trajectory | None) -> ReferenceChecks:
    """COLMAP vs VIO (VIO as reference), COLMAP vs GT and VIO vs GT on the registered stamps.

    Args:
        camera_trajectory: the model's cam0 poses ``T_W_C0`` (frame C0).
        metric: the model is metric (stereo rig): SE(3), plus a Sim(3) row against GT;
            else Sim(3), plus an SE(3) VIO-vs-GT row.
        T_B_C0: (4, 4) cam0 -> body extrinsic [m].
        gt, vio: body trajectories ``T_W_B`` (frame B), each optional.
    """
    cam = camera_trajectory
    rows: list[ReferenceComparison] = []
    skipped: list[str] = []
    with_scale = not metric

    def add(reference: Trajectory, estimate: Trajectory, label: str, scaled: bool, tol: int) -> None:
        try:
            rows.append(compare_to_reference(reference, estimate, label, scaled, tol))
        except VioError as err:  # e.g. a static trajectory: report why, keep the reconstruction
            skipped.append(str(err))

    if vio is not None:
        add(vio.with_frame(T_B_C0, "C0"), cam, "COLMAP vs VIO (VIO = reference)", with_scale,
            association_tolerance_ns(vio))
    span = None
    if gt is not None:
        tol_gt = association_tolerance_ns(gt)
        gt_c0 = gt.with_frame(T_B_C0, "C0")
        add(gt_c0, cam, "COLMAP vs GT", with_scale, tol_gt)
        if metric:
            add(gt_c0, cam, "COLMAP vs GT", True, tol_gt)
        if vio is not None:
            # VIO on the same (registered) timestamps, for a side-by-side comparison.
            _, j = associate(cam, vio, max_diff_ns=association_tolerance_ns(vio))
            vio_c0 = vio.subset(np.unique(j)).with_frame(T_B_C0, "C0")
            add(gt_c0, vio_c0, "VIO vs GT", with_scale, tol_gt)
            if with_scale:
                add(gt_c0, vio_c0, "VIO vs GT", False, tol_gt)
        i_gt, _ = associate(gt, cam, max_diff_ns=tol_gt)
        span = motion_span_m(gt.subset(i_gt).with_frame(T_B_C0, "C0"))
    return ReferenceChecks(rows, skipped, span)


def comparison_markdown(rows: Sequence[ReferenceComparison], title: str = "Reference comparison") -> str:
    """A markdown table of several comparisons side by side (metres and degrees)."""
    lines = [
        f"# {title}",
        "",
        "ATE on cam0 poses at the registered image timestamps; the estimate is aligned onto the reference.",
        "",
        "| comparison | align | pairs | scale | ATE rmse [m] | mean [m] | median [m] | max [m] "
        "| rot rmse [deg] | rot max [deg] |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        a, q = r.ate_m, r.ate_rot_deg
        lines.append(
            f"| {r.label} | {r.alignment} | {r.pairs} | {r.scale:.4f} | {a['rmse']:.4f} | {a['mean']:.4f} | "
            f"{a['median']:.4f} | {a['max']:.4f} | {q['rmse']:.3f} | {q['max']:.3f} |"
        )
    return "\n".join(lines) + "\n"
