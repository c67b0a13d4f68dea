"""A pycolmap reference reconstruction of selected frames, and its summary report.

Structure-from-motion (SIFT features, sequential or exhaustive matching, incremental or
global mapping with full bundle adjustment) builds a model whose camera poses, converted
to the body frame (``T_W_B = T_W_C0 @ inv(T_B_C0)``), are a reference for a VIO estimate
where no motion capture exists. Monocular SfM has no scale (compare with Sim(3)); with
``cam1`` added as a rig with the known ``cam1_from_cam0`` the model is metric (SE(3)).
"""

from __future__ import annotations

import math
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import EvalError, VioError
from vio.eval.colmapref.access import ColmapLogLevel, camera_poses, colmap_camera, registered_count, require_pycolmap
from vio.eval.colmapref.comparison import motion_span_m
from vio.eval.colmapref.config import REF_SENSOR, ColmapConfig, RefImage
from vio.eval.colmapref.diagnosis import failure_reason, feature_motion_px, looks_static
from vio.eval.colmapref.stages import (
    drop_disconnected_frames,
    extract_features,
    largest_model,
    link_images,
    map_images,
    match_images,
)
from vio.types import CameraModel, Trajectory


@dataclass(frozen=True)
class ColmapReference:
    """A reference reconstruction.

    Attributes:
        camera_trajectory: cam0 poses ``T_W_C0`` of the registered cam0 images in
            COLMAP's world frame (frame ``"C0"``), sorted by time; metric iff ``metric``.
        T_B_C0: (4, 4) cam0 -> body extrinsic [m].
        metric: True when the scale is metric (stereo rig with the known baseline).
        model_dir: folder holding the COLMAP binary model (cameras/images/points3D.bin ...).
        report: JSON-serialisable summary (see :func:`build_reference`).
    """

    camera_trajectory: Trajectory
    T_B_C0: np.ndarray
    metric: bool
    model_dir: Path
    report: dict[str, Any] = field(default_factory=dict)

    def body_trajectory(self, scale: float = 1.0) -> Trajectory:
        """Body poses ``T_W_B = T_W_C0 @ inv(T_B_C0)`` after scaling COLMAP's world by ``scale``.

        For a monocular (non-metric) model the lever arm ``T_B_C0`` is metric while the
        reconstruction is not: pass the metric scale (e.g. from :func:`vio.eval.colmapref.metric_scale`)
        or accept a lever-arm error of ``|t_B_C0| * |1 - 1/s|``.
        """
        cam = self.camera_trajectory
        if scale != 1.0:
            cam = cam.transformed(np.eye(4), scale=scale)
        return cam.with_frame(np.linalg.inv(self.T_B_C0), "B")


def build_reference(
    images: Sequence[RefImage],
    cameras: Mapping[str, CameraModel],
    work_dir: str | Path,
    config: ColmapConfig = ColmapConfig(),
    progress: Callable[[str], None] | None = None,
) -> ColmapReference:
    """Run SfM on the given images with the known calibration.

    Args:
        images: cam0 images (and, for a stereo rig, cam1 images with the same stamps).
        cameras: sensor name -> calibration (``CameraModel.T_B_C`` used for the rig and
            the body conversion); must hold ``"cam0"`` and every sensor in ``images``.
        work_dir: empty or new folder; receives ``images/`` (links), ``database.db``,
            ``model/`` (COLMAP binary model of the largest reconstruction).
        config: settings.
        progress: called with a short stage description.
    Returns:
        The reference; ``report`` holds ``images``, ``registered``, ``points``,
        ``mean_reprojection_error_px``, ``mean_track_length``, ``seconds`` and more.
    Raises:
        DatasetError: an image file is missing.
        EvalError: too few images registered (the message says how many and why).
        VioError: bad arguments or an unusable pycolmap.
    """
    pycolmap = require_pycolmap()
    say = progress or (lambda _msg: None)
    work = Path(work_dir)
    t_start = time.perf_counter()
    sensors = sorted({img.sensor for img in images})
    if REF_SENSOR not in sensors:
        raise VioError("colmap: no cam0 images selected")
    for s in sensors:
        if s not in cameras:
            raise VioError(f"colmap: no calibration for sensor {s!r}")
    names = [img.name for img in images]
    if len(set(names)) != len(names):
        raise VioError("colmap: duplicate image (same sensor and timestamp) in the selection")
    n_ref = sum(img.sensor == REF_SENSOR for img in images)
    if n_ref < max(2, config.min_registered):
        raise EvalError(f"colmap: {n_ref} cam0 images selected; need at least {max(2, config.min_registered)}")
    stereo = len(sensors) > 1
    name_to_t_ns = {img.name: int(img.t_ns) for img in images}

    work.mkdir(parents=True, exist_ok=True)
    image_dir = work / "images"
    link_images(images, image_dir)
    database = work / "database.db"
    if database.exists():
        database.unlink()
    seconds: dict[str, float] = {}

    with ColmapLogLevel(pycolmap, config.colmap_log_level):
        pycolmap.set_random_seed(config.seed)
        say(f"extracting features from {len(images)} images")
        t0 = time.perf_counter()
        extract_features(pycolmap, database, image_dir, names, cameras, sensors, config)
        seconds["extract"] = time.perf_counter() - t0

        t0 = time.perf_counter()
        loop_used = match_images(pycolmap, database, work, n_ref, config, say)
        seconds["match"] = time.perf_counter() - t0

        say(f"{config.mapper.value} mapping")
        t0 = time.perf_counter()
        needed = max(config.min_registered, math.ceil(config.min_registered_fraction * n_ref))
        relaxed = stereo and looks_static(feature_motion_px(pycolmap, database))
        if relaxed:
            say("the camera looks static: initialising from the stereo baseline")
        models = map_images(pycolmap, database, image_dir, work / "sparse", config, relaxed=relaxed)
        best, registered_ref = largest_model(models)
        if registered_ref < needed and stereo and not relaxed:
            # A static rig still has the stereo baseline: retry with a small initial triangulation angle.
            say(f"only {registered_ref} cam0 images registered; retrying with the stereo-baseline initialisation")
            models = map_images(pycolmap, database, image_dir, work / "sparse_relaxed", config, relaxed=True)
            best, registered_ref = largest_model(models)
            relaxed = True
        seconds["map"] = time.perf_counter() - t0

    if best is None or registered_ref < needed:
        diag = feature_motion_px(pycolmap, database)
        reason = failure_reason(diag)
        if stereo and relaxed:
            reason += " (also with the stereo-baseline initialisation)"
        raise EvalError(f"colmap: only {registered_ref} of {n_ref} cam0 images registered (need {needed}): {reason}")

    dropped = drop_disconnected_frames(best)
    registered_ref = registered_count(best)
    if dropped:
        say(f"dropped {len(dropped)} images of frames disconnected from the rest")
    if registered_ref < needed:
        raise EvalError(f"colmap: only {registered_ref} of {n_ref} cam0 images registered (need {needed}) after "
                        f"dropping {len(dropped)} images of disconnected frames")
    model_dir = work / "model"
    model_dir.mkdir(exist_ok=True)
    best.write_binary(str(model_dir))
    cam_traj = camera_poses(best, name_to_t_ns, REF_SENSOR)
    for d in (work / "sparse", work / "sparse_relaxed"):
        shutil.rmtree(d, ignore_errors=True)
    seconds["total"] = time.perf_counter() - t_start
    report: dict[str, Any] = {
        "images": len(images),
        "registered": int(best.num_reg_images()),
        "images_cam0": n_ref,
        "registered_cam0": registered_ref,
        "registered_fraction": registered_ref / n_ref,
        "points": int(best.num_points3D()),
        "motion_span": motion_span_m(cam_traj),
        "path_length": cam_traj.path_length_m(),
        "mean_reprojection_error_px": float(best.compute_mean_reprojection_error()),
        "mean_track_length": float(best.compute_mean_track_length()),
        "mean_observations_per_image": float(best.compute_mean_observations_per_reg_image()),
        "seconds": seconds["total"],
        "seconds_by_stage": seconds,
        "models": len(models),
        "matcher": config.matcher.value,
        "mapper": config.mapper.value,
        "loop_detection": loop_used,
        "stereo_rig": stereo,
        "relaxed_initialisation": relaxed,
        "dropped_disconnected": dropped,
        "metric_scale": stereo,
        "intrinsics": "refined" if config.refine_intrinsics else "fixed",
        "camera_models": {s: colmap_camera(cameras[s])[0] for s in sensors},
        "seed": config.seed,
        "max_num_features": config.max_num_features,
        "sift_first_octave": config.sift_first_octave,
        "pycolmap_version": pycolmap.__version__,
        "colmap_version": str(getattr(pycolmap, "COLMAP_version", "?")),
        "unregistered_cam0": sorted(set(n for n in names if n.startswith(REF_SENSOR + "/"))
                                    - {best.image(i).name for i in best.reg_image_ids()}),
    }
    return ColmapReference(cam_traj, cameras[REF_SENSOR].T_B_C, stereo, model_dir, report)
