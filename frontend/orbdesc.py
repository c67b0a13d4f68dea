"""Upright single-scale ORB descriptors at given pixels, and the extra FAST corners of loop closure (OpenCV).

Loop closure (:mod:`vio.frontend.loop`) and the vocabulary training (``benchmarks/train_vocabulary.py``)
describe keyframes through these functions, so both see the same descriptors.
"""

from __future__ import annotations

import cv2
import numpy as np

from vio.frontend.features import fast_strongest_first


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
