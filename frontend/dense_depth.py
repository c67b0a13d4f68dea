"""Dense depth of a rectified stereo pair: OpenCV semi-global matching, checked and filtered.

Depth is the z coordinate [m] in the rectified left camera (``RectifiedStereoCamera``),
``z = fx * baseline / disparity``; invalid pixels are 0. The disparity range follows from
the depth limits, so nothing nearer than ``min_depth_m`` can be matched at all.
OpenCV is imported on first use, so the configuration can be read without it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio.errors import ConfigError
from vio.types import RectifiedStereoCamera


@dataclass(frozen=True)
class StereoDepthConfig:
    """Parameters of :func:`stereo_depth` (rectified-image pixels unless stated).

    Attributes:
        min_depth_m, max_depth_m: accepted depth range [m]; ``min_depth_m`` sets the largest
            disparity searched (rounded up to a multiple of 16, as SGBM needs).
        block_size_px: SGBM matching block side (odd).
        p1, p2: SGBM smoothness penalties per unit block area (multiplied by ``block_size_px ** 2``).
        uniqueness_ratio: SGBM uniqueness margin [%] of the best cost over the second best.
        lr_max_diff_px: left-right consistency check: the left disparity and the right image's
            disparity at the matched pixel may differ by at most this (OpenCV's ``disp12MaxDiff``).
        speckle_window_px: connected regions of similar disparity smaller than this many pixels are
            removed (0: no speckle filter).
        speckle_range_px: disparity variation allowed inside one such region [px].
        mode_3way: OpenCV's ``MODE_SGBM_3WAY`` (faster, slightly less smooth) instead of 5-path SGBM.
        vertical_symmetric: also match the upside-down pair and average the two disparities. OpenCV's
            single-pass SGBM aggregates costs along paths that all come from above, which pulls the
            disparity of surfaces slanted in the vertical direction (floors, ceilings) towards the rows
            above (measured on rendered rooms: floors 4 cm too far, ceilings 3 cm too near at 2-3.5 m);
            the flipped pass has the opposite pull. Twice the matching time.
        flip_max_diff_px: with ``vertical_symmetric``, pixels whose two disparities differ by more than
            this are dropped.
        border_px: pixels this close to the image border are dropped (block support leaves the image).
        edge_max_range_px, edge_max_span_m: a pixel is dropped when the valid disparities of the
            ``block_size_px`` square around it span more than ``edge_max_range_px`` (beyond the matching
            noise, about 0.2 px) and the depths they stand for more than ``edge_max_span_m``. Such a block
            straddles a depth discontinuity, whose nearer surface it takes (foreground fattening), or a
            surface so slanted that the fronto-parallel block does not fit it; its error is bounded by
            the span, so spans the map cannot resolve (under two 5 cm voxels) are kept. On rendered
            rooms the dropped pixels (2-6 % of the valid ones) had mean depth errors of 8-23 cm
            against 3-5 cm for the kept ones. ``edge_max_range_px`` 0 keeps every pixel.
    """

    min_depth_m: float = 0.5
    max_depth_m: float = 5.0
    block_size_px: int = 11
    p1: int = 8
    p2: int = 32
    uniqueness_ratio: int = 10
    lr_max_diff_px: int = 1
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    mode_3way: bool = True
    vertical_symmetric: bool = True
    flip_max_diff_px: float = 1.0
    border_px: int = 4
    edge_max_range_px: float = 2.0
    edge_max_span_m: float = 0.1

    def __post_init__(self) -> None:
        # Range checks when the dataclass is built, like every other config (ConfigError naming the key).
        if not self.min_depth_m > 0:
            raise ConfigError(f"dense.stereo.min_depth_m: must be > 0, got {self.min_depth_m}")
        if not self.max_depth_m > self.min_depth_m:
            raise ConfigError(f"dense.stereo.max_depth_m: must exceed min_depth_m ({self.min_depth_m}), "
                              f"got {self.max_depth_m}")
        if self.block_size_px < 1 or self.block_size_px % 2 == 0:
            raise ConfigError(f"dense.stereo.block_size_px: must be odd and >= 1, got {self.block_size_px}")
        for name in ("p1", "p2", "uniqueness_ratio", "lr_max_diff_px", "speckle_window_px", "speckle_range_px",
                     "border_px", "flip_max_diff_px", "edge_max_range_px", "edge_max_span_m"):
            if getattr(self, name) < 0:
                raise ConfigError(f"dense.stereo.{name}: must be >= 0, got {getattr(self, name)}")
        if self.p2 <= self.p1:
            raise ConfigError(f"dense.stereo.p2: must exceed p1 ({self.p1}), got {self.p2}")


class StereoDepth:
    """Semi-global block matching (``cv2.StereoSGBM``) for one rectified stereo camera."""

    def __init__(self, camera: RectifiedStereoCamera, cfg: StereoDepthConfig = StereoDepthConfig()) -> None:
        import cv2

        self.camera = camera
        self.cfg = cfg
        fb = camera.fx * camera.baseline_m
        self._fb = fb
        self.num_disparities = int(16 * np.ceil(fb / cfg.min_depth_m / 16.0))
        area = cfg.block_size_px * cfg.block_size_px
        self._sgbm = cv2.StereoSGBM.create(
            minDisparity=0, numDisparities=self.num_disparities, blockSize=cfg.block_size_px,
            P1=cfg.p1 * area, P2=cfg.p2 * area, disp12MaxDiff=cfg.lr_max_diff_px,
            uniquenessRatio=cfg.uniqueness_ratio, speckleWindowSize=cfg.speckle_window_px,
            speckleRange=cfg.speckle_range_px,
            mode=cv2.StereoSGBM_MODE_SGBM_3WAY if cfg.mode_3way else cv2.StereoSGBM_MODE_SGBM,
        )

    def _match(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        import cv2

        # SGBM leaves the first numDisparities columns unmatched; a replicated left margin gives
        # their true matches (which lie inside the right image) a place to be searched.
        n = self.num_disparities
        lp = cv2.copyMakeBorder(left, 0, 0, n, 0, cv2.BORDER_REPLICATE)
        rp = cv2.copyMakeBorder(right, 0, 0, n, 0, cv2.BORDER_REPLICATE)
        raw = self._sgbm.compute(lp, rp)[:, n:]  # fixed point, 4 fractional bits; invalid < 0
        return raw.astype(np.float32) * (1.0 / 16.0)

    def disparity(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W) float32 disparity ``u_left - u_right`` [px] of rectified uint8 images; invalid <= 0."""
        disp = self._match(left, right)
        if self.cfg.vertical_symmetric:
            flipped = self._match(np.ascontiguousarray(left[::-1]), np.ascontiguousarray(right[::-1]))[::-1]
            both = (disp > 0) & (flipped > 0) & (np.abs(disp - flipped) <= self.cfg.flip_max_diff_px)
            disp = np.where(both, 0.5 * (disp + flipped), -1.0).astype(np.float32)
        # a disparity larger than the column would match the replicated margin, not the image
        disp[disp > np.arange(disp.shape[1], dtype=np.float32)[None, :]] = -1.0
        if self.cfg.edge_max_range_px > 0:
            disp = self._drop_discontinuities(disp)
        return disp

    def _drop_discontinuities(self, disp: np.ndarray) -> np.ndarray:
        """``disp`` with -1 where the valid disparities of the block around a pixel span more than
        ``edge_max_range_px`` and their depths more than ``edge_max_span_m`` (invalid pixels take part
        in neither the maximum nor the minimum)."""
        import cv2

        ok = disp > 0
        kernel = np.ones((self.cfg.block_size_px, self.cfg.block_size_px), np.uint8)
        hi = cv2.dilate(np.where(ok, disp, np.float32(0.0)), kernel)
        lo = cv2.erode(np.where(ok, disp, np.float32(np.inf)), kernel)
        lo_ok = np.where(ok, lo, np.float32(1.0))  # lo is a valid disparity wherever ok
        span_m = self._fb / lo_ok - self._fb / np.where(ok, hi, np.float32(1.0))
        bad = ok & (hi - lo > self.cfg.edge_max_range_px) & (span_m > self.cfg.edge_max_span_m)
        return np.where(bad, np.float32(-1.0), disp).astype(np.float32)

    def depth(self, left: np.ndarray, right: np.ndarray) -> np.ndarray:
        """(H, W) float32 depth z [m] in the rectified left camera; 0 where invalid or out of range."""
        disp = self.disparity(left, right)
        z = np.zeros_like(disp)
        ok = disp > 0
        z[ok] = self._fb / disp[ok]
        z[(z < self.cfg.min_depth_m) | (z > self.cfg.max_depth_m)] = 0.0
        b = self.cfg.border_px
        if b > 0:
            z[:b] = 0.0
            z[-b:] = 0.0
            z[:, :b] = 0.0
            z[:, -b:] = 0.0
        return z


def stereo_depth(camera: RectifiedStereoCamera, left: np.ndarray, right: np.ndarray,
                 cfg: StereoDepthConfig = StereoDepthConfig()) -> np.ndarray:
    """One-shot :meth:`StereoDepth.depth` of a rectified (H, W) uint8 pair -> (H, W) float32 z [m], 0 invalid."""
    return StereoDepth(camera, cfg).depth(left, right)
