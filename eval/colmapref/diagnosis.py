"""Why a reconstruction failed: statistics of the verified matches and the reason they point to.

A camera that does not move (the shared EuRoC head) gives verified pairs whose features
barely move: monocular SfM has no baseline to triangulate from, which is said plainly.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vio.eval.colmapref.config import REF_SENSOR


def feature_motion_px(pycolmap: Any, database_path: Path, sensor: str = REF_SENSOR) -> dict[str, Any]:
    """Statistics of the verified matches, for diagnosing a failed reconstruction.

    Returns the number of verified pairs and the median over pairs of the median
    pixel displacement of inlier matches between two images of ``sensor``.
    """
    db = pycolmap.Database.open(str(database_path))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        kp_cache: dict[int, np.ndarray] = {}
        motions, inliers = [], []
        for pair_id, geom in zip(pair_ids, geoms):
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            m = np.asarray(geom.inlier_matches)
            if not (names[i1].startswith(sensor + "/") and names[i2].startswith(sensor + "/")):
                continue
            inliers.append(len(m))
            if len(m) == 0:
                continue
            for i in (i1, i2):
                if i not in kp_cache:
                    kp_cache[i] = np.asarray(db.read_keypoints(i))[:, :2]
            d = np.linalg.norm(kp_cache[i1][m[:, 0]] - kp_cache[i2][m[:, 1]], axis=1)
            motions.append(float(np.median(d)))
    finally:
        db.close()
    return {
        "verified_pairs": len(inliers),
        "median_inliers_per_pair": float(np.median(inliers)) if inliers else 0.0,
        "median_feature_motion_px": float(np.median(motions)) if motions else None,
        "max_feature_motion_px": float(np.max(motions)) if motions else None,
    }


STATIC_MAX_MOTION_PX = 2.0


def looks_static(diag: dict[str, Any]) -> bool:
    """Every verified cam0 pair moves its features by less than ``STATIC_MAX_MOTION_PX`` (median)."""
    return diag["max_feature_motion_px"] is not None and diag["max_feature_motion_px"] < STATIC_MAX_MOTION_PX


def failure_reason(diag: dict[str, Any]) -> str:
    """One-line cause of a failed reconstruction, from :func:`feature_motion_px`'s statistics."""
    motion = diag.get("median_feature_motion_px")
    if diag["verified_pairs"] == 0:
        return "no image pair could be matched and verified (too little texture or overlap; try a smaller --every)"
    if looks_static(diag):
        return (f"the camera looks static (median feature motion {motion:.2f} px between matched images, "
                f"max {diag['max_feature_motion_px']:.2f} px): no baseline to triangulate from; "
                "choose a span where the camera moves (--start/--seconds)")
    motion_text = "n/a" if motion is None else f"{motion:.1f} px"
    return (f"{diag['verified_pairs']} verified pairs (median {diag['median_inliers_per_pair']:.0f} inliers, "
            f"median feature motion {motion_text}) were not enough to chain the images")
