"""Keyframes without an IMU factor: the motion-only stereo fit and the weak link factors.

One mechanism serves an IMU gap, IMU missing at the start or end of a sequence, and
stereo-only odometry (no IMU at all): a frame whose IMU since the last keyframe has a
hole is posed by :func:`fit_pose` (its stereo tracks against the 3-D points the landmark
table knows, from a constant-velocity guess), and a keyframe there is joined to the
previous one by its stereo landmarks plus :func:`link_factors` instead of a
``CombinedImuFactor``.

Frames: W world, B body; poses are (4, 4) ``T_W_B`` [m].
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.types import FrameObservations

from .config import VisualLinkConfig
from .landmarks import LandmarkTable

_FIT_POINT_SIGMA_M = 1e-4  # the fit holds the known points where they are (a pose-only problem)
_FIT_POSE = gtsam.symbol("f", 0)
_POINT_BASE = gtsam.symbol("q", 0)  # point i is q<i>: a Symbol key is the character in the top byte, i below


def fit_pose(table: LandmarkTable, obs: FrameObservations, kf_pose: Callable[[int], np.ndarray], T_guess: np.ndarray,
             cfg: VisualLinkConfig) -> tuple[np.ndarray, int] | None:
    """(4, 4) T_W_B of the frame ``obs`` from its tracks with known 3-D points, and the inlier count.

    Levenberg-Marquardt from ``T_guess`` on the table's robust stereo factors (left-image projection
    factors for tracks without a right pixel in this frame), the points held fixed by tight priors;
    ``kf_pose(j)`` is keyframe j's current (4, 4) pose. None when fewer than ``cfg.min_points`` points
    are known, or fewer reproject within the table's outlier threshold afterwards.
    """
    rows, P_W, stereo = table.known_points(obs, kf_pose)
    if len(rows) < cfg.min_points:
        return None
    meas = table.measurements(obs)[rows]
    meas[~stereo, 2] = obs.uv_left[rows[~stereo], 1]  # no right pixel: the left row alone
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    values.insert(_FIT_POSE, gtsam.Pose3(T_guess))
    hold = gtsam.noiseModel.Isotropic.Sigma(3, _FIT_POINT_SIGMA_M)
    add, insert = graph.add, values.insert
    for i, (p, m, st) in enumerate(zip(P_W, meas.tolist(), stereo.tolist())):
        key = _POINT_BASE | i
        add(table.stereo_factor(_FIT_POSE, key, m) if st else table.mono_factor(_FIT_POSE, key, (m[0], m[2])))
        add(gtsam.PriorFactorPoint3(key, p, hold))
        insert(key, p)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.fit_iterations)
    try:
        est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    except (RuntimeError, IndexError, ValueError):  # GTSAM's C++ exceptions
        return None
    T = est.atPose3(_FIT_POSE).matrix()
    inliers = int(np.count_nonzero(table.reprojection_px(T, P_W, meas, stereo) <= table.cfg.outlier_reproj_px))
    if inliers < cfg.min_points or not np.all(np.isfinite(T)):
        return None
    return T, inliers


def link_factors(k: int, dt_s: float, T_prev: np.ndarray, T_cur: np.ndarray,
                 params: gtsam.PreintegrationCombinedParams, cfg: VisualLinkConfig) -> list:
    """Factors joining keyframe ``k - 1`` (pose ``T_prev``) to ``k`` (pose ``T_cur``), ``dt_s`` [s] apart.

    A weak ``BetweenFactorPose3`` holding the relative pose, a ``BetweenFactorVector`` on the
    velocities (std ``accel_sigma_m_s2 * dt``) and a ``BetweenFactorConstantBias`` whose std is the
    IMU random walk of ``params`` over ``dt`` (as a ``CombinedImuFactor`` would let the bias move).
    """
    dt = max(float(dt_s), 1e-3)
    rel = gtsam.Pose3(np.linalg.inv(T_prev) @ T_cur)
    pose_sig = np.r_[np.full(3, cfg.rot_sigma_rad), np.full(3, cfg.pos_sigma_m)]
    bias_var = np.r_[np.diag(params.getBiasAccCovariance()), np.diag(params.getBiasOmegaCovariance())] * dt
    return [
        gtsam.BetweenFactorPose3(X(k - 1), X(k), rel, gtsam.noiseModel.Diagonal.Sigmas(pose_sig)),
        gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(3),
                                  gtsam.noiseModel.Isotropic.Sigma(3, cfg.accel_sigma_m_s2 * dt)),
        gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(),
                                        gtsam.noiseModel.Diagonal.Sigmas(np.sqrt(bias_var))),
    ]
