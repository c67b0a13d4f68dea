"""Pose graph of a run localised in a saved map: odometry + loops + map anchors, robustly optimised (GTSAM).

Nodes ``X(k)`` are this run's keyframe body poses in the *map's* frame. Factors:

* ``BetweenFactorPose3`` odometry edges and loop factors as in :mod:`vio.backend.posegraph`,
* one ``PriorFactorPose3`` per map anchor: a verified match of keyframe q of this run to a
  keyframe j of the map fixes ``X(q)`` near ``T_map_Bj @ T_Bj_Bq`` with the match's covariance.
  The map keyframes are not variables: the map is fixed, so a match to it is a prior on the
  query (the same residual as a between factor to a constant node),
* a weak prior on ``X(0)`` at its initial value (``GAUGE_SIGMA``): it only fixes the gauge if
  every anchor is rejected; against anchors of centimetre sigmas it moves nothing measurable.

Loops and anchors go through graduated non-convexity (TLS) like the loops of the plain pose
graph (``PoseGraphConfig.robust``), so a wrong match to the map is rejected rather than bending
the trajectory. Tangent order is GTSAM's (rotation, translation), body frame.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import gtsam
import numpy as np

from vio.errors import EstimatorError
from vio.types import LoopConstraint

from .posegraph import PoseGraphConfig, X, constraint_noise, odometry_edge_sigmas, robust_optimize

GAUGE_SIGMA = 10.0  # [rad] and [m]: std of the gauge prior on the first keyframe


@dataclass(frozen=True)
class MapAnchor:
    """A keyframe of this run matched to a map keyframe.

    Attributes:
        query_kf: keyframe index of this run.
        T_map_B: (4, 4) its body pose in the map frame implied by the match [m].
        covariance: (6, 6) covariance of that pose (GTSAM tangent order, body frame).
    """

    query_kf: int
    T_map_B: np.ndarray
    covariance: np.ndarray


@dataclass(frozen=True)
class MapGraphResult:
    """Optimised keyframe poses in the map frame.

    Attributes:
        T_map_B: (N, 4, 4) keyframe body poses [m].
        loop_inlier: (L,) bool per loop; anchor_inlier: (A,) bool per anchor (input order).
        ms: optimisation wall time [ms].
    """

    T_map_B: np.ndarray
    loop_inlier: np.ndarray
    anchor_inlier: np.ndarray
    ms: float


def optimize_in_map(T_odom_B: np.ndarray, loops: Sequence[LoopConstraint], anchors: Sequence[MapAnchor],
                    initial: np.ndarray, cfg: PoseGraphConfig | None = None,
                    weak_edges: Mapping[int, np.ndarray] | None = None) -> MapGraphResult:
    """Optimise this run's keyframes against the map.

    Args:
        T_odom_B: (N, 4, 4) odometry keyframe poses (odometry frame) [m]: the relative poses.
        loops: loops between this run's keyframes; anchors: matches to the map (at least one).
        initial: (N, 4, 4) initial poses in the map frame [m].
        weak_edges: odometry edge k (keyframe k -> k + 1) -> its (6,) std (rot [rad], trans [m]), for
            the edges across a long tracking loss (as in ``optimize_pose_graph``).
    """
    cfg = cfg or PoseGraphConfig()
    T = np.asarray(T_odom_B, np.float64).reshape(-1, 4, 4)
    init = np.asarray(initial, np.float64).reshape(-1, 4, 4)
    n = len(T)
    if n == 0 or len(init) != n or not anchors:
        raise EstimatorError(f"map pose graph: {n} keyframes, {len(init)} initial poses, {len(anchors)} anchors")
    for q in [lc.query_kf for lc in loops] + [lc.match_kf for lc in loops] + [a.query_kf for a in anchors]:
        if not 0 <= q < n:
            raise EstimatorError(f"map pose graph: keyframe {q} outside the {n} keyframes")
    tic = time.perf_counter()
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    for k in range(n):
        values.insert(X(k), gtsam.Pose3(init[k]))
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(init[0]), gtsam.noiseModel.Isotropic.Sigma(6, GAUGE_SIGMA)))
    for k in range(n - 1):
        noise = gtsam.noiseModel.Diagonal.Sigmas(odometry_edge_sigmas(T, k, cfg, weak_edges))
        graph.add(gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(np.linalg.inv(T[k]) @ T[k + 1]), noise))
    n_known = graph.size()

    for lc in loops:
        graph.add(gtsam.BetweenFactorPose3(X(lc.match_kf), X(lc.query_kf), gtsam.Pose3(lc.T_match_query),
                                           constraint_noise(lc.covariance, cfg)))
    for a in anchors:
        graph.add(gtsam.PriorFactorPose3(X(a.query_kf), gtsam.Pose3(a.T_map_B), constraint_noise(a.covariance, cfg)))
    m = len(loops) + len(anchors)
    weights = np.ones(m)
    est, w = robust_optimize(graph, values, n_known, cfg, "map pose graph")
    if w is not None:
        weights = w
    out = np.stack([est.atPose3(X(k)).matrix() for k in range(n)])
    inl = weights > 0.5
    return MapGraphResult(out, inl[:len(loops)], inl[len(loops):], (time.perf_counter() - tic) * 1e3)
