"""Frontend parameters (one frozen dataclass, EuRoC defaults).

Units are in the names: ``_px`` pixels of the *rectified* images, ``_m`` metres,
``_s`` seconds. Modes are enums. :func:`vio.configtools.from_mapping` fills it
from YAML. Ranges are checked in ``__post_init__``, so an invalid configuration cannot
be built at all; the error is one ConfigError naming the dotted key
(:func:`vio.configtools.require`, the validation helper of every config).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from vio.configtools import require


class Detector(enum.Enum):
    """Corner detector used for (re-)detection."""

    SHI_TOMASI = "shi_tomasi"  # cv2.goodFeaturesToTrack (min-eigenvalue score)
    FAST = "fast"  # cv2.FastFeatureDetector + per-cell best response


class OutlierRejection(enum.Enum):
    """Geometric check of the temporal (previous -> current) tracks."""

    NONE = "none"
    FUNDAMENTAL = "fundamental"  # cv2.findFundamentalMat RANSAC on rectified pixels (8-point)
    ROTATION_2PT = "rotation_2pt"  # 2-point RANSAC on the translation, rotation known from the gyro
    PNP = "pnp"  # cv2.solvePnPRansac on the previous frame's stereo-triangulated points


@dataclass(frozen=True)
class FrontendConfig:
    """Parameters of :class:`vio.frontend.tracker.StereoTracker`.

    Attributes (rectified-image pixels unless stated):
        detector: corner detector for new features.
        grid_cols, grid_rows: bucketing grid over the image.
        max_features: target number of tracks; each cell holds at most
            ``ceil(max_features / (grid_cols * grid_rows))`` of them.
        min_distance_px: no new corner closer than this to any track or other new corner.
        quality_level: Shi-Tomasi relative quality threshold.
        fast_threshold: FAST intensity threshold [grey levels].
        border_px: corners are not detected this close to the image border.
        redetect_fraction: re-detect when fewer than ``redetect_fraction * max_features`` tracks remain and
            either fewer than ``min_tracks_ok`` remain, the count fell below ``redetect_fraction`` of the
            count after the last detection, or ``redetect_interval`` frames have passed (so a poor image
            is not re-scanned every frame).
        redetect_interval: see above [frames].
        max_track_age: a track older than this many frames is ended (its landmark gets a fresh id).
        klt_window_px: temporal KLT window side (odd).
        klt_levels: pyramid levels above the base image (2 -> 3 images) of the temporal KLT. Two suffice
            with the gyro + parallax-flow start; one lost accuracy on the synthetic benchmark.
        klt_backward_levels: pyramid levels of the backward (forward-backward check) pass when a gyro
            prediction seeds it (it then starts about as close to its answer as the forward pass did).
        klt_backward_window_px: KLT window side of that backward pass (odd). The pass only checks the
            forward answer (it fails 0.1-0.3 % of the tracks); a window of 11 costs 0.3 ms per frame less than
            15 and flips 0.1-0.2 % of the check's decisions.
        klt_flow_prediction: start the temporal KLT at the gyro rotation prediction plus the track's last
            parallax flow (its image motion beyond the rotation), not at the rotation prediction alone.
        klt_tracked_levels: pyramid levels of the temporal KLT for tracks started at that full prediction
            (gyro and a flow of their own: seen in two frames before); new tracks use ``klt_levels``. 1
            (two images) lands them within 0.006 px (99th percentile) of the 3-level answer and saves
            0.3-0.4 ms per frame. 0 (the base image alone) saves 1.2 ms but the odometry drifted more on
            the synthetic benchmarks (ATE without loop closure +20 to +60 %).
        klt_retry_fraction: with ``klt_tracked_levels`` below ``klt_levels``: when more than this fraction
            of those tracks fail (a sudden change of motion the prediction missed), the failed ones are
            tracked again on ``klt_levels``.
        klt_max_iterations, klt_epsilon: KLT termination criteria.
        fb_max_error_px: forward-backward (cur -> prev) round-trip error limit.
        stereo_window_px: KLT window side of the stereo match (odd; 11 left the real EuRoC matches
            less well row-aligned: 95th percentile |v_left - v_right| 1.0 px against 0.83 px).
        stereo_levels: pyramid levels above the base image of the stereo match of tracks without a
            known disparity (and of the left-right check): the search starts at a guess anywhere in
            the 2-160 px disparity range (two levels gave wrong matches in a rendered room).
        stereo_tracked_levels: the same for tracks whose disparity is known from an earlier match (the
            search starts near its answer).
        stereo_on_keyframes_only: match stereo on the frontend's keyframes only (the backend uses stereo
            at keyframes only); non-keyframes then carry NaN right pixels and PnP uses the last
            keyframe's stereo points. The backend's own keyframes: its time-gap backstop (this
            ``kf_max_gap_s``, handed over by the pipeline) is measured from a keyframe at least as
            recent, so it does not fire between frontend keyframes; its
            initialisation frame may lack stereo, and its landmarks then start at the next keyframes
            (no accuracy loss measured on the benchmarks).
        stereo_skip_after_failures: on non-keyframes, a track whose last this many stereo matches failed
            (occluded, outside the right image, ambiguous) is only retried every ``stereo_retry_interval``
            frames; keyframes always try every track.
        stereo_retry_interval: see above [frames].
        stereo_prior_tolerance_px: a tracked point whose new disparity is within this of its previous
            one skips the right -> left check.
        stereo_max_dv_px: epipolar check |v_left - v_right| of a stereo match.
        min_depth_m, max_depth_m: accepted stereo depth range, the one home of it: the disparity range
            of the stereo match is ``RectifiedStereoCamera.disparity_range(min_depth_m, max_depth_m)``,
            every right pixel handed out lies in it (loop closure and the backend rely on that), and
            ``min_depth_m`` bounds the motion of depth-less tracks in the PnP check.
        stereo_lr_check: re-track right -> left and require a round-trip error below ``stereo_lr_max_error_px``.
        stereo_lr_max_error_px: see above.
        outlier_rejection: geometric RANSAC model for temporal tracks.
        ransac_threshold_px: RANSAC inlier threshold (reprojection / epipolar distance).
        ransac_confidence: RANSAC success probability.
        ransac_max_iterations: RANSAC iteration cap.
        kf_min_parallax_px: keyframe when the median rotation-compensated parallax since the last keyframe exceeds this.
        kf_min_tracked_fraction: keyframe when fewer than this fraction of the last keyframe's tracks survive.
        kf_max_gap_s: keyframe when this long has passed since the last keyframe: the one home of the keyframe
            time gap (the pipeline hands it to the backend, which also bounds its IMU-only propagation by it).
        kf_min_gap_frames: frames between keyframes at least (parallax/fraction rules only; the first frame and
            tracking trouble always make a keyframe).
        min_tracks_ok: fewer tracks -> status FEW_FEATURES (and a keyframe).
        min_tracks_lost: fewer tracks -> status LOST.
        gain_compensation: before KLT, map the right image (stereo) and the previous image
            (temporal) onto the grey-level mean and std of the current left image.
        exposure_jump_ratio: a left image whose mean brightness differs from the previous one's by more than
            this factor (either way) is reported as an exposure or lighting change, with its time (a warning,
            at most one a second).
        gain_min_change: skip that map when it would move no grey level by this much or more [grey levels]
            (0: always apply it).
        fast_remap: convert the rectification maps to fixed point CV_16SC2 (1/32 px steps; measured slower than
            float maps with OpenCV 5.1 on x86, so off by default).
    """

    detector: Detector = Detector.FAST
    grid_cols: int = 8
    grid_rows: int = 6
    max_features: int = 240
    min_distance_px: float = 15.0
    quality_level: float = 0.01
    fast_threshold: int = 10
    border_px: int = 8
    redetect_fraction: float = 0.9
    redetect_interval: int = 5
    max_track_age: int = 400
    klt_window_px: int = 15
    klt_levels: int = 2
    klt_backward_levels: int = 0
    klt_backward_window_px: int = 11
    klt_flow_prediction: bool = True
    klt_tracked_levels: int = 1
    klt_retry_fraction: float = 0.2
    stereo_levels: int = 3
    stereo_tracked_levels: int = 1
    klt_max_iterations: int = 10
    klt_epsilon: float = 0.03
    fb_max_error_px: float = 0.7
    stereo_window_px: int = 15
    stereo_on_keyframes_only: bool = True
    stereo_skip_after_failures: int = 2
    stereo_retry_interval: int = 5
    stereo_prior_tolerance_px: float = 1.0
    stereo_max_dv_px: float = 1.5
    min_depth_m: float = 0.3
    max_depth_m: float = 20.0
    stereo_lr_check: bool = True
    stereo_lr_max_error_px: float = 1.0
    outlier_rejection: OutlierRejection = OutlierRejection.PNP
    ransac_threshold_px: float = 1.5
    ransac_confidence: float = 0.999
    ransac_max_iterations: int = 200
    kf_min_parallax_px: float = 25.0
    kf_min_tracked_fraction: float = 0.6
    kf_max_gap_s: float = 0.5
    kf_min_gap_frames: int = 1
    min_tracks_ok: int = 40
    min_tracks_lost: int = 10
    gain_compensation: bool = True
    gain_min_change: float = 1.0
    exposure_jump_ratio: float = 1.25
    fast_remap: bool = False

    def __post_init__(self) -> None:
        # range checks at construction (YAML, code, dataclasses.replace alike): ConfigError naming the key
        s = "frontend"
        require(s, self, ("grid_cols", "grid_rows", "max_features", "max_track_age", "klt_max_iterations",
                          "ransac_max_iterations", "redetect_interval", "stereo_retry_interval", "fast_threshold"),
                lambda v: v > 0, "positive")
        require(s, self, ("min_distance_px", "quality_level", "fb_max_error_px", "stereo_max_dv_px", "min_depth_m",
                          "stereo_lr_max_error_px", "stereo_prior_tolerance_px", "ransac_threshold_px",
                          "klt_epsilon", "kf_max_gap_s"), lambda v: v > 0, "> 0")
        require(s, self, ("klt_window_px", "klt_backward_window_px", "stereo_window_px"),
                lambda v: v % 2 == 1 and v >= 3, "odd and >= 3")
        require(s, self, ("klt_levels", "klt_backward_levels", "klt_tracked_levels", "stereo_levels",
                          "stereo_tracked_levels",
                          "gain_min_change",
                          "border_px", "kf_min_gap_frames",
                          "stereo_skip_after_failures"), lambda v: v >= 0, ">= 0")
        require(s, self, ("redetect_fraction", "kf_min_tracked_fraction", "ransac_confidence", "klt_retry_fraction"),
                lambda v: 0.0 <= v <= 1.0, "in [0, 1]")
        require(s, self, ("exposure_jump_ratio",), lambda v: v > 1.0, "> 1")
        require(s, self, ("max_depth_m",), lambda v: v > self.min_depth_m, f"> min_depth_m ({self.min_depth_m})")
        require(s, self, ("min_tracks_lost",), lambda v: v <= self.min_tracks_ok,
                f"<= min_tracks_ok ({self.min_tracks_ok})")

    @property
    def max_per_cell(self) -> int:
        """Most tracks one grid cell may hold."""
        cells = self.grid_cols * self.grid_rows
        return -(-self.max_features // cells)
