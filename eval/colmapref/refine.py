"""Pose-prior bundle adjustment: how far the images move a trajectory given to them as position priors."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import EvalError, VioError
from vio.eval.colmapref.access import load_model, require_pycolmap, rigid3d_matrix
from vio.eval.colmapref.config import REF_SENSOR
from vio.eval.metrics import stats as error_stats
from vio.types import Trajectory


@dataclass(frozen=True)
class RefinementResult:
    """How far pose-prior bundle adjustment moved each prior pose.

    Attributes:
        t_ns: (N,) int64 timestamps of the refined cam0 images [ns].
        shift_m: (N,) distance between the prior and the refined cam0 centre [m].
        rotation_deg: (N,) angle between the prior and the refined cam0 orientation [deg].
        camera_trajectory: refined cam0 poses ``T_W_C0`` in the prior's world frame.
        summary: JSON-serialisable statistics (rmse/mean/median/std/min/max of both, counts, settings).
    """

    t_ns: np.ndarray
    shift_m: np.ndarray
    rotation_deg: np.ndarray
    camera_trajectory: Trajectory
    summary: dict[str, Any]


def refine_with_pose_priors(
    model_dir: str | Path,
    name_to_t_ns: Mapping[str, int],
    prior_body: Trajectory,
    T_B_C0: np.ndarray,
    prior_sigma_m: float = 0.05,
    max_diff_ns: int = 1_000_000,
    out_model_dir: str | Path | None = None,
    num_threads: int = -1,
) -> RefinementResult:
    """Bundle-adjust a reconstruction with our trajectory as position priors.

    pycolmap 4 pose priors constrain positions only (``PosePrior.position`` and its
    covariance; no orientation). The pose-prior bundle adjuster first Sim(3)-aligns the
    model to the prior positions, then minimises reprojection error plus the prior terms
    (intrinsics fixed). How far each image then sits from its prior (metres, and degrees
    for the unconstrained orientation) scores our estimate's consistency with the images.

    Args:
        model_dir: COLMAP binary model (from :func:`build_reference`).
        name_to_t_ns: exact image name -> timestamp [ns].
        prior_body: our body trajectory ``T_W_B`` (frame B, metric).
        T_B_C0: (4, 4) cam0 -> body extrinsic [m].
        prior_sigma_m: standard deviation of each position prior [m].
        max_diff_ns: a cam0 image gets a prior from the nearest pose within this time.
        out_model_dir: where to write the refined binary model (optional).
        num_threads: Ceres threads (-1: all).
    """
    pycolmap = require_pycolmap()
    needed = ("PosePrior", "PosePriorBundleAdjustmentOptions", "create_pose_prior_bundle_adjuster")
    if not all(hasattr(pycolmap, n) for n in needed):
        raise VioError(f"colmap: pycolmap {pycolmap.__version__} has no pose-prior bundle adjustment")
    rec = load_model(model_dir)
    prior_cam = prior_body.with_frame(np.asarray(T_B_C0, dtype=np.float64), "C0")
    t_prior = prior_cam.t_ns
    priors, image_ids, stamps, prior_idx = [], [], [], []
    cov = np.eye(3) * prior_sigma_m**2
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        if not image.name.startswith(REF_SENSOR + "/") or image.name not in name_to_t_ns:
            continue
        t = int(name_to_t_ns[image.name])
        j = int(np.argmin(np.abs(t_prior - t))) if len(t_prior) else -1
        if j < 0 or abs(int(t_prior[j]) - t) > max_diff_ns:
            continue
        priors.append(pycolmap.PosePrior(
            position=prior_cam.p_W_X[j].copy(), position_covariance=cov,
            coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN, corr_data_id=image.data_id,
        ))
        image_ids.append(image_id)
        stamps.append(t)
        prior_idx.append(j)
    if len(priors) < 3:
        raise EvalError(f"colmap: only {len(priors)} registered cam0 images have a prior pose within "
                        f"{max_diff_ns * 1e-6:.1f} ms; need at least 3 for pose-prior bundle adjustment")
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_extra_params = False
    ba.refine_principal_point = False
    ba.refine_sensor_from_rig = False
    ba.print_summary = False
    ba.ceres.solver_options.num_threads = num_threads
    prior_opts = pycolmap.PosePriorBundleAdjustmentOptions()
    prior_opts.alignment_ransac.max_error = 3.0 * prior_sigma_m
    prior_opts.alignment_ransac.random_seed = 0
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(ba, prior_opts, config, priors, rec)
    summary = adjuster.solve()
    if summary is not None and not summary.is_solution_usable():
        raise EvalError(f"colmap: pose-prior bundle adjustment failed ({summary.termination_type.name})")
    if out_model_dir is not None:
        Path(out_model_dir).mkdir(parents=True, exist_ok=True)
        rec.write_binary(str(out_model_dir))

    order = np.argsort(stamps, kind="stable")
    t_ns = np.asarray(stamps, dtype=np.int64)[order]
    T_W_C = np.stack([np.linalg.inv(rigid3d_matrix(rec.image(image_ids[k]).cam_from_world())) for k in order])
    jj = np.asarray(prior_idx)[order]
    shift = np.linalg.norm(T_W_C[:, :3, 3] - prior_cam.p_W_X[jj], axis=1)
    R_rel = np.einsum("nji,njk->nik", prior_cam.R_W_X[jj], T_W_C[:, :3, :3])
    rot = np.degrees(Rotation.from_matrix(R_rel).magnitude())
    refined = Trajectory.from_matrices(t_ns, T_W_C, frame="C0")
    report = {
        "method": "pycolmap pose-prior bundle adjustment (position priors; intrinsics fixed)",
        "prior_sigma_m": prior_sigma_m,
        "poses": int(len(t_ns)),
        "termination": summary.termination_type.name if summary is not None else "n/a",
        "shift_m": error_stats(shift),
        "rotation_deg": error_stats(rot),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
    }
    return RefinementResult(t_ns, shift, rot, refined, report)
