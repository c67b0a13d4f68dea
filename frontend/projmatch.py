"""Map reuse by projection: stored stereo points of nearby keyframes matched into a keyframe (OpenCV + numpy).

ORB-SLAM's local-map tracking in spirit, at keyframe level: the stereo points (with ORB
descriptors) of earlier keyframes near the predicted pose are projected into the query
keyframe with that pose, each is matched to the query's ORB features within
``search_radius_px`` of its projection (Hamming distance, ratio test among the features in the
window, one point per feature), and the pose is verified by PnP as a loop is: RANSAC (OpenCV's
USAC, seeded), LM refinement, an inlier minimum, their spread over the image, the mean
reprojection error, and agreement with the prediction (``max_correction_m`` / ``_deg``): a
correction larger than that is not a small step of a pose that was nearly right, and is left
to place recognition.

Frames: ``W`` is the frame of the predicted pose and of the points (the loop-corrected map
frame), ``B`` the body (IMU), ``Rl`` the rectified left camera (``T_B_Rl`` of the
:class:`~vio.types.RectifiedStereoCamera`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from vio.configtools import require
from vio.frontend.pnp import intrinsics, refine_checked, usac_pnp
from vio.geometry import rotation_angle_rad
from vio.types import RectifiedStereoCamera

_POPCOUNT = np.array([bin(i).count("1") for i in range(256)], np.int32)


@dataclass(frozen=True)
class MapReuseConfig:
    """Map reuse by projection matching at every keyframe (``loop.reuse``; EuRoC defaults).

    Attributes:
        enabled: match earlier keyframes' stereo points by projection at every keyframe.
        min_age_s: keyframes younger than this [s] are not reused (the odometry window holds them).
        radius_m: earlier keyframes within this distance [m] of the predicted pose are reused.
        max_view_angle_deg: ... and whose optical axis is within this angle [deg] of the query's.
        max_keyframes: the nearest this many of them give their points.
        search_radius_px: a point is matched among the query features within this radius [px]
            of its projection.
        max_hamming: maximum Hamming distance of a match [bits].
        ratio_test: best / second-best distance in the search window must be below this.
        min_inliers, min_inlier_cells, ransac_reprojection_px, max_mean_reprojection_px: PnP checks, as
            the loop closer's (inliers, occupied cells of a 4 x 4 grid, inlier threshold and mean [px]).
        ransac_max_iterations, ransac_confidence: the PnP RANSAC's (OpenCV USAC) iteration cap and success
            probability.
        max_correction_m, max_correction_deg: largest accepted difference between the verified and
            the predicted pose [m], [deg].
        sigma_rot_rad, sigma_trans_m: constraint standard deviation at ``min_inliers`` inliers,
            scaled by ``sqrt(min_inliers / inliers)``.
        optimize_every_keyframes: the pose graph is re-optimised at most this often when only
            map-reuse constraints are new (loops keep ``posegraph.online_min_keyframes``).
    """

    enabled: bool = True
    min_age_s: float = 10.0
    radius_m: float = 1.5
    max_view_angle_deg: float = 40.0
    max_keyframes: int = 3
    search_radius_px: float = 10.0
    max_hamming: int = 50
    ratio_test: float = 0.9
    min_inliers: int = 30
    min_inlier_cells: int = 5
    ransac_reprojection_px: float = 2.0
    max_mean_reprojection_px: float = 1.2
    ransac_max_iterations: int = 200
    ransac_confidence: float = 0.999
    max_correction_m: float = 0.10
    max_correction_deg: float = 2.0
    sigma_rot_rad: float = 0.01
    sigma_trans_m: float = 0.03
    optimize_every_keyframes: int = 4

    def __post_init__(self) -> None:
        s = "loop.reuse"
        require(s, self, ("min_age_s",), lambda v: v >= 0, ">= 0")
        require(s, self, ("max_keyframes", "optimize_every_keyframes", "ransac_max_iterations"), lambda v: v >= 1,
                ">= 1")
        require(s, self, ("ransac_confidence",), lambda v: 0 < v < 1, "in (0, 1)")
        require(s, self, ("min_inliers",), lambda v: v >= 6, ">= 6 (PnP)")
        require(s, self, ("min_inlier_cells",), lambda v: 1 <= v <= 16, "in [1, 16] (cells of a 4 x 4 grid)")
        require(s, self, ("max_hamming",), lambda v: 0 <= v <= 256, "in [0, 256] bits")
        require(s, self, ("ratio_test",), lambda v: 0 < v <= 1, "in (0, 1]")
        require(s, self, ("max_view_angle_deg",), lambda v: 0 < v <= 180, "in (0, 180]")
        require(s, self, ("radius_m", "search_radius_px", "ransac_reprojection_px", "max_mean_reprojection_px",
                          "max_correction_m", "max_correction_deg", "sigma_rot_rad", "sigma_trans_m"),
                lambda v: v > 0, "> 0")


@dataclass(frozen=True)
class ProjectionMatch:
    """A verified pose of the query keyframe from projected points.

    Attributes:
        T_W_B: (4, 4) verified body pose [m]; inliers: (K,) indices into the points given.
        point_idx, query_idx: (M,) matches (indices into the points and the query features).
    """

    T_W_B: np.ndarray
    inliers: np.ndarray
    point_idx: np.ndarray
    query_idx: np.ndarray


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances [bits] of (P, 32) uint8 descriptors ``a`` and ``b`` -> (P,) int32."""
    return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=1)


def project(camera: RectifiedStereoCamera, T_W_B: np.ndarray, p_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3) points in W [m] -> ((M, 2) rectified left pixels [px], (M,) bool in front and inside the image)."""
    T_Rl_W = np.linalg.inv(np.asarray(T_W_B, np.float64) @ camera.T_B_Rl)
    p = np.asarray(p_W, np.float64) @ T_Rl_W[:3, :3].T + T_Rl_W[:3, 3]
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([camera.fx * p[:, 0] / z + camera.cx, camera.fy * p[:, 1] / z + camera.cy], axis=1)
    ok = (z > 1e-3) & np.all(np.isfinite(uv), axis=1)
    ok &= (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0) & (uv[:, 1] < camera.height)
    return uv, ok


def match_by_projection(uv_proj: np.ndarray, desc_pts: np.ndarray, uv_q: np.ndarray, desc_q: np.ndarray,
                        cfg: MapReuseConfig) -> tuple[np.ndarray, np.ndarray]:
    """Match projected points to query features within ``cfg.search_radius_px`` of each projection.

    Args:
        uv_proj: (M, 2) projections [px]; desc_pts: (M, 32) uint8 their descriptors.
        uv_q: (N, 2) query pixels [px]; desc_q: (N, 32) uint8 query descriptors.
    Returns:
        (point indices, query indices), one point per query feature (the closest in Hamming
        distance; ties by index), each point's best feature passing ``max_hamming`` and the ratio test.
    """
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64))
    if not len(uv_proj) or not len(uv_q):
        return empty
    pairs = cKDTree(np.asarray(uv_q, np.float64)).query_ball_point(np.asarray(uv_proj, np.float64),
                                                                    cfg.search_radius_px)
    cnt = np.array([len(p) for p in pairs], np.int64)
    if not cnt.sum():
        return empty
    pi = np.repeat(np.arange(len(uv_proj)), cnt)
    qi = np.concatenate([np.asarray(p, np.int64) for p in pairs if p])
    d = hamming(desc_pts[pi], desc_q[qi])
    # best and second best distance per point (sorted by point, then distance, then feature index)
    order = np.lexsort((qi, d, pi))
    pi, qi, d = pi[order], qi[order], d[order]
    first = np.flatnonzero(np.r_[True, pi[1:] != pi[:-1]])
    has_second = np.r_[first[1:], len(pi)] - first > 1
    second = np.where(has_second, d[np.minimum(first + 1, len(d) - 1)], 257)
    best_d = d[first]
    good = (best_d <= cfg.max_hamming) & (best_d < cfg.ratio_test * second)
    p_sel, q_sel, d_sel = pi[first][good], qi[first][good], best_d[good]
    # one point per query feature: its closest descriptor
    order = np.lexsort((p_sel, d_sel))
    p_sel, q_sel = p_sel[order], q_sel[order]
    _, keep = np.unique(q_sel, return_index=True)
    keep.sort()
    return p_sel[keep], q_sel[keep]


def verify_pose(camera: RectifiedStereoCamera, p_W: np.ndarray, uv: np.ndarray, T_W_B_pred: np.ndarray,
                cfg: MapReuseConfig, seed: int = 0) -> tuple[np.ndarray | None, np.ndarray, str]:
    """PnP of matched (K, 3) points in W [m] and (K, 2) query pixels [px] -> (T_W_B (4, 4) or None, inlier
    indices, reason).

    The points are expressed in the predicted camera frame (well conditioned, the solution near
    identity); RANSAC, LM refinement, then the inlier, spread, reprojection and prediction checks.
    """
    none = np.zeros(0, np.int64)
    if len(p_W) < cfg.min_inliers:
        return None, none, "too few projection matches"
    T_W_Rp = np.asarray(T_W_B_pred, np.float64) @ camera.T_B_Rl
    T_Rp_W = np.linalg.inv(T_W_Rp)
    obj = np.asarray(p_W, np.float64) @ T_Rp_W[:3, :3].T + T_Rp_W[:3, 3]
    img = np.asarray(uv, np.float64)
    K = intrinsics(camera)
    ok, rvec, tvec, inl = usac_pnp(obj, img, K, cfg.ransac_reprojection_px, cfg.ransac_max_iterations,
                                   cfg.ransac_confidence, seed)
    if not ok or inl is None or len(inl) < cfg.min_inliers:
        return None, none, "too few PnP inliers"
    T_Rq_Rp, inl, why = refine_checked(obj, img, K, rvec, tvec, inl.reshape(-1), (camera.width, camera.height),
                                       cfg.ransac_reprojection_px, cfg.min_inliers, cfg.max_mean_reprojection_px,
                                       cfg.min_inlier_cells)  # the query camera from the predicted camera
    if T_Rq_Rp is None:
        return None, inl, why
    T_Rp_Rq = np.linalg.inv(T_Rq_Rp)
    angle = np.degrees(rotation_angle_rad(T_Rp_Rq[:3, :3]))
    if np.linalg.norm(T_Rp_Rq[:3, 3]) > cfg.max_correction_m or angle > cfg.max_correction_deg:
        return None, inl, "correction larger than a small step"
    return T_W_Rp @ T_Rp_Rq @ np.linalg.inv(camera.T_B_Rl), inl, "verified"


def locate(camera: RectifiedStereoCamera, T_W_B_pred: np.ndarray, p_W: np.ndarray, desc_pts: np.ndarray,
           uv_q: np.ndarray, desc_q: np.ndarray, cfg: MapReuseConfig, seed: int = 0
           ) -> tuple[ProjectionMatch | None, int, str]:
    """Project (M, 3) points in W [m] with (M, 32) descriptors into a query keyframe at the predicted
    pose ``T_W_B_pred`` (4, 4), match them to its (N, 2) pixels / (N, 32) descriptors and verify.

    Returns (the verified match or None, number of projection matches, reason).
    """
    uv_proj, vis = project(camera, T_W_B_pred, p_W)
    idx = np.flatnonzero(vis)
    pi, qi = match_by_projection(uv_proj[idx], desc_pts[idx], uv_q, desc_q, cfg)
    pi = idx[pi]
    T, inl, why = verify_pose(camera, p_W[pi], uv_q[qi], T_W_B_pred, cfg, seed)
    if T is None:
        return None, len(pi), why
    return ProjectionMatch(T, inl, pi, qi), len(pi), why
