"""Checked PnP for place recognition and map reuse: OpenCV's USAC RANSAC, LM refinement, and the
inlier, reprojection and image-spread checks that a pose from matched points must pass.

Points ``obj`` are (K, 3) in some camera frame ``Ro`` [m], pixels ``img`` (K, 2) in the rectified left
image of the query camera ``Rq`` [px]; the pose found is ``T_Rq_Ro`` (4, 4).
"""

from __future__ import annotations

import cv2
import numpy as np

from vio.types import RectifiedStereoCamera


def intrinsics(camera: RectifiedStereoCamera) -> np.ndarray:
    """(3, 3) intrinsic matrix of the rectified images [px]."""
    return np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], np.float64)


def usac_pnp(obj: np.ndarray, img: np.ndarray, K: np.ndarray, threshold_px: float, max_iterations: int,
             confidence: float, seed: int) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray | None]:
    """OpenCV's USAC PnP (P3P samples, MSAC score, seeded): (ok, rvec, tvec, (K, 1) inlier indices or None)."""
    p = cv2.UsacParams()
    p.maxIterations = max_iterations
    p.threshold = threshold_px
    p.confidence = confidence
    p.sampler = cv2.SAMPLING_UNIFORM
    p.score = cv2.SCORE_METHOD_MSAC
    p.loMethod = cv2.LOCAL_OPTIM_NULL
    p.randomGeneratorState = seed
    try:
        ok, _, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, K, None, params=p)
    except cv2.error:
        return False, np.zeros(3), np.zeros(3), None
    return bool(ok), rvec, tvec, inl


def refine_checked(obj: np.ndarray, img: np.ndarray, K: np.ndarray, rvec: np.ndarray, tvec: np.ndarray,
                   inl: np.ndarray, size: tuple[int, int], threshold_px: float, min_inliers: int,
                   max_mean_px: float, min_cells: int) -> tuple[np.ndarray | None, np.ndarray, str]:
    """LM refinement from (rvec, tvec) on the ``inl`` indices, then the checks.

    Inliers are re-selected by ``threshold_px`` under the refined pose; at least ``min_inliers`` of
    them, with a mean reprojection error of at most ``max_mean_px``, covering at least ``min_cells``
    cells of a 4 x 4 grid over the image of ``size`` (width, height) [px].
    Returns (``T_Rq_Ro`` (4, 4) or None, the final inlier indices, the reason: "verified" or why not).
    """
    rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], K, None, rvec, tvec)
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, None)
    err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
    inl = np.flatnonzero(err < threshold_px)
    if len(inl) < min_inliers:
        return None, inl, "too few PnP inliers"
    if float(err[inl].mean()) > max_mean_px:
        return None, inl, "reprojection error too large"
    width, height = size
    cells = np.unique(np.clip(img[inl, 0] / width * 4, 0, 3).astype(int) * 4
                      + np.clip(img[inl, 1] / height * 4, 0, 3).astype(int))
    if len(cells) < min_cells:
        return None, inl, "inliers cover too little of the image"
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(rvec)[0]
    T[:3, 3] = tvec.reshape(3)
    return T, inl, "verified"
