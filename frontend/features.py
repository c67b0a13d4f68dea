"""Corner detection with grid bucketing and a minimum distance to existing tracks."""

from __future__ import annotations

import cv2
import numpy as np

from vio.frontend.config import Detector, FrontendConfig


def cell_index(uv: np.ndarray, width: int, height: int, cols: int, rows: int) -> np.ndarray:
    """Grid cell (row-major, ``rows x cols``) of (N, 2) pixel positions -> (N,) int."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    c = np.clip((uv[:, 0] * cols / width).astype(np.int64), 0, cols - 1)
    r = np.clip((uv[:, 1] * rows / height).astype(np.int64), 0, rows - 1)
    return r * cols + c


def _rank_within_group(groups: np.ndarray) -> np.ndarray:
    """For (N,) group labels in priority order, the 0-based rank of each item inside its group."""
    order = np.argsort(groups, kind="stable")
    sorted_groups = groups[order]
    starts = np.flatnonzero(np.r_[True, sorted_groups[1:] != sorted_groups[:-1]])
    run_start = np.repeat(starts, np.diff(np.r_[starts, len(groups)]))
    rank = np.empty(len(groups), dtype=np.int64)
    rank[order] = np.arange(len(groups)) - run_start
    return rank


def fast_strongest_first(fast: cv2.FastFeatureDetector, image: np.ndarray, mask: np.ndarray | None = None
                         ) -> np.ndarray:
    """(N, 2) float32 pixels [px] of the FAST corners of a (H, W) uint8 image, strongest response first."""
    kps = fast.detect(image, mask)
    if not kps:
        return np.zeros((0, 2), np.float32)
    pts = cv2.KeyPoint.convert(kps).reshape(-1, 2)
    resp = np.fromiter((k.response for k in kps), np.float32, len(kps))
    return pts[np.argsort(-resp, kind="stable")]


def _fast_corners(image: np.ndarray, mask: np.ndarray, cfg: FrontendConfig, max_corners: int) -> np.ndarray:
    """FAST corners, strongest first, thinned to one per ``min_distance_px`` square."""
    fast = cv2.FastFeatureDetector_create(threshold=cfg.fast_threshold, nonmaxSuppression=True)
    pts = fast_strongest_first(fast, image, mask)
    if not len(pts):
        return pts
    q = np.floor(pts / cfg.min_distance_px).astype(np.int64)
    key = q[:, 1] * 100003 + q[:, 0]
    _, first = np.unique(key, return_index=True)
    return pts[np.sort(first)][:max_corners]


def detect_features(image: np.ndarray, existing_uv: np.ndarray, cfg: FrontendConfig) -> np.ndarray:
    """New corners that fill the grid cells up to ``cfg.max_per_cell``.

    Args:
        image: (H, W) uint8 rectified left image.
        existing_uv: (N, 2) current track positions [px]; no new corner within
            ``cfg.min_distance_px`` of them, and their cells' counts are respected.
        cfg: frontend parameters.
    Returns:
        (M, 2) float32 new corner positions [px], strongest first within each cell.
    """
    h, w = image.shape
    cols, rows = cfg.grid_cols, cfg.grid_rows
    existing_uv = np.asarray(existing_uv, dtype=np.float64).reshape(-1, 2)
    counts = np.bincount(cell_index(existing_uv, w, h, cols, rows), minlength=cols * rows)
    capacity = np.maximum(cfg.max_per_cell - counts, 0)
    need = int(capacity.sum())
    if need == 0:
        return np.zeros((0, 2), np.float32)

    mask = np.zeros((h, w), np.uint8)
    b = cfg.border_px
    mask[b:h - b, b:w - b] = 255
    # Close full cells so the relative quality threshold adapts to the cells that still need corners.
    for cell in np.flatnonzero(capacity == 0):
        r, c = divmod(int(cell), cols)
        mask[r * h // rows:(r + 1) * h // rows, c * w // cols:(c + 1) * w // cols] = 0
    radius = int(round(cfg.min_distance_px))
    for u, v in np.rint(existing_uv).astype(np.int64).tolist():  # rint rounds half to even, as round()
        cv2.circle(mask, (u, v), radius, 0, -1)

    max_corners = 3 * need + 20
    if cfg.detector is Detector.FAST:
        cand = _fast_corners(image, mask, cfg, 20 * need + 100)
    else:
        found = cv2.goodFeaturesToTrack(image, maxCorners=max_corners, qualityLevel=cfg.quality_level,
                                        minDistance=cfg.min_distance_px, mask=mask, blockSize=3)
        cand = np.zeros((0, 2), np.float32) if found is None else found.reshape(-1, 2).astype(np.float32)
    if len(cand) == 0:
        return cand
    cells = cell_index(cand, w, h, cols, rows)
    keep = _rank_within_group(cells) < capacity[cells]
    return cand[keep]
