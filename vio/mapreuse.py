"""Map reuse inside a run: at every keyframe, earlier keyframes near the corrected pose give their stereo
points, matched by projection (:mod:`vio.frontend.projmatch`); a verified match is a pose-graph constraint.

Used by :class:`vio.loopclosure.LoopClosure`. The predicted pose of the query keyframe is its
odometry pose moved by the loop closer's latest corrections (``T_map_odom``, or the last
optimisation's per-keyframe correction), in the same frame as the earlier keyframes' corrected
poses. A match to this run's keyframes becomes a loop-like edge to the keyframe that gave the
most inliers (``LoopConstraint``); a match to a prior map's keyframes (once relocalised) becomes
a map anchor (``MapAnchor``, map keyframes are fixed). Place recognition (bag of words) still
finds the first re-entry, when the drift is too large for a prediction to be near.

Frames: ``map`` (``W`` of the loop closer's output), ``B`` body, ``Rl`` rectified left camera.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vio.backend.mapgraph import MapAnchor
from vio.frontend.placedb import KeyframeFeatures
from vio.frontend.projmatch import MapReuseConfig, locate
from vio.mapstore import VioMap
from vio.stats import summarize
from vio.types import KeyframeState, LoopConstraint, RectifiedStereoCamera


@dataclass(frozen=True)
class ReuseMatch:
    """One accepted map-reuse match of a query keyframe.

    Attributes:
        query_kf: the query keyframe; ref: the keyframe (this run's or the map's) with most inliers.
        T_map_B: (4, 4) verified query body pose [m]; T_map_ref: (4, 4) the reference's pose used [m].
        inliers: PnP inliers; covariance: (6, 6) of the query pose (GTSAM order rot, trans; body frame).
        correction_m: distance between the verified and the predicted position [m].
        in_map: the points came from the prior map.
    """

    query_kf: int
    ref: int
    T_map_B: np.ndarray
    T_map_ref: np.ndarray
    inliers: int
    covariance: np.ndarray
    correction_m: float
    in_map: bool

    def constraint(self) -> LoopConstraint | MapAnchor:
        """The pose-graph factor: an edge from the reference keyframe, or an anchor in the prior map."""
        if self.in_map:
            return MapAnchor(self.query_kf, self.T_map_B, self.covariance)
        return LoopConstraint(query_kf=self.query_kf, match_kf=self.ref,
                              T_match_query=np.linalg.inv(self.T_map_ref) @ self.T_map_B,
                              num_inliers=self.inliers, score=0.0, covariance=self.covariance)


def corrected_poses(T_odom: np.ndarray, T_map_odom: np.ndarray, last_T_map_B: np.ndarray | None,
                    last_T_odom: np.ndarray | None) -> np.ndarray:
    """(N, 4, 4) odometry keyframe poses -> the loop closer's current estimate of them in the map frame.

    Keyframes of the last optimisation take its correction (``last_T_map_B @ inv(last_T_odom)``, (M, 4, 4)),
    newer ones ``T_map_odom`` (4, 4).
    """
    C = np.repeat(np.asarray(T_map_odom, np.float64)[None], len(T_odom), axis=0)
    if last_T_map_B is not None and last_T_odom is not None:
        n = min(len(last_T_map_B), len(T_odom))
        C[:n] = last_T_map_B[:n] @ np.linalg.inv(last_T_odom[:n])
    return C @ T_odom


class MapReuse:
    """Projection matching of a keyframe against nearby older keyframes (this run's, or a prior map's).

    Args:
        camera: the rectified stereo camera; cfg: parameters; seed: RANSAC seed.
    """

    def __init__(self, camera: RectifiedStereoCamera, cfg: MapReuseConfig, seed: int = 0) -> None:
        self.camera, self.cfg, self.seed = camera, cfg, seed
        self.queries = 0
        self.with_neighbours = 0
        self.accepted: list[ReuseMatch] = []
        self.rejections: dict[str, int] = {}
        self.ms_cpu: list[float] = []  # per query: neighbours, projection, matching, PnP
        self.ms_cpu_step: list[float] = []  # per keyframe: the whole step, reading the odometry poses included

    def neighbours(self, T_map_Bq: np.ndarray, T_map_Bk: np.ndarray, eligible: np.ndarray) -> np.ndarray:
        """Indices (nearest first, at most ``max_keyframes``) of the eligible (K,) keyframes with poses
        (K, 4, 4) within ``radius_m`` of the query pose (4, 4) and viewing within ``max_view_angle_deg``."""
        cfg = self.cfg
        if not len(T_map_Bk):
            return np.zeros(0, np.int64)
        R = self.camera.T_B_Rl[:3, :3]
        axis_q = T_map_Bq[:3, :3] @ R[:, 2]
        axes = np.einsum("kij,j->ki", T_map_Bk[:, :3, :3], R[:, 2])
        dist = np.linalg.norm(T_map_Bk[:, :3, 3] - T_map_Bq[:3, 3], axis=1)
        ok = eligible & (dist <= cfg.radius_m) & (axes @ axis_q >= np.cos(np.radians(cfg.max_view_angle_deg)))
        idx = np.flatnonzero(ok)
        return idx[np.argsort(dist[idx], kind="stable")][:cfg.max_keyframes]

    def at_keyframe(self, kf: int, keyframe_poses: Callable[[], list[KeyframeState]],
                    features: list[KeyframeFeatures], T_map_odom: np.ndarray, last_T_map_B: np.ndarray | None,
                    last_T_odom: np.ndarray | None, prior_map: VioMap | None = None
                    ) -> tuple[ReuseMatch | None, list[KeyframeState]]:
        """The reuse step of keyframe ``kf``: its predicted pose from the odometry ``keyframe_poses()`` and the
        loop closer's corrections (:func:`corrected_poses`), matched against the prior map's keyframes
        (``prior_map``, once the run is in its frame) and, failing that, against this run's old keyframes.

        ``features``: this run's keyframe features (``LoopDetector.keyframe_features``). Returns (the
        accepted match or None, the keyframe states read).
        """
        cpu = time.thread_time()
        states = keyframe_poses()
        feats = {f.kf: f for f in features}
        m = None
        if kf in feats and kf < len(states):
            T_map = corrected_poses(np.stack([k.T_W_B for k in states]), T_map_odom, last_T_map_B, last_T_odom)
            q = feats[kf]
            if prior_map is not None:
                m = self.query(q, T_map[kf], prior_map.T_W_B, np.ones(prior_map.num_keyframes, bool),
                               lambda j: KeyframeFeatures(j, 0, *prior_map.features(j)), in_map=True)
            if m is None:
                t = np.array([k.t_ns for k in states], np.int64)
                old = (t <= q.t_ns - int(self.cfg.min_age_s * 1e9)) & np.isin(np.arange(len(t)), list(feats))
                m = self.query(q, T_map[kf], T_map, old, feats.get)
        self.ms_cpu_step.append((time.thread_time() - cpu) * 1e3)
        return m, states

    def query(self, q: KeyframeFeatures, T_map_Bq: np.ndarray, T_map_Bk: np.ndarray, eligible: np.ndarray,
              features: Callable[[int], KeyframeFeatures | None], in_map: bool = False) -> ReuseMatch | None:
        """Match keyframe ``q`` (predicted pose ``T_map_Bq`` (4, 4)) against the keyframes ``k`` with poses
        ``T_map_Bk`` (K, 4, 4), ``eligible`` (K,) bool, whose features ``features(k)`` gives.

        Returns the accepted match or None (the reason is counted in :meth:`stats`).
        """
        cpu = time.thread_time()
        self.queries += 1
        try:
            return self._query(q, T_map_Bq, T_map_Bk, eligible, features, in_map)
        finally:
            self.ms_cpu.append((time.thread_time() - cpu) * 1e3)

    def _query(self, q, T_map_Bq, T_map_Bk, eligible, features, in_map) -> ReuseMatch | None:
        cfg = self.cfg
        near = self.neighbours(T_map_Bq, T_map_Bk, eligible)
        pts, descs, src = [], [], []
        for k in near:
            f = features(int(k))
            if f is None:
                continue
            has3 = np.isfinite(f.p_Rl[:, 2])
            T = T_map_Bk[k] @ self.camera.T_B_Rl
            pts.append(f.p_Rl[has3].astype(np.float64) @ T[:3, :3].T + T[:3, 3])
            descs.append(f.desc[has3])
            src.append(np.full(int(has3.sum()), int(k)))
        if not pts:
            return None
        self.with_neighbours += 1
        p_W, desc, src = np.concatenate(pts), np.concatenate(descs), np.concatenate(src)
        m, _, why = locate(self.camera, T_map_Bq, p_W, desc, q.uv.astype(np.float64), q.desc, cfg, self.seed)
        if m is None:
            self.rejections[why] = self.rejections.get(why, 0) + 1
            return None
        ref_src = src[m.point_idx[m.inliers]]
        vals, counts = np.unique(ref_src, return_counts=True)
        ref = int(vals[np.argmax(counts)])
        n = len(m.inliers)
        sig = np.r_[np.full(3, cfg.sigma_rot_rad), np.full(3, cfg.sigma_trans_m)] * np.sqrt(cfg.min_inliers / n)
        res = ReuseMatch(q.kf, ref, m.T_W_B, T_map_Bk[ref].copy(), n, np.diag(sig ** 2),
                         float(np.linalg.norm(m.T_W_B[:3, 3] - T_map_Bq[:3, 3])), in_map)
        self.accepted.append(res)
        return res

    def stats(self, edge_inlier: np.ndarray | None = None, anchor_inlier: np.ndarray | None = None) -> dict:
        """``stats.json`` ``loop.reuse`` entries; ``edge_inlier`` / ``anchor_inlier``: (K,) bool, the final pose
        graph's verdict on the edges / anchors (None: no final graph)."""
        own = [m for m in self.accepted if not m.in_map]
        return {"enabled": True, "queries": self.queries, "queries_with_neighbours": self.with_neighbours,
                "accepted": len(own), "accepted_in_prior_map": len(self.accepted) - len(own),
                "posegraph_edges": len(own), "map_anchors": len(self.accepted) - len(own),
                "posegraph_inliers": None if edge_inlier is None else int(np.sum(edge_inlier)),
                "map_anchor_inliers": None if anchor_inlier is None else int(np.sum(anchor_inlier)),
                "rejections": dict(self.rejections),
                "inliers": summarize([m.inliers for m in self.accepted]),
                "correction_m": summarize([m.correction_m for m in self.accepted]),
                "ms_cpu_query": summarize(self.ms_cpu), "ms_cpu_per_keyframe": summarize(self.ms_cpu_step)}
