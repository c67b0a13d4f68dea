"""Loop detection: appearance-based place recognition + geometric verification (OpenCV + numpy).

At every keyframe :class:`LoopDetector` describes, with upright single-scale ORB descriptors in the
rectified left image, the frontend's tracks and the ``extra_corners`` strongest other FAST corners.
The tracks are already stereo-matched by the frontend, so each one with a right match is a 3-D point
(``z = fx * b / disparity``) without a second detection or a second stereo search (the design of
VINS-Mono's loop closer: tracked features carry the 3-D points, extra corners widen the appearance).
The descriptors become a TF-IDF bag of words with the shipped
:class:`~vio.frontend.vocabulary.Vocabulary`, which queries an inverted index of the earlier keyframes:

1. candidates: keyframes older than ``min_gap_s`` whose L1 BoW score (DBoW2: ``1 - |v/|v| - w/|w||_1 / 2``)
   is at least ``min_score`` and at least ``min_relative_score`` times the score of the query against the
   previous keyframe (the "expected" self-similarity); the best ``max_candidates`` are verified. The pose
   estimate is never used: recognition is by appearance only.
2. verification: ratio-test matching of every query descriptor among the candidate's 3-D points, PnP
   RANSAC (OpenCV's USAC), LM refinement, a minimum inlier count, a minimum image spread of the inliers
   (grid cells) and a mean reprojection error check; then the reverse direction (candidate pixels vs the
   query's 3-D points, independent matches and depths) from the inverted pose, and the two relative
   poses must agree (a pose biased by poor depth on one side rarely does).
3. temporal consistency: a verified match is accepted as a loop only when the previous ``consistency - 1``
   keyframes also verified a match close in time to it (``consistency_window_s``), which suppresses
   one-off aliasing (repeated texture).

With a saved map (:meth:`LoopDetector.set_map`) each keyframe is also queried against a second database
(:class:`~vio.frontend.placedb.Database`) holding the map's keyframes, through the same three steps (no
``min_gap_s`` across sessions; :meth:`LoopDetector.query_map` for a frame before the first keyframe); its
result is ``LoopResult.map``. Descriptors: :mod:`vio.frontend.orbdesc`; index: :mod:`vio.frontend.placedb`.

Frames: ``Rl`` is the rectified left camera, ``B`` the body (IMU); ``T_B_Rl`` comes from the
:class:`~vio.types.RectifiedStereoCamera`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vio.configtools import require
from vio.geometry import rotation_angle_rad
from vio.frontend.orbdesc import describe, extra_corners, make_descriptor
from vio.frontend.placedb import Database, InvertedIndex, KeyframeFeatures, l1_score
from vio.frontend.pnp import intrinsics, refine_checked, usac_pnp
from vio.frontend.projmatch import MapReuseConfig
from vio.frontend.vocabulary import DEFAULT_PATH, Vocabulary
from vio.stats import summarize
from vio.types import FrameObservations, LoopConstraint, RectifiedStereoCamera

__all__ = ["Database", "InvertedIndex", "KeyframeFeatures", "LoopConfig", "LoopDetector", "LoopResult", "describe",
           "extra_corners", "l1_score", "make_descriptor"]


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure parameters (EuRoC defaults).

    Attributes:
        enabled: run loop closure at all (``vio run --no-loop-closure`` turns it off).
        worker_thread: run detection in a worker thread, collected at the next keyframe (deterministic).
        vocabulary: path of the vocabulary ``.npz`` ("" = the shipped one).
        descriptor_patch_px: ORB patch size [px] (pixels closer to the border are not described).
        extra_corners: strongest FAST corners added to the tracks for the bag of words and as
            query pixels of the verification (they have no 3-D point).
        extra_fast_threshold: FAST threshold of those corners.
        min_gap_s: keyframes younger than this [s] are never loop candidates.
        min_score: minimum BoW L1 score of a candidate.
        min_relative_score: minimum score relative to the score against the previous keyframe.
        max_candidates: candidates verified per keyframe.
        ratio_test: Lowe ratio for query -> candidate descriptor matches.
        max_hamming: maximum Hamming distance of a descriptor match [bits].
        min_inliers: minimum PnP RANSAC inliers.
        min_inlier_cells: minimum occupied cells of a 4 x 4 grid over the query image by the inliers.
        ransac_reprojection_px: PnP RANSAC inlier threshold [px].
        max_mean_reprojection_px: maximum mean inlier reprojection error after refinement [px].
        max_depth_m: tracks whose stereo depth exceeds this [m] get no 3-D point here (depth error grows with
            its square); the near limit is the frontend's stereo depth range, which every track satisfies.
        consistency: consecutive keyframes that must verify a consistent match (1: no check).
        consistency_window_s: how close in time [s] the matches of consecutive queries must be.
        max_pose_disagreement_m, max_pose_disagreement_deg: maximum disagreement of the forward
            (query pixels vs match points) and reverse PnP poses [m], [deg].
        min_loop_separation_kf: after an accepted loop, the next this many keyframes accept none (fewer,
            well-spread loop factors); only the last ``consistency - 1`` of them are queried and verified.
        sigma_rot_rad, sigma_trans_m: loop constraint standard deviation at ``min_inliers`` inliers,
            scaled by ``sqrt(min_inliers / inliers)``.
        ransac_max_iterations, ransac_confidence: the forward PnP RANSAC's (OpenCV USAC) iteration cap
            and success probability.
        reuse: map reuse by projection matching at every keyframe (:mod:`vio.frontend.projmatch`).
    """

    enabled: bool = True
    worker_thread: bool = True
    vocabulary: str = ""
    descriptor_patch_px: int = 19
    extra_corners: int = 300
    extra_fast_threshold: int = 20
    min_gap_s: float = 15.0
    min_score: float = 0.03
    min_relative_score: float = 0.3
    max_candidates: int = 1
    ratio_test: float = 0.8
    max_hamming: int = 64
    min_inliers: int = 30
    min_inlier_cells: int = 5
    ransac_reprojection_px: float = 2.0
    max_mean_reprojection_px: float = 1.2
    max_depth_m: float = 15.0
    consistency: int = 2
    consistency_window_s: float = 2.0
    min_loop_separation_kf: int = 4
    max_pose_disagreement_m: float = 0.05
    max_pose_disagreement_deg: float = 1.0
    sigma_rot_rad: float = 0.01
    sigma_trans_m: float = 0.03
    ransac_max_iterations: int = 200
    ransac_confidence: float = 0.999
    reuse: MapReuseConfig = field(default_factory=MapReuseConfig)

    def __post_init__(self) -> None:
        # range checks at construction, as every frontend config: ConfigError naming the key
        s = "loop"
        require(s, self, ("extra_corners", "min_gap_s", "consistency_window_s", "min_loop_separation_kf"),
                lambda v: v >= 0, ">= 0")
        require(s, self, ("extra_fast_threshold", "consistency", "max_candidates", "ransac_max_iterations"),
                lambda v: v >= 1, ">= 1")
        require(s, self, ("descriptor_patch_px",), lambda v: 7 <= v <= 63, "in [7, 63]")
        require(s, self, ("min_inliers",), lambda v: v >= 6, ">= 6 (PnP)")
        require(s, self, ("min_inlier_cells",), lambda v: 1 <= v <= 16, "in [1, 16] (cells of a 4 x 4 grid)")
        require(s, self, ("max_hamming",), lambda v: 0 <= v <= 256, "in [0, 256] bits")
        require(s, self, ("ratio_test",), lambda v: 0 < v <= 1, "in (0, 1]")
        require(s, self, ("ransac_confidence",), lambda v: 0 < v < 1, "in (0, 1)")
        require(s, self, ("max_depth_m", "ransac_reprojection_px", "max_mean_reprojection_px",
                          "max_pose_disagreement_m", "max_pose_disagreement_deg", "sigma_rot_rad", "sigma_trans_m"),
                lambda v: v > 0, "> 0")


@dataclass
class LoopResult:
    """What :meth:`LoopDetector.process` did for one keyframe."""

    loop: LoopConstraint | None
    candidates: list[tuple[int, float]] = field(default_factory=list)  # (kf, score) verified
    verified: tuple[int, int] | None = None  # (match kf, inliers) of the best verified candidate
    reason: str = ""
    ms: float = 0.0
    map: "LoopResult | None" = None  # the same against a loaded map (``loop`` then names a map keyframe)


class LoopDetector:
    """Place recognition + geometric verification over the keyframes of one run.

    Args:
        camera: the rectified stereo camera (``StereoTracker.camera``).
        cfg: parameters.
        vocabulary: a loaded vocabulary (default: ``cfg.vocabulary`` or the shipped file).
        seed: seed of OpenCV's RNG for RANSAC.
    """

    def __init__(self, camera: RectifiedStereoCamera, cfg: LoopConfig | None = None,
                 vocabulary: Vocabulary | None = None, seed: int = 0) -> None:
        self.cfg = cfg or LoopConfig()
        self.camera = camera
        self.voc = vocabulary or Vocabulary.load(Path(self.cfg.vocabulary) if self.cfg.vocabulary else DEFAULT_PATH)
        self._orb = make_descriptor(self.cfg.descriptor_patch_px)
        self._fast = cv2.FastFeatureDetector_create(self.cfg.extra_fast_threshold, nonmaxSuppression=True)
        self._d_min = camera.disparity(self.cfg.max_depth_m)  # smallest disparity of a 3-D point [px]
        self._K = intrinsics(camera)
        self._T_B_Rl = np.asarray(camera.T_B_Rl, np.float64)
        self._own = Database(InvertedIndex(self.voc.num_words))
        self._map: Database | None = None
        self._pending: list[KeyframeFeatures] = []  # not yet old enough to be candidates
        self._prev: KeyframeFeatures | None = None
        self._seed = seed
        self._lift_before_ns: int | None = None
        self.ms_extract: list[float] = []
        self.ms_query: list[float] = []
        self.ms_total: list[float] = []
        self.ms_cpu: list[float] = []  # CPU time of the calling thread (excludes waiting for the CPU or the GIL)

    @property
    def candidates(self) -> int:
        """Queries of this run's keyframes that had a candidate above the score thresholds."""
        return self._own.candidates

    @property
    def verified(self) -> int:
        return self._own.verified

    @property
    def rejected(self) -> int:
        return self._own.rejected

    @property
    def rejections(self) -> dict[str, int]:
        return self._own.rejections

    # ------------------------------------------------------------------ a loaded map
    def set_map(self, keyframes: list[KeyframeFeatures]) -> None:
        """Make the keyframes of a saved map (another session) candidates of every later query.

        Their ``kf`` are map keyframe indices; the recent-keyframe gap (``min_gap_s``) does not
        apply across sessions, every other check does (scores, both-way PnP, consistency).
        """
        db = Database(InvertedIndex(self.voc.num_words))
        for f in keyframes:
            db.index.add(f.kf, f.words, f.weights)
            db.kfs[f.kf] = f
        self._map = db

    def query_map(self, kf: int, t_ns: int, left: np.ndarray, obs: FrameObservations) -> LoopResult | None:
        """The map alone queried with a frame kept nowhere (``kf`` < 0, before the estimator starts)."""
        return None if self._map is None else self._detect(self.features(kf, t_ns, left, obs), self._map)

    def keyframe_features(self) -> list[KeyframeFeatures]:
        """This run's keyframe features, in keyframe order (what a saved map keeps)."""
        return [self._own.kfs[k] for k in sorted(self._own.kfs)]

    def cull(self, kf: int) -> None:
        """Drop this run's keyframe ``kf`` from the place database (a kept keyframe covers its place);
        never while :meth:`process` runs."""
        self._own.remove(kf)

    # ------------------------------------------------------------------ features
    def features(self, kf: int, t_ns: int, left: np.ndarray, obs: FrameObservations) -> KeyframeFeatures:
        """ORB descriptors at the keyframe's tracks and extra corners, the tracks' stereo points, the bag of words.

        Args:
            left: (H, W) uint8 rectified left image of the keyframe.
            obs: the frontend's observations of that image (rectified pixels; ``uv_right`` NaN
                where a track has no stereo match).
        """
        uv_l = obs.uv_left
        extra = extra_corners(self._fast, left, uv_l, self.cfg.extra_corners)
        uv_all = np.concatenate([uv_l, extra.astype(np.float64)])
        idx, desc = describe(self._orb, left, uv_all)
        uv = uv_all[idx]
        is_track = idx < len(uv_l)
        d = np.full(len(idx), np.nan)
        d[is_track] = uv[is_track, 0] - obs.uv_right[idx[is_track], 0]
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d >= self._d_min)
        p = np.full((len(uv), 3), np.nan)
        p[ok] = self.camera.backproject(uv[ok], d[ok])
        words, weights = self.voc.bow(desc)
        return KeyframeFeatures(kf, int(t_ns), uv.astype(np.float32), desc, p, words, weights)

    # ------------------------------------------------------------------ main step
    def lift_gap(self, before_ns: int) -> None:
        """Keyframes at or before ``before_ns`` [ns] are candidates from the next query on, whatever their
        age (``min_gap_s``): after a tracking loss the keyframes from before it are where the run relocalises."""
        self._lift_before_ns = max(self._lift_before_ns or 0, int(before_ns))

    def process(self, kf: int, t_ns: int, left: np.ndarray, obs: FrameObservations) -> LoopResult:
        """Add keyframe ``kf`` (rectified left image + its frontend observations) and look for a loop."""
        tic, cpu = time.perf_counter(), time.thread_time()
        cfg = self.cfg
        f = self.features(kf, t_ns, left, obs)
        t_feat = time.perf_counter()
        self.ms_extract.append((t_feat - tic) * 1e3)
        # keyframes old enough (or from before a loss) become candidates
        old_ns = f.t_ns - int(cfg.min_gap_s * 1e9)
        if self._lift_before_ns is not None:
            old_ns = max(old_ns, self._lift_before_ns)
        while self._pending and self._pending[0].t_ns <= old_ns:
            old = self._pending.pop(0)
            self._own.index.add(old.kf, old.words, old.weights)
        result = self._detect(f, self._own)
        if self._map is not None:
            result.map = self._detect(f, self._map)
        self._pending.append(f)
        self._own.kfs[kf] = f
        self._prev = f
        toc = time.perf_counter()
        self.ms_query.append((toc - t_feat) * 1e3)
        self.ms_total.append((toc - tic) * 1e3)
        self.ms_cpu.append((time.thread_time() - cpu) * 1e3)
        result.ms = (toc - tic) * 1e3
        return result

    def _detect(self, f: KeyframeFeatures, db: Database) -> LoopResult:
        cfg = self.cfg
        # right after an accepted loop no loop can be accepted: skip the query, except for the last
        # keyframes of that gap, which start the temporal-consistency chain of the next loop
        quiet_kf = cfg.min_loop_separation_kf - (cfg.consistency - 1)
        if db.last_loop_kf is not None and f.kf - db.last_loop_kf <= quiet_kf:
            db.recent.clear()
            return LoopResult(None, reason="too close to the last accepted loop")
        if not len(db.index) or not len(f.words):
            db.recent.clear()
            return LoopResult(None, reason="no candidates")
        scores = db.index.query(f.words, f.weights)
        expected = (l1_score(f.words, f.weights, self._prev.words, self._prev.weights)
                    if self._prev is not None else 0.0)
        thresh = max(cfg.min_score, cfg.min_relative_score * expected)
        ranked = sorted(((s, k) for k, s in scores.items() if s >= thresh), reverse=True)[:cfg.max_candidates]
        if not ranked:
            db.recent.clear()
            return LoopResult(None, reason="no candidate above the score threshold")
        db.candidates += 1
        best: tuple[np.ndarray, int, float, int] | None = None
        reason = ""
        for s, k in ranked:
            T, inliers, why = self.verify(f, db.kfs[k])
            if T is None:
                reason = why
                continue
            if best is None or inliers > best[1]:
                best = (T, inliers, s, k)
        cands = [(k, s) for s, k in ranked]
        if best is None:
            db.rejected += 1
            db.rejections[reason] = db.rejections.get(reason, 0) + 1
            db.recent.clear()
            return LoopResult(None, cands, reason=reason)
        T_match_query, inliers, score, k = best
        db.verified += 1
        match_t = db.kfs[k].t_ns
        window = int(cfg.consistency_window_s * 1e9)
        # the chain of consecutive keyframes whose verified matches agree in time
        chain = [m for m in db.recent if abs(m[1] - match_t) <= window]
        db.recent = chain[-(cfg.consistency - 1):] + [(f.kf, match_t)] if cfg.consistency > 1 else []
        if cfg.consistency > 1 and len(chain) < cfg.consistency - 1:
            return LoopResult(None, cands, verified=(k, inliers), reason="waiting for temporal consistency")
        if db.last_loop_kf is not None and f.kf - db.last_loop_kf <= cfg.min_loop_separation_kf:
            return LoopResult(None, cands, verified=(k, inliers), reason="too close to the last accepted loop")
        db.last_loop_kf = f.kf
        scale = np.sqrt(cfg.min_inliers / inliers)
        sig = np.r_[np.full(3, cfg.sigma_rot_rad), np.full(3, cfg.sigma_trans_m)] * scale
        loop = LoopConstraint(query_kf=f.kf, match_kf=k, T_match_query=T_match_query, num_inliers=int(inliers),
                              score=float(score), covariance=np.diag(sig ** 2))
        return LoopResult(loop, cands, verified=(k, inliers), reason="accepted")

    # ------------------------------------------------------------------ verification
    def verify(self, q: KeyframeFeatures, m: KeyframeFeatures) -> tuple[np.ndarray | None, int, str]:
        """PnP both ways: query pixels vs match stereo points, then match pixels vs query points.

        The forward pose comes from RANSAC; the reverse direction (independent descriptor
        matches and the *query's* stereo depth) starts from the inverted forward pose and is
        refined on its own inliers. The two relative poses must agree
        (``max_pose_disagreement_m`` / ``_deg``): a pose biased by poor stereo depth on one
        side, or an aliased match, rarely survives both directions.
        Returns (T_match_query (4, 4) body frame or None, inlier count, rejection reason).
        """
        cfg = self.cfg
        T_mq, n, why = self._pnp(q, m)
        if T_mq is None:
            return None, n, why
        T_qm, n_back, why = self._pnp(m, q, guess_T_m_q=np.linalg.inv(T_mq))
        if T_qm is None:
            return None, n_back, "reverse PnP failed"
        D = T_mq @ T_qm
        if (np.linalg.norm(D[:3, 3]) > cfg.max_pose_disagreement_m
                or np.degrees(rotation_angle_rad(D[:3, :3])) > cfg.max_pose_disagreement_deg):
            return None, n, "forward and reverse PnP disagree"
        return T_mq, min(n, n_back), "verified"

    def _matches(self, q: KeyframeFeatures, m: KeyframeFeatures) -> tuple[np.ndarray, np.ndarray]:
        """Ratio-test matches of every ``q`` descriptor among ``m``'s stereo points.

        Returns (q indices, m indices), best (smallest Hamming distance) first; one match per
        stereo point (its best).
        """
        cfg = self.cfg
        idx3 = np.flatnonzero(np.isfinite(m.p_Rl[:, 2]))
        if len(idx3) < max(cfg.min_inliers, 2) or len(q.desc) < cfg.min_inliers:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        dist, nn = cv2.batchDistance(q.desc, m.desc[idx3], cv2.CV_32S, normType=cv2.NORM_HAMMING, K=2)
        good = (dist[:, 0] <= cfg.max_hamming) & (dist[:, 0] < cfg.ratio_test * dist[:, 1])
        qi, mi, d = np.flatnonzero(good), idx3[nn[good, 0]], dist[good, 0]
        order = np.argsort(d, kind="stable")
        qi, mi = qi[order], mi[order]
        _, first = np.unique(mi, return_index=True)  # one match per stereo point: its best
        first.sort()
        return qi[first], mi[first]

    def _pnp(self, q: KeyframeFeatures, m: KeyframeFeatures, guess_T_m_q: np.ndarray | None = None
             ) -> tuple[np.ndarray | None, int, str]:
        """Pose of ``q``'s pixels against ``m``'s stereo points -> (T_m_q body frame or None, inliers, reason).

        Without ``guess_T_m_q`` (4, 4) the pose comes from PnP RANSAC; with it, the matches
        within ``2 * ransac_reprojection_px`` of their projection under the guess start the
        refinement. Then: LM refinement, inliers, reprojection and image-spread checks
        (:func:`vio.frontend.pnp.refine_checked`). The RANSAC is OpenCV's USAC
        (:func:`vio.frontend.pnp.usac_pnp`): measured against ``SOLVEPNP_AP3P`` / ``EPNP`` RANSAC on the
        candidates of a semi-real V1_01 run, 2x faster at the same 200 iterations and more candidates
        reach the inlier minimum (``ransac_max_iterations``, ``ransac_confidence``).
        """
        cfg = self.cfg
        qi, mi = self._matches(q, m)
        if len(qi) < cfg.min_inliers:
            return None, len(qi), "too few descriptor matches"
        obj = m.p_Rl[mi].astype(np.float64)
        img = q.uv[qi].astype(np.float64)
        if guess_T_m_q is None:
            ok, rvec, tvec, inl = usac_pnp(obj, img, self._K, cfg.ransac_reprojection_px, cfg.ransac_max_iterations,
                                           cfg.ransac_confidence, self._seed)
            if not ok or inl is None or len(inl) < cfg.min_inliers:
                return None, 0 if inl is None else len(inl), "too few PnP inliers"
            inl = inl.reshape(-1)
        else:
            T_Rq_Rm = np.linalg.inv(self._T_B_Rl) @ np.linalg.inv(guess_T_m_q) @ self._T_B_Rl
            rvec, tvec = cv2.Rodrigues(T_Rq_Rm[:3, :3])[0], T_Rq_Rm[:3, 3].reshape(3, 1).copy()
            proj, _ = cv2.projectPoints(obj, rvec, tvec, self._K, None)
            inl = np.flatnonzero(np.linalg.norm(proj.reshape(-1, 2) - img, axis=1) < 2 * cfg.ransac_reprojection_px)
            if len(inl) < cfg.min_inliers:
                return None, len(inl), "too few PnP inliers"
        T_Rq_Rm, inl, why = refine_checked(obj, img, self._K, rvec, tvec, inl, (self.camera.width, self.camera.height),
                                           cfg.ransac_reprojection_px, cfg.min_inliers, cfg.max_mean_reprojection_px,
                                           cfg.min_inlier_cells)
        if T_Rq_Rm is None:
            return None, len(inl), why
        T_Rm_Rq = np.linalg.inv(T_Rq_Rm)
        T_match_query = self._T_B_Rl @ T_Rm_Rq @ np.linalg.inv(self._T_B_Rl)
        return T_match_query, int(len(inl)), "verified"

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict:
        """Counts and timings [ms] (JSON-serialisable)."""
        map_stats = None if self._map is None else {"keyframes": len(self._map.kfs)} | self._map.stats()
        return {"keyframes": len(self._own.kfs)} | self._own.stats() | {
            "map": map_stats,
            "ms_features": summarize(self.ms_extract), "ms_recognition_verification": summarize(self.ms_query),
            "ms_total": summarize(self.ms_total), "ms_total_cpu": summarize(self.ms_cpu)}
