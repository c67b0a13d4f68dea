"""The stereo frontend on the 40 real EuRoC V1_01 frames (drone standing on the floor).

Thresholds are written here: the camera does not move, so tracks must persist and
stay put, stereo matches must share the rectified row, and depths must be those of
a room seen from the floor with the known 0.110 m baseline.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.sensor_yaml import read_camera_yaml
from vio.frontend import FrontendConfig, KeyframeReason, OutlierRejection, StereoTracker
from vio.frontend.features import cell_index
from vio.frontend.outliers import apply_homography, rotation_homography
from vio.types import FrameObservations, StereoFrame, StereoRig, TrackingStatus


def load_rig(root: Path) -> StereoRig:
    mav = root / "mav0"
    return StereoRig(read_camera_yaml(mav / "cam0" / "sensor.yaml"), read_camera_yaml(mav / "cam1" / "sensor.yaml"))


def load_frames(root: Path) -> list[StereoFrame]:
    mav = root / "mav0"
    names = sorted(p.name for p in (mav / "cam0" / "data").iterdir() if p.suffix == ".png")
    frames = []
    for i, name in enumerate(names):
        left = cv2.imread(str(mav / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
        right = cv2.imread(str(mav / "cam1" / "data" / name), cv2.IMREAD_GRAYSCALE)
        frames.append(StereoFrame(i, int(Path(name).stem), left, right))
    return frames


def gyro_rotations(root: Path, frames: list[StereoFrame], bias_window_ns: int = 250_000_000) -> list[np.ndarray]:
    """R_Bprev_Bcur between consecutive frames from the real gyro (trapezoidal, bias = mean of the first 0.25 s).

    Element 0 (no previous frame) is the identity.
    """
    d = np.loadtxt(root / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#")
    t, w = d[:, 0].astype(np.int64), d[:, 1:4]
    t0 = frames[0].t_ns
    bias = w[(t >= t0) & (t < t0 + bias_window_ns)].mean(axis=0)
    out = [np.eye(3)]
    for a, b in zip(frames, frames[1:]):
        grid = np.unique(np.r_[a.t_ns, t[(t > a.t_ns) & (t < b.t_ns)], b.t_ns])
        rate = np.stack([np.interp(grid, t, w[:, k]) for k in range(3)], axis=1) - bias
        R = Rotation.identity()
        for i in range(len(grid) - 1):
            R = R * Rotation.from_rotvec(0.5 * (rate[i] + rate[i + 1]) * (grid[i + 1] - grid[i]) * 1e-9)
        out.append(R.as_matrix())
    return out


@pytest.fixture(scope="module")
def real(v101_head: Path) -> tuple[StereoRig, list[StereoFrame]]:
    return load_rig(v101_head), load_frames(v101_head)


@pytest.fixture(scope="module")
def gyro(v101_head: Path, real) -> list[np.ndarray]:
    return gyro_rotations(v101_head, real[1])


@pytest.fixture(scope="module")
def run(real, gyro) -> tuple[StereoTracker, list[FrameObservations], list]:
    rig, frames = real
    tracker = StereoTracker(rig, FrontendConfig(stereo_on_keyframes_only=False))  # stereo on every frame
    obs, reasons = [], []
    for f, R in zip(frames, gyro):
        obs.append(tracker.track(f, R))
        reasons.append(tracker.last_decision.reason)
    return tracker, obs, reasons


def common(a: FrameObservations, b: FrameObservations) -> tuple[np.ndarray, np.ndarray]:
    _, ia, ib = np.intersect1d(a.track_ids, b.track_ids, return_indices=True)
    return a.uv_left[ia], b.uv_left[ib]


def test_the_sequence_has_forty_stereo_frames_of_the_standing_drone(real) -> None:
    _, frames = real
    assert len(frames) == 40
    assert frames[0].left.shape == (480, 752)


def test_most_tracks_survive_all_forty_frames(run) -> None:
    _, obs, _ = run
    first, last = set(obs[0].track_ids.tolist()), set(obs[-1].track_ids.tolist())
    assert len(obs[0]) >= 150
    assert all(len(o) >= 150 for o in obs)
    assert len(first & last) / len(first) > 0.9
    assert all(o.status is TrackingStatus.OK for o in obs)


def test_track_ids_are_unique_within_a_frame_and_never_reused(run) -> None:
    _, obs, _ = run
    seen_ended: set[int] = set()
    prev: set[int] = set()
    for o in obs:
        ids = o.track_ids.tolist()
        assert len(ids) == len(set(ids))
        cur = set(ids)
        assert not (cur & seen_ended), "an ended track id came back"
        seen_ended |= prev - cur
        prev = cur


def test_tracked_points_barely_move_while_the_drone_stands(run) -> None:
    _, obs, _ = run
    steps = [np.median(np.linalg.norm(a - b, axis=1)) for a, b in (common(p, c) for p, c in zip(obs, obs[1:]))]
    assert np.median(steps) < 0.5
    assert max(steps) < 1.0  # the standing drone rocks by up to ~0.9 px around t = 0.5 s (the gyro sees it)
    a, b = common(obs[0], obs[-1])
    assert np.median(np.linalg.norm(a - b, axis=1)) < 0.5


def test_the_gyro_rotation_explains_the_small_image_motion_of_the_rocking_drone(run, gyro) -> None:
    tracker, obs, _ = run
    K = np.array([[tracker.camera.fx, 0, tracker.camera.cx], [0, tracker.camera.fy, tracker.camera.cy], [0, 0, 1]])
    raw, derotated, inverted = [], [], []
    for p, c, R in zip(obs, obs[1:], gyro[1:]):
        a, b = common(p, c)
        raw.append(np.median(np.linalg.norm(b - a, axis=1)))
        for R_used, out in ((R, derotated), (R.T, inverted)):
            pred = apply_homography(rotation_homography(K, tracker.rotation_to_camera(R_used)), a)
            out.append(np.median(np.linalg.norm(b - pred, axis=1)))
    assert max(raw) > 0.5, "the drone is expected to rock visibly in this clip"
    assert max(derotated) < 0.25
    assert max(inverted) > 2 * max(raw) - 0.1  # a transposed rotation doubles the motion instead


def test_stereo_matches_share_the_rectified_row_and_give_room_depths(run) -> None:
    tracker, obs, _ = run
    cam = tracker.camera
    assert cam.baseline_m == pytest.approx(0.110, abs=0.001)
    for o in obs:
        m = np.isfinite(o.uv_right[:, 0])
        assert m.mean() > 0.4, "too few stereo matches"
        dv = np.abs(o.uv_left[m, 1] - o.uv_right[m, 1])
        assert np.percentile(dv, 95) < 1.0
        z = cam.fx * cam.baseline_m / (o.uv_left[m, 0] - o.uv_right[m, 0])
        assert np.all((z > 0.3) & (z < 20.0))
        assert 1.0 < np.median(z) < 5.0  # the room in front of the drone


def test_stereo_depth_of_a_track_is_stable_over_time(run) -> None:
    tracker, obs, _ = run
    cam = tracker.camera
    disparities: dict[int, list[float]] = {}
    for o in obs:
        m = np.isfinite(o.uv_right[:, 0])
        for i, d in zip(o.track_ids[m], o.uv_left[m, 0] - o.uv_right[m, 0]):
            disparities.setdefault(int(i), []).append(float(d))
    spread = [np.ptp(v) for v in disparities.values() if len(v) >= 20]
    assert len(spread) >= 50
    assert np.median(spread) < 0.5  # px of disparity over >= 1 s of a standing camera
    assert cam.fx > 0


def test_with_stereo_on_keyframes_only_non_keyframes_carry_no_right_pixels(real, gyro, run) -> None:
    rig, frames = real
    assert FrontendConfig().stereo_on_keyframes_only  # the default; the `run` fixture matches every frame
    tracker = StereoTracker(rig, FrontendConfig())
    obs = [tracker.track(f, R) for f, R in zip(frames, gyro)]
    every = run[1]
    for o, e in zip(obs, every):
        m = np.isfinite(o.uv_right[:, 0])
        assert o.is_keyframe == e.is_keyframe
        if o.is_keyframe:
            assert m.mean() > 0.4
        else:
            assert not m.any()
    # PnP then checks against the last keyframe's points instead of the previous frame's: same tracks
    shared = set(obs[-1].track_ids.tolist()) & set(every[-1].track_ids.tolist())
    assert len(shared) > 0.95 * len(every[-1])


def test_features_cover_the_image_grid(run) -> None:
    tracker, obs, _ = run
    cfg = tracker.cfg
    cells = cell_index(obs[0].uv_left, tracker.camera.width, tracker.camera.height, cfg.grid_cols, cfg.grid_rows)
    counts = np.bincount(cells, minlength=cfg.grid_cols * cfg.grid_rows)
    assert (counts > 0).sum() >= 0.8 * cfg.grid_cols * cfg.grid_rows
    assert counts.max() <= cfg.max_per_cell


def test_a_standing_camera_makes_keyframes_only_at_the_start_and_by_time(run) -> None:
    tracker, obs, reasons = run
    assert obs[0].is_keyframe and reasons[0] is KeyframeReason.FIRST
    kf = [i for i, o in enumerate(obs) if o.is_keyframe]
    gap = round(tracker.cfg.kf_max_gap_s * 20)  # 20 Hz
    assert kf == list(range(0, 40, gap))
    assert all(reasons[i] is KeyframeReason.TIME_GAP for i in kf[1:])


def test_stats_report_counts_and_stage_times_as_json(run) -> None:
    tracker, obs, _ = run
    stats = json.loads(json.dumps(tracker.stats()))
    assert stats["frames"] == 40
    assert stats["features_per_frame"] == [len(o) for o in obs]
    assert stats["keyframes"] == sum(o.is_keyframe for o in obs)
    for stage in ("remap", "klt", "ransac", "detect", "stereo", "keyframe", "total"):
        assert stats["ms_per_stage"][stage]["mean"] >= 0.0
    assert stats["ms_per_stage"]["total"]["mean"] > 0.0


@pytest.mark.parametrize("mode", list(OutlierRejection))
def test_no_outlier_model_throws_away_the_good_tracks_of_a_standing_camera(real, mode: OutlierRejection) -> None:
    rig, frames = real
    tracker = StereoTracker(rig, FrontendConfig(outlier_rejection=mode))
    obs = [tracker.track(f, np.eye(3)) for f in frames[:15]]
    stats = tracker.stats()
    assert sum(stats["rejected_per_frame"]) <= 0.02 * sum(stats["features_per_frame"])
    assert len(set(obs[0].track_ids) & set(obs[-1].track_ids)) > 0.9 * len(obs[0])
