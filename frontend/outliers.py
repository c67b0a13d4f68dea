"""Geometric outlier rejection of temporal tracks (previous -> current rectified left image).

All functions work on *rectified* (undistorted pinhole) pixels with intrinsics ``K``
and return an (N,) bool inlier mask. ``R_cur_prev`` maps previous-camera
coordinates into the current camera (rectified left frames). Each is
deterministic (fixed RNG seed per call).
"""

from __future__ import annotations

import cv2
import numpy as np


def rotation_homography(K: np.ndarray, R_cur_prev: np.ndarray) -> np.ndarray:
    """(3, 3) infinite homography ``K R K^-1`` mapping previous pixels to current ones under pure rotation."""
    K = np.asarray(K, dtype=np.float64)
    return K @ np.asarray(R_cur_prev, dtype=np.float64) @ np.linalg.inv(K)


def apply_homography(H: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Map (N, 2) pixels [px] with a (3, 3) homography -> (N, 2) pixels."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    p = uv @ H[:, :2].T + H[:, 2]
    return p[:, :2] / p[:, 2:3]


def _normalized(K: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(N, 2) pixels -> (N, 3) homogeneous normalised coordinates (z = 1)."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    x = (uv[:, 0] - K[0, 2]) / K[0, 0]
    y = (uv[:, 1] - K[1, 2]) / K[1, 1]
    return np.stack([x, y, np.ones_like(x)], axis=1)


def reject_fundamental(uv_prev: np.ndarray, uv_cur: np.ndarray, threshold_px: float,
                       confidence: float = 0.999, max_iterations: int = 200) -> np.ndarray:
    """8-point fundamental-matrix RANSAC (``cv2.findFundamentalMat``) on (N, 2) rectified pixels.

    Fewer than 8 points: everything is kept. Degenerate under (near-)zero translation,
    where the epipolar geometry is undefined; measure before relying on it.
    """
    n = len(uv_prev)
    if n < 8:
        return np.ones(n, bool)
    _, mask = cv2.findFundamentalMat(np.asarray(uv_prev, np.float64), np.asarray(uv_cur, np.float64),
                                     cv2.FM_RANSAC, threshold_px, confidence, max_iterations)
    if mask is None:
        return np.ones(n, bool)
    return mask.reshape(-1).astype(bool)


# The zero-translation model wins when it explains this share of the best 2-point model's inliers: an epipolar
# model with a free epipole also "explains" a few random outliers, so a tie must go to the simpler model.
ROTATION_MODEL_PREFERENCE = 0.8


def reject_rotation_2pt(uv_prev: np.ndarray, uv_cur: np.ndarray, K: np.ndarray, R_cur_prev: np.ndarray,
                        threshold_px: float, hypotheses: int = 64, seed: int = 0) -> np.ndarray:
    """2-point RANSAC on the translation direction with the rotation known (e.g. from the gyro).

    With ``a = R_cur_prev x_prev`` and ``b = x_cur`` (normalised), the epipolar constraint is
    ``t . (a x b) = 0``; two points give ``t = n_i x n_j`` (both signs tried; an inlier must move
    away from the epipole, i.e. lie in front of the cameras). The zero-translation model
    (``b ~ a``, pure rotation) competes too and wins when it explains at least
    ``ROTATION_MODEL_PREFERENCE`` as many points, which keeps the check meaningful for a static
    or purely rotating camera.

    Args:
        uv_prev, uv_cur: (N, 2) rectified pixels in the previous / current image [px].
        K: (3, 3) rectified intrinsics [px].
        R_cur_prev: (3, 3) rotation previous camera -> current camera.
        threshold_px: inlier distance (epipolar line or rotation-prediction residual) [px].
        hypotheses: number of 2-point samples.
        seed: RNG seed (deterministic).
    Returns:
        (N,) bool inlier mask.
    """
    n = len(uv_prev)
    if n < 3:
        return np.ones(n, bool)
    f = 0.5 * (K[0, 0] + K[1, 1])
    a = _normalized(K, uv_prev) @ np.asarray(R_cur_prev, np.float64).T
    a = a / a[:, 2:3]
    b = _normalized(K, uv_cur)
    rot_res = np.linalg.norm(a[:, :2] - b[:, :2], axis=1) * f
    rot_in = rot_res < threshold_px

    nvec = np.cross(a, b)
    rng = np.random.default_rng(seed)
    i = rng.integers(0, n, hypotheses)
    j = (i + rng.integers(1, n, hypotheses)) % n
    t = np.cross(nvec[i], nvec[j])  # (H, 3), sign arbitrary
    norm = np.linalg.norm(t, axis=1)
    t = t[norm > 1e-12] / norm[norm > 1e-12, None]
    if len(t) == 0:
        return rot_in
    t = np.concatenate([t, -t])  # both signs: cheirality decides
    # distance of b to the epipolar line l = t x a (a_z = 1), as (H, N) products instead of (H, N, 3) crosses:
    # b . (t x a) = t . (a x b),  l_x = t_y - t_z a_y,  l_y = t_z a_x - t_x
    num = np.abs(t @ nvec.T)
    lx = t[:, 1:2] - t[:, 2:3] * a[None, :, 1]
    ly = t[:, 2:3] * a[None, :, 0] - t[:, 0:1]
    close = num / (np.sqrt(lx * lx + ly * ly) + 1e-15) * f < threshold_px
    # a point in front of both cameras moves away from the epipole: (t_xy - t_z a_xy) . flow > 0
    flow = (b - a)[:, :2]
    along = np.stack([flow[:, 0], flow[:, 1], -np.sum(a[:, :2] * flow, axis=1)], axis=1)
    forward = t @ along.T > 0
    epi_in = close & (forward | rot_in[None, :])
    best = int(np.argmax(epi_in.sum(axis=1)))
    if rot_in.sum() >= ROTATION_MODEL_PREFERENCE * epi_in[best].sum():
        return rot_in
    return epi_in[best]


def reject_pnp(p_prev: np.ndarray, uv_cur: np.ndarray, K: np.ndarray, threshold_px: float,
               confidence: float = 0.999, max_iterations: int = 200
               ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PnP RANSAC (``cv2.solvePnPRansac``, P3P hypotheses) of reference-frame 3-D points against current pixels.

    The tracker passes the stereo points of its last stereo frame (the previous frame by
    default), so ``p_prev``/``R``/``t`` below are relative to that reference frame.

    Args:
        p_prev: (N, 3) points in the previous rectified left camera frame [m] (stereo-triangulated).
        uv_cur: (N, 2) their current rectified pixels [px].
        K: (3, 3) rectified intrinsics [px].
        threshold_px: reprojection inlier threshold [px].
        confidence, max_iterations: RANSAC parameters.
    Returns:
        ((N,) bool inliers, (3, 3) R_cur_prev or None, (3,) t_cur_prev [m] or None); all
        points are kept (and no pose returned) when fewer than 6 are given or PnP fails.
    """
    n = len(p_prev)
    if n < 6:
        return np.ones(n, bool), None, None
    obj = np.ascontiguousarray(p_prev, np.float64).reshape(-1, 1, 3)
    img = np.ascontiguousarray(uv_cur, np.float64).reshape(-1, 1, 2)
    ok, rvec, tvec, inl = cv2.solvePnPRansac(
        obj, img, np.asarray(K, np.float64), None, iterationsCount=max_iterations,
        reprojectionError=threshold_px, confidence=confidence, flags=cv2.SOLVEPNP_P3P,
    )
    if not ok or inl is None or len(inl) < 6:
        return np.ones(n, bool), None, None
    mask = np.zeros(n, bool)
    mask[inl.reshape(-1)] = True
    R, _ = cv2.Rodrigues(rvec)
    return mask, R, tvec.reshape(3)


def check_with_pose(uv_prev: np.ndarray, uv_cur: np.ndarray, K: np.ndarray, R_cur_prev: np.ndarray,
                    t_cur_prev: np.ndarray, threshold_px: float, min_depth_m: float) -> np.ndarray:
    """Check tracks without depth against a known relative pose.

    A point at depth >= ``min_depth_m`` can move at most ``f |t| / min_depth_m`` px away from
    its pure-rotation prediction; when ``|t|`` is large enough for a stable epipole (> 2 cm)
    its epipolar distance must also be below ``threshold_px``.

    Args:
        uv_prev, uv_cur: (N, 2) rectified pixels [px].
        K: (3, 3) rectified intrinsics [px].
        R_cur_prev, t_cur_prev: (3, 3), (3,) pose previous -> current camera [m].
        threshold_px: tolerance [px].
        min_depth_m: nearest plausible depth [m].
    Returns:
        (N,) bool inlier mask.
    """
    n = len(uv_prev)
    if n == 0:
        return np.ones(0, bool)
    f = 0.5 * (K[0, 0] + K[1, 1])
    a = _normalized(K, uv_prev) @ R_cur_prev.T
    a = a / a[:, 2:3]
    b = _normalized(K, uv_cur)
    t = np.asarray(t_cur_prev, np.float64)
    tn = float(np.linalg.norm(t))
    ok = row_norm(a[:, :2] - b[:, :2]) * f < threshold_px + f * tn / min_depth_m
    if tn > 0.02:
        e = t / tn
        # np.cross(e, a), spelled out (the same products and differences, a fraction of the call's cost)
        lines = np.stack([e[1] * a[:, 2] - e[2] * a[:, 1], e[2] * a[:, 0] - e[0] * a[:, 2],
                          e[0] * a[:, 1] - e[1] * a[:, 0]], axis=1)
        dist = np.abs(np.sum(lines * b, axis=1)) / (row_norm(lines[:, :2]) + 1e-15) * f
        ok &= dist < threshold_px
    return ok


def row_norm(v: np.ndarray) -> np.ndarray:
    """(N,) Euclidean lengths of the rows of an (N, 2) array: ``np.linalg.norm(v, axis=1)`` bit for bit,
    without that call's overhead (it runs a few times per frame)."""
    return np.sqrt(v[:, 0] * v[:, 0] + v[:, 1] * v[:, 1])
