"""pycolmap reference reconstructions: an independent, bundle-adjusted check of a trajectory.

* :mod:`.config`: settings (:class:`ColmapConfig`) and inputs (:class:`RefImage`);
* :mod:`.selection`: which frames to reconstruct;
* :mod:`.access`: pycolmap version check, camera models, poses read from a model;
* :mod:`.stages` and :mod:`.reconstruct`: features, matching, mapping -> :class:`ColmapReference`;
* :mod:`.diagnosis`: why a reconstruction failed (a static camera, no verified pairs);
* :mod:`.refine`: pose-prior bundle adjustment from our trajectory;
* :mod:`.comparison`: ATE against the reference through :func:`vio.eval.evaluate`.

Conventions: ``Image.cam_from_world()`` is ``T_C_W``; ``T_W_C0 = inv(T_C0_W)`` and
``T_W_B = T_W_C0 @ inv(T_B_C0)``. Image names are exact and carry the timestamp
(``cam0/<t_ns>.png``). The known calibration is COLMAP's ``OPENCV`` / ``OPENCV_FISHEYE`` /
``PINHOLE`` model with the principal point moved by +0.5 px (COLMAP's pixel-centre
convention), one camera per folder, intrinsics fixed by default. Monocular SfM has no scale
(compare with Sim(3)); with ``cam1`` as a rig of known ``cam1_from_cam0`` the model is metric.

Imports only numpy, scipy, pycolmap, the vio kernel and :mod:`vio.eval`; reading datasets
and writing TUM files is the caller's job (:mod:`vio.colmap_reference`).
"""

from vio.eval.colmapref.access import camera_poses, colmap_camera, load_model, require_pycolmap
from vio.eval.colmapref.comparison import (
    ReferenceChecks,
    ReferenceComparison,
    association_tolerance_ns,
    check_reference,
    compare_to_reference,
    comparison_markdown,
    metric_scale,
    motion_span_m,
)
from vio.eval.colmapref.config import REF_SENSOR, ColmapConfig, Mapper, Matcher, RefImage
from vio.eval.colmapref.diagnosis import failure_reason
from vio.eval.colmapref.reconstruct import ColmapReference, build_reference
from vio.eval.colmapref.refine import RefinementResult, refine_with_pose_priors
from vio.eval.colmapref.selection import select_every, select_timestamps

__all__ = [
    "REF_SENSOR", "ColmapConfig", "ColmapReference", "Mapper", "Matcher", "RefImage", "ReferenceChecks",
    "ReferenceComparison", "RefinementResult", "association_tolerance_ns", "build_reference", "camera_poses",
    "check_reference", "colmap_camera", "compare_to_reference", "comparison_markdown", "failure_reason",
    "load_model", "metric_scale", "motion_span_m", "refine_with_pose_priors", "require_pycolmap",
    "select_every", "select_timestamps",
]
