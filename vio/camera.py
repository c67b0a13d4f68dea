"""Camera models, stereo rigs and their rectification (OpenCV imported lazily inside the methods).

Frames: ``T_B_C`` maps camera coordinates into the body (IMU) frame; pixel coordinates are
``(u, v)`` with the origin at the centre of the top-left pixel (OpenCV's convention).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

from vio.checks import as_transform as _as_transform
from vio.errors import VioError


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
