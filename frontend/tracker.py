"""The stereo KLT tracker: raw stereo frames in, :class:`FrameObservations` out.

Per frame: rectify both images (maps computed once) -> KLT previous -> current
left image, started at the gyro rotation prediction ``K R_cur_prev K^-1 uv_prev``
when a rotation is given, with a forward-backward check -> geometric RANSAC
(:class:`OutlierRejection`; PnP against the stereo points of the last stereo frame)
-> end tracks older than ``max_track_age`` -> re-detect in under-filled grid cells
-> keyframe decision -> KLT left -> right stereo match (same-row start, epipolar,
disparity and left-right checks), on every frame, or on keyframes only with
``stereo_on_keyframes_only`` (non-keyframes then carry NaN right pixels). Every pixel
in the output is in the *rectified* images.

Track history stays here; the backend sees only the per-frame batch.
"""

from __future__ import annotations

import time
from collections import defaultdict

import numpy as np

from vio.errors import VioError
from vio.frontend.config import FrontendConfig, OutlierRejection
from vio.frontend.features import detect_features
from vio.frontend.keyframes import KeyframeDecision, KeyframeSelector
from vio.frontend.klt import disparity_range_px, match_brightness, match_stereo, mean_std, track_temporal
from vio.frontend.outliers import (apply_homography, check_with_pose, reject_fundamental, reject_pnp,
                                   reject_rotation_2pt, rotation_homography)
from vio.frontend.rectify import Rectifier
from vio.stats import summarize
from vio.types import (FrameObservations, RectifiedStereoCamera, StereoFrame, StereoRectification, StereoRig,
                       TrackingStatus)

STAGES = ("remap", "klt", "ransac", "detect", "stereo", "keyframe", "total")


class StereoTracker:
    """Stereo feature tracker with stable track ids.

    Args:
        rig: calibrated stereo rig (raw cameras, with distortion).
        cfg: frontend parameters (validated here).
    """

    def __init__(self, rig: StereoRig, cfg: FrontendConfig | None = None) -> None:
        self.cfg = (cfg or FrontendConfig()).validated()
        self._rectifier = Rectifier(rig, fast=self.cfg.fast_remap)
        cam = self._rectifier.camera
        self._K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        self._R_B_Rl = np.asarray(cam.T_B_Rl)[:3, :3]
        self._size = (cam.width, cam.height)
        self._disp_range = disparity_range_px(cam.fx, cam.baseline_m, self.cfg)
        self._disp_nominal = float(np.sqrt(self._disp_range[0] * self._disp_range[1]))
        self._keyframes = KeyframeSelector(self.cfg, self._K)
        self._next_id = 0
        self._frames_since_detect = self.cfg.redetect_interval  # detect on the first frame
        self._count_after_detect = 0
        # state of the previous frame
        self._img_prev = None
        self._ids = np.zeros(0, np.int64)
        self._uv = np.zeros((0, 2), np.float32)
        self._age = np.zeros(0, np.int64)
        self._disp = np.zeros(0)  # last measured disparity [px], NaN where never matched
        self._p_ref = np.zeros((0, 3))  # stereo point in the reference camera [m], NaN where none
        self._stereo_fail = np.zeros(0, np.int64)  # consecutive frames without a stereo match
        self._T_prev_ref: np.ndarray | None = None  # previous camera <- reference camera (last stereo frame)
        # statistics
        self._ms: dict[str, list[float]] = defaultdict(list)
        self._n_tracks: list[int] = []
        self._n_stereo: list[int] = []
        self._n_new: list[int] = []
        self._n_rejected: list[int] = []
        self._n_keyframes = 0
        self._status_counts = {s.value: 0 for s in TrackingStatus}
        self.last_decision: KeyframeDecision | None = None
        self.last_left: np.ndarray | None = None  # the last rectified left image (loop closure describes it)

    # ------------------------------------------------------------------ properties
    @property
    def camera(self) -> RectifiedStereoCamera:
        """The rectified stereo camera all output pixels refer to."""
        return self._rectifier.camera

    @property
    def rectification(self) -> StereoRectification:
        """Rectification rotations, intrinsics and maps (from ``rig.rectify()``)."""
        return self._rectifier.rectification

    def rotation_to_camera(self, R_Bprev_Bcur: np.ndarray) -> np.ndarray:
        """(3, 3) body rotation prev -> cur  ->  (3, 3) ``R_cur_prev`` of the rectified left camera."""
        R_Rprev_Rcur = self._R_B_Rl.T @ np.asarray(R_Bprev_Bcur, np.float64) @ self._R_B_Rl
        return R_Rprev_Rcur.T

    # ------------------------------------------------------------------ main step
    def track(self, frame: StereoFrame, R_Bprev_Bcur: np.ndarray | None = None) -> FrameObservations:
        """Track one stereo frame.

        Args:
            frame: raw (distorted) stereo pair with its timestamp.
            R_Bprev_Bcur: optional (3, 3) body (IMU) rotation from the previous frame to this
                one (gyro-integrated), ``p_Bprev = R_Bprev_Bcur p_Bcur``; seeds KLT and the
                2-point RANSAC.
        Returns:
            FrameObservations in rectified pixels.
        """
        cfg = self.cfg
        t_start = time.perf_counter()
        ms = {}
        t = t_start

        def lap(name: str) -> None:
            nonlocal t
            now = time.perf_counter()
            ms[name] = (now - t) * 1e3
            t = now

        if frame.right.shape != frame.left.shape:
            raise VioError(f"frontend: left {frame.left.shape} and right {frame.right.shape} images differ in size")
        left = self._rectifier.remap(frame.left, 0)
        self.last_left = left
        lap("remap")
        stats_left = mean_std(left) if cfg.gain_compensation else None

        if R_Bprev_Bcur is not None:
            R_Bprev_Bcur = np.asarray(R_Bprev_Bcur, np.float64)
            if R_Bprev_Bcur.shape != (3, 3) or not np.all(np.isfinite(R_Bprev_Bcur)):
                raise VioError(f"frontend: R_Bprev_Bcur must be a finite 3x3 rotation, got shape {R_Bprev_Bcur.shape}")
        R_cur_prev = None if R_Bprev_Bcur is None else self.rotation_to_camera(R_Bprev_Bcur)
        ids, uv, age, disp, p_ref = self._ids, self._uv, self._age, self._disp, self._p_ref
        stereo_fail = self._stereo_fail
        uv_prev_kept = uv
        if self._img_prev is not None and len(ids):
            guess = uv if R_cur_prev is None else apply_homography(
                rotation_homography(self._K, R_cur_prev), uv).astype(np.float32)
            prev = self._img_prev if stats_left is None else match_brightness(self._img_prev, stats_left)
            uv_cur, ok = track_temporal(prev, left, uv, guess, cfg, self._size, predicted=R_cur_prev is not None)
            ids, uv, age, disp, p_ref, uv_prev_kept = ids[ok], uv_cur[ok], age[ok] + 1, disp[ok], p_ref[ok], uv[ok]
            stereo_fail = stereo_fail[ok]
        else:
            ids, uv, age, disp, p_ref = ids[:0], uv[:0], age[:0], disp[:0], p_ref[:0]
            stereo_fail = stereo_fail[:0]
            uv_prev_kept = uv_prev_kept[:0]
        lap("klt")

        keep, T_cur_ref, R_est = self._reject(uv_prev_kept, uv, p_ref, R_cur_prev)
        n_rejected = int((~keep).sum())
        keep &= age <= cfg.max_track_age
        ids, uv, age, disp, p_ref = ids[keep], uv[keep], age[keep], disp[keep], p_ref[keep]
        stereo_fail = stereo_fail[keep]
        self._T_prev_ref = T_cur_ref
        lap("ransac")

        n_new = 0
        self._frames_since_detect += 1
        if len(ids) < cfg.redetect_fraction * cfg.max_features and (
                len(ids) < cfg.min_tracks_ok
                or len(ids) < cfg.redetect_fraction * self._count_after_detect
                or self._frames_since_detect >= cfg.redetect_interval):
            new_uv = detect_features(left, uv, cfg)
            n_new = len(new_uv)
            if n_new:
                new_ids = np.arange(self._next_id, self._next_id + n_new, dtype=np.int64)
                self._next_id += n_new
                ids = np.concatenate([ids, new_ids])
                uv = np.concatenate([uv, new_uv.astype(np.float32)])
                age = np.concatenate([age, np.zeros(n_new, np.int64)])
                disp = np.concatenate([disp, np.full(n_new, np.nan)])
                p_ref = np.concatenate([p_ref, np.full((n_new, 3), np.nan)])
                stereo_fail = np.concatenate([stereo_fail, np.zeros(n_new, np.int64)])
            self._frames_since_detect = 0
            self._count_after_detect = len(ids)
        lap("detect")

        n = len(ids)
        if n < cfg.min_tracks_lost:
            status = TrackingStatus.LOST
        elif n < cfg.min_tracks_ok:
            status = TrackingStatus.FEW_FEATURES
        else:
            status = TrackingStatus.OK
        decision = self._keyframes.decide(frame.t_ns, ids, uv, R_est if R_est is not None else R_cur_prev,
                                          status is not TrackingStatus.OK)
        self.last_decision = decision
        lap("keyframe")

        uv_right = np.full((n, 2), np.nan)
        right_remap_ms = 0.0
        if decision.is_keyframe or not cfg.stereo_on_keyframes_only:
            t_remap = time.perf_counter()
            right = self._rectifier.remap(frame.right, 1)  # only needed here
            right_remap_ms = (time.perf_counter() - t_remap) * 1e3
            known = np.isfinite(disp)
            # new features start at the median disparity of the matched ones, else at the geometric-mean depth
            fallback = float(np.median(disp[known])) if known.any() else self._disp_nominal
            guess_d = np.where(known, disp, fallback)
            # keyframes try every track; other frames skip tracks whose last matches failed, but retry
            # them every stereo_retry_interval frames
            attempt = ((stereo_fail < cfg.stereo_skip_after_failures)
                       | (stereo_fail % cfg.stereo_retry_interval == 0) | decision.is_keyframe)
            right_matched = right if stats_left is None else match_brightness(right, stats_left)
            uv_right[attempt] = match_stereo(left, right_matched, uv[attempt], guess_d[attempt], self._disp_range,
                                             cfg, self._size, prior_known=known[attempt])
            matched = np.isfinite(uv_right[:, 0])
            stereo_fail = np.where(matched, 0, stereo_fail + 1)
            disp = np.where(matched, uv[:, 0] - uv_right[:, 0], disp)
            # this frame becomes the PnP reference: its stereo points, pose identity
            p_ref = np.full((n, 3), np.nan)
            p_ref[matched] = self.camera.backproject(uv[matched], disp[matched])
            self._T_prev_ref = np.eye(4)
        lap("stereo")
        ms["stereo"] -= right_remap_ms
        ms["remap"] += right_remap_ms

        self._img_prev, self._ids, self._uv, self._age, self._disp, self._p_ref = left, ids, uv, age, disp, p_ref
        self._stereo_fail = stereo_fail
        ms["total"] = (time.perf_counter() - t_start) * 1e3
        for k, v in ms.items():
            self._ms[k].append(v)
        self._n_tracks.append(n)
        self._n_stereo.append(int(np.isfinite(uv_right[:, 0]).sum()))
        self._n_new.append(n_new)
        self._n_rejected.append(n_rejected)
        self._n_keyframes += int(decision.is_keyframe)
        self._status_counts[status.value] += 1
        return FrameObservations(
            t_ns=int(frame.t_ns), track_ids=ids.copy(), uv_left=uv.astype(np.float64), uv_right=uv_right,
            is_keyframe=decision.is_keyframe, status=status,
            R_Cprev_Ccur=None if R_est is None else R_est.T.copy(),
        )

    # ------------------------------------------------------------------ helpers

    def _reject(self, uv_prev: np.ndarray, uv_cur: np.ndarray, p_ref: np.ndarray, R_cur_prev: np.ndarray | None
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Geometric check of the temporal tracks.

        Args:
            uv_prev, uv_cur: (N, 2) previous / current rectified left pixels [px].
            p_ref: (N, 3) stereo points in the reference (last stereo) camera [m], NaN if none.
            R_cur_prev: (3, 3) gyro rotation previous -> current camera, or None.
        Returns:
            ((N,) inlier mask, (4, 4) T_cur_ref from PnP or None, (3, 3) PnP R_cur_prev or None).
        """
        cfg = self.cfg
        n = len(uv_cur)
        mode = cfg.outlier_rejection
        if n == 0 or mode is OutlierRejection.NONE:
            return np.ones(n, bool), None, None
        thr = cfg.ransac_threshold_px
        if mode is OutlierRejection.ROTATION_2PT and R_cur_prev is not None:
            return reject_rotation_2pt(uv_prev, uv_cur, self._K, R_cur_prev, thr), None, None
        if mode is OutlierRejection.PNP:
            has3d = np.isfinite(p_ref[:, 0])
            if has3d.sum() >= 6:
                inl, R, tvec = reject_pnp(p_ref[has3d], uv_cur[has3d], self._K, thr, cfg.ransac_confidence,
                                          cfg.ransac_max_iterations)
                if R is not None:
                    T_cur_ref = np.eye(4)
                    T_cur_ref[:3, :3], T_cur_ref[:3, 3] = R, tvec
                    keep = np.ones(n, bool)
                    keep[has3d] = inl
                    R_est = None
                    if self._T_prev_ref is not None:
                        T_cur_prev = T_cur_ref @ np.linalg.inv(self._T_prev_ref)
                        R_est = T_cur_prev[:3, :3]
                        if (~has3d).any():
                            keep[~has3d] = check_with_pose(uv_prev[~has3d], uv_cur[~has3d], self._K, R_est,
                                                           T_cur_prev[:3, 3], thr, cfg.min_depth_m)
                    return keep, T_cur_ref, R_est
        # FUNDAMENTAL, or a fallback when the chosen model lacks its inputs
        keep = reject_fundamental(uv_prev, uv_cur, thr, cfg.ransac_confidence, cfg.ransac_max_iterations)
        return keep, None, None

    # ------------------------------------------------------------------ statistics
    def stats(self) -> dict:
        """JSON-serialisable statistics: counts per frame and milliseconds per stage."""
        frames = len(self._n_tracks)


        return {
            "frames": frames,
            "keyframes": self._n_keyframes,
            "features_per_frame": list(self._n_tracks),
            "stereo_matches_per_frame": list(self._n_stereo),
            "new_features_per_frame": list(self._n_new),
            "rejected_per_frame": list(self._n_rejected),
            "status_counts": dict(self._status_counts),
            "ms_per_stage": {k: summarize(self._ms.get(k, [])) for k in STAGES},
        }
