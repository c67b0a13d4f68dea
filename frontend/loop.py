"""Loop detection: appearance-based place recognition + geometric verification (OpenCV + numpy).

At every keyframe :class:`LoopDetector` describes, with upright single-scale ORB
descriptors in the rectified left image, the frontend's tracks and the
``extra_corners`` strongest other FAST corners. The tracks are already
stereo-matched by the frontend, so each one with a right match is a 3-D point
(``z = fx * b / disparity``) without a second detection or a second stereo
search (the design of VINS-Mono's loop closer: tracked features carry the 3-D
points, extra corners widen the appearance). The descriptors become a TF-IDF bag
of words with the shipped :class:`~vio.frontend.vocabulary.Vocabulary`, which
queries an inverted index of the earlier keyframes:

1. candidates: keyframes older than ``min_gap_s`` whose L1 BoW score
   (DBoW2: ``1 - |v/|v| - w/|w||_1 / 2``) is at least ``min_score`` and at least
   ``min_relative_score`` times the score of the query against the previous
   keyframe (the "expected" self-similarity); the best ``max_candidates`` are
   verified. The pose estimate is never used: recognition is by appearance only.
2. verification: ratio-test matching of every query descriptor among the
   candidate's 3-D points, PnP RANSAC (OpenCV's USAC), LM refinement, a minimum
   inlier count, a minimum image spread of the inliers (grid cells) and a mean
   reprojection error check; then the reverse direction (candidate pixels vs the
   query's 3-D points, independent matches and depths) from the inverted pose,
   and the two relative poses must agree (a pose biased by poor depth on one
   side rarely does).
3. temporal consistency: a verified match is accepted as a loop only when the
   previous ``consistency - 1`` keyframes also verified a match close in time to
   it (``consistency_window_s``), which suppresses one-off aliasing (repeated
   texture).

Frames: ``Rl`` is the rectified left camera, ``B`` the body (IMU);
``T_B_Rl`` comes from the :class:`~vio.types.RectifiedStereoCamera`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vio.errors import ConfigError
from vio.frontend.features import fast_strongest_first
from vio.frontend.vocabulary import DEFAULT_PATH, Vocabulary
from vio.stats import summarize
from vio.types import FrameObservations, LoopConstraint, RectifiedStereoCamera


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure parameters (EuRoC defaults).

    Attributes:
        enabled: run loop closure at all (``vio run --no-loop-closure`` turns it off).
        worker_thread: run detection in a worker thread, collected at the next keyframe
            (``vio.loopclosure``; deterministic).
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
        min_depth_m, max_depth_m: depth range of stereo points [m].
        consistency: consecutive keyframes that must verify a consistent match (1: no check).
        consistency_window_s: how close in time [s] the matches of consecutive queries must be.
        max_pose_disagreement_m, max_pose_disagreement_deg: maximum disagreement of the forward
            (query pixels vs match points) and reverse PnP poses [m], [deg].
        min_loop_separation_kf: after an accepted loop, the next this many keyframes accept none
            (fewer, well-spread loop factors); only the last ``consistency - 1`` of them are
            queried and verified (to start the consistency chain of the next loop).
        sigma_rot_rad, sigma_trans_m: loop constraint standard deviation at ``min_inliers`` inliers,
            scaled by ``sqrt(min_inliers / inliers)``.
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
    min_depth_m: float = 0.3
    max_depth_m: float = 15.0
    consistency: int = 2
    consistency_window_s: float = 2.0
    min_loop_separation_kf: int = 4
    max_pose_disagreement_m: float = 0.05
    max_pose_disagreement_deg: float = 1.0
    sigma_rot_rad: float = 0.01
    sigma_trans_m: float = 0.03

    def validated(self) -> "LoopConfig":
        if self.extra_corners < 0 or self.extra_fast_threshold < 1:
            raise ConfigError("loop.extra_corners must be >= 0 and loop.extra_fast_threshold >= 1")
        if not 7 <= self.descriptor_patch_px <= 63:
            raise ConfigError("loop.descriptor_patch_px must be in [7, 63]")
        if self.min_inliers < 6:
            raise ConfigError("loop.min_inliers must be >= 6 (PnP)")
        if self.consistency < 1 or self.max_candidates < 1:
            raise ConfigError("loop.consistency and loop.max_candidates must be >= 1")
        if not 0 < self.ratio_test <= 1:
            raise ConfigError("loop.ratio_test must be in (0, 1]")
        if self.min_gap_s < 0 or self.min_depth_m <= 0 or self.max_depth_m <= self.min_depth_m:
            raise ConfigError("loop: min_gap_s >= 0 and 0 < min_depth_m < max_depth_m required")
        return self


@dataclass
class KeyframeFeatures:
    """ORB features of one keyframe.

    Attributes:
        kf: keyframe index; t_ns: its time [ns].
        uv: (N, 2) rectified left pixels [px]; desc: (N, 32) uint8 ORB descriptors.
        p_Rl: (N, 3) stereo points in the rectified left camera [m], NaN without depth.
        words, weights: its TF-IDF bag of words.
    """

    kf: int
    t_ns: int
    uv: np.ndarray
    desc: np.ndarray
    p_Rl: np.ndarray
    words: np.ndarray
    weights: np.ndarray


@dataclass
class LoopResult:
    """What :meth:`LoopDetector.process` did for one keyframe."""

    loop: LoopConstraint | None
    candidates: list[tuple[int, float]] = field(default_factory=list)  # (kf, score) verified
    verified: tuple[int, int] | None = None  # (match kf, inliers) of the best verified candidate
    reason: str = ""
    ms: float = 0.0


def make_descriptor(patch_px: int = 19) -> cv2.ORB:
    """The ORB descriptor extractor of loop closure (and of the vocabulary training).

    Used through :func:`describe` only: descriptors are computed at given pixels, one
    pyramid level, upright (angle 0), ``patch_px`` x ``patch_px`` patch.
    """
    return cv2.ORB_create(nfeatures=1, nlevels=1, edgeThreshold=patch_px, patchSize=patch_px)


def describe(orb: cv2.ORB, image: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upright ORB descriptors at given pixels.

    Args:
        orb: from :func:`make_descriptor`; image: (H, W) uint8 rectified left image.
        uv: (N, 2) pixels [px] (e.g. the frontend's tracks).
    Returns:
        ((M,) indices into ``uv`` of the pixels far enough from the border to be described,
        (M, 32) uint8 descriptors).
    """
    uv = np.asarray(uv, np.float32).reshape(-1, 2)
    b = orb.getEdgeThreshold()
    h, w = image.shape
    # OpenCV drops pixels whose rounded position is within the border; filter (a bit more strictly) first
    idx = np.flatnonzero((uv[:, 0] >= b) & (uv[:, 0] < w - b - 0.5) & (uv[:, 1] >= b) & (uv[:, 1] < h - b - 0.5))
    if not len(idx):
        return idx, np.zeros((0, 32), np.uint8)
    kps, desc = orb.compute(image, cv2.KeyPoint.convert(uv[idx], float(orb.getPatchSize())))
    if desc is None:
        return np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
    if len(kps) != len(idx):  # not expected: map the described keypoints back by position
        where = {(float(x), float(y)): i for i, (x, y) in zip(idx.tolist(), uv[idx].tolist())}
        idx = np.array([where[k.pt] for k in kps], np.int64)
    return idx, desc


def extra_corners(fast: cv2.FastFeatureDetector, image: np.ndarray, uv_tracks: np.ndarray, n: int,
                  cell_px: int = 4) -> np.ndarray:
    """The ``n`` strongest FAST corners of ``image`` that are not already tracks.

    Args:
        fast: a FAST detector (non-maximum suppression on); image: (H, W) uint8 rectified left image.
        uv_tracks: (K, 2) track pixels [px]; a corner in the same ``cell_px`` square as a track is dropped.
    Returns:
        (M, 2) float32 pixels [px], M <= n, strongest first.
    """
    if n <= 0:
        return np.zeros((0, 2), np.float32)
    uv = fast_strongest_first(fast, image)
    h, w = image.shape
    occupied = np.zeros((h // cell_px + 1, w // cell_px + 1), bool)
    tq = np.clip(np.asarray(uv_tracks, np.float64).reshape(-1, 2) // cell_px, 0, None).astype(np.int64)
    tq = tq[(tq[:, 0] < occupied.shape[1]) & (tq[:, 1] < occupied.shape[0])]
    occupied[tq[:, 1], tq[:, 0]] = True
    q = (uv // cell_px).astype(np.int64)
    return uv[~occupied[q[:, 1], q[:, 0]]][:n]


class InvertedIndex:
    """Word -> keyframes posting lists with TF-IDF weights; L1 scoring (DBoW2), vectorised.

    Entries (word, keyframe, weight) live in arrays sorted by word (looked up with
    ``searchsorted``) plus a short unsorted tail of recent additions, merged into the sorted
    part once it holds ``merge_entries`` entries, so a query costs O(matching entries) and an
    addition O(1) amortised.
    """

    def __init__(self, num_words: int, merge_entries: int = 20000) -> None:
        self._num_words = num_words
        self._merge = merge_entries
        self._w = np.zeros(0, np.int64)
        self._kf = np.zeros(0, np.int64)
        self._x = np.zeros(0)
        self._tail: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._tail_len = 0
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, kf: int, words: np.ndarray, weights: np.ndarray) -> None:
        """Index keyframe ``kf``: (M,) word ids and their (M,) weights."""
        words = np.asarray(words, np.int64)
        self._tail.append((words, np.full(len(words), kf, np.int64), np.asarray(weights, np.float64)))
        self._tail_len += len(words)
        self._n += 1
        if self._tail_len >= self._merge:
            w, k, x = (np.concatenate([a, *t]) for a, *t in zip((self._w, self._kf, self._x), *self._tail))
            order = np.argsort(w, kind="stable")
            self._w, self._kf, self._x = w[order], k[order], x[order]
            self._tail, self._tail_len = [], 0

    def query(self, words: np.ndarray, weights: np.ndarray) -> dict[int, float]:
        """L1 scores in [0, 1] of every indexed keyframe sharing a word with the query."""
        words = np.asarray(words, np.int64)
        weights = np.asarray(weights, np.float64)
        lo = np.searchsorted(self._w, words, "left")
        cnt = np.searchsorted(self._w, words, "right") - lo
        start = np.cumsum(cnt) - cnt
        idx = np.arange(int(cnt.sum())) - np.repeat(start - lo, cnt)
        kfs, wq, wd = [self._kf[idx]], [np.repeat(weights, cnt)], [self._x[idx]]
        if self._tail:
            tw, tk, tx = (np.concatenate(c) for c in zip(*self._tail))
            dense = np.zeros(self._num_words)
            dense[words] = weights
            hit = dense[tw] != 0
            kfs.append(tk[hit]), wq.append(dense[tw[hit]]), wd.append(tx[hit])
        k, a, b = np.concatenate(kfs), np.concatenate(wq), np.concatenate(wd)
        if not len(k):
            return {}
        uniq, inv = np.unique(k, return_inverse=True)
        s = np.bincount(inv, weights=np.abs(a) + np.abs(b) - np.abs(a - b)) * 0.5
        return dict(zip(uniq.tolist(), s.tolist()))


def l1_score(words_a: np.ndarray, w_a: np.ndarray, words_b: np.ndarray, w_b: np.ndarray) -> float:
    """DBoW2 L1 score of two L1-normalised bags of words."""
    common, ia, ib = np.intersect1d(words_a, words_b, return_indices=True)
    if not len(common):
        return 0.0
    a, b = w_a[ia], w_b[ib]
    return float(0.5 * np.sum(np.abs(a) + np.abs(b) - np.abs(a - b)))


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
        self.cfg = (cfg or LoopConfig()).validated()
        self.camera = camera
        self.voc = vocabulary or Vocabulary.load(Path(self.cfg.vocabulary) if self.cfg.vocabulary else DEFAULT_PATH)
        self._orb = make_descriptor(self.cfg.descriptor_patch_px)
        self._fast = cv2.FastFeatureDetector_create(self.cfg.extra_fast_threshold, nonmaxSuppression=True)
        self._d_min = camera.fx * camera.baseline_m / self.cfg.max_depth_m  # disparity range [px]
        self._d_max = camera.fx * camera.baseline_m / self.cfg.min_depth_m
        self._K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], np.float64)
        self._T_B_Rl = np.asarray(camera.T_B_Rl, np.float64)
        self._index = InvertedIndex(self.voc.num_words)
        self._kfs: dict[int, KeyframeFeatures] = {}
        self._pending: list[KeyframeFeatures] = []  # not yet old enough to be candidates
        self._prev: KeyframeFeatures | None = None
        self._recent_matches: list[tuple[int, int]] = []  # (query kf, match t_ns) of the last verified queries
        self._last_loop_kf: int | None = None
        self._seed = seed
        self.ms_extract: list[float] = []
        self.ms_query: list[float] = []
        self.ms_total: list[float] = []
        self.ms_cpu: list[float] = []  # CPU time of the calling thread (excludes waiting for the CPU or the GIL)
        self.candidates = 0
        self.verified = 0
        self.rejected = 0
        self.rejections: dict[str, int] = {}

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
            ok = np.isfinite(d) & (d >= self._d_min) & (d <= self._d_max)
        p = np.full((len(uv), 3), np.nan)
        p[ok] = self.camera.backproject(uv[ok], d[ok])
        words, weights = self.voc.bow(desc)
        return KeyframeFeatures(kf, int(t_ns), uv.astype(np.float32), desc, p, words, weights)

    # ------------------------------------------------------------------ main step
    def process(self, kf: int, t_ns: int, left: np.ndarray, obs: FrameObservations) -> LoopResult:
        """Add keyframe ``kf`` (rectified left image + its frontend observations) and look for a loop."""
        tic, cpu = time.perf_counter(), time.thread_time()
        cfg = self.cfg
        f = self.features(kf, t_ns, left, obs)
        t_feat = time.perf_counter()
        self.ms_extract.append((t_feat - tic) * 1e3)
        # keyframes old enough become candidates
        gap_ns = int(cfg.min_gap_s * 1e9)
        while self._pending and self._pending[0].t_ns <= f.t_ns - gap_ns:
            old = self._pending.pop(0)
            self._index.add(old.kf, old.words, old.weights)
        result = self._detect(f)
        self._pending.append(f)
        self._kfs[kf] = f
        self._prev = f
        toc = time.perf_counter()
        self.ms_query.append((toc - t_feat) * 1e3)
        self.ms_total.append((toc - tic) * 1e3)
        self.ms_cpu.append((time.thread_time() - cpu) * 1e3)
        result.ms = (toc - tic) * 1e3
        return result

    def _detect(self, f: KeyframeFeatures) -> LoopResult:
        cfg = self.cfg
        # right after an accepted loop no loop can be accepted: skip the query, except for the last
        # keyframes of that gap, which start the temporal-consistency chain of the next loop
        quiet_kf = cfg.min_loop_separation_kf - (cfg.consistency - 1)
        if self._last_loop_kf is not None and f.kf - self._last_loop_kf <= quiet_kf:
            self._recent_matches.clear()
            return LoopResult(None, reason="too close to the last accepted loop")
        if not len(self._index) or not len(f.words):
            self._recent_matches.clear()
            return LoopResult(None, reason="no candidates")
        scores = self._index.query(f.words, f.weights)
        expected = (l1_score(f.words, f.weights, self._prev.words, self._prev.weights)
                    if self._prev is not None else 0.0)
        thresh = max(cfg.min_score, cfg.min_relative_score * expected)
        ranked = sorted(((s, k) for k, s in scores.items() if s >= thresh), reverse=True)[:cfg.max_candidates]
        if not ranked:
            self._recent_matches.clear()
            return LoopResult(None, reason="no candidate above the score threshold")
        self.candidates += 1
        best: tuple[np.ndarray, int, float, int] | None = None
        reason = ""
        for s, k in ranked:
            T, inliers, why = self.verify(f, self._kfs[k])
            if T is None:
                reason = why
                continue
            if best is None or inliers > best[1]:
                best = (T, inliers, s, k)
        cands = [(k, s) for s, k in ranked]
        if best is None:
            self.rejected += 1
            self.rejections[reason] = self.rejections.get(reason, 0) + 1
            self._recent_matches.clear()
            return LoopResult(None, cands, reason=reason)
        T_match_query, inliers, score, k = best
        self.verified += 1
        match_t = self._kfs[k].t_ns
        window = int(cfg.consistency_window_s * 1e9)
        # the chain of consecutive keyframes whose verified matches agree in time
        chain = [m for m in self._recent_matches if abs(m[1] - match_t) <= window]
        self._recent_matches = chain[-(cfg.consistency - 1):] + [(f.kf, match_t)] if cfg.consistency > 1 else []
        if cfg.consistency > 1 and len(chain) < cfg.consistency - 1:
            return LoopResult(None, cands, verified=(k, inliers), reason="waiting for temporal consistency")
        if self._last_loop_kf is not None and f.kf - self._last_loop_kf <= cfg.min_loop_separation_kf:
            return LoopResult(None, cands, verified=(k, inliers), reason="too close to the last accepted loop")
        self._last_loop_kf = f.kf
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
                or np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) > cfg.max_pose_disagreement_deg):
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
        refinement. Then: LM refinement, inliers, reprojection and image-spread checks.
        """
        cfg = self.cfg
        qi, mi = self._matches(q, m)
        if len(qi) < cfg.min_inliers:
            return None, len(qi), "too few descriptor matches"
        obj = m.p_Rl[mi].astype(np.float64)
        img = q.uv[qi].astype(np.float64)
        if guess_T_m_q is None:
            ok, rvec, tvec, inl = self._ransac(obj, img)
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
        rvec, tvec = cv2.solvePnPRefineLM(obj[inl], img[inl], self._K, None, rvec, tvec)
        proj, _ = cv2.projectPoints(obj, rvec, tvec, self._K, None)
        err = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
        inl = np.flatnonzero(err < cfg.ransac_reprojection_px)
        if len(inl) < cfg.min_inliers:
            return None, len(inl), "too few PnP inliers"
        if float(err[inl].mean()) > cfg.max_mean_reprojection_px:
            return None, len(inl), "reprojection error too large"
        cells = np.unique((np.clip(img[inl, 0] / self.camera.width * 4, 0, 3).astype(int) * 4
                           + np.clip(img[inl, 1] / self.camera.height * 4, 0, 3).astype(int)))
        if len(cells) < cfg.min_inlier_cells:
            return None, len(inl), "inliers cover too little of the image"
        T_Rq_Rm = np.eye(4)
        T_Rq_Rm[:3, :3] = cv2.Rodrigues(rvec)[0]
        T_Rq_Rm[:3, 3] = tvec.reshape(3)
        T_Rm_Rq = np.linalg.inv(T_Rq_Rm)
        T_match_query = self._T_B_Rl @ T_Rm_Rq @ np.linalg.inv(self._T_B_Rl)
        return T_match_query, int(len(inl)), "verified"

    def _ransac(self, obj: np.ndarray, img: np.ndarray) -> tuple[bool, np.ndarray, np.ndarray, np.ndarray | None]:
        """OpenCV's USAC PnP (P3P samples, MSAC score, seeded): (ok, rvec, tvec, (K, 1) inlier indices).

        Measured against ``SOLVEPNP_AP3P`` / ``EPNP`` RANSAC on the candidates of a semi-real V1_01
        run: 2x faster at the same 200 iterations and more candidates reach the inlier minimum.
        """
        p = cv2.UsacParams()
        p.maxIterations = 200
        p.threshold = self.cfg.ransac_reprojection_px
        p.confidence = 0.999
        p.sampler = cv2.SAMPLING_UNIFORM
        p.score = cv2.SCORE_METHOD_MSAC
        p.loMethod = cv2.LOCAL_OPTIM_NULL
        p.randomGeneratorState = self._seed
        try:
            ok, _, rvec, tvec, inl = cv2.solvePnPRansac(obj, img, self._K, None, params=p)
        except cv2.error:
            return False, np.zeros(3), np.zeros(3), None
        return bool(ok), rvec, tvec, inl

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict:
        """Counts and timings [ms] (JSON-serialisable)."""
        return {"keyframes": len(self._kfs), "queries_with_candidates": self.candidates,
                "verified": self.verified, "rejected": self.rejected, "rejections": dict(self.rejections),
                "ms_features": summarize(self.ms_extract), "ms_recognition_verification": summarize(self.ms_query),
                "ms_total": summarize(self.ms_total), "ms_total_cpu": summarize(self.ms_cpu)}
