"""What the frontend's one-core budget rests on: right images decoded only where stereo needs them,
the optional base-image temporal KLT of well-predicted tracks (with its retry), the gyro seed."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.euroc import open_euroc
from vio.errors import DatasetError
from vio.frontend import FrontendConfig, StereoTracker
from vio.frontend.klt import track_temporal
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


def test_well_predicted_tracks_land_on_the_base_image_alone_as_on_the_pyramid(shifted_pair) -> None:
    img, moved, pts, shift = shifted_pair
    cfg = FrontendConfig(klt_tracked_levels=0)
    assert FrontendConfig().klt_tracked_levels == cfg.klt_levels  # the default: the full pyramid for all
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


def test_the_default_pyramid_depth_tracks_every_point_as_before(shifted_pair) -> None:
    img, moved, pts, shift = shifted_pair
    cfg = FrontendConfig()  # klt_tracked_levels == klt_levels
    guess = pts + shift + 0.3
    a = track_temporal(img, moved, pts, guess, cfg, img.shape[::-1], predicted=True, mature=np.ones(len(pts), bool))
    b = track_temporal(img, moved, pts, guess, cfg, img.shape[::-1], predicted=True)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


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
