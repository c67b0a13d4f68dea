"""What the frontend's one-core budget rests on: right images decoded only where stereo needs them,
the optional base-image temporal KLT of well-predicted tracks (with its retry), shortcuts that give
the same answer as the longer way (backward check, brightness statistics, keyframe parallax), the
gyro seed."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.euroc import open_euroc
from vio.errors import ConfigError, DatasetError
from vio.frontend import FrontendConfig, StereoTracker
from vio.frontend.keyframes import KeyframeSelector
from vio.frontend.klt import match_brightness, mean_std, track_temporal
from vio.frontend.outliers import apply_homography, row_norm
from vio.geometry import integrate_gyro
from vio.prefetch import prefetch
from vio.types import ImuBatch, StereoFrame


# ----------------------------------------------------------------------------- deferred right images


def test_a_deferred_right_image_is_decoded_once_at_its_first_read() -> None:
    calls = []

    def decode() -> np.ndarray:
        calls.append(1)
        return np.full((4, 6), 7, np.uint8)

    frame = StereoFrame(0, 0, np.zeros((4, 6), np.uint8), decode)
    assert frame.has_right and not calls  # asking does not decode
    assert frame.right[0, 0] == 7 and frame.right.shape == (4, 6) and len(calls) == 1
    assert not StereoFrame(0, 0, np.zeros((4, 6), np.uint8), None).has_right


def test_decoding_ahead_keeps_an_error_for_the_first_read() -> None:
    def broken() -> np.ndarray:
        raise DatasetError(Path("cam1/data/5.png"), "corrupt PNG (CRC error in IDAT chunk at byte 33)")

    frame = StereoFrame(5, 0, np.zeros((4, 6), np.uint8), broken)
    frame.decode_right()  # what the decoding thread does: no error yet
    assert frame.has_right
    with pytest.raises(DatasetError, match="CRC error"):
        frame.right


def test_the_prefetch_worker_prepares_each_item_in_its_thread() -> None:
    seen = []

    def decode() -> np.ndarray:
        seen.append(threading.current_thread().name)
        return np.zeros((2, 2), np.uint8)

    frames = (StereoFrame(i, i, np.zeros((2, 2), np.uint8), decode) for i in range(5))
    out = list(prefetch(frames, depth=2, prepare=StereoFrame.decode_right))
    assert seen == ["vio-decode"] * 5  # decoded in the worker, before the consumer read them
    assert all(f.right.shape == (2, 2) for f in out) and len(seen) == 5


def test_the_tracker_decodes_right_images_on_stereo_frames_only(v101_head: Path) -> None:
    seq = open_euroc(v101_head)
    eager = [seq.frame(i) for i in range(12)]
    decoded: list[int] = []

    def deferred(i: int) -> StereoFrame:
        def right() -> np.ndarray:
            decoded.append(i)
            return eager[i].right
        return StereoFrame(i, eager[i].t_ns, eager[i].left, right)

    a, b = StereoTracker(seq.rig), StereoTracker(seq.rig)
    obs_a = [a.track(f) for f in eager]
    obs_b = [b.track(deferred(i)) for i in range(12)]
    keyframes = [i for i, o in enumerate(obs_b) if o.is_keyframe]
    assert decoded == keyframes and 0 < len(keyframes) < 12  # the other right images were never decoded
    for x, y in zip(obs_a, obs_b):
        np.testing.assert_array_equal(x.uv_left, y.uv_left)
        np.testing.assert_array_equal(x.uv_right, y.uv_right)


def test_frames_with_imu_defer_the_right_image_and_give_the_same_pixels(v101_head: Path) -> None:
    seq = open_euroc(v101_head)
    frame, _ = next(seq.frames_with_imu())
    assert callable(frame.__dict__["_right_value"])  # not decoded yet
    np.testing.assert_array_equal(frame.right, seq.frame(0).right)


# ----------------------------------------------------------------------------- temporal KLT levels


@pytest.fixture(scope="module")
def shifted_pair(v101_head: Path):
    """(image, the image moved by (dx, dy) = (3.3, -2.1) px, FAST corners of the first, that shift)."""
    img = open_euroc(v101_head).frame(0).left
    shift = np.array([3.3, -2.1])
    moved = cv2.warpAffine(img, np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]]), img.shape[::-1],
                           flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    fast = cv2.FastFeatureDetector_create(20)
    pts = cv2.KeyPoint.convert(fast.detect(img)).reshape(-1, 2)
    h, w = img.shape
    pts = pts[(pts[:, 0] > 40) & (pts[:, 0] < w - 40) & (pts[:, 1] > 40) & (pts[:, 1] < h - 40)][:150]
    return img, moved, pts.astype(np.float32), shift


@pytest.mark.parametrize("levels", [0, FrontendConfig().klt_tracked_levels])
def test_well_predicted_tracks_land_on_fewer_levels_as_on_the_pyramid(shifted_pair, levels: int) -> None:
    img, moved, pts, shift = shifted_pair
    cfg = FrontendConfig(klt_tracked_levels=levels)
    assert levels < cfg.klt_levels  # the default tracks them on fewer levels than new tracks too
    guess = pts + shift + 0.3  # a prediction a fraction of a pixel off
    mature = np.ones(len(pts), bool)
    fine, ok_f = track_temporal(img, moved, pts, guess, cfg, img.shape[::-1], predicted=True, mature=mature)
    full, ok_p = track_temporal(img, moved, pts, guess, cfg, img.shape[::-1], predicted=True)
    both = ok_f & ok_p
    assert both.mean() > 0.9
    assert np.median(np.linalg.norm(fine[both] - (pts[both] + shift), axis=1)) < 0.05
    assert np.percentile(np.linalg.norm(fine[both] - full[both], axis=1), 95) < 0.02


def test_a_missed_prediction_is_tracked_again_on_the_whole_pyramid(shifted_pair) -> None:
    img, moved, pts, shift = shifted_pair
    guess = pts + shift + np.array([5.0, -5.0], np.float32)  # the prediction missed a sudden motion by 7 px
    mature = np.ones(len(pts), bool)
    size = img.shape[::-1]
    base_only = FrontendConfig(klt_tracked_levels=0)
    _, ok_once = track_temporal(img, moved, pts, guess, dataclasses.replace(base_only, klt_retry_fraction=1.0), size,
                                True, mature)
    assert ok_once.mean() < 0.6  # many fail on the base image alone: the perturbation took
    uv, ok = track_temporal(img, moved, pts, guess, base_only, size, True, mature)
    _, ok_pyramid = track_temporal(img, moved, pts, guess, base_only, size, True)  # all on the pyramid
    assert ok.mean() > ok_once.mean() + 0.1 and ok.mean() >= ok_pyramid.mean()
    assert np.median(np.linalg.norm(uv[ok] - (pts[ok] + shift), axis=1)) < 0.05


def test_the_full_pyramid_for_tracked_points_tracks_them_as_new_ones(shifted_pair) -> None:
    img, moved, pts, shift = shifted_pair
    cfg = FrontendConfig(klt_tracked_levels=FrontendConfig().klt_levels)
    guess = pts + shift + 0.3
    a = track_temporal(img, moved, pts, guess, cfg, img.shape[::-1], predicted=True, mature=np.ones(len(pts), bool))
    b = track_temporal(img, moved, pts, guess, cfg, img.shape[::-1], predicted=True)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


# ----------------------------------------------------------------------------- shortcuts that change no answer


def _old_forward_backward(img, moved, pts, guess, cfg, size):
    """The temporal KLT as it was: OpenCV's patch error computed, the backward pass over every point."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.klt_max_iterations, cfg.klt_epsilon)
    win = (cfg.klt_window_px, cfg.klt_window_px)
    fwd, ok, _ = cv2.calcOpticalFlowPyrLK(img, moved, pts.reshape(-1, 1, 2), guess.reshape(-1, 1, 2).copy(),
                                          winSize=win, maxLevel=cfg.klt_levels, criteria=crit,
                                          flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fwd = fwd.reshape(-1, 2)
    back, ok_b, _ = cv2.calcOpticalFlowPyrLK(moved, img, fwd.reshape(-1, 1, 2), (fwd - (guess - pts)).reshape(-1, 1, 2),
                                             winSize=win, maxLevel=cfg.klt_backward_levels, criteria=crit,
                                             flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    fb = np.linalg.norm(back.reshape(-1, 2) - pts, axis=1)
    inside = (fwd[:, 0] >= 1) & (fwd[:, 0] <= size[0] - 2) & (fwd[:, 1] >= 1) & (fwd[:, 1] <= size[1] - 2)
    return fwd, ok.reshape(-1).astype(bool) & ok_b.reshape(-1).astype(bool) & (fb < cfg.fb_max_error_px) & inside


def test_the_backward_check_of_the_forward_survivors_only_gives_the_old_answer(shifted_pair) -> None:
    img, moved, pts, shift = shifted_pair
    size = img.shape[::-1]
    guess = (pts + shift + 0.3).astype(np.float32)
    guess[:10] += 40.0  # wrong predictions: these fail the check
    guess[10:15, 0] = size[0] + 30.0  # predictions outside the image: these fail forward
    cfg = FrontendConfig(klt_backward_window_px=FrontendConfig().klt_window_px)  # the old check's window
    old_uv, old_ok = _old_forward_backward(img, moved, pts, guess, cfg, size)
    assert 15 <= (~old_ok).sum() < len(pts) - 100  # some fail, most pass: the subset differs from all points
    uv, ok = track_temporal(img, moved, pts, guess, cfg, size, predicted=True)
    np.testing.assert_array_equal(uv, old_uv)
    np.testing.assert_array_equal(ok, old_ok)


def test_a_smaller_backward_window_changes_the_check_only(shifted_pair) -> None:
    img, moved, pts, shift = shifted_pair
    guess = (pts + shift + 0.3).astype(np.float32)
    small = FrontendConfig()
    assert small.klt_backward_window_px < small.klt_window_px  # the default check uses a smaller window
    big = FrontendConfig(klt_backward_window_px=small.klt_window_px)
    a_uv, a_ok = track_temporal(img, moved, pts, guess, big, img.shape[::-1], predicted=True)
    b_uv, b_ok = track_temporal(img, moved, pts, guess, small, img.shape[::-1], predicted=True)
    np.testing.assert_array_equal(a_uv, b_uv)  # the same forward answer
    assert b_ok.mean() > 0.9 and (a_ok == b_ok).mean() > 0.97
    with pytest.raises(ConfigError, match="frontend.klt_backward_window_px: must be odd"):
        FrontendConfig(klt_backward_window_px=12)


def test_the_brightness_map_with_known_statistics_is_the_measured_one(shifted_pair) -> None:
    img, moved, _, _ = shifted_pair
    darker = cv2.convertScaleAbs(moved, alpha=0.8, beta=-5.0)
    ref = mean_std(img)
    mapped = match_brightness(darker, ref, 1.0)
    assert not np.array_equal(mapped, darker)  # the map did something
    np.testing.assert_array_equal(match_brightness(darker, ref, 1.0, mean_std(darker)), mapped)


@pytest.mark.parametrize("n_common", [37, 38])  # odd and even counts: the median's two cases
@pytest.mark.parametrize("shuffled", [False, True])  # increasing ids (the tracker's) and any order
def test_the_keyframe_parallax_is_the_numpy_median_over_the_shared_tracks(n_common: int, shuffled: bool) -> None:
    rng = np.random.default_rng(n_common)
    K = np.array([[450.0, 0.0, 370.0], [0.0, 450.0, 240.0], [0.0, 0.0, 1.0]])
    sel = KeyframeSelector(FrontendConfig(kf_min_parallax_px=1e9, kf_min_tracked_fraction=0.0), K)
    ids0 = np.sort(rng.choice(500, 60, replace=False)).astype(np.int64)
    uv0 = rng.uniform(0, 700, (60, 2))
    sel.decide(0, ids0, uv0, None, False)  # the reference keyframe
    keep = np.sort(rng.choice(60, n_common, replace=False))
    ids1 = np.concatenate([ids0[keep], np.arange(600, 620)])
    uv1 = np.concatenate([uv0[keep] + rng.normal(0, 3, (n_common, 2)), rng.uniform(0, 700, (20, 2))])
    if shuffled:
        order = rng.permutation(len(ids1))
        ids1, uv1 = ids1[order], uv1[order]
    R = Rotation.from_rotvec([0.01, -0.02, 0.005]).as_matrix()
    d = sel.decide(50_000_000, ids1, uv1, R, False)
    common, i0, i1 = np.intersect1d(ids0, ids1, assume_unique=True, return_indices=True)
    assert len(common) == n_common
    pred = apply_homography(K @ R @ np.linalg.inv(K), uv0[i0])
    assert d.parallax_px == float(np.median(np.linalg.norm(uv1[i1] - pred, axis=1)))
    assert d.tracked_fraction == n_common / 60


def test_row_norm_is_numpys_norm_bit_for_bit() -> None:
    v = np.random.default_rng(5).normal(0.0, 50.0, (1000, 2))
    np.testing.assert_array_equal(row_norm(v), np.linalg.norm(v, axis=1))


# ----------------------------------------------------------------------------- gyro seed


def test_the_gyro_rotation_is_the_product_of_the_midpoint_steps() -> None:
    rng = np.random.default_rng(3)
    t = np.arange(12, dtype=np.int64) * 5_000_000
    w = rng.normal(0.0, 1.5, (12, 3))
    bias = np.array([0.01, -0.02, 0.03])
    R = Rotation.identity()
    for step in Rotation.from_rotvec(0.5 * ((w - bias)[1:] + (w - bias)[:-1]) * 0.005):
        R = R * step
    np.testing.assert_allclose(integrate_gyro(ImuBatch(t, w, np.zeros((12, 3))), bias), R.as_matrix(), atol=1e-12)
    assert np.abs(R.as_matrix() - np.eye(3)).max() > 0.01  # a real rotation
