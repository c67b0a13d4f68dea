"""Stereo rectification of raw (distorted) images (maps computed once) and of single pixels, both ways."""

from __future__ import annotations

import cv2
import numpy as np

from vio.errors import VioError
from vio.types import DistortionModel, RectifiedStereoCamera, StereoRectification, StereoRig

# undistortPoints iterates to 1e-6 px (OpenCV's default of 5 fixed iterations leaves ~0.4 px at the corners)
_UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-6)


class Rectifier:
    """Undistort + rectify both images of a :class:`StereoRig` with ``cv2.remap`` (INTER_LINEAR).

    The maps come from ``rig.rectify()`` once; with ``fast=True`` they are converted to
    OpenCV's fixed-point ``CV_16SC2`` format (1/32 px interpolation steps; slower than the float
    maps with OpenCV 5 on x86 in our measurement, so off by default).
    """

    def __init__(self, rig: StereoRig, fast: bool = False) -> None:
        self.rig = rig
        self.rectification: StereoRectification = rig.rectify()
        self.camera: RectifiedStereoCamera = rig.rectified_camera(self.rectification)
        self._size = (rig.left.height, rig.left.width)
        maps = []
        for mx, my in (self.rectification.map_left, self.rectification.map_right):
            if fast:
                m1, m2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            else:
                m1, m2 = mx, my
            maps.append((m1, m2))
        self._maps = maps
        self._cams = (rig.left, rig.right)
        self._R = (np.asarray(self.rectification.R_left, np.float64), np.asarray(self.rectification.R_right, np.float64))
        self._K = np.asarray(self.rectification.K, np.float64)
        # projectPoints rotates rectified-camera rays into the original camera: R_Rx_Cx^T as a rotation vector
        self._rvec = tuple(cv2.Rodrigues(np.ascontiguousarray(R.T))[0] for R in self._R)

    def check(self, image: np.ndarray) -> np.ndarray:
        """The (H, W) uint8 raw image itself, after checking its size and type (VioError otherwise)."""
        if image.shape != self._size:
            raise VioError(f"frontend: image of shape {image.shape} does not match the calibration {self._size}")
        if image.dtype != np.uint8:
            raise VioError(f"frontend: expected 8-bit grey images, got {image.dtype}")
        return image

    def remap(self, image: np.ndarray, side: int) -> np.ndarray:
        """Rectify one (H, W) uint8 image; ``side`` 0 = left (cam0), 1 = right (cam1)."""
        self.check(image)
        m1, m2 = self._maps[side]
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR)

    def rectify_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectify a raw (H, W) uint8 stereo pair -> (left, right) rectified images."""
        return self.remap(left, 0), self.remap(right, 1)

    def to_raw(self, uv: np.ndarray, side: int) -> np.ndarray:
        """(N, 2) rectified pixels [px] of one side (0 left, 1 right) -> (N, 2) float32 raw (distorted) pixels."""
        uv = np.asarray(uv, np.float64).reshape(-1, 2)
        if not len(uv):
            return np.zeros((0, 2), np.float32)
        K = self._K
        x = np.empty((len(uv), 3))  # ray in the rectified camera
        x[:, 0] = (uv[:, 0] - K[0, 2]) / K[0, 0]
        x[:, 1] = (uv[:, 1] - K[1, 2]) / K[1, 1]
        x[:, 2] = 1.0
        cam = self._cams[side]
        project = cv2.fisheye.projectPoints if cam.distortion_model is DistortionModel.EQUIDISTANT else cv2.projectPoints
        out, _ = project(x.reshape(-1, 1, 3), self._rvec[side], np.zeros(3), cam.K, cam.dist_coeffs)
        return out.reshape(-1, 2).astype(np.float32)

    def to_rect(self, uv_raw: np.ndarray, side: int) -> np.ndarray:
        """(N, 2) raw (distorted) pixels [px] of one side -> (N, 2) float64 rectified pixels [px]."""
        pts = np.asarray(uv_raw, np.float64).reshape(-1, 1, 2)
        if not len(pts):
            return np.zeros((0, 2))
        cam = self._cams[side]
        if cam.distortion_model is DistortionModel.EQUIDISTANT:
            out = cv2.fisheye.undistortPoints(pts, cam.K, cam.dist_coeffs, R=self._R[side], P=self._K,
                                              criteria=_UNDISTORT_CRITERIA)
        else:
            out = cv2.undistortPoints(pts, cam.K, cam.dist_coeffs, None, self._R[side], self._K, _UNDISTORT_CRITERIA)
        return out.reshape(-1, 2)
