"""Frontend pieces on their own: config, bucketing, keyframe rules, tracking loss and recovery."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.configtools import from_mapping, to_mapping
from vio.datasets.sensor_yaml import read_camera_yaml
from vio.errors import ConfigError, VioError
from vio.frontend import (Detector, FrontendConfig, KeyframeReason, KeyframeSelector, OutlierRejection,
                          StereoTracker)
from vio.frontend.features import _rank_within_group, cell_index, detect_features
from vio.frontend.loop import LoopConfig
from vio.frontend.rectify import Rectifier
from vio.frontend.tracks import Tracks
from vio.types import StereoFrame, StereoRig, TrackingStatus

K = np.array([[436.0, 0.0, 364.0], [0.0, 436.0, 257.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def real_pair(v101_head: Path):
    mav = v101_head / "mav0"
    rig = StereoRig(read_camera_yaml(mav / "cam0" / "sensor.yaml"), read_camera_yaml(mav / "cam1" / "sensor.yaml"))
    names = sorted(p.name for p in (mav / "cam0" / "data").iterdir())
    frames = [StereoFrame(i, int(Path(n).stem), cv2.imread(str(mav / "cam0" / "data" / n), cv2.IMREAD_GRAYSCALE),
                          cv2.imread(str(mav / "cam1" / "data" / n), cv2.IMREAD_GRAYSCALE))
              for i, n in enumerate(names[:6])]
    return rig, frames


# ----------------------------------------------------------------------------- config


def test_the_config_round_trips_through_a_mapping_with_enum_values() -> None:
    cfg = from_mapping(FrontendConfig, {"detector": "shi_tomasi", "outlier_rejection": "rotation_2pt",
                                        "max_features": 300})
    assert cfg.detector is Detector.SHI_TOMASI and cfg.outlier_rejection is OutlierRejection.ROTATION_2PT
    assert from_mapping(FrontendConfig, to_mapping(cfg)) == cfg
    assert to_mapping(FrontendConfig())["outlier_rejection"] == "pnp"


@pytest.mark.parametrize("bad", [{"klt_window_px": 20}, {"max_depth_m": 0.2}, {"kf_min_tracked_fraction": 1.5},
                                 {"max_features": 0}, {"min_tracks_lost": 100}])
def test_out_of_range_values_are_refused_with_the_key_name(bad: dict) -> None:
    from_mapping(FrontendConfig, {})  # the defaults pass
    with pytest.raises(ConfigError, match=f"frontend.{next(iter(bad))}: must be"):
        from_mapping(FrontendConfig, bad)


def test_an_unknown_mode_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="outlier_rejection"):
        from_mapping(FrontendConfig, {"outlier_rejection": "magic"})


# ----------------------------------------------------------------------------- detection


def test_rank_within_group_counts_items_of_each_group_in_order() -> None:
    groups = np.array([3, 1, 3, 3, 1, 0])
    assert _rank_within_group(groups).tolist() == [0, 0, 1, 2, 1, 0]


def test_cell_index_is_row_major_and_clamps_the_border() -> None:
    uv = np.array([[0.0, 0.0], [751.9, 0.0], [0.0, 479.9], [800.0, 500.0], [100.0, 90.0]])
    assert cell_index(uv, 752, 480, 8, 6).tolist() == [0, 7, 40, 47, 9]


@pytest.mark.parametrize("detector", list(Detector))
def test_detection_fills_cells_keeps_its_distance_and_respects_existing_tracks(real_pair, detector) -> None:
    rig, frames = real_pair
    left, _ = Rectifier(rig).rectify_pair(frames[0].left, frames[0].right)
    cfg = FrontendConfig(detector=detector)
    first = detect_features(left, np.zeros((0, 2)), cfg)
    assert len(first) > 100
    counts = np.bincount(cell_index(first, 752, 480, cfg.grid_cols, cfg.grid_rows), minlength=48)
    assert counts.max() <= cfg.max_per_cell
    existing = first[::2]
    more = detect_features(left, existing, cfg)
    d = np.linalg.norm(more[:, None, :] - existing[None, :, :], axis=2)
    assert d.min() >= cfg.min_distance_px - 1.0
    total = np.bincount(cell_index(np.vstack([existing, more]), 752, 480, cfg.grid_cols, cfg.grid_rows),
                        minlength=48)
    assert total.max() <= cfg.max_per_cell


def test_a_full_grid_detects_nothing(real_pair) -> None:
    rig, frames = real_pair
    left, _ = Rectifier(rig).rectify_pair(frames[0].left, frames[0].right)
    cfg = FrontendConfig(grid_cols=2, grid_rows=1, max_features=2)
    assert len(detect_features(left, np.array([[10.0, 10.0], [700.0, 10.0]]), cfg)) == 0


# ----------------------------------------------------------------------------- keyframes


def test_pure_rotation_is_no_parallax_but_translation_is() -> None:
    cfg = FrontendConfig(kf_min_parallax_px=10.0, kf_max_gap_s=100.0)
    rng = np.random.default_rng(0)
    uv = rng.uniform([50, 50], [700, 430], (100, 2))
    ids = np.arange(100)
    sel = KeyframeSelector(cfg, K)
    assert sel.decide(0, ids, uv, None, False).reason is KeyframeReason.FIRST
    # a 5 degree yaw moves every point by ~40 px, all explained by the rotation
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("y", 5, degrees=True).as_matrix()
    Hm = K @ R @ np.linalg.inv(K)
    p = np.c_[uv, np.ones(100)] @ Hm.T
    rotated = p[:, :2] / p[:, 2:]
    assert np.median(np.linalg.norm(rotated - uv, axis=1)) > 30
    d = sel.decide(50_000_000, ids, rotated, R, False)
    assert d.reason is KeyframeReason.NONE and d.parallax_px < 1e-6
    # without the rotation the same motion reads as parallax
    sel2 = KeyframeSelector(cfg, K)
    sel2.decide(0, ids, uv, None, False)
    assert sel2.decide(50_000_000, ids, rotated, None, False).reason is KeyframeReason.PARALLAX


def test_losing_tracks_or_time_makes_a_keyframe() -> None:
    cfg = FrontendConfig(kf_min_tracked_fraction=0.6, kf_max_gap_s=0.5)
    uv = np.tile([[100.0, 100.0]], (100, 1))
    sel = KeyframeSelector(cfg, K)
    sel.decide(0, np.arange(100), uv, None, False)
    assert sel.decide(50_000_000, np.arange(70), uv[:70], None, False).reason is KeyframeReason.NONE
    assert sel.decide(100_000_000, np.arange(50), uv[:50], None, False).reason is KeyframeReason.TRACKED_FRACTION
    assert sel.decide(400_000_000, np.arange(50), uv[:50], None, False).reason is KeyframeReason.NONE
    assert sel.decide(600_000_000, np.arange(50), uv[:50], None, False).reason is KeyframeReason.TIME_GAP
    assert sel.decide(650_000_000, np.arange(5), uv[:5], None, True).reason is KeyframeReason.FEW_TRACKS


# ----------------------------------------------------------------------------- tracker behaviour


def test_black_frames_report_lost_and_tracking_recovers_with_new_ids(real_pair) -> None:
    rig, frames = real_pair
    tracker = StereoTracker(rig, FrontendConfig())
    good = tracker.track(frames[0])
    black = np.zeros_like(frames[1].left)
    lost = tracker.track(StereoFrame(1, frames[1].t_ns, black, black))
    assert good.status is TrackingStatus.OK and len(good) > 100
    assert lost.status is TrackingStatus.LOST and len(lost) == 0 and lost.is_keyframe
    back = tracker.track(frames[2])
    assert back.status is TrackingStatus.OK and back.is_keyframe
    assert len(back) > 100
    assert set(back.track_ids.tolist()).isdisjoint(good.track_ids.tolist())


def test_tracks_older_than_the_max_age_get_fresh_ids(real_pair) -> None:
    rig, frames = real_pair
    tracker = StereoTracker(rig, FrontendConfig(max_track_age=2))
    obs = [tracker.track(f) for f in frames[:5]]
    first = set(obs[0].track_ids.tolist())
    assert first & set(obs[2].track_ids.tolist())  # alive at age 2
    assert not first & set(obs[3].track_ids.tolist())  # ended at age 3
    assert len(obs[3]) > 100  # and replaced


def test_an_image_of_the_wrong_size_is_a_vio_error(real_pair) -> None:
    rig, frames = real_pair
    tracker = StereoTracker(rig)
    small = np.zeros((240, 376), np.uint8)
    with pytest.raises(VioError, match="does not match the calibration"):
        tracker.track(StereoFrame(0, 0, small, small))


def test_a_malformed_gyro_rotation_is_a_vio_error(real_pair) -> None:
    rig, frames = real_pair
    tracker = StereoTracker(rig)
    tracker.track(frames[0])
    with pytest.raises(VioError, match="R_Bprev_Bcur"):
        tracker.track(frames[1], np.full((3, 3), np.nan))
    with pytest.raises(VioError, match="8-bit"):
        tracker.track(StereoFrame(2, frames[2].t_ns, frames[2].left.astype(np.uint16), frames[2].right))


def test_the_camera_property_is_the_rectified_camera_of_the_rig(real_pair) -> None:
    rig, _ = real_pair
    tracker = StereoTracker(rig)
    expected = rig.rectified_camera(rig.rectify())
    assert tracker.camera.fx == pytest.approx(expected.fx)
    assert tracker.camera.baseline_m == pytest.approx(rig.baseline_m, rel=1e-6)
    assert np.allclose(tracker.camera.T_B_Rl, expected.T_B_Rl)


@pytest.mark.parametrize("mode", [OutlierRejection.PNP, OutlierRejection.ROTATION_2PT, OutlierRejection.FUNDAMENTAL])
def test_tracking_is_deterministic(real_pair, mode: OutlierRejection) -> None:
    rig, frames = real_pair
    runs = []
    for _ in range(2):
        tracker = StereoTracker(rig, FrontendConfig(outlier_rejection=mode))
        runs.append([tracker.track(f, np.eye(3)) for f in frames[:4]])
    for a, b in zip(*runs):
        assert np.array_equal(a.track_ids, b.track_ids)
        assert np.array_equal(a.uv_left, b.uv_left)
        assert np.array_equal(a.uv_right, b.uv_right, equal_nan=True)


# ----------------------------------------------------------------------------- track table, shared geometry


def test_the_track_table_filters_and_grows_every_column_in_lock_step() -> None:
    uv = np.array([[1, 2], [3, 4], [5, 6]], np.float64)
    tracks = Tracks.empty().extend(np.array([7, 8, 9]), uv, uv + 0.5)
    assert tracks.uv_raw.dtype == np.float32 and tracks.ids.dtype == np.int64
    assert np.all(np.isnan(tracks.disp)) and np.all(np.isnan(tracks.p_ref)) and not tracks.age.any()
    assert not tracks.flow.any()
    tracks.disp = np.array([1.0, 2.0, 3.0])
    kept = tracks.keep(np.array([True, False, True]))
    assert kept.ids.tolist() == [7, 9] and kept.uv[:, 0].tolist() == [1, 5] and kept.disp.tolist() == [1, 3]
    assert kept.uv_raw[:, 0].tolist() == [1.5, 5.5]
    assert all(len(getattr(kept, name)) == 2 for name in ("age", "p_ref", "stereo_fail", "flow"))
    assert len(kept.extend(np.array([10]), np.zeros((1, 2)), np.zeros((1, 2)))) == 3


def test_the_stereo_disparity_range_comes_from_the_depth_range_through_the_rectified_camera(real_pair) -> None:
    rig, _ = real_pair
    cam = StereoTracker(rig).camera
    d_min, d_max = cam.disparity_range(0.5, 10.0)
    fb = cam.fx * cam.baseline_m
    assert d_min == pytest.approx(fb / 10.0) and d_max == pytest.approx(fb / 0.5)
    p = cam.backproject(np.array([[cam.cx, cam.cy]]), np.array([d_max]))
    assert p[0, 2] == pytest.approx(0.5)


def test_the_observations_carry_the_rectified_left_image(real_pair) -> None:
    rig, frames = real_pair
    tracker = StereoTracker(rig)
    obs = tracker.track(frames[0])
    expected = Rectifier(rig).remap(frames[0].left, 0)
    assert obs.image_left is not None and np.array_equal(obs.image_left, expected)
    assert not np.array_equal(expected, frames[0].left)  # rectification changed the image


@pytest.mark.parametrize("bad", [{"ransac_max_iterations": 0}, {"ransac_confidence": 1.0}, {"max_depth_m": 0.0},
                                 {"ratio_test": 1.5}, {"min_inliers": 3}])
def test_loop_config_values_out_of_range_are_refused_with_the_key_name(bad: dict) -> None:
    from_mapping(LoopConfig, {})  # the defaults pass
    with pytest.raises(ConfigError, match=f"loop.{next(iter(bad))}: must be"):
        from_mapping(LoopConfig, bad)
    with pytest.raises(ConfigError, match="loop.ransac_max_iterations"):
        dataclasses.replace(LoopConfig(), ransac_max_iterations=-1)


def test_pixels_map_between_raw_and_rectified_images_as_the_remap_tables_do(real_pair) -> None:
    rig, _ = real_pair
    rect = Rectifier(rig)
    uv = np.array([[10.0, 12.0], [700.0, 400.0], [376.0, 240.0], [5.0, 470.0]])
    for side, (mx, my) in enumerate((rect.rectification.map_left, rect.rectification.map_right)):
        row, col = uv[:, 1].astype(int), uv[:, 0].astype(int)
        table = np.stack([mx[row, col], my[row, col]], axis=1)
        raw = rect.to_raw(uv, side)
        assert np.abs(raw - uv).max() > 5  # the distortion moved them
        assert np.allclose(raw, table, atol=1e-3)
        assert np.allclose(rect.to_rect(raw, side), uv, atol=1e-3)
