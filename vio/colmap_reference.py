"""A pycolmap reference of a EuRoC sequence written to an output folder (the library side of ``vio colmap-ref``).

Selects frames (every N-th cam0 frame, or a run's keyframes; optionally cam1 as a rig),
runs :func:`vio.eval.colmapref.build_reference` with the known calibration, and writes:

* ``model/``: the COLMAP binary model (cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin);
* ``colmap_trajectory.txt``: TUM, body (IMU) frame; ``colmap_trajectory_cam0.txt``: TUM, cam0 frame;
* ``colmap_report.json``: counts, errors, timings, settings (and comparisons);
* with a run / ground truth: ``comparison.md`` (VIO vs COLMAP, COLMAP vs GT, VIO vs GT);
* with a prior run: ``refined_model/``, ``refinement.csv`` (per-pose BA shift).
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import DatasetError, VioError
from vio.types import Trajectory

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ReferenceRequest:
    """What to reconstruct and what to compare it with.

    Attributes:
        dataset: EuRoC folder (ROOT or ROOT/mav0); out: output folder (replaced atomically).
        every: use every N-th cam0 frame (None: 5, unless ``keyframes_run``).
        keyframes_run: use the keyframe stamps of this run folder's ``keyframes.txt``.
        start_s, seconds: span [s] from the first frame (seconds None: to the end).
        stereo: add cam1 as a rig with the known extrinsics (metric scale).
        gt_tum: ground truth TUM file (body frame) overriding the dataset's.
        run: compare this run folder's ``trajectory.txt`` with the model (and GT).
        refine_from: pose-prior BA with this run folder's ``trajectory.txt`` as position priors.
        prior_sigma_m: position prior std for ``refine_from`` [m].
        keep_work: keep ``images/`` links and ``database.db`` in ``out``.
    """

    dataset: Path
    out: Path
    every: int | None = None
    keyframes_run: Path | None = None
    start_s: float = 0.0
    seconds: float | None = None
    stereo: bool = False
    gt_tum: Path | None = None
    run: Path | None = None
    refine_from: Path | None = None
    prior_sigma_m: float = 0.05
    keep_work: bool = False


def run_trajectory(run_dir: Path, name: str) -> Trajectory:
    """``run_dir/name`` (a TUM file of ``vio run``), with an error naming it when missing."""
    from vio.datasets.trajectory_io import read_tum

    path = run_dir / name
    if not path.is_file():
        raise DatasetError(path, f"not found (is {run_dir} a run directory of `vio run`?)")
    return read_tum(path)


def write_colmap_reference(req: ReferenceRequest, config: Any) -> dict[str, Any]:
    """Reconstruct, convert, compare and write ``req.out``; returns the report (``colmap_report.json``).

    ``config`` is a :class:`vio.eval.colmapref.ColmapConfig`.
    """
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import write_tum
    from vio.eval import colmapref as cr
    from vio.fsutil import atomic_output_dir
    from vio.stats import jsonable

    seq = open_euroc(req.dataset, gt_tum=req.gt_tum)
    idx_span = np.asarray(seq.index_range(req.start_s, req.seconds), dtype=np.int64)
    if len(idx_span) == 0:
        raise VioError(f"colmap-ref: no frames in [{req.start_s}, {req.start_s} + {req.seconds}] s of {req.dataset}")
    t_span = seq.frame_t_ns[idx_span]
    if req.keyframes_run is not None:
        kf = run_trajectory(req.keyframes_run, "keyframes.txt")
        local, missing = cr.select_timestamps(t_span, kf.t_ns)
        if missing:
            log.warning("colmap-ref: %d keyframe stamps have no frame within 1 ms in the span; skipped", missing)
        selection = "keyframes of " + str(req.keyframes_run)
    else:
        every = 5 if req.every is None else req.every
        local = cr.select_every(t_span, every)
        selection = f"every {every}th cam0 frame"
    indices = idx_span[local]
    images = [cr.RefImage(int(seq.frame_t_ns[i]), seq.image_path(0, int(i)), "cam0") for i in indices]
    cameras = {"cam0": seq.rig.left}
    if req.stereo:
        images += [cr.RefImage(int(seq.frame_t_ns[i]), seq.image_path(1, int(i)), "cam1") for i in indices]
        cameras["cam1"] = seq.rig.right
    vio_traj = run_trajectory(req.run, "trajectory.txt") if req.run is not None else None
    prior_traj = run_trajectory(req.refine_from, "trajectory.txt") if req.refine_from is not None else None
    gt = seq.ground_truth
    T_B_C0 = seq.rig.left.T_B_C

    with atomic_output_dir(req.out) as tmp:
        ref = cr.build_reference(images, cameras, tmp, config, progress=lambda m: log.info("colmap-ref: %s", m))
        report: dict[str, Any] = dict(ref.report)
        report.update({"dataset": str(req.dataset), "selection": selection, "start_s": req.start_s,
                       "span_s": req.seconds, "t_first_ns": int(images[0].t_ns), "t_last_ns": int(images[-1].t_ns)})
        cam = ref.camera_trajectory
        # Scale for the body conversion: metric rig -> 1; monocular -> Sim(3) scale to GT, else to the run.
        scale, scale_source = 1.0, "metric (stereo rig)" if ref.metric else "none (arbitrary monocular scale)"
        metric_ref = gt if gt is not None else vio_traj
        if not ref.metric and metric_ref is not None:
            try:
                scale = cr.metric_scale(metric_ref.with_frame(T_B_C0, "C0"), cam,
                                        max_diff_ns=cr.association_tolerance_ns(metric_ref))
                scale_source = "Sim(3) scale to " + ("ground truth" if gt is not None else "the VIO run")
            except VioError as err:
                log.warning("colmap-ref: no metric scale: %s", err)
        report["body_scale"] = scale
        report["body_scale_source"] = scale_source
        world = "COLMAP world" + ("" if scale == 1.0 else f" scaled by {scale:.6g} to metres")
        write_tum(tmp / "colmap_trajectory.txt", ref.body_trajectory(scale),
                  header=f"pycolmap reference: body (IMU) frame B in the {world}; {scale_source}")
        write_tum(tmp / "colmap_trajectory_cam0.txt", cam,
                  header="pycolmap reference: cam0 frame C0 in the COLMAP world (T_W_C0 = inv(cam_from_world))")

        checks = cr.check_reference(cam, ref.metric, T_B_C0, gt, vio_traj)
        for reason in checks.skipped:
            log.warning("colmap-ref: %s", reason)
        if checks.skipped:
            report["comparisons_skipped"] = checks.skipped
        if checks.gt_motion_span_m is not None:
            report["gt_motion_span_m"] = checks.gt_motion_span_m
        if checks.rows:
            report["comparisons"] = [r.as_dict() for r in checks.rows]
            (tmp / "comparison.md").write_text(cr.comparison_markdown(checks.rows), encoding="utf-8")

        if prior_traj is not None:
            _refine(report, tmp, ref.model_dir, images, prior_traj, T_B_C0, req.prior_sigma_m, config.num_threads)

        if not req.keep_work:
            shutil.rmtree(tmp / "images", ignore_errors=True)
            (tmp / "database.db").unlink(missing_ok=True)
            (tmp / "vocab_tree.bin").unlink(missing_ok=True)
        (tmp / "colmap_report.json").write_text(json.dumps(jsonable(report), indent=2) + "\n", encoding="utf-8")
    return report


def _refine(report: dict[str, Any], out: Path, model_dir: Path, images: list, prior: Trajectory,
            T_B_C0: np.ndarray, sigma_m: float, num_threads: int) -> None:
    """Pose-prior BA into ``out/refined_model`` and ``out/refinement.csv``; a failure is reported, not raised."""
    from vio.eval import colmapref as cr

    try:
        refined = cr.refine_with_pose_priors(
            model_dir, {im.name: im.t_ns for im in images}, prior, T_B_C0,
            prior_sigma_m=sigma_m, max_diff_ns=cr.association_tolerance_ns(prior),
            out_model_dir=out / "refined_model", num_threads=num_threads,
        )
    except VioError as err:
        log.warning("colmap-ref: pose-prior refinement skipped: %s", err)
        report["refinement_skipped"] = str(err)
        return
    report["refinement"] = refined.summary
    lines = ["# t_ns,shift_m,rotation_deg (pose-prior BA: refined cam0 pose vs the run's)"]
    lines += [f"{t},{s:.6f},{r:.6f}" for t, s, r in zip(refined.t_ns, refined.shift_m, refined.rotation_deg)]
    (out / "refinement.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")


def summary_lines(out: Path, report: dict[str, Any]) -> list[str]:
    """The lines ``vio colmap-ref`` prints about a finished reference."""
    lines = [
        f"colmap-ref: {report['registered_cam0']}/{report['images_cam0']} cam0 images registered "
        f"({100 * report['registered_fraction']:.1f} %), {report['points']} points, "
        f"reprojection {report['mean_reprojection_error_px']:.3f} px, track length {report['mean_track_length']:.2f}, "
        f"{report['seconds']:.1f} s"
    ]
    unit = "m" if report["metric_scale"] else "model units"
    lines.append(f"  cam0 moves {report['motion_span']:.4f} {unit} from its mean position"
                 + (f" (ground truth: {report['gt_motion_span_m']:.4f} m)" if "gt_motion_span_m" in report else ""))
    for row in report.get("comparisons", []):
        lines.append(f"  {row['label']:<34} {row['alignment']:>4}  pairs {row['pairs']:4d}  "
                     f"ATE rmse {row['ate_m']['rmse']:.4f} m  rot {row['ate_rot_deg']['rmse']:.3f} deg  "
                     f"scale {row['scale']:.4f}")
    if "refinement" in report:
        r = report["refinement"]
        lines.append(f"  pose-prior BA moved {r['poses']} poses: shift rmse {r['shift_m']['rmse']:.4f} m "
                     f"(max {r['shift_m']['max']:.4f}), rotation rmse {r['rotation_deg']['rmse']:.3f} deg")
    lines.append(f"colmap-ref: wrote {out}")
    return lines
