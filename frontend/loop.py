"""Loop detection: appearance-based place recognition + geometric verification (OpenCV + numpy).

At every keyframe :class:`LoopDetector` extracts ORB features in the rectified
left image (and the rectified right image, for stereo depth of the left
features: row-constrained descriptor matching, then sub-pixel zero-mean SSD block
matching along the row, ``z = fx * b / disparity``),
turns the left descriptors into a TF-IDF bag of words with the shipped
:class:`~vio.frontend.vocabulary.Vocabulary`, and queries an inverted index of
the earlier keyframes:

1. candidates: keyframes older than ``min_gap_s`` whose L1 BoW score
   (DBoW2: ``1 - |v/|v| - w/|w||_1 / 2``) is at least ``min_score`` and at least
   ``min_relative_score`` times the score of the query against the previous
   keyframe (the "expected" self-similarity); the best ``max_candidates`` are
   verified. The pose estimate is never used: recognition is by appearance only.
2. verification: ratio-test descriptor matching query -> candidate features that
   have stereo depth, ``cv2.solvePnPRansac`` (query pixels vs candidate 3-D
   points), a minimum inlier count, a minimum image spread of the inliers
   (grid cells) and a mean reprojection error check after refinement; then the
   same in reverse (candidate pixels vs query 3-D points), and the two relative
   poses must agree (a pose biased by poor depth on one side rarely does).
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
from vio.frontend.vocabulary import DEFAULT_PATH, Vocabulary
from vio.stats import summarize
from vio.types import LoopConstraint, RectifiedStereoCamera


@dataclass(frozen=True)
class LoopConfig:
    """Loop-closure parameters (EuRoC defaults).

    Attributes:
        enabled: run loop closure at all (``vio run --no-loop-closure`` turns it off).
        worker_thread: run detection in a worker thread, collected at the next keyframe
            (``vio.loopclosure``; deterministic).
        vocabulary: path of the vocabulary ``.npz`` ("" = the shipped one).
        orb_features: ORB features per keyframe image.
        orb_fast_threshold: FAST threshold of the ORB detector.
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
        stereo_refine_radius_px: search radius of the sub-pixel block-matching refinement of the
            descriptor-matched disparity [px].
        stereo_max_row_px: maximum row difference of a left/right ORB match in the rectified pair [px].
        min_depth_m, max_depth_m: depth range of stereo points [m].
        consistency: consecutive keyframes that must verify a consistent match (1: no check).
        consistency_window_s: how close in time [s] the matches of consecutive queries must be.
        max_pose_disagreement_m, max_pose_disagreement_deg: maximum disagreement of the forward
            (query pixels vs match points) and reverse PnP poses [m], [deg].
        min_loop_separation_kf: after an accepted loop, the next this many keyframes accept none
            (they are still verified; fewer, well-spread loop factors).
        sigma_rot_rad, sigma_trans_m: loop constraint standard deviation at ``min_inliers`` inliers,
            scaled by ``sqrt(min_inliers / inliers)``.
    """

    enabled: bool = True
    worker_thread: bool = True
    vocabulary: str = ""
    orb_features: int = 500
    orb_fast_threshold: int = 12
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
    stereo_max_row_px: float = 1.5
    stereo_refine_radius_px: int = 2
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
        if self.orb_features < 50:
            raise ConfigError("loop.orb_features must be >= 50")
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


def extract_orb(orb: cv2.ORB, image: np.ndarray, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """ORB on a uint8 image -> ((N, 2) float32 pixels [px], (N, 32) uint8 descriptors)."""
    kps, desc = orb.detectAndCompute(image, mask)
    if desc is None or not kps:
        return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8)
    return np.array([k.pt for k in kps], np.float32), desc


def refine_disparity(left: np.ndarray, right: np.ndarray, uv: np.ndarray, d0: np.ndarray, radius: int = 2,
                     half: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Sub-pixel disparity by zero-mean SSD block matching along the rectified row.

    Args:
        left, right: rectified (H, W) uint8 images.
        uv: (N, 2) left pixels [px] (rounded to the nearest pixel here).
        d0: (N,) initial disparities [px] (e.g. from descriptor matching).
        radius: integer search radius around ``round(d0)`` [px]; half: patch half size [px].
    Returns:
        ((N, 2) the rounded left pixels the disparities refer to, (N,) disparities [px], NaN where
        the patch leaves the image or the SSD minimum is on the search border).
    """
    h, w = left.shape
    n = len(uv)
    xy = np.round(uv).astype(np.int64)
    di = np.round(d0).astype(np.int64)
    offs = np.arange(-radius, radius + 1)
    x, y = xy[:, 0], xy[:, 1]
    xr_min = x - di - radius - half
    ok = (x - half >= 0) & (x + half < w) & (y - half >= 0) & (y + half < h) & (xr_min >= 0) \
        & (x - di + radius + half < w)
    out = np.full(n, np.nan)
    if not ok.any():
        return xy.astype(np.float64), out
    k = np.flatnonzero(ok)
    g = np.arange(-half, half + 1)
    rows = (y[k, None] + g[None, :])[:, :, None]  # (K, P, 1)
    cols_l = (x[k, None] + g[None, :])[:, None, :]  # (K, 1, P)
    pl = left[rows, cols_l].astype(np.float32)  # (K, P, P)
    pl -= pl.mean(axis=(1, 2), keepdims=True)
    ssd = np.empty((len(k), len(offs)), np.float32)
    for j, o in enumerate(offs):
        cols_r = (x[k] - di[k] - o)[:, None, None] + g[None, None, :]
        pr = right[rows, cols_r].astype(np.float32)
        pr -= pr.mean(axis=(1, 2), keepdims=True)
        ssd[:, j] = ((pl - pr) ** 2).sum(axis=(1, 2))
    best = np.argmin(ssd, axis=1)
    inner = (best > 0) & (best < len(offs) - 1)
    r = np.arange(len(k))
    b = np.clip(best, 1, len(offs) - 2)
    c_m, c_0, c_p = ssd[r, b - 1], ssd[r, b], ssd[r, b + 1]
    den = c_m - 2 * c_0 + c_p
    frac = np.where(den > 0, 0.5 * (c_m - c_p) / np.where(den > 0, den, 1), 0.0)
    d = di[k] + offs[b] + frac
    out[k[inner]] = d[inner]
    return xy.astype(np.float64), out


def make_orb(n_features: int, fast_threshold: int = 12) -> cv2.ORB:
    """The ORB detector used for loop closure (and for training the vocabulary)."""
    return cv2.ORB_create(nfeatures=n_features, scaleFactor=1.2, nlevels=4, edgeThreshold=19,
                          patchSize=19, fastThreshold=fast_threshold)


class InvertedIndex:
    """Word -> keyframes posting lists with TF-IDF weights; L1 scoring (DBoW2)."""

    def __init__(self, num_words: int) -> None:
        self._post_kf: list[list[int]] = [[] for _ in range(num_words)]
        self._post_w: list[list[float]] = [[] for _ in range(num_words)]
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def add(self, kf: int, words: np.ndarray, weights: np.ndarray) -> None:
        for w, x in zip(words.tolist(), weights.tolist()):
            self._post_kf[w].append(kf)
            self._post_w[w].append(x)
        self._n += 1

    def query(self, words: np.ndarray, weights: np.ndarray) -> dict[int, float]:
        """L1 scores in [0, 1] of every indexed keyframe sharing a word with the query."""
        kfs: list[int] = []
        wd: list[float] = []
        wq: list[float] = []
        for w, q in zip(words.tolist(), weights.tolist()):
            post = self._post_kf[w]
            if post:
                kfs += post
                wd += self._post_w[w]
                wq += [q] * len(post)
        if not kfs:
            return {}
        a, b = np.asarray(wq), np.asarray(wd)
        uniq, inv = np.unique(np.asarray(kfs), return_inverse=True)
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
        self._orb = make_orb(self.cfg.orb_features, self.cfg.orb_fast_threshold)
        self._K = np.array([[camera.fx, 0, camera.cx], [0, camera.fy, camera.cy], [0, 0, 1]], np.float64)
        self._T_B_Rl = np.asarray(camera.T_B_Rl, np.float64)
        self._index = InvertedIndex(self.voc.num_words)
        self._kfs: dict[int, KeyframeFeatures] = {}
        self._pending: list[KeyframeFeatures] = []  # not yet old enough to be candidates
        self._prev: KeyframeFeatures | None = None
        self._recent_matches: list[tuple[int, int]] = []  # (query kf, match t_ns) of the last verified queries
        self._last_loop_kf: int | None = None
        self._matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        self._seed = seed
        self.ms_extract: list[float] = []
        self.ms_query: list[float] = []
        self.ms_total: list[float] = []
        self.candidates = 0
        self.verified = 0
        self.rejected = 0
        self.rejections: dict[str, int] = {}

    # ------------------------------------------------------------------ features
    def features(self, kf: int, t_ns: int, left: np.ndarray, right: np.ndarray | None) -> KeyframeFeatures:
        """ORB features, stereo depth and bag of words of one keyframe (rectified uint8 images)."""
        cfg, cam = self.cfg, self.camera
        uv, desc = extract_orb(self._orb, left)
        p = np.full((len(uv), 3), np.nan)
        if right is not None and len(uv):
            uv_r, desc_r = extract_orb(self._orb, right)
            if len(uv_r):
                d_min = cam.fx * cam.baseline_m / cfg.max_depth_m
                d_max = cam.fx * cam.baseline_m / cfg.min_depth_m
                disp = uv[:, None, 0] - uv_r[None, :, 0]
                mask = ((np.abs(uv[:, None, 1] - uv_r[None, :, 1]) <= cfg.stereo_max_row_px)
                        & (disp >= d_min) & (disp <= d_max)).astype(np.uint8)
                knn = self._matcher.knnMatch(desc, desc_r, k=2, mask=mask)
                li, d0 = [], []
                for m in knn:
                    if not m:
                        continue
                    best = m[0]
                    if best.distance > cfg.max_hamming:
                        continue
                    if len(m) > 1 and best.distance > cfg.ratio_test * m[1].distance:
                        continue
                    li.append(best.queryIdx)
                    d0.append(float(uv[best.queryIdx, 0] - uv_r[best.trainIdx, 0]))
                if li:
                    li_a = np.asarray(li)
                    xy, d = refine_disparity(left, right, uv[li_a], np.asarray(d0), cfg.stereo_refine_radius_px)
                    ok = np.isfinite(d) & (d >= d_min) & (d <= d_max)
                    z = cam.fx * cam.baseline_m / d[ok]
                    x, y = xy[ok, 0], xy[ok, 1]
                    p[li_a[ok]] = np.stack([(x - cam.cx) * z / cam.fx, (y - cam.cy) * z / cam.fy, z], axis=1)
        words, weights = self.voc.bow(desc)
        return KeyframeFeatures(kf, int(t_ns), uv, desc, p, words, weights)

    # ------------------------------------------------------------------ main step
    def process(self, kf: int, t_ns: int, left: np.ndarray, right: np.ndarray | None) -> LoopResult:
        """Add keyframe ``kf`` and look for a loop to an older keyframe."""
        tic = time.perf_counter()
        cfg = self.cfg
        f = self.features(kf, t_ns, left, right)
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
        result.ms = (toc - tic) * 1e3
        return result

    def _detect(self, f: KeyframeFeatures) -> LoopResult:
        cfg = self.cfg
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
        """PnP RANSAC both ways: query pixels vs match stereo points, and match pixels vs query points.

        The two relative poses must agree (``max_pose_disagreement_m`` / ``_deg``): a pose biased
        by poor stereo depth on one side, or an aliased match, rarely survives both directions.
        Returns (T_match_query (4, 4) body frame or None, inlier count, rejection reason).
        """
        cfg = self.cfg
        T_mq, n, why = self._pnp(q, m)
        if T_mq is None:
            return None, n, why
        T_qm, n_back, why = self._pnp(m, q)
        if T_qm is None:
            return None, n_back, "reverse PnP failed"
        D = T_mq @ T_qm
        if (np.linalg.norm(D[:3, 3]) > cfg.max_pose_disagreement_m
                or np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))) > cfg.max_pose_disagreement_deg):
            return None, n, "forward and reverse PnP disagree"
        return T_mq, min(n, n_back), "verified"

    def _pnp(self, q: KeyframeFeatures, m: KeyframeFeatures) -> tuple[np.ndarray | None, int, str]:
        """PnP RANSAC of ``q`` pixels against ``m`` stereo points -> (T_m_q body frame or None, inliers, reason)."""
        cfg = self.cfg
        has3d = np.isfinite(m.p_Rl[:, 2])
        if has3d.sum() < cfg.min_inliers or len(q.desc) < cfg.min_inliers:
            return None, 0, "too few stereo points"
        idx3 = np.flatnonzero(has3d)
        knn = self._matcher.knnMatch(q.desc, m.desc[idx3], k=2)
        qi, mi = [], []
        for mm in knn:
            if len(mm) < 2:
                continue
            a, b = mm
            if a.distance <= cfg.max_hamming and a.distance < cfg.ratio_test * b.distance:
                qi.append(a.queryIdx)
                mi.append(idx3[a.trainIdx])
        if len(qi) < cfg.min_inliers:
            return None, len(qi), "too few descriptor matches"
        qi, mi = np.asarray(qi), np.asarray(mi)
        # one match per candidate point (keep the first)
        _, first = np.unique(mi, return_index=True)
        qi, mi = qi[first], mi[first]
        obj = m.p_Rl[mi].astype(np.float64)
        img = q.uv[qi].astype(np.float64)
        cv2.setRNGSeed(self._seed)
        ok, rvec, tvec, inl = cv2.solvePnPRansac(
            obj, img, self._K, None, iterationsCount=200, reprojectionError=cfg.ransac_reprojection_px,
            confidence=0.999, flags=cv2.SOLVEPNP_EPNP)
        if not ok or inl is None or len(inl) < cfg.min_inliers:
            return None, 0 if inl is None else len(inl), "too few PnP inliers"
        inl = inl.reshape(-1)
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

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict:
        """Counts and timings [ms] (JSON-serialisable)."""
        return {"keyframes": len(self._kfs), "queries_with_candidates": self.candidates,
                "verified": self.verified, "rejected": self.rejected, "rejections": dict(self.rejections),
                "ms_features": summarize(self.ms_extract), "ms_recognition_verification": summarize(self.ms_query),
                "ms_total": summarize(self.ms_total)}
