"""``vio colmap-ref``: a pycolmap reference reconstruction of a EuRoC sequence.

Selects frames (every N-th cam0 frame, or a run's keyframes; optionally cam1 as a rig),
runs pycolmap SfM with the known calibration, and writes into ``--out``:

* ``model/``: the COLMAP binary model (cameras.bin, images.bin, points3D.bin, rigs.bin, frames.bin);
* ``colmap_trajectory.txt``: TUM, body (IMU) frame; ``colmap_trajectory_cam0.txt``: TUM, cam0 frame;
* ``colmap_report.json``: counts, errors, timings, settings (and comparisons);
* with ``--run`` / ground truth: ``comparison.md`` (VIO vs COLMAP, COLMAP vs GT, VIO vs GT);
* with ``--refine-from``: ``refined_model/``, ``refinement.csv`` (per-pose BA shift).
"""

from __future__ import annotations

import argparse
import json
import logging
import shutil
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "colmap-ref",
        help="pycolmap SfM reference trajectory of a EuRoC sequence",
        description="Build a bundle-adjusted pycolmap reconstruction of selected frames and write it as a "
        "reference trajectory (TUM, body frame) with a report; optionally compare with a VIO run.",
    )
    p.add_argument("dataset", type=Path, help="EuRoC folder (ROOT or ROOT/mav0)")
    p.add_argument("--out", type=Path, required=True, help="output folder (replaced atomically)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--every", type=int, default=None, help="use every N-th cam0 frame (default 5)")
    sel.add_argument("--keyframes", type=Path, metavar="RUN_DIR",
                     help="use the keyframe stamps of RUN_DIR/keyframes.txt")
    p.add_argument("--start", type=float, default=0.0, help="start offset from the first frame [s]")
    p.add_argument("--seconds", type=float, default=None, help="span length [s] (default: to the end)")
    p.add_argument("--matcher", choices=["sequential", "exhaustive"], default="sequential")
    p.add_argument("--mapper", choices=["incremental", "global"], default="incremental",
                   help="incremental SfM (default) or global SfM (GLOMAP)")
    p.add_argument("--overlap", type=int, default=10, help="sequential matching: neighbours per image")
    p.add_argument("--no-loop-detection", action="store_true", help="sequential matching without loop detection")
    p.add_argument("--stereo", action="store_true", help="add cam1 as a rig with the known extrinsics (metric scale)")
    p.add_argument("--refine-intrinsics", action="store_true", help="let BA refine focal length and distortion")
    p.add_argument("--max-features", type=int, default=4096, help="SIFT features per image")
    p.add_argument("--sift-upsample", action="store_true",
                   help="SIFT from an upsampled image (first octave -1: more features, ~5x slower extraction)")
    p.add_argument("--threads", type=int, default=-1, help="pycolmap threads (-1: all cores)")
    p.add_argument("--seed", type=int, default=0, help="pycolmap random seed")
    p.add_argument("--gt", type=Path, default=None, help="ground truth TUM file (body frame) overriding the dataset's")
    p.add_argument("--run", type=Path, metavar="RUN_DIR", help="compare RUN_DIR/trajectory.txt with COLMAP (and GT)")
    p.add_argument("--refine-from", type=Path, metavar="RUN_DIR",
                   help="pose-prior BA with RUN_DIR/trajectory.txt as position priors; report per-pose shifts")
    p.add_argument("--prior-sigma", type=float, default=0.05, help="position prior std for --refine-from [m]")
    p.add_argument("--keep-work", action="store_true", help="keep images/ links and database.db in --out")
    p.set_defaults(func=run)


def _run_trajectory(run_dir: Path, name: str) -> Any:
    from vio.datasets.trajectory_io import read_tum
    from vio.errors import DatasetError

    path = run_dir / name
    if not path.is_file():
        raise DatasetError(path, f"not found (is {run_dir} a run directory of `vio run`?)")
    return read_tum(path)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import write_tum
    from vio.errors import VioError
    from vio.eval import colmap_ref as cr
    from vio.fsutil import atomic_output_dir
    from vio.stats import jsonable

    seq = open_euroc(args.dataset, gt_tum=args.gt)
    idx_span = np.asarray(seq.index_range(args.start, args.seconds), dtype=np.int64)
    if len(idx_span) == 0:
        raise VioError(f"colmap-ref: no frames in [{args.start}, {args.start} + {args.seconds}] s of {args.dataset}")
    t_span = seq.frame_t_ns[idx_span]
    if args.keyframes is not None:
        kf = _run_trajectory(args.keyframes, "keyframes.txt")
        local, missing = cr.select_timestamps(t_span, kf.t_ns)
        if missing:
            log.warning("colmap-ref: %d keyframe stamps have no frame within 1 ms in the span; skipped", missing)
        selection = "keyframes of " + str(args.keyframes)
    else:
        every = 5 if args.every is None else args.every
        local = cr.select_every(t_span, every)
        selection = f"every {every}th cam0 frame"
    indices = idx_span[local]
    images = [cr.RefImage(int(seq.frame_t_ns[i]), seq.image_path(0, int(i)), "cam0") for i in indices]
    cameras = {"cam0": seq.rig.left}
    if args.stereo:
        images += [cr.RefImage(int(seq.frame_t_ns[i]), seq.image_path(1, int(i)), "cam1") for i in indices]
        cameras["cam1"] = seq.rig.right
    config = cr.ColmapConfig(
        matcher=cr.Matcher(args.matcher), mapper=cr.Mapper(args.mapper), overlap=args.overlap,
        loop_detection=not args.no_loop_detection,
        refine_intrinsics=args.refine_intrinsics, max_num_features=args.max_features,
        sift_first_octave=-1 if args.sift_upsample else 0,
        num_threads=args.threads, seed=args.seed,
    )
    vio_traj = _run_trajectory(args.run, "trajectory.txt") if args.run is not None else None
    prior_traj = _run_trajectory(args.refine_from, "trajectory.txt") if args.refine_from is not None else None
    gt = seq.ground_truth
    T_B_C0 = seq.rig.left.T_B_C

    with atomic_output_dir(args.out) as tmp:
        ref = cr.build_reference(images, cameras, tmp, config, progress=lambda m: log.info("colmap-ref: %s", m))
        report: dict[str, Any] = dict(ref.report)
        report.update({"dataset": str(args.dataset), "selection": selection, "start_s": args.start,
                       "span_s": args.seconds, "t_first_ns": int(images[0].t_ns), "t_last_ns": int(images[-1].t_ns)})
        cam = ref.camera_trajectory
        # Scale for the body conversion: metric rig -> 1; monocular -> Sim(3) scale to GT, else to the run.
        scale, scale_source = 1.0, "metric (stereo rig)" if ref.metric else "none (arbitrary monocular scale)"
        metric_ref = gt if gt is not None else vio_traj
        if not ref.metric and metric_ref is not None:
            try:
                scale = cr.metric_scale(metric_ref.with_frame(T_B_C0, "C0"), cam, max_diff_ns=_tol_ns(metric_ref))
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

        rows: list[cr.Comparison] = []
        skipped: list[str] = []
        with_scale = not ref.metric

        def add(reference: Any, estimate: Any, label: str, scaled: bool, tol: int) -> None:
            try:
                rows.append(cr.compare(reference, estimate, label, scaled, tol))
            except VioError as err:  # e.g. a static trajectory: report why, keep the reconstruction
                log.warning("colmap-ref: %s", err)
                skipped.append(str(err))

        if vio_traj is not None:
            add(vio_traj.with_frame(T_B_C0, "C0"), cam, "COLMAP vs VIO (VIO = reference)", with_scale,
                _tol_ns(vio_traj))
        if gt is not None:
            gt_c0 = gt.with_frame(T_B_C0, "C0")
            add(gt_c0, cam, "COLMAP vs GT", with_scale, _tol_ns(gt))
            if ref.metric:
                add(gt_c0, cam, "COLMAP vs GT", True, _tol_ns(gt))
            if vio_traj is not None:
                # VIO on the same (registered) timestamps, for a side-by-side comparison.
                from vio.trajectory import associate

                _, j = associate(cam, vio_traj, max_diff_ns=_tol_ns(vio_traj))
                vio_c0 = vio_traj.subset(np.unique(j)).with_frame(T_B_C0, "C0")
                add(gt_c0, vio_c0, "VIO vs GT", with_scale, _tol_ns(gt))
                if with_scale:
                    add(gt_c0, vio_c0, "VIO vs GT", False, _tol_ns(gt))
        if skipped:
            report["comparisons_skipped"] = skipped
        if gt is not None:
            from vio.trajectory import associate

            i_gt, _ = associate(gt, cam, max_diff_ns=_tol_ns(gt))
            report["gt_motion_span_m"] = cr.motion_span_m(gt.subset(i_gt).with_frame(T_B_C0, "C0"))
        if rows:
            report["comparisons"] = [r.as_dict() for r in rows]
            (tmp / "comparison.md").write_text(cr.comparison_markdown(rows), encoding="utf-8")

        refined = None
        if prior_traj is not None:
            try:
                refined = cr.refine_with_pose_priors(
                    ref.model_dir, {im.name: im.t_ns for im in images}, prior_traj, T_B_C0,
                    prior_sigma_m=args.prior_sigma, max_diff_ns=_tol_ns(prior_traj),
                    out_model_dir=tmp / "refined_model", num_threads=args.threads,
                )
            except VioError as err:
                log.warning("colmap-ref: pose-prior refinement skipped: %s", err)
                report["refinement_skipped"] = str(err)
        if refined is not None:
            report["refinement"] = refined.summary
            lines = ["# t_ns,shift_m,rotation_deg (pose-prior BA: refined cam0 pose vs the run's)"]
            lines += [f"{t},{s:.6f},{r:.6f}" for t, s, r in zip(refined.t_ns, refined.shift_m, refined.rotation_deg)]
            (tmp / "refinement.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")

        if not args.keep_work:
            shutil.rmtree(tmp / "images", ignore_errors=True)
            (tmp / "database.db").unlink(missing_ok=True)
            (tmp / "vocab_tree.bin").unlink(missing_ok=True)
        (tmp / "colmap_report.json").write_text(json.dumps(jsonable(report), indent=2) + "\n", encoding="utf-8")

    _print_summary(args.out, report)
    return 0


def _tol_ns(traj: Any) -> int:
    """Association tolerance: half the median sampling interval, at most 10 ms, at least 1 ms."""
    import numpy as np

    if len(traj) < 2:
        return 10_000_000
    half = int(np.median(np.diff(traj.t_ns)) // 2)
    return int(min(10_000_000, max(1_000_000, half)))


def _print_summary(out: Path, report: dict[str, Any]) -> None:
    print(
        f"colmap-ref: {report['registered_cam0']}/{report['images_cam0']} cam0 images registered "
        f"({100 * report['registered_fraction']:.1f} %), {report['points']} points, "
        f"reprojection {report['mean_reprojection_error_px']:.3f} px, track length {report['mean_track_length']:.2f}, "
        f"{report['seconds']:.1f} s"
    )
    unit = "m" if report["metric_scale"] else "model units"
    print(f"  cam0 moves {report['motion_span']:.4f} {unit} from its mean position"
          + (f" (ground truth: {report['gt_motion_span_m']:.4f} m)" if "gt_motion_span_m" in report else ""))
    for row in report.get("comparisons", []):
        print(f"  {row['label']:<34} {row['alignment']:>4}  pairs {row['pairs']:4d}  "
              f"ATE rmse {row['ate_m']['rmse']:.4f} m  rot {row['ate_rot_deg']['rmse']:.3f} deg  "
              f"scale {row['scale']:.4f}")
    if "refinement" in report:
        r = report["refinement"]
        print(f"  pose-prior BA moved {r['poses']} poses: shift rmse {r['shift_m']['rmse']:.4f} m "
              f"(max {r['shift_m']['max']:.4f}), rotation rmse {r['rotation_deg']['rmse']:.3f} deg")
    print(f"colmap-ref: wrote {out}")
