"""The stereo KLT tracker: raw stereo frames in, :class:`FrameObservations` out.

The temporal KLT runs on the *raw* (distorted) left images; each track keeps its raw pixel
(what KLT follows) and its rectified pixel (what every check and the output use), mapped point
by point (:class:`~vio.frontend.rectify.Rectifier`), which costs far less than rectifying
whole images every frame. Images are rectified only on the frames that need them:
re-detection (corners are found in the rectified left image), stereo frames (both images: the
match runs on rectified images) and keyframes (loop closure describes the left one; it
travels in ``FrameObservations.image_left``).

Per frame: KLT previous -> current raw left image, started at the gyro rotation prediction
``K R_cur_prev K^-1 uv_prev`` plus the track's last parallax flow, with a forward-backward
check -> geometric RANSAC (:class:`OutlierRejection`; PnP against the stereo points of the
last stereo frame) -> end tracks older than ``max_track_age`` -> re-detect in under-filled
grid cells -> keyframe decision -> KLT left -> right stereo match (same-row start at the last
disparity, epipolar, disparity and left-right checks), on keyframes only with
``stereo_on_keyframes_only`` (the default; non-keyframes then carry NaN right pixels) or on
every frame. Every pixel in the output is in the
*rectified* images.

Track history stays here; the backend sees only the per-frame batch.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable
from typing import TypeVar

import numpy as np

from vio.errors import VioError
from vio.frontend.config import FrontendConfig, OutlierRejection
from vio.frontend.features import detect_features
from vio.frontend.keyframes import KeyframeDecision, KeyframeSelector
from vio.frontend.klt import inside, match_brightness, match_stereo, mean_std, track_temporal
from vio.frontend.outliers import (apply_homography, check_with_pose, reject_fundamental, reject_pnp,
                                   reject_rotation_2pt)
from vio.frontend.rectify import Rectifier
from vio.frontend.tracks import Tracks
from vio.geometry import rigid_inverse
from vio.stats import summarize
from vio.warnings import warn
from vio.types import (FrameObservations, RectifiedStereoCamera, StereoFrame, StereoRectification, StereoRig,
                       TrackingStatus)

STAGES = ("decode", "remap", "klt", "ransac", "detect", "stereo", "keyframe", "total")  # decode: deferred right images
T = TypeVar("T")


class StereoTracker:
    """Stereo feature tracker with stable track ids.

    Args:
        rig: calibrated stereo rig (raw cameras, with distortion).
        cfg: frontend parameters.
    """

    def __init__(self, rig: StereoRig, cfg: FrontendConfig | None = None) -> None:
        self.cfg = cfg or FrontendConfig()
        self._rectifier = Rectifier(rig, fast=self.cfg.fast_remap)
        cam = self._rectifier.camera
        self._K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
        self._K_inv = np.linalg.inv(self._K)
        self._R_B_Rl = np.asarray(cam.T_B_Rl)[:3, :3]
        self._size = (cam.width, cam.height)
        self._disp_range = cam.disparity_range(self.cfg.min_depth_m, self.cfg.max_depth_m)
        self._disp_nominal = float(np.sqrt(self._disp_range[0] * self._disp_range[1]))
        self._keyframes = KeyframeSelector(self.cfg, self._K)
        self._next_id = 0
        self._frames_since_detect = self.cfg.redetect_interval  # detect on the first frame
        self._count_after_detect = 0
        # state of the previous frame
        self._img_prev: np.ndarray | None = None  # raw left image
        self._stats_prev: tuple[float, float] | None = None  # its (mean, std) grey level
        self._exposure_warned_ns: int | None = None
        self._left_rect: np.ndarray | None = None  # rectified left image of the current frame, when made
        self._tracks = Tracks.empty()
        self._T_prev_ref: np.ndarray | None = None  # previous camera <- reference camera (last stereo frame)
        # statistics
        self._ms: dict[str, list[float]] = defaultdict(list)  # wall time per stage [ms]
        self._ms_cpu: dict[str, list[float]] = defaultdict(list)  # thread CPU time per stage [ms]
        self._n_tracks: list[int] = []
        self._n_stereo: list[int] = []
        self._n_new: list[int] = []
        self._n_rejected: list[int] = []
        self._n_keyframes = 0
        self._status_counts = {s.value: 0 for s in TrackingStatus}
        self.last_decision: KeyframeDecision | None = None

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
            FrameObservations in rectified pixels; ``image_left`` is the rectified left image on the
            frames that needed it (keyframes, stereo, re-detection), else None (see :meth:`rectify_left`).
        """
        cfg = self.cfg
        laps = _Laps()
        mono = not frame.has_right  # a left image without its right partner: tracked on the left only
        left = self._rectifier.check(frame.left)
        self._left_rect = None
        stats = mean_std(left)  # raw left (mean, std): the exposure check, and the brightness maps
        stats_left = stats if cfg.gain_compensation else None
        self._check_exposure(frame.t_ns, stats[0])
        R_cur_prev = self._camera_rotation(R_Bprev_Bcur)
        laps.lap("remap")

        uv_prev = self._track_temporal(left, R_cur_prev, stats_left)
        laps.lap("klt")
        n_rejected, R_est = self._reject_outliers(uv_prev, R_cur_prev)
        laps.lap("ransac")
        n_new = self._redetect(frame.left, laps)
        laps.lap("detect")
        status = self._status(len(self._tracks))
        decision = self._keyframes.decide(frame.t_ns, self._tracks.ids, self._tracks.uv,
                                          R_est if R_est is not None else R_cur_prev, status is not TrackingStatus.OK,
                                          can_be_keyframe=not mono)
        self.last_decision = decision
        if decision.is_keyframe and self._left_rect is None:  # loop closure describes keyframes
            self._left_rect = laps.timed("remap", lambda: self.rectify_left(frame.left))
        laps.lap("keyframe")
        uv_right = np.full((len(self._tracks), 2), np.nan)
        if not mono and (decision.is_keyframe or not cfg.stereo_on_keyframes_only):
            uv_right = self._match_stereo(frame, decision.is_keyframe, stats_left, laps)
        laps.lap("stereo")
        self._img_prev, self._stats_prev = left, stats

        tracks = self._tracks
        self._record(laps.finish(), len(tracks), int(np.isfinite(uv_right[:, 0]).sum()), n_new, n_rejected,
                     decision.is_keyframe, status)
        return FrameObservations(
            t_ns=int(frame.t_ns), track_ids=tracks.ids.copy(), uv_left=tracks.uv.copy(),
            uv_right=uv_right, is_keyframe=decision.is_keyframe, status=status,
            R_Cprev_Ccur=None if R_est is None else R_est.T.copy(), image_left=self._left_rect,
        )

    def _check_exposure(self, t_ns: int, brightness: float) -> None:
        """Warn (with the frame time, at most once a second) when the image brightness jumps between frames:
        an exposure change, a light switched or the lens covered costs tracks, and the run should say where."""
        if self._stats_prev is None:
            return
        prev = self._stats_prev[0]  # the previous left image's mean grey level
        ratio = (brightness + 1.0) / (prev + 1.0)  # +1 grey level: a black frame is a jump, not a division by 0
        if max(ratio, 1.0 / ratio) <= self.cfg.exposure_jump_ratio:
            return
        if self._exposure_warned_ns is not None and t_ns - self._exposure_warned_ns < 1_000_000_000:
            return
        self._exposure_warned_ns = int(t_ns)
        warn(f"frontend: image brightness changed x{ratio:.2f} (mean grey {prev:.0f} -> {brightness:.0f}) at "
             f"{int(t_ns)} ns: exposure or lighting change, tracking may suffer there", t_ns=int(t_ns))

    def rectify_left(self, image: np.ndarray) -> np.ndarray:
        """The rectified (H, W) uint8 left image of a raw left image (what loop closure describes)."""
        return self._rectifier.remap(image, 0)

    # ------------------------------------------------------------------ steps
    def _camera_rotation(self, R_Bprev_Bcur: np.ndarray | None) -> np.ndarray | None:
        """Checked (3, 3) gyro body rotation prev -> cur  ->  rectified-camera ``R_cur_prev`` (or None)."""
        if R_Bprev_Bcur is None:
            return None
        R_Bprev_Bcur = np.asarray(R_Bprev_Bcur, np.float64)
        if R_Bprev_Bcur.shape != (3, 3) or not np.all(np.isfinite(R_Bprev_Bcur)):
            raise VioError(f"frontend: R_Bprev_Bcur must be a finite 3x3 rotation, got shape {R_Bprev_Bcur.shape}")
        return self.rotation_to_camera(R_Bprev_Bcur)

    def _track_temporal(self, left: np.ndarray, R_cur_prev: np.ndarray | None,
                        stats_left: tuple[float, float] | None) -> np.ndarray:
        """KLT of the tracks from the previous into the current raw left image.

        The start is the gyro rotation prediction plus the track's last parallax flow, both in
        rectified pixels, mapped into the raw image. Keeps the tracks that passed (inside both the
        raw and the rectified image), moved and one frame older; returns their (N, 2) previous
        rectified pixels [px].
        """
        tracks = self._tracks
        if self._img_prev is None or not len(tracks):
            self._tracks = tracks.keep(np.zeros(len(tracks), bool))
            return tracks.uv[:0]
        uv = tracks.uv
        rotated = uv if R_cur_prev is None else apply_homography(self._K @ R_cur_prev @ self._K_inv, uv)
        guess = rotated + tracks.flow if self.cfg.klt_flow_prediction else rotated
        prev = (self._img_prev if stats_left is None
                else match_brightness(self._img_prev, stats_left, self.cfg.gain_min_change, self._stats_prev))
        raw_cur, ok = track_temporal(prev, left, tracks.uv_raw, self._rectifier.to_raw(guess, 0), self.cfg,
                                     self._size, predicted=R_cur_prev is not None,
                                     mature=tracks.age >= 1 if self.cfg.klt_flow_prediction else None)
        idx = np.flatnonzero(ok)
        uv_rect = self._rectifier.to_rect(raw_cur[idx], 0)
        kept = inside(uv_rect, *self._size)
        idx, uv_rect = idx[kept], uv_rect[kept]
        moved = tracks.keep(idx)
        moved.uv_raw, moved.uv = raw_cur[idx], uv_rect
        moved.age, moved.flow = moved.age + 1, uv_rect - rotated[idx]
        self._tracks = moved
        return uv[idx]

    def _reject_outliers(self, uv_prev: np.ndarray, R_cur_prev: np.ndarray | None) -> tuple[int, np.ndarray | None]:
        """Geometric RANSAC of the temporal tracks, then the end of tracks older than ``max_track_age``.

        Returns (number rejected by RANSAC, (3, 3) PnP rotation ``R_cur_prev`` or None).
        """
        tracks = self._tracks
        keep, T_cur_ref, R_est = self._reject(uv_prev, tracks.uv, tracks.p_ref, R_cur_prev)
        n_rejected = int((~keep).sum())
        keep &= tracks.age <= self.cfg.max_track_age
        self._tracks = tracks.keep(keep)
        self._T_prev_ref = T_cur_ref
        return n_rejected, R_est

    def _redetect(self, left_raw: np.ndarray, laps: "_Laps") -> int:
        """New corners in under-filled grid cells of the rectified left image when the track count calls
        for it; returns how many."""
        cfg = self.cfg
        n = len(self._tracks)
        self._frames_since_detect += 1
        if not (n < cfg.redetect_fraction * cfg.max_features and (
                n < cfg.min_tracks_ok
                or n < cfg.redetect_fraction * self._count_after_detect
                or self._frames_since_detect >= cfg.redetect_interval)):
            return 0
        self._left_rect = laps.timed("remap", lambda: self.rectify_left(left_raw))
        new_uv = detect_features(self._left_rect, self._tracks.uv, cfg)
        n_new = len(new_uv)
        if n_new:
            self._tracks = self._tracks.extend(np.arange(self._next_id, self._next_id + n_new, dtype=np.int64),
                                               new_uv, self._rectifier.to_raw(new_uv, 0))
            self._next_id += n_new
        self._frames_since_detect = 0
        self._count_after_detect = len(self._tracks)
        return n_new

    def _status(self, n: int) -> TrackingStatus:
        if n < self.cfg.min_tracks_lost:
            return TrackingStatus.LOST
        if n < self.cfg.min_tracks_ok:
            return TrackingStatus.FEW_FEATURES
        return TrackingStatus.OK

    def _match_stereo(self, frame: StereoFrame, is_keyframe: bool, stats_left: tuple[float, float] | None,
                      laps: "_Laps") -> np.ndarray:
        """Left -> right KLT of the tracks in the rectified images; this frame becomes the PnP reference.

        Returns (N, 2) rectified right pixels [px], NaN where unmatched or not attempted. The images'
        rectification is clocked as ``remap``, the decoding of a deferred right image as ``decode``.
        """
        cfg = self.cfg
        tracks = self._tracks
        if self._left_rect is None:
            self._left_rect = laps.timed("remap", lambda: self.rectify_left(frame.left))
        raw_right = laps.timed("decode", lambda: self._right_image(frame))
        right = laps.timed("remap", lambda: self._rectifier.remap(raw_right, 1))
        known = np.isfinite(tracks.disp)
        # new features start at the median disparity of the matched ones, else at the geometric-mean depth
        fallback = float(np.median(tracks.disp[known])) if known.any() else self._disp_nominal
        guess_d = np.where(known, tracks.disp, fallback)
        # keyframes try every track; other frames skip tracks whose last matches failed, but retry
        # them every stereo_retry_interval frames
        attempt = ((tracks.stereo_fail < cfg.stereo_skip_after_failures)
                   | (tracks.stereo_fail % cfg.stereo_retry_interval == 0) | is_keyframe)
        if stats_left is not None:  # the rectified image's statistics, not the raw one's
            right = match_brightness(right, mean_std(self._left_rect), cfg.gain_min_change)
        uv_right = np.full((len(tracks), 2), np.nan)
        uv_right[attempt] = match_stereo(self._left_rect, right, tracks.uv[attempt], guess_d[attempt],
                                         self._disp_range, cfg, self._size, prior_known=known[attempt])
        matched = np.isfinite(uv_right[:, 0])
        tracks.stereo_fail = np.where(matched, 0, tracks.stereo_fail + 1)
        tracks.disp = np.where(matched, tracks.uv[:, 0] - uv_right[:, 0], tracks.disp)
        tracks.p_ref = np.full((len(tracks), 3), np.nan)
        tracks.p_ref[matched] = self.camera.backproject(tracks.uv[matched], tracks.disp[matched])
        self._T_prev_ref = np.eye(4)
        return uv_right

    def _right_image(self, frame: StereoFrame) -> np.ndarray:
        """The frame's raw right image, read (and so decoded, when deferred) only here: stereo frames need it."""
        right = frame.right
        if right.shape != frame.left.shape:
            raise VioError(f"frontend: left {frame.left.shape} and right {right.shape} images differ in size")
        return self._rectifier.check(right)

    def _record(self, ms: tuple[dict[str, float], dict[str, float]], n_tracks: int, n_stereo: int, n_new: int,
                n_rejected: int, is_keyframe: bool, status: TrackingStatus) -> None:
        for store, laps in zip((self._ms, self._ms_cpu), ms):
            for k, v in laps.items():
                store[k].append(v)
        self._n_tracks.append(n_tracks)
        self._n_stereo.append(n_stereo)
        self._n_new.append(n_new)
        self._n_rejected.append(n_rejected)
        self._n_keyframes += int(is_keyframe)
        self._status_counts[status.value] += 1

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
                        T_cur_prev = T_cur_ref @ rigid_inverse(self._T_prev_ref)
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
        """JSON-serialisable statistics: counts per frame and milliseconds per stage (wall and thread CPU)."""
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
            "cpu_ms_per_stage": {k: summarize(self._ms_cpu.get(k, [])) for k in STAGES},
        }


class _Laps:
    """Milliseconds per stage of one frame, as consecutive laps of two clocks: wall (``perf_counter``)
    and this thread's CPU time (``thread_time``; unlike wall time, not inflated by other processes).

    :meth:`timed` runs a call inside the current lap but books its time to another stage.
    """

    def __init__(self) -> None:
        self.t0 = self.t = (time.perf_counter(), time.thread_time())
        # (wall, cpu); every stage present on every frame, so the per-stage means are per frame
        self.ms: tuple[dict[str, float], dict[str, float]] = tuple({k: 0.0 for k in STAGES[:-1]} for _ in range(2))
        self._booked = (0.0, 0.0)  # time inside the current lap already booked elsewhere [ms]

    def _book(self, stage: str, since: tuple[float, float], minus: tuple[float, float] = (0.0, 0.0)
              ) -> tuple[float, float]:
        now = (time.perf_counter(), time.thread_time())
        dt = ((now[0] - since[0]) * 1e3 - minus[0], (now[1] - since[1]) * 1e3 - minus[1])
        for d, v in zip(self.ms, dt):
            d[stage] = d.get(stage, 0.0) + v
        return dt

    def lap(self, stage: str) -> None:
        self._book(stage, self.t, self._booked)
        self.t, self._booked = (time.perf_counter(), time.thread_time()), (0.0, 0.0)

    def timed(self, stage: str, call: Callable[[], T]) -> T:
        tic = (time.perf_counter(), time.thread_time())
        out = call()
        dt = self._book(stage, tic)
        self._booked = (self._booked[0] + dt[0], self._booked[1] + dt[1])
        return out

    def finish(self) -> tuple[dict[str, float], dict[str, float]]:
        self._book("total", self.t0)
        return self.ms
