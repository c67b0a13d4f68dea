"""Frames before the estimator starts, posed in a prior map (the start in the map's frame), and the map stats.

With ``vio run --map``, every frontend keyframe before the estimator's first keyframe is matched
against the saved map. The first one goes through place recognition (:meth:`LoopDetector.query_map`:
BoW scores, both-way PnP, spread, reprojection), whose verified match also starts the detector's
temporal-consistency chain that the first estimator keyframe completes. Later early frames are
verified (same score threshold and geometric checks) against the map keyframes next in time to the
last early match: the place is already known, and going through the detector again would accept
a match before keyframe 0 and hold back the first anchors (the loop-separation rule). Each
verified frame gives ``T_map_B = T_map_Bmatch @ T_match_query``; the pipeline hands them to the
backend, whose moving start checks two of them against its stereo-only motion and the IMU's
gravity before starting in the map frame (:mod:`vio.backend.moving_init`).
"""

from __future__ import annotations

import time

import numpy as np

from vio import mapstore
from vio.frontend.loop import KeyframeFeatures, LoopDetector
from vio.frontend.placedb import l1_score
from vio.types import FrameObservations


class EarlyMapPoses:
    """Poses in ``prior_map`` of the frames queried before the estimator starts.

    Args:
        detector: the run's loop detector, its map database set (:meth:`LoopDetector.set_map`).
        prior_map: the saved map; neighbours: map keyframes (nearest in time to the last match) verified
            for a later early frame.
    """

    def __init__(self, detector: LoopDetector, prior_map: mapstore.VioMap, neighbours: int = 3) -> None:
        self.detector = detector
        self.prior_map = prior_map
        self.neighbours = neighbours
        a = prior_map.arrays
        self._t = a["kf_t_ns"].astype(np.int64)
        self._session = a["kf_session"].astype(np.int64)
        self.queries: list[dict] = []  # one per early frame: t_ns, verified (map_kf, inliers), reason, ms_cpu
        self._last_kf: int | None = None

    @property
    def first(self) -> dict | None:
        """The first frame's query (``map.first_frame_query`` in stats.json), None before it."""
        return self.queries[0] if self.queries else None

    def _map_features(self, j: int) -> KeyframeFeatures:
        return KeyframeFeatures(j, int(self._t[j]), *self.prior_map.features(j))

    def _near_last(self) -> list[int]:
        """Map keyframes of the last match's session nearest in time to it (itself first)."""
        k = self._last_kf
        window = int(self.detector.cfg.consistency_window_s * 1e9)
        same = np.flatnonzero((self._session == self._session[k]) & (np.abs(self._t - self._t[k]) <= window))
        return [int(j) for j in same[np.argsort(np.abs(self._t[same] - self._t[k]), kind="stable")][:self.neighbours]]

    def query(self, t_ns: int, left: np.ndarray, obs: FrameObservations) -> np.ndarray | None:
        """(4, 4) T_map_B of this frame (rectified uint8 left image, observations with stereo) [m], or None."""
        det = self.detector
        cpu = time.thread_time()
        reason, cands = "", []
        if self._last_kf is None:  # place recognition
            res = det.query_map(-1, t_ns, left, obs)
            reason = "no map" if res is None else res.reason
            if res is not None and res.verified is not None:
                cands = [res.verified[0]]
        else:
            cands = self._near_last()
        best: tuple[np.ndarray, int, int] | None = None
        if cands:
            f = det.features(-1, t_ns, left, obs)
            for j in cands:
                m = self._map_features(j)
                if l1_score(f.words, f.weights, m.words, m.weights) < det.cfg.min_score:
                    reason = reason or "no candidate above the score threshold"
                    continue
                T, inliers, why = det.verify(f, m)
                if T is None:
                    reason = why
                elif best is None or inliers > best[1]:
                    best = (T, inliers, j)
        q = {"t_ns": int(t_ns), "verified": None, "reason": reason or None,
             "ms_cpu": round((time.thread_time() - cpu) * 1e3, 2)}
        self.queries.append(q)
        if best is None:
            return None
        T_mq, inliers, j = best
        q["verified"] = {"map_kf": j, "inliers": int(inliers)}
        q["reason"] = "verified"
        self._last_kf = j
        return self.prior_map.T_W_B[j] @ T_mq

    def stats(self, start_t_ns: int | None) -> list[dict]:
        """The early queries, each with ``after_start_s`` (seconds after the run's first frame ``start_t_ns``)."""
        return [q | {"after_start_s": None if start_t_ns is None else (q["t_ns"] - start_t_ns) * 1e-9}
                for q in self.queries]


def map_stats(prior_map: mapstore.VioMap, map_path: str, start_t_ns: int | None,
              relocalised: tuple[int, int] | None, kf_t_ns: dict[int, int], map_matches: list,
              map_inlier: np.ndarray | None, early: EarlyMapPoses | None, start_in_map: dict | None,
              recognition: dict, update_map: bool) -> dict:
    """``stats.json`` ``map``: relocalisation (keyframe, seconds after the first frame / first keyframe, when it
    was applied), the start in the map frame, early queries, accepted matches and the map keyframes they used.

    ``relocalised``: (keyframe, t_ns at which the map frame was applied); ``kf_t_ns``: keyframe -> t_ns;
    ``map_matches``: accepted ``LoopConstraint`` s to map keyframes; ``map_inlier``: their pose-graph verdicts.
    """
    t0 = start_t_ns
    reloc = None
    if relocalised is not None:
        kf, t_applied = relocalised
        t_kf, t_first = kf_t_ns.get(kf), kf_t_ns.get(min(kf_t_ns)) if kf_t_ns else None
        reloc = {"keyframe": kf, "t_ns": t_kf,
                 "after_start_s": None if t0 is None or t_kf is None else (t_kf - t0) * 1e-9,
                 "after_first_keyframe_s": None if t_kf is None or t_first is None else (t_kf - t_first) * 1e-9,
                 "applied_after_start_s": None if t0 is None else (t_applied - t0) * 1e-9,
                 "how": "started in the map frame" if start_in_map and start_in_map.get("used")
                 else "map match"}
    used = sorted({lc.match_kf for lc in map_matches})
    early_q = [] if early is None else early.stats(t0)
    return {"path": map_path, "map_keyframes": prior_map.num_keyframes,
            "relocalised": relocalised is not None, "relocalisation": reloc,
            "first_frame_query": early_q[0] if early_q else None, "early_queries": early_q,
            "start_in_map": start_in_map,
            "matches_accepted": len(map_matches),
            "matches_posegraph_inliers": None if map_inlier is None else int(np.sum(map_inlier)),
            "map_keyframes_used": len(used), "map_keyframes_used_ids": used,
            "matches": [{"query_kf": lc.query_kf, "map_kf": lc.match_kf, "inliers": lc.num_inliers,
                         "score": lc.score} for lc in map_matches],
            "recognition": recognition, "update_map": update_map}
