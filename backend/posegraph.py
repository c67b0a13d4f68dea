"""Global pose graph of all keyframes: VIO odometry + loop closures, robustly optimised (GTSAM).

Nodes ``X(k)`` are keyframe body poses ``T_map_B``. Factors:

* a tight prior on the first keyframe (the map frame is the odometry frame at the start),
* ``BetweenFactorPose3`` between consecutive keyframes with the VIO relative pose
  ``T_odom_Bk^-1 T_odom_Bk+1`` and a covariance that grows with the distance and the
  rotation angle travelled (:class:`PoseGraphConfig`); the edges across a long tracking loss
  or a smoother reset (``weak_edges``, :mod:`vio.recovery`) get the caller's loose sigmas, so a
  loop across the loss, not the dead reckoning, places the keyframes after it,
* one ``BetweenFactorPose3(X(match), X(query), T_match_query)`` per loop closure, with
  the loop's covariance (``PoseGraphConfig.default_loop_*`` when it has none).

Outlier loops are handled by GTSAM's graduated non-convexity (``GncLMOptimizer`` with a
truncated least squares loss; the prior and odometry factors are known inliers): a loop
whose residual stays above the chi-square threshold of ``inlier_probability`` gets weight
0 and does not move the trajectory. ``RobustMode.HUBER`` (a Huber kernel on the loops,
plain Levenberg-Marquardt) and ``RobustMode.NONE`` exist for comparison.

Tangent order is GTSAM's (rotation, translation), body frame. ``PoseGraphConfig`` and
``RobustMode`` live in :mod:`vio.backend.config` (imported here for callers).
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vio.errors import EstimatorError
from vio.geometry import rotation_angle_rad
from vio.types import LoopConstraint, Trajectory

from .config import PoseGraphConfig, RobustMode

__all__ = ["PoseGraphConfig", "PoseGraphResult", "RobustMode", "correct_trajectory", "odometry_sigmas",
           "optimize_pose_graph", "optimize_window"]


@dataclass(frozen=True)
class PoseGraphResult:
    """Optimised keyframe poses.

    Attributes:
        T_map_B: (N, 4, 4) corrected keyframe body poses [m].
        loop_inlier: (M,) bool, per loop (input order): kept by the robust optimiser.
        loop_weight: (M,) float GNC weights (1 inlier, 0 outlier), Huber kernel weights, 1 without either.
        ms: optimisation wall time [ms].
        first_free: the first keyframe the optimisation moved (0: the whole graph; :func:`optimize_window`).
    """

    T_map_B: np.ndarray
    loop_inlier: np.ndarray
    loop_weight: np.ndarray
    ms: float
    first_free: int = 0


def X(k: int) -> int:
    return gtsam.symbol("x", k)


def odometry_sigmas(T_a: np.ndarray, T_b: np.ndarray, cfg: PoseGraphConfig) -> np.ndarray:
    """(6,) std (rot [rad], trans [m]) of the odometry edge between (4, 4) poses ``T_a``, ``T_b``."""
    T_ab = np.linalg.inv(T_a) @ T_b
    angle = rotation_angle_rad(T_ab[:3, :3])
    dist = float(np.linalg.norm(T_ab[:3, 3]))
    r = cfg.odom_rot_sigma_rad + cfg.odom_rot_sigma_per_rad * angle
    t = cfg.odom_trans_sigma_m + cfg.odom_trans_sigma_per_m * dist
    return np.array([r, r, r, t, t, t])


def odometry_edge_sigmas(T: np.ndarray, k: int, cfg: PoseGraphConfig,
                         weak_edges: Mapping[int, np.ndarray] | None = None) -> np.ndarray:
    """(6,) std of odometry edge k (keyframe k -> k + 1 of the (N, 4, 4) poses ``T``): ``weak_edges[k]`` where
    given, else :func:`odometry_sigmas`."""
    return weak_edges[k] if weak_edges and k in weak_edges else odometry_sigmas(T[k], T[k + 1], cfg)


def constraint_noise(cov: np.ndarray | None, cfg: PoseGraphConfig) -> gtsam.noiseModel.Base:
    """Noise of a loop or map anchor with (6, 6) covariance ``cov`` (GTSAM order rot, trans; None: the
    ``default_loop_*_var`` diagonal), wrapped in a Huber kernel in ``RobustMode.HUBER``."""
    cov = np.diag([cfg.default_loop_rot_var_rad2] * 3 + [cfg.default_loop_trans_var_m2] * 3) if cov is None else cov
    noise = gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, np.float64))
    if cfg.robust is RobustMode.HUBER:
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(cfg.huber_k), noise)
    return noise


def optimize_pose_graph(T_odom_B: np.ndarray | Sequence[np.ndarray], loops: Sequence[LoopConstraint],
                        cfg: PoseGraphConfig | None = None, initial: np.ndarray | None = None,
                        weak_edges: Mapping[int, np.ndarray] | None = None) -> PoseGraphResult:
    """Optimise the keyframe pose graph.

    Args:
        T_odom_B: (N, 4, 4) VIO keyframe body poses in the odometry frame [m], keyframe order.
        loops: loop constraints between keyframe indices in [0, N).
        cfg: parameters.
        initial: optional (N, 4, 4) initial guess (default: the odometry poses).
        weak_edges: odometry edge k (keyframe k -> k + 1) -> its (6,) std (rot [rad], trans [m])
            in place of :func:`odometry_sigmas`.
    Returns:
        :class:`PoseGraphResult` in the map frame (= the odometry frame at keyframe 0).
    """
    cfg = cfg or PoseGraphConfig()
    T = np.asarray(T_odom_B, np.float64).reshape(-1, 4, 4)
    n = len(T)
    tic = time.perf_counter()
    if n == 0:
        return PoseGraphResult(T.copy(), np.zeros(0, bool), np.zeros(0), 0.0)
    for lc in loops:
        if not (0 <= lc.match_kf < n and 0 <= lc.query_kf < n):
            raise EstimatorError(f"posegraph: loop {lc.match_kf}-{lc.query_kf} outside the {n} keyframes")
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    init = T if initial is None else np.asarray(initial, np.float64).reshape(n, 4, 4)
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(init[k]))
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(init[0]), gtsam.noiseModel.Isotropic.Sigma(6, cfg.prior_sigma)))
    for k in range(n - 1):
        rel = gtsam.Pose3(np.linalg.inv(T[k]) @ T[k + 1])
        sig = odometry_edge_sigmas(T, k, cfg, weak_edges)
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), rel, gtsam.noiseModel.Diagonal.Sigmas(sig)))
    n_known = graph.size()
    for lc in loops:
        graph.add(gtsam.BetweenFactorPose3(X(lc.match_kf), X(lc.query_kf), gtsam.Pose3(lc.T_match_query),
                                           constraint_noise(lc.covariance, cfg)))
    m = len(loops)
    weights = np.ones(m)
    est, w = robust_optimize(graph, values, n_known, cfg, "posegraph", gnc=m > 0)
    if w is not None:
        weights = w
    out = np.stack([est.atPose3(X(k)).matrix() for k in range(n)])
    if cfg.robust is RobustMode.HUBER and m > 0:
        weights = _kernel_weights(graph, est, n_known, m)
    return PoseGraphResult(out, weights > 0.5, weights, (time.perf_counter() - tic) * 1e3)


def _kernel_weights(graph, est, n_known: int, m: int) -> np.ndarray:
    """(m,) weights the robust kernel gives the factors ``n_known ..`` at ``est`` (the smallest over a
    factor's rows; 1 without a kernel): loops it down-weighted below half are reported as outliers."""
    weights = np.ones(m)
    for i in range(m):
        f = graph.at(n_known + i)
        w = f.noiseModel().weight(f.unwhitenedError(est)) if hasattr(f.noiseModel(), "weight") else 1.0
        weights[i] = float(np.min(w)) if np.ndim(w) else float(w)
    return weights


def optimize_window(T_odom_B: np.ndarray | Sequence[np.ndarray], loops: Sequence[LoopConstraint],
                    cfg: PoseGraphConfig | None, initial: np.ndarray | None, window: int,
                    weak_edges: Mapping[int, np.ndarray] | None = None) -> PoseGraphResult:
    """Online pose graph over the last ``window`` keyframes only; older keyframes stay where ``initial`` has them.

    The keyframes before the window are constants, so each factor that touches one becomes a prior
    on a window keyframe: the odometry edge into the window a prior on its first keyframe (its mean
    the older keyframe's pose composed with the VIO relative pose, the edge's sigmas), a loop from an
    older match keyframe a prior on its query keyframe (``initial[match] @ T_match_query``, the loop's
    covariance, still an outlier candidate for GNC). Loops among older keyframes only are left out:
    the caller optimises often enough (``online_min_keyframes`` < ``window``) that their effect is in
    ``initial``. The cost depends on ``window`` and the loops in it, not on the length of the run.

    The frozen past is an approximation that holds while the loops agree with it. When GNC rejects a
    loop of the window (a re-entry after a long drift, which the window alone cannot absorb, or a
    wrong match), the whole graph is solved instead (:func:`optimize_pose_graph`): it may accept the
    loop by moving older keyframes too, and it gives the next windows a corrected past.

    Args:
        T_odom_B: (N, 4, 4) VIO keyframe body poses in the odometry frame [m].
        loops: loop constraints between keyframe indices in [0, N).
        initial: (N, 4, 4) current map-frame estimates (older keyframes: their last optimised poses).
        window: keyframes optimised; 0, N <= window or no ``initial``: the whole graph
            (:func:`optimize_pose_graph`).
        weak_edges: as in :func:`optimize_pose_graph`.
    Returns:
        :class:`PoseGraphResult` with all N poses (older ones copied from ``initial``); loops left out
        count as inliers (weight 1).
    """
    cfg = cfg or PoseGraphConfig()
    T = np.asarray(T_odom_B, np.float64).reshape(-1, 4, 4)
    n = len(T)
    if window <= 0 or initial is None or n <= window:
        return optimize_pose_graph(T, loops, cfg, initial=initial, weak_edges=weak_edges)
    tic = time.perf_counter()
    init = np.asarray(initial, np.float64).reshape(n, 4, 4)
    s = n - window
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(s, n):
        values.insert(X(k), gtsam.Pose3(init[k]))

    rel = [np.linalg.inv(T[k]) @ T[k + 1] for k in range(s - 1, n - 1)]
    graph.add(gtsam.PriorFactorPose3(X(s), gtsam.Pose3(init[s - 1] @ rel[0]),
                                     gtsam.noiseModel.Diagonal.Sigmas(odometry_edge_sigmas(T, s - 1, cfg, weak_edges))))
    for k in range(s, n - 1):
        sig = odometry_edge_sigmas(T, k, cfg, weak_edges)
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(rel[k - s + 1]), gtsam.noiseModel.Diagonal.Sigmas(sig)))
    n_known = graph.size()
    used = [i for i, lc in enumerate(loops) if max(lc.match_kf, lc.query_kf) >= s]
    for i in used:
        lc = loops[i]
        noise = constraint_noise(lc.covariance, cfg)
        a, b, T_ab = lc.match_kf, lc.query_kf, lc.T_match_query
        if a > b:  # the older keyframe first
            a, b, T_ab = b, a, np.linalg.inv(T_ab)
        if a >= s:
            graph.add(gtsam.BetweenFactorPose3(X(a), X(b), gtsam.Pose3(T_ab), noise))
        else:
            graph.add(gtsam.PriorFactorPose3(X(b), gtsam.Pose3(init[a] @ T_ab), noise))
    weights = np.ones(len(loops))
    est, w = robust_optimize(graph, values, n_known, cfg, "posegraph (window)", gnc=bool(used))
    if w is not None:
        if np.any(w <= 0.5):
            return optimize_pose_graph(T, loops, cfg, initial=init, weak_edges=weak_edges)
        weights[used] = w
    elif cfg.robust is RobustMode.HUBER and used:
        weights[used] = _kernel_weights(graph, est, n_known, len(used))
    out = init.copy()
    out[s:] = np.stack([est.atPose3(X(k)).matrix() for k in range(s, n)])
    return PoseGraphResult(out, weights > 0.5, weights, (time.perf_counter() - tic) * 1e3, s)


def robust_optimize(graph, values, n_known: int, cfg: PoseGraphConfig, what: str, gnc: bool = True):
    """Optimise a pose graph whose first ``n_known`` factors are trusted (odometry, priors) and whose
    others (loops, map anchors) may be wrong.

    With ``RobustMode.GNC_TLS`` (and ``gnc``): graduated non-convexity with a truncated-least-squares
    loss, then plain Levenberg-Marquardt over the trusted factors and the kept ones only (GNC leaves
    outliers with small but non-zero weights). Returns (gtsam.Values, (m,) weights of the untrusted
    factors or None without GNC); a solver failure is an EstimatorError naming ``what``.
    """
    lm = gtsam.LevenbergMarquardtParams()
    lm.setMaxIterations(cfg.max_iterations)
    try:
        if cfg.robust is RobustMode.GNC_TLS and gnc:
            params = gtsam.GncLMParams(lm)
            params.setLossType(gtsam.GncLossType.TLS)
            params.setKnownInliers(list(range(n_known)))
            opt = gtsam.GncLMOptimizer(graph, values, params)
            opt.setInlierCostThresholdsAtProbability(cfg.inlier_probability)
            est = opt.optimize()
            weights = np.asarray(opt.getWeights())[n_known:].astype(float)
            keep = gtsam.NonlinearFactorGraph()
            for i in range(graph.size()):
                if i < n_known or weights[i - n_known] > 0.5:
                    keep.add(graph.at(i))
            return gtsam.LevenbergMarquardtOptimizer(keep, est, lm).optimize(), weights
        return gtsam.LevenbergMarquardtOptimizer(graph, values, lm).optimize(), None
    except RuntimeError as err:
        raise EstimatorError(f"{what}: optimisation failed ({err})") from err


def correct_trajectory(traj: Trajectory, kf_t_ns: np.ndarray, T_odom_kf: np.ndarray, T_map_kf: np.ndarray) -> Trajectory:
    """Apply keyframe corrections to every pose of an odometry trajectory.

    The correction of keyframe k is ``C_k = T_map_Bk T_odom_Bk^-1``; a frame between keyframes
    a and b gets C interpolated in time (rotation slerp, translation linear) and becomes
    ``C(t) T_odom_B(t)``; frames before the first / after the last keyframe take its correction.

    Args:
        traj: odometry poses (frame "odom").
        kf_t_ns: (N,) keyframe times [ns], increasing.
        T_odom_kf, T_map_kf: (N, 4, 4) keyframe poses before / after the pose graph [m].
    """
    kf_t = np.asarray(kf_t_ns, np.int64)
    if len(kf_t) == 0 or len(traj) == 0:
        return traj
    C = np.asarray(T_map_kf) @ np.linalg.inv(np.asarray(T_odom_kf))
    t = np.asarray(traj.t_ns, np.int64)
    tq = np.clip(t, kf_t[0], kf_t[-1])
    if len(kf_t) == 1:
        R_c = np.repeat(C[:1, :3, :3], len(t), axis=0)
        p_c = np.repeat(C[:1, :3, 3], len(t), axis=0)
    else:
        x = (kf_t - kf_t[0]).astype(np.float64)
        xq = (tq - kf_t[0]).astype(np.float64)
        R_c = Slerp(x, Rotation.from_matrix(C[:, :3, :3]))(xq).as_matrix()
        p_c = np.stack([np.interp(xq, x, C[:, i, 3]) for i in range(3)], axis=1)
    T_odom = traj.matrices()
    T_out = np.zeros_like(T_odom)
    T_out[:, :3, :3] = R_c @ T_odom[:, :3, :3]
    T_out[:, :3, 3] = np.einsum("nij,nj->ni", R_c, T_odom[:, :3, 3]) + p_c
    T_out[:, 3, 3] = 1.0
    return Trajectory.from_matrices(t, T_out, traj.frame)
