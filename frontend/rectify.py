"""Stereo rectification of raw (distorted) image pairs, maps computed once."""

from __future__ import annotations

import cv2
import numpy as np

from vio.errors import VioError
from vio.types import RectifiedStereoCamera, StereoRectification, StereoRig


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

    def remap(self, image: np.ndarray, side: int) -> np.ndarray:
        """Rectify one (H, W) uint8 image; ``side`` 0 = left (cam0), 1 = right (cam1)."""
        if image.shape != self._size:
            raise VioError(f"frontend: image of shape {image.shape} does not match the calibration {self._size}")
        if image.dtype != np.uint8:
            raise VioError(f"frontend: expected 8-bit grey images, got {image.dtype}")
        m1, m2 = self._maps[side]
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR)

    def rectify_pair(self, left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rectify a raw (H, W) uint8 stereo pair -> (left, right) rectified images."""
        return self.remap(left, 0), self.remap(right, 1)
