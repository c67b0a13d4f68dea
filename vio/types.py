"""Small typed data passed between the stages of vio.

Conventions (the whole package follows them):

* Timestamps are ``int64`` nanoseconds; seconds appear only in file formats.
* ``T_A_B`` is a 4x4 homogeneous transform mapping B-coordinates into frame A,
  so ``T_W_C = T_W_B @ T_B_C``. ``p_A_X`` is the position of X in frame A.
* The body frame ``B`` is the IMU frame. EuRoC's ``T_BS`` is sensor -> body,
  i.e. ``T_B_S``.
* Quaternion order is always in the name: ``_xyzw`` (TUM, scipy) or ``_wxyz``
  (EuRoC csv, GTSAM constructors).

Sensor models use OpenCV underneath; ``cv2`` is imported lazily inside the
methods so the kernel stays importable (and cheap) everywhere.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import VioError


def _as_transform(T: Any, name: str) -> np.ndarray:
    """Validate a 4x4 SE(3) matrix and return it as float64 (read-only)."""
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise VioError(f"{name}: expected a 4x4 transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise VioError(f"{name}: transform contains NaN or inf")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise VioError(f"{name}: last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise VioError(f"{name}: rotation part is not orthonormal with det +1")
    T.setflags(write=False)
    return T


def _frozen(a: Any, dtype: Any, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=dtype)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise VioError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    arr.setflags(write=False)
    return arr


# ----------------------------------------------------------------------------- cameras


class DistortionModel(enum.Enum):
    """Lens distortion models of the EuRoC / Kalibr ``sensor.yaml``."""

    NONE = "none"
    RADTAN = "radial-tangential"  # k1 k2 p1 p2 (OpenCV plumb-bob with k3 = 0)
    EQUIDISTANT = "equidistant"  # k1 k2 k3 k4 (OpenCV fisheye)


# Rectified pinhole of a fisheye rig: 110 degrees across (TUM-VI: f = 179 px, 94 % of the lens's 191 px at the
# centre, so the centre keeps its resolution; the border, 55 degrees off-axis, is stretched ~3x radially, the
# corners ~5x; every rectified pixel sees through the lens, well inside its ~190-degree image circle).
FISHEYE_RECTIFIED_HFOV_DEG = 110.0


@dataclass(frozen=True)
class CameraModel:
    """Pinhole camera with optional distortion.

    Attributes:
        width, height: image size [px].
        fx, fy, cx, cy: intrinsics [px].
        distortion_model: which model ``distortion`` holds.
        distortion: (4,) coefficients (radtan: k1 k2 p1 p2; equidistant: k1..k4).
        T_B_C: (4, 4) camera -> body transform (EuRoC ``T_BS``) [m].
        rate_hz: nominal frame rate [Hz].
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: DistortionModel = DistortionModel.NONE
    distortion: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0)
    T_B_C: np.ndarray = field(default_factory=lambda: np.eye(4))
    rate_hz: float = 20.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_B_C", _as_transform(self.T_B_C, "camera T_B_C"))
        object.__setattr__(self, "distortion", tuple(float(d) for d in self.distortion))
        if self.width <= 0 or self.height <= 0:
            raise VioError(f"camera: image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise VioError(f"camera: focal lengths must be positive, got fx={self.fx} fy={self.fy}")
        if len(self.distortion) != 4:
            raise VioError(f"camera: expected 4 distortion coefficients, got {len(self.distortion)}")

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsic matrix [px]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist_coeffs(self) -> np.ndarray:
        """(4,) distortion coefficients in OpenCV's order for this model."""
        if self.distortion_model is DistortionModel.NONE:
            return np.zeros(4)
        return np.asarray(self.distortion, dtype=np.float64)

    def project(self, p_C: np.ndarray) -> np.ndarray:
        """Project points in the camera frame.

        Args:
            p_C: (N, 3) points in the camera frame [m], z > 0.
        Returns:
            (N, 2) distorted pixel coordinates [px].
        """
        p_C = np.asarray(p_C, dtype=np.float64).reshape(-1, 3)
        xy = p_C[:, :2] / p_C[:, 2:3]
        return self.distort_normalized(xy)

    def distort_normalized(self, xy: np.ndarray) -> np.ndarray:
        """Map (N, 2) normalised undistorted coordinates to (N, 2) distorted pixels [px]."""
        import cv2

        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 0:
            return np.zeros((0, 2))
        pts = np.hstack([xy, np.ones((len(xy), 1))]).reshape(-1, 1, 3)
        zero = np.zeros(3)
        if self.distortion_model is DistortionModel.EQUIDISTANT:
            uv, _ = cv2.fisheye.projectPoints(pts, zero, zero, self.K, self.dist_coeffs)
        else:
            uv, _ = cv2.projectPoints(pts, zero, zero, self.K, self.dist_coeffs)
        return uv.reshape(-1, 2)

    def undistort_points(self, uv: np.ndarray) -> np.ndarray:
        """Map (N, 2) distorted pixels [px] to (N, 2) normalised undistorted coordinates."""
        import cv2

        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 1, 2)
        if len(uv) == 0:
            return np.zeros((0, 2))
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        if self.distortion_model is DistortionModel.EQUIDISTANT:
            xy = cv2.fisheye.undistortPoints(uv, self.K, self.dist_coeffs, criteria=criteria)
        else:
            xy = cv2.undistortPoints(uv, self.K, self.dist_coeffs, None, None, None, criteria)
        return xy.reshape(-1, 2)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Map (N, 2) distorted pixels [px] to (N, 3) unit bearing vectors in the camera frame.

        Equidistant: valid at any off-axis angle the lens polynomial reaches, 90 degrees and beyond
        (a TUM-VI image corner is ~115 degrees off-axis; there the ray has z <= 0).
        """
        if self.distortion_model is DistortionModel.EQUIDISTANT:
            return self._unproject_equidistant(uv)
        xy = self.undistort_points(uv)
        rays = np.hstack([xy, np.ones((len(xy), 1))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def _unproject_equidistant(self, uv: np.ndarray) -> np.ndarray:
        """Kannala-Brandt inverse: the off-axis angle theta solving ``theta_d = theta (1 + k1 theta^2 + ...
        + k4 theta^8)`` by Newton steps. ``cv2.fisheye.undistortPoints`` cannot give these rays: it returns
        points on the z = 1 plane and clamps theta_d at pi/2, so rays at or past 90 degrees come out flipped."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        a = (uv[:, 0] - self.cx) / self.fx
        b = (uv[:, 1] - self.cy) / self.fy
        theta_d = np.hypot(a, b)
        k1, k2, k3, k4 = self.distortion
        theta = theta_d.copy()
        for _ in range(30):
            t2 = theta * theta
            step = (theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4)))) - theta_d) / (
                1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4))))
            theta -= step
            if len(step) == 0 or np.abs(step).max() < 1e-15:
                break
        s = np.sin(theta) / np.maximum(theta_d, 1e-300)
        rays = np.stack([a * s, b * s, np.cos(theta)], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)


@dataclass(frozen=True)
class StereoRectification:
    """Rectified stereo geometry (from ``cv2.stereoRectify``).

    Attributes:
        R_left, R_right: (3, 3) rotations mapping original camera coordinates into
            the rectified camera frames (``R_Rl_Cl``, ``R_Rr_Cr``).
        K: (3, 3) common intrinsics of both rectified images [px].
        baseline_m: distance between the optical centres [m]; right = left + b x.
        map_left, map_right: (x-map, y-map) float32 (H, W) pairs for ``cv2.remap``.
    """

    R_left: np.ndarray
    R_right: np.ndarray
    K: np.ndarray
    baseline_m: float
    map_left: tuple[np.ndarray, np.ndarray]
    map_right: tuple[np.ndarray, np.ndarray]


@dataclass(frozen=True)
class RectifiedStereoCamera:
    """The ideal (rectified, undistorted) stereo camera the backend works with.

    Both rectified images share ``fx, fy, cx, cy``; a point at depth z in the
    rectified left frame has disparity ``u_left - u_right = fx * baseline_m / z``.

    Attributes:
        fx, fy, cx, cy: rectified intrinsics [px].
        baseline_m: stereo baseline [m] (> 0).
        T_B_Rl: (4, 4) rectified-left-camera -> body transform [m].
        width, height: rectified image size [px].
    """

    fx: float
    fy: float
    cx: float
    cy: float
    baseline_m: float
    T_B_Rl: np.ndarray
    width: int
    height: int

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_B_Rl", _as_transform(self.T_B_Rl, "rectified camera T_B_Rl"))
        if not (self.baseline_m > 0 and self.fx > 0 and self.fy > 0):
            raise VioError("rectified stereo camera: baseline and focal lengths must be positive")

    def backproject(self, uv: np.ndarray, disparity: np.ndarray) -> np.ndarray:
        """Stereo points: (N, 2) rectified left pixels [px] and (N,) disparities ``u_left - u_right``
        [px] -> (N, 3) points in the rectified left camera [m]."""
        z = self.fx * self.baseline_m / disparity
        return np.stack([(uv[:, 0] - self.cx) * z / self.fx, (uv[:, 1] - self.cy) * z / self.fy, z], axis=1)

    def disparity(self, depth_m: float) -> float:
        """Disparity ``u_left - u_right`` [px] of a point at depth ``depth_m`` [m]: ``fx * baseline_m / z``."""
        return self.fx * self.baseline_m / depth_m

    def disparity_range(self, min_depth_m: float, max_depth_m: float) -> tuple[float, float]:
        """(min, max) disparity [px] of the points between ``max_depth_m`` and ``min_depth_m`` [m] in front of
        the rectified left camera."""
        return self.disparity(max_depth_m), self.disparity(min_depth_m)


@dataclass(frozen=True)
class StereoRig:
    """Two calibrated cameras on one body. ``left`` is cam0, ``right`` is cam1."""

    left: CameraModel
    right: CameraModel

    def __post_init__(self) -> None:
        if (self.left.width, self.left.height) != (self.right.width, self.right.height):
            raise VioError("stereo rig: left and right image sizes differ")

    @property
    def T_Cl_Cr(self) -> np.ndarray:
        """(4, 4) right-camera -> left-camera transform [m]."""
        return np.linalg.inv(self.left.T_B_C) @ self.right.T_B_C

    @property
    def baseline_m(self) -> float:
        """Distance between the two optical centres [m]."""
        return float(np.linalg.norm(self.T_Cl_Cr[:3, 3]))

    def rectify(self, alpha: float = 0.0) -> StereoRectification:
        """Compute rectification rotations, common intrinsics and remap tables.

        ``alpha`` is OpenCV's free-scaling parameter (0: only valid pixels) for radtan rigs; an equidistant
        (fisheye) rig is rectified to the pinhole of :meth:`_fisheye_pinhole`.
        """
        import cv2

        size = (self.left.width, self.left.height)
        T_Cr_Cl = np.linalg.inv(self.T_Cl_Cr)
        R, t = T_Cr_Cl[:3, :3].copy(), T_Cr_Cl[:3, 3].reshape(3, 1).copy()
        if self.left.distortion_model is DistortionModel.EQUIDISTANT:
            R1, R2, P1, P2, _ = cv2.fisheye.stereoRectify(
                self.left.K, self.left.dist_coeffs, self.right.K, self.right.dist_coeffs,
                size, R, t, flags=cv2.CALIB_ZERO_DISPARITY, balance=alpha,
            )
            P1, P2 = self._fisheye_pinhole(R1, R2, float(-P2[0, 3] / P2[0, 0]))
            init = cv2.fisheye.initUndistortRectifyMap
        else:
            R1, R2, P1, P2, *_ = cv2.stereoRectify(
                self.left.K, self.left.dist_coeffs, self.right.K, self.right.dist_coeffs,
                size, R, t, flags=cv2.CALIB_ZERO_DISPARITY, alpha=alpha,
            )
            init = cv2.initUndistortRectifyMap
        maps = []
        for cam, Ri, Pi in ((self.left, R1, P1), (self.right, R2, P2)):
            maps.append(init(cam.K, cam.dist_coeffs, Ri, Pi[:3, :3], size, cv2.CV_32FC1))
        return StereoRectification(
            R_left=R1, R_right=R2, K=P1[:3, :3].copy(), baseline_m=float(-P2[0, 3] / P2[0, 0]),
            map_left=(maps[0][0], maps[0][1]), map_right=(maps[1][0], maps[1][1]),
        )

    def _fisheye_pinhole(self, R1: np.ndarray, R2: np.ndarray, baseline_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(3, 4) rectified projections ``P1, P2`` of a fisheye pair: raw image size, centred principal point,
        horizontal field of view ``FISHEYE_RECTIFIED_HFOV_DEG`` (less if a lens sees less across its image).

        OpenCV's balance / fov_scale fit the focal length to the undistorted image border, which for a lens that
        sees ~80 degrees off-axis there collapses it (62 px for TUM-VI's 191 px lens: the image centre would lose
        two thirds of its resolution) and shifts the principal point off-centre; only the rotations are kept.
        """
        w, h = self.left.width, self.left.height
        half = np.radians(0.5 * FISHEYE_RECTIFIED_HFOV_DEG)
        for cam, Ri in ((self.left, R1), (self.right, R2)):
            rays = cam.unproject(np.array([[0.0, cam.cy], [w - 1.0, cam.cy]])) @ np.asarray(Ri).T
            half = min(half, float(np.arctan2(np.abs(rays[:, 0]), rays[:, 2]).min()))
        f = 0.5 * w / np.tan(half)
        P1 = np.array([[f, 0.0, 0.5 * (w - 1), 0.0], [0.0, f, 0.5 * (h - 1), 0.0], [0.0, 0.0, 1.0, 0.0]])
        P2 = P1.copy()
        P2[0, 3] = -f * baseline_m
        return P1, P2

    def rectified_camera(self, rect: StereoRectification) -> RectifiedStereoCamera:
        """The ideal stereo camera of a rectification of this rig (what the backend needs)."""
        T_Cl_Rl = np.eye(4)
        T_Cl_Rl[:3, :3] = np.asarray(rect.R_left).T
        K = rect.K
        return RectifiedStereoCamera(
            fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
            baseline_m=rect.baseline_m, T_B_Rl=self.left.T_B_C @ T_Cl_Rl,
            width=self.left.width, height=self.left.height,
        )


# ----------------------------------------------------------------------------- IMU


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (EuRoC / Kalibr ``sensor.yaml``).

    Attributes:
        gyro_noise_density: white noise [rad / s / sqrt(Hz)].
        gyro_random_walk: bias diffusion [rad / s^2 / sqrt(Hz)].
        acc_noise_density: white noise [m / s^2 / sqrt(Hz)].
        acc_random_walk: bias diffusion [m / s^3 / sqrt(Hz)].
        rate_hz: nominal sample rate [Hz].
        T_B_S: (4, 4) IMU -> body transform (identity for EuRoC: body = IMU).
    """

    gyro_noise_density: float
    gyro_random_walk: float
    acc_noise_density: float
    acc_random_walk: float
    rate_hz: float = 200.0
    T_B_S: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_B_S", _as_transform(self.T_B_S, "imu T_B_S"))
        for name in ("gyro_noise_density", "gyro_random_walk", "acc_noise_density", "acc_random_walk", "rate_hz"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise VioError(f"imu noise: {name} must be positive and finite, got {v}")


@dataclass(frozen=True)
class ImuBatch:
    """IMU samples in the body (= IMU) frame.

    Attributes:
        t_ns: (N,) int64 timestamps [ns], strictly increasing.
        gyro_rad_s: (N, 3) angular rate of B w.r.t. the world, in B [rad/s].
        acc_m_s2: (N, 3) specific force in B [m/s^2] (reads +g upwards at rest).
    """

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    acc_m_s2: np.ndarray

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.t_ns, dtype=np.int64)
        if t.ndim != 1:
            raise VioError(f"imu batch: t_ns must be 1-D, got shape {t.shape}")
        t.setflags(write=False)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "gyro_rad_s", _frozen(self.gyro_rad_s, np.float64, (3,), "imu gyro_rad_s"))
        object.__setattr__(self, "acc_m_s2", _frozen(self.acc_m_s2, np.float64, (3,), "imu acc_m_s2"))
        if not (len(t) == len(self.gyro_rad_s) == len(self.acc_m_s2)):
            raise VioError("imu batch: t_ns, gyro and acc lengths differ")
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0)) + 1
            raise VioError(f"imu batch: timestamps not strictly increasing at sample {i}")
        if not (np.all(np.isfinite(self.gyro_rad_s)) and np.all(np.isfinite(self.acc_m_s2))):
            raise VioError("imu batch: NaN or inf in samples")

    def __len__(self) -> int:
        return len(self.t_ns)

    def interpolate(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linearly interpolate (gyro, acc), each (M, 3), at (M,) int64 times inside the span."""
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        base = self.t_ns[0]
        x = (self.t_ns - base).astype(np.float64)
        q = (t_ns - base).astype(np.float64)
        gyro = np.stack([np.interp(q, x, self.gyro_rad_s[:, k]) for k in range(3)], axis=1)
        acc = np.stack([np.interp(q, x, self.acc_m_s2[:, k]) for k in range(3)], axis=1)
        return gyro, acc

    def slice(self, t0_ns: int, t1_ns: int) -> "ImuBatch":
        """Samples covering [t0_ns, t1_ns] exactly.

        Interior samples are kept; the two end samples are interpolated at t0 and
        t1 (Kimera's interpolated borders), so integrating the batch covers the
        interval with no gap or overlap. Requires the batch to span [t0, t1].
        """
        if t1_ns <= t0_ns:
            raise VioError(f"imu slice: empty interval [{t0_ns}, {t1_ns}]")
        if len(self.t_ns) == 0 or t0_ns < self.t_ns[0] or t1_ns > self.t_ns[-1]:
            raise VioError(f"imu slice: [{t0_ns}, {t1_ns}] ns not covered by IMU samples")
        inner = (self.t_ns > t0_ns) & (self.t_ns < t1_ns)
        ends = np.array([t0_ns, t1_ns], dtype=np.int64)
        g_end, a_end = self.interpolate(ends)
        t = np.concatenate([ends[:1], self.t_ns[inner], ends[1:]])
        g = np.concatenate([g_end[:1], self.gyro_rad_s[inner], g_end[1:]])
        a = np.concatenate([a_end[:1], self.acc_m_s2[inner], a_end[1:]])
        return ImuBatch(t, g, a)


# ----------------------------------------------------------------------------- frames


@dataclass(frozen=True)
class StereoFrame:
    """One synchronised stereo pair.

    Attributes:
        index: 0-based index among the paired frames of the sequence.
        t_ns: timestamp [ns].
        left, right: (H, W) uint8 grayscale images (cam0, cam1), distorted as recorded.
    """

    index: int
    t_ns: int
    left: np.ndarray
    right: np.ndarray


class TrackingStatus(enum.Enum):
    """Frontend health for one frame."""

    OK = "ok"
    FEW_FEATURES = "few_features"
    LOST = "lost"


@dataclass(frozen=True)
class FrameObservations:
    """Frontend -> backend contract for one frame (struct of arrays).

    Attributes:
        t_ns: frame timestamp [ns].
        track_ids: (N,) int64 stable landmark ids.
        uv_left: (N, 2) pixel coordinates in the *rectified* left image [px]
            (see :class:`RectifiedStereoCamera`).
        uv_right: (N, 2) pixel coordinates in the rectified right image [px], NaN
            where unmatched; same row as uv_left up to noise.
        is_keyframe: whether the backend should create a state for this frame.
        status: tracking health.
        R_Cprev_Ccur: optional (3, 3) frontend rotation estimate, rectified left camera.
        image_left: optional (H, W) uint8 rectified left image these pixels refer to (loop
            closure describes it at keyframes); never modified after it is handed out.
    """

    t_ns: int
    track_ids: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    is_keyframe: bool = False
    status: TrackingStatus = TrackingStatus.OK
    R_Cprev_Ccur: np.ndarray | None = None
    image_left: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = np.ascontiguousarray(self.track_ids, dtype=np.int64).reshape(-1)
        object.__setattr__(self, "track_ids", ids)
        object.__setattr__(self, "uv_left", np.asarray(self.uv_left, dtype=np.float64).reshape(-1, 2))
        object.__setattr__(self, "uv_right", np.asarray(self.uv_right, dtype=np.float64).reshape(-1, 2))
        if not (len(ids) == len(self.uv_left) == len(self.uv_right)):
            raise VioError("frame observations: track_ids, uv_left and uv_right lengths differ")

    def __len__(self) -> int:
        return len(self.track_ids)


@dataclass(frozen=True)
class KeyframeState:
    """Estimated navigation state at a keyframe (numpy only, no GTSAM types).

    Attributes:
        kf_index: 0-based keyframe number.
        t_ns: timestamp [ns].
        T_W_B: (4, 4) body -> world pose [m].
        v_W: (3,) body velocity in the world frame [m/s].
        bias_acc: (3,) accelerometer bias [m/s^2].
        bias_gyro: (3,) gyroscope bias [rad/s].
        covariance: optional (6, 6) marginal pose covariance (GTSAM ``Pose3`` tangent order: rotation,
            translation, both body-frame perturbations).
    """

    kf_index: int
    t_ns: int
    T_W_B: np.ndarray
    v_W: np.ndarray
    bias_acc: np.ndarray
    bias_gyro: np.ndarray
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class LoopConstraint:
    """A verified loop closure between two keyframes.

    Attributes:
        query_kf, match_kf: keyframe indices (query is the newer one).
        T_match_query: (4, 4) pose of the query body in the match body frame [m].
        num_inliers: PnP/3D-3D inlier count.
        score: appearance similarity score.
        covariance: (6, 6) covariance of T_match_query (GTSAM tangent order rot, trans).
    """

    query_kf: int
    match_kf: int
    T_match_query: np.ndarray
    num_inliers: int
    score: float
    covariance: np.ndarray | None = None


# ----------------------------------------------------------------------------- trajectory


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses of a frame X (default the body B) in a world frame W.

    Attributes:
        t_ns: (N,) int64 timestamps [ns], strictly increasing.
        p_W_X: (N, 3) positions of X in W [m].
        R_W_X: (N, 3, 3) rotations X -> W.
        frame: name of the moving frame ("B" = body/IMU, "C0" = cam0, ...).

    Methods return new objects; arrays are read-only, nothing mutates in place.
    """

    t_ns: np.ndarray
    p_W_X: np.ndarray
    R_W_X: np.ndarray
    frame: str = "B"

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.t_ns, dtype=np.int64).reshape(-1)
        t.setflags(write=False)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "p_W_X", _frozen(self.p_W_X, np.float64, (3,), "trajectory positions"))
        object.__setattr__(self, "R_W_X", _frozen(self.R_W_X, np.float64, (3, 3), "trajectory rotations"))
        if not (len(t) == len(self.p_W_X) == len(self.R_W_X)):
            raise VioError("trajectory: t_ns, positions and rotations lengths differ")
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0)) + 1
            raise VioError(f"trajectory: timestamps not strictly increasing at pose {i}")

    # -- construction / conversion
    @classmethod
    def from_quat_xyzw(cls, t_ns: np.ndarray, p_W_X: np.ndarray, q_W_X_xyzw: np.ndarray, frame: str = "B") -> "Trajectory":
        """Build from (N, 4) quaternions in x y z w order (need not be normalised)."""
        q = np.asarray(q_W_X_xyzw, dtype=np.float64).reshape(-1, 4)
        R = Rotation.from_quat(q).as_matrix() if len(q) else np.zeros((0, 3, 3))
        return cls(t_ns, p_W_X, R, frame)

    @classmethod
    def empty(cls, frame: str = "B") -> "Trajectory":
        """A trajectory with no poses."""
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), frame)

    @classmethod
    def from_matrices(cls, t_ns: np.ndarray, T_W_X: np.ndarray, frame: str = "B") -> "Trajectory":
        """Build from (N, 4, 4) poses."""
        T = np.asarray(T_W_X, dtype=np.float64).reshape(-1, 4, 4)
        return cls(t_ns, T[:, :3, 3], T[:, :3, :3], frame)

    def quat_xyzw(self) -> np.ndarray:
        """(N, 4) unit quaternions, x y z w order, w >= 0."""
        if len(self) == 0:
            return np.zeros((0, 4))
        q = Rotation.from_matrix(self.R_W_X).as_quat()
        return q * np.where(q[:, 3:4] < 0, -1.0, 1.0)

    def quat_wxyz(self) -> np.ndarray:
        """(N, 4) unit quaternions, w x y z order, w >= 0."""
        return self.quat_xyzw()[:, [3, 0, 1, 2]]

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) poses T_W_X."""
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3] = self.R_W_X
        T[:, :3, 3] = self.p_W_X
        T[:, 3, 3] = 1.0
        return T

    # -- queries
    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) * 1e-9 if len(self) > 1 else 0.0

    def path_length_m(self) -> float:
        """Total travelled distance [m]."""
        return float(np.linalg.norm(np.diff(self.p_W_X, axis=0), axis=1).sum()) if len(self) > 1 else 0.0

    # -- new trajectories
    def subset(self, index: np.ndarray | slice) -> "Trajectory":
        """Poses at an index array, boolean mask or slice."""
        return Trajectory(self.t_ns[index], self.p_W_X[index], self.R_W_X[index], self.frame)

    def transformed(self, T_V_W: np.ndarray, scale: float = 1.0) -> "Trajectory":
        """Express in another world frame V: p' = s R p + t, R' = R R_W_X."""
        T_V_W = np.asarray(T_V_W, dtype=np.float64)
        R, t = T_V_W[:3, :3], T_V_W[:3, 3]
        return Trajectory(self.t_ns, scale * self.p_W_X @ R.T + t, R @ self.R_W_X, self.frame)

    def with_frame(self, T_X_Y: np.ndarray, frame: str) -> "Trajectory":
        """Poses of another rigidly attached frame Y: T_W_Y = T_W_X @ T_X_Y."""
        T_X_Y = np.asarray(T_X_Y, dtype=np.float64)
        p = self.p_W_X + self.R_W_X @ T_X_Y[:3, 3]
        return Trajectory(self.t_ns, p, self.R_W_X @ T_X_Y[:3, :3], frame)

    def time_shifted(self, offset_ns: int) -> "Trajectory":
        """Same poses with every timestamp moved by ``offset_ns``."""
        return Trajectory(self.t_ns + np.int64(offset_ns), self.p_W_X, self.R_W_X, self.frame)


@dataclass(frozen=True)
class RunResult:
    """Everything one VIO run produced (numpy only).

    Attributes:
        trajectory: best final body poses, one per processed stereo frame.
        trajectory_online: causal estimate at each frame as it was emitted.
        keyframes: keyframe states in order.
        landmarks_W: (M, 3) map points in the world frame [m].
        loops: accepted loop closures.
        stats: JSON-serialisable statistics.
        trajectory_odom: odometry-only final poses (before loop closure; None: same as ``trajectory``).
        saved_map: this run's map to save (a ``vio.mapstore.VioMap``; None without loop closure).
        health: the per-frame health record (a ``vio.health.HealthLog``; None when not recorded).
        pose_covariance: ((N,) t_ns, (N, 6, 6)) covariances of the odometry poses, ROS order
            ``[dp_W, dtheta_W]`` (world-frame perturbations), or None (``trajectory_cov.txt``).
    """

    trajectory: Trajectory
    trajectory_online: Trajectory
    keyframes: list[KeyframeState]
    landmarks_W: np.ndarray
    loops: list[LoopConstraint] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    trajectory_odom: Trajectory | None = None
    saved_map: Any = None
    health: Any = None
    pose_covariance: Any = None
