"""Pyramidal Lucas-Kanade tracking: temporal (with forward-backward check) and left -> right stereo.

OpenCV's Python binding does not accept precomputed pyramids (``buildOpticalFlowPyramid``
output) in ``calcOpticalFlowPyrLK`` (OpenCV 5.1: "prevImg is not a numerical tuple"), so every
call builds its own from the images; the tracker therefore keeps the number of calls and of
pyramid levels small. The temporal pass runs on the *raw* (distorted) images (rectifying a
whole image per frame cost more than mapping the tracked points, see
:class:`~vio.frontend.rectify.Rectifier`); the stereo match runs on rectified images.
"""

from __future__ import annotations

import cv2
import numpy as np

from vio.frontend.config import FrontendConfig


Image = np.ndarray  # (H, W) uint8
# OpenCV's third output (the patch error, or with this flag the minimum eigenvalue it computes anyway) is
# never used; the flag spares the extra pass over every window at the base level. Positions and status are
# the same either way (the eigenvalue threshold applies in both modes).
_FLAGS = cv2.OPTFLOW_USE_INITIAL_FLOW | cv2.OPTFLOW_LK_GET_MIN_EIGENVALS


def _lk(img_a: Image, img_b: Image, pts_a: np.ndarray, guess_b: np.ndarray, cfg: FrontendConfig,
        window_px: int | None = None, levels: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    side = window_px or cfg.klt_window_px
    win = (side, side)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.klt_max_iterations, cfg.klt_epsilon)
    p_b, status, _ = cv2.calcOpticalFlowPyrLK(
        img_a, img_b, pts_a.reshape(-1, 1, 2), guess_b.reshape(-1, 1, 2).copy(), winSize=win,
        maxLevel=cfg.klt_levels if levels is None else levels, criteria=criteria,
        flags=_FLAGS,
    )
    return p_b.reshape(-1, 2), status.reshape(-1).astype(bool)


def match_brightness(image: np.ndarray, reference_mean_std: tuple[float, float], min_change: float = 0.0,
                     image_mean_std: tuple[float, float] | None = None) -> np.ndarray:
    """Affine grey-level map of a (H, W) uint8 image onto a reference (mean, std) [grey levels].

    KLT has no gain/bias term; the EuRoC cameras differ by ~15 grey levels between left and
    right and change exposure over time, which alone loses a third of the stereo matches.
    The image itself is returned when the map moves no grey level by ``min_change`` or more.
    ``image_mean_std``: the image's own :func:`mean_std` when already known (else measured here).
    """
    mean, std = mean_std(image) if image_mean_std is None else image_mean_std
    gain = reference_mean_std[1] / max(std, 1e-6)
    bias = reference_mean_std[0] - gain * mean
    if max(abs(bias), abs(255.0 * (gain - 1.0) + bias)) < min_change:  # the largest move is at 0 or 255
        return image
    lut = np.clip(np.arange(256) * gain + bias + 0.5, 0, 255).astype(np.uint8)
    return cv2.LUT(image, lut)


def mean_std(image: np.ndarray) -> tuple[float, float]:
    """(mean, standard deviation) of a (H, W) uint8 image [grey levels]."""
    m, s = cv2.meanStdDev(image)
    return float(m[0, 0]), float(s[0, 0])


def inside(uv: np.ndarray, width: int, height: int, margin: float = 1.0) -> np.ndarray:
    """(N,) bool: (N, 2) pixels at least ``margin`` [px] inside a ``width`` x ``height`` image."""
    return ((uv[:, 0] >= margin) & (uv[:, 0] <= width - 1 - margin)
            & (uv[:, 1] >= margin) & (uv[:, 1] <= height - 1 - margin))


def track_temporal(img_prev: Image, img_cur: Image, uv_prev: np.ndarray, uv_guess: np.ndarray,
                   cfg: FrontendConfig, size_wh: tuple[int, int], predicted: bool = False,
                   mature: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Track points from the previous to the current (rectified left) image.

    Args:
        img_prev, img_cur: previous and current (H, W) uint8 images.
        uv_prev: (N, 2) float32 positions in the previous image [px].
        uv_guess: (N, 2) float32 predicted positions in the current image [px]
            (e.g. from the gyro rotation; ``uv_prev`` when unknown).
        cfg: frontend parameters (windows, levels, ``fb_max_error_px``; the backward pass uses
            ``klt_backward_window_px``).
        size_wh: (width, height) of the images [px].
        predicted: ``uv_guess`` is a motion prediction (gyro); the backward pass then starts at
            the mirrored prediction, which is as close to its answer as the forward start was,
            and runs on ``cfg.klt_backward_levels`` pyramid levels only (cheaper).
        mature: optional (N,) bool, with ``predicted``: the guess also holds the point's own last
            image motion (a track seen in two frames before), so it starts within a fraction of a
            pixel of its answer and is tracked on ``cfg.klt_tracked_levels`` pyramid levels; when
            more than ``cfg.klt_retry_fraction`` of those fail (a sudden change of motion), the
            failed ones are tracked again on ``cfg.klt_levels``.
    Returns:
        ((N, 2) float32 current positions [px], (N,) bool: tracked and passed the
        forward-backward check ``|back(forward(p)) - p| < fb_max_error_px``).
    """
    n = len(uv_prev)
    if n == 0:
        return np.zeros((0, 2), np.float32), np.zeros(0, bool)
    uv_prev = np.ascontiguousarray(uv_prev, dtype=np.float32)
    uv_guess = np.asarray(uv_guess, np.float32)
    # with klt_tracked_levels == klt_levels mature tracks get nothing a retry could change
    fine = (np.asarray(mature, bool) if mature is not None and predicted and cfg.klt_tracked_levels != cfg.klt_levels
            else np.zeros(n, bool))
    uv_cur, ok = _forward_backward(img_prev, img_cur, uv_prev, uv_guess, cfg, size_wh, predicted, fine)
    failed = fine & ~ok
    if failed.sum() > cfg.klt_retry_fraction * fine.sum():
        uv_cur[failed], ok[failed] = _forward_backward(img_prev, img_cur, uv_prev[failed], uv_guess[failed], cfg,
                                                       size_wh, predicted, np.zeros(int(failed.sum()), bool))
    return uv_cur, ok


def _forward_backward(img_prev: Image, img_cur: Image, uv_prev: np.ndarray, uv_guess: np.ndarray,
                      cfg: FrontendConfig, size_wh: tuple[int, int], predicted: bool, fine: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`track_temporal`'s forward pass (``fine`` points on ``klt_tracked_levels``, the others on
    ``klt_levels``) and its forward-backward check, one KLT call per pyramid depth."""
    levels = np.where(fine, cfg.klt_tracked_levels, cfg.klt_levels)
    if (levels == levels[0]).all():
        uv_cur, ok = _lk(img_prev, img_cur, uv_prev, uv_guess, cfg, levels=int(levels[0]))
    else:
        uv_cur, ok = np.zeros_like(uv_prev), np.zeros(len(uv_prev), bool)
        for lev in np.unique(levels):
            sel = levels == lev
            uv_cur[sel], ok[sel] = _lk(img_prev, img_cur, uv_prev[sel], uv_guess[sel], cfg, levels=int(lev))
    # the backward pass starts at the mirrored prediction, not at the answer, so a wrong
    # forward match cannot simply slide back onto uv_prev
    back_levels = min(cfg.klt_backward_levels, cfg.klt_levels) if predicted else cfg.klt_levels
    # only the points that passed forward can pass at all (KLT tracks every point on its own, so the
    # subset gives each the same answer as the full call)
    ok &= inside(uv_cur, *size_wh)
    idx = np.flatnonzero(ok)
    if len(idx):
        start = uv_cur[idx] - (uv_guess[idx] - uv_prev[idx])
        uv_back, ok_back = _lk(img_cur, img_prev, uv_cur[idx], start, cfg, cfg.klt_backward_window_px, back_levels)
        fb = np.linalg.norm(uv_back - uv_prev[idx], axis=1)
        ok[idx] = ok_back & (fb < cfg.fb_max_error_px)
    return uv_cur, ok


def match_stereo(img_left: Image, img_right: Image, uv_left: np.ndarray, disparity_guess: np.ndarray,
                 disparity_range: tuple[float, float], cfg: FrontendConfig, size_wh: tuple[int, int],
                 prior_known: np.ndarray | None = None) -> np.ndarray:
    """Find left points in the rectified right image (rectified images: KLT between the raw images
    measured disparities about twice as far off on a rendered room, the two raw cameras' differing
    distortion and intrinsics warping the two patches differently).

    Args:
        img_left, img_right: rectified (H, W) uint8 left and right images.
        uv_left: (N, 2) float32 left positions [px].
        disparity_guess: (N,) initial disparity guesses [px] (the search starts at
            ``(u - d, v)``, the same row).
        disparity_range: (min, max) accepted disparity [px]
            (``RectifiedStereoCamera.disparity_range`` of the frontend's depth range).
        cfg: frontend parameters (``stereo_max_dv_px``, the left-right check).
        size_wh: (width, height) [px].
        prior_known: optional (N,) bool, the guess is a previously measured disparity: such points
            are searched on ``stereo_tracked_levels`` pyramid levels, and a match that lands within
            ``stereo_prior_tolerance_px`` of it skips the right -> left check.
    Returns:
        (N, 2) right positions [px], NaN where no match passed the epipolar
        (|dv| < stereo_max_dv_px), disparity and optional right -> left checks.
        The window is ``cfg.stereo_window_px``.
    """
    n = len(uv_left)
    out = np.full((n, 2), np.nan)
    if n == 0:
        return out
    uv_left = np.ascontiguousarray(uv_left, dtype=np.float32)
    guess = uv_left.copy()
    guess[:, 0] -= np.asarray(disparity_guess, np.float32)
    win = cfg.stereo_window_px
    known = np.zeros(n, bool) if prior_known is None else np.asarray(prior_known, bool)
    uv_right, ok = np.zeros((n, 2), np.float32), np.zeros(n, bool)
    # a known disparity starts the search close to its answer: fewer pyramid levels do
    for sel, levels in ((known, cfg.stereo_tracked_levels), (~known, cfg.stereo_levels)):
        if sel.any():
            uv_right[sel], ok[sel] = _lk(img_left, img_right, uv_left[sel], guess[sel], cfg, win, levels)
    d = uv_left[:, 0] - uv_right[:, 0]
    ok &= (np.abs(uv_left[:, 1] - uv_right[:, 1]) < cfg.stereo_max_dv_px)
    ok &= (d >= disparity_range[0]) & (d <= disparity_range[1]) & inside(uv_right, *size_wh)
    check = ok.copy()
    if prior_known is not None:
        same = np.abs(d - np.asarray(disparity_guess)) < cfg.stereo_prior_tolerance_px
        check &= ~(np.asarray(prior_known, bool) & same)
    if cfg.stereo_lr_check and check.any():
        idx = np.flatnonzero(check)
        start = uv_right[idx].copy()  # mirrored guess: the same disparity back
        start[:, 0] += np.asarray(disparity_guess, np.float32)[idx]
        back, ok_back = _lk(img_right, img_left, uv_right[idx], start, cfg, win, cfg.stereo_levels)
        err = np.linalg.norm(back - uv_left[idx], axis=1)
        ok[idx] = ok_back & (err < cfg.stereo_lr_max_error_px)
    out[ok] = uv_right[ok]
    return out
