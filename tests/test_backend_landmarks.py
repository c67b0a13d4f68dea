"""The landmark table and the frame log on their own (exact synthetic geometry, no smoother).

Camera: EuRoC rectified stereo geometry (tests/backend_scenario.py), the body at the
identity; points in front of the rectified left camera are projected exactly.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backend_scenario import EUROC_NOISE, euroc_camera  # noqa: E402

from vio.backend.config import ImuConfig, VisualConfig  # noqa: E402
from vio.backend.framelog import FrameLog, KeyframeNav  # noqa: E402
from vio.backend.imu import make_preintegration_params  # noqa: E402
from vio.backend.landmarks import L, LandmarkTable  # noqa: E402
from vio.types import FrameObservations, ImuBatch  # noqa: E402

CAM = euroc_camera()
T_B_C = np.asarray(CAM.T_B_Rl)


def _observe(t_ns: int, ids: np.ndarray, p_W: np.ndarray, T_W_B: np.ndarray, is_keyframe=True) -> FrameObservations:
    """Exact rectified stereo pixels of (N, 3) world points seen from body pose T_W_B."""
    T_C_W = np.linalg.inv(T_W_B @ T_B_C)
    p = p_W @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    uvl = np.column_stack([CAM.fx * p[:, 0] / p[:, 2] + CAM.cx, CAM.fy * p[:, 1] / p[:, 2] + CAM.cy])
    uvr = np.column_stack([CAM.fx * (p[:, 0] - CAM.baseline_m) / p[:, 2] + CAM.cx, uvl[:, 1]])
    return FrameObservations(int(t_ns), ids.astype(np.int64), uvl, uvr, is_keyframe)


def _points_in_front(n: int, depth: float) -> np.ndarray:
    xy = np.column_stack([np.linspace(-1.0, 1.0, n), np.linspace(-0.5, 0.5, n)])
    p_C = np.column_stack([xy, np.full(n, depth)])
    return p_C @ T_B_C[:3, :3].T + T_B_C[:3, 3]  # body = world at the identity


def test_tracks_become_landmarks_after_two_keyframes_and_a_bad_one_is_removed_with_the_configured_prior():
    cfg = VisualConfig(removed_prior_sigma_m=0.25)
    table = LandmarkTable(CAM, cfg, lag_s=2.0)
    p_W = _points_in_front(6, 4.0)
    ids = np.arange(6)
    T = np.eye(4)
    table.start(0, 0.0, _observe(0, ids, p_W, T))
    assert len(table) == 0  # one keyframe is not enough

    graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(1): 0.1}
    obs1 = _observe(100_000_000, ids, p_W, T)
    added = table.add_keyframe(1, obs1, T, lambda j: T, graph, values, stamps)
    assert len(table) == 6 and graph.size() == 12 and len(added) == 12
    np.testing.assert_allclose(table.positions(), p_W, atol=1e-9)  # exact triangulation
    table.register_factors(added, list(range(100, 112)), 0)

    # the estimate moves landmark 2 by 0.5 m sideways: its factors reproject > 5 px off
    est = gtsam.Values()
    for n in range(6):
        est.insert(L(n), p_W[n] + (np.array([0.5, 0.0, 0.0]) if n == 2 else 0.0))
    table.store(est)
    table.reject_outliers(est, added, lambda j: T)
    assert table.outliers == 1
    removed = table.take_removals()
    assert sorted(removed) == [100 + i for i, (n, _, _) in enumerate(added) if n == 2]
    (prior,) = table.take_extra_factors()
    assert list(prior.keys()) == [L(2)]
    np.testing.assert_allclose(prior.noiseModel().sigmas(), np.full(3, 0.25))
    assert table.take_removals() == [] and table.take_extra_factors() == []

    # its track is ignored from then on; the others get one more factor each
    graph2, values2, stamps2 = gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(2): 0.2}
    added2 = table.add_keyframe(2, _observe(200_000_000, ids, p_W, T), T, lambda j: T, graph2, values2, stamps2)
    assert sorted(n for n, _, _ in added2) == [0, 1, 3, 4, 5] and values2.size() == 0


def test_the_minimum_depth_knob_decides_whether_a_near_landmark_is_an_outlier():
    p_W = _points_in_front(4, 0.5)

    def outliers(min_depth: float) -> int:
        table = LandmarkTable(CAM, VisualConfig(outlier_min_depth_m=min_depth, max_disparity_px=500.0), lag_s=2.0)
        T = np.eye(4)
        table.start(0, 0.0, _observe(0, np.arange(4), p_W, T))
        added = table.add_keyframe(1, _observe(1, np.arange(4), p_W, T), T, lambda j: T,
                                   gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(1): 0.1})
        assert len(added) == 8
        table.reject_outliers(gtsam.Values(), added, lambda j: T)
        return table.outliers

    assert outliers(0.05) == 0
    assert outliers(0.6) == 4  # 0.5 m deep: closer than the limit


def _imu(t0: int, t1: int, rate_hz: int = 200) -> ImuBatch:
    t = np.arange(t0, t1 + 1, 1_000_000_000 // rate_hz, dtype=np.int64)
    w = np.column_stack([0.1 * np.sin(1e-9 * t), 0.2 * np.ones(len(t)), np.zeros(len(t))])
    a = np.column_stack([np.cos(1e-9 * t), np.zeros(len(t)), np.full(len(t), 9.81)])
    return ImuBatch(t, w, a)


def test_frame_poses_are_the_same_before_and_after_their_keyframe_is_final():
    """Re-propagation in the window (trajectory) and at finalisation are the same computation,
    and finalising drops the IMU pieces."""
    params = make_preintegration_params(EUROC_NOISE, ImuConfig())
    log = FrameLog(params)
    bias = gtsam.imuBias.ConstantBias(np.array([0.01, 0.0, 0.0]), np.array([0.0, 0.001, 0.0]))
    kfs = [KeyframeNav(0, gtsam.NavState(gtsam.Pose3(), np.array([0.5, 0.0, 0.0])), bias)]
    log.restart(bias, 0)
    log.record(0, 0, is_keyframe=True)
    step = 50_000_000
    for i in range(1, 9):
        log.add_imu(_imu((i - 1) * step, i * step))
        log.extend_to(i * step)
        if i == 4:  # keyframe 1
            kfs.append(KeyframeNav(i * step, log.predict(kfs[0]), bias))
            log.restart(bias, i * step)
            log.record(i * step, 1, is_keyframe=True)
        else:
            log.record(i * step, 0 if i < 4 else 1, is_keyframe=False)
    before = log.trajectory(kfs, None)
    assert len(before) == 9 and log.held_imu_pieces() == 8
    assert np.linalg.norm(before.p_W_X[3] - before.p_W_X[0]) > 0.05  # the IMU really moved it
    log.finalize(1, kfs)
    assert log.held_imu_pieces() == 5  # keyframe 0's frames are final (keyframe 1 onwards keep theirs)
    after = log.trajectory(kfs, None)
    np.testing.assert_array_equal(after.matrices(), before.matrices())


def _track_for(table: LandmarkTable, keyframes: int, dt_s: float) -> list[dict[int, float]]:
    """Feed one unchanging scene to ``table`` at keyframes ``dt_s`` apart; the stamps of each keyframe's graph
    (factor indices made up, landmarks forgotten as the smoother would)."""
    p_W = _points_in_front(4, 3.0)
    ids = np.arange(4)
    T = np.eye(4)
    table.start(0, 0.0, _observe(0, ids, p_W, T))
    out = []
    for k in range(1, keyframes):
        t = k * dt_s
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(k): t}
        added = table.add_keyframe(k, _observe(int(t * 1e9), ids, p_W, T), T, lambda j: T, graph, values, stamps)
        table.register_factors(added, list(range(10 * k, 10 * k + len(added))), 0)
        table.forget_marginalised(t)
        out.append({key: s for key, s in stamps.items() if key != X(k)})
    return out


def test_a_landmark_span_caps_its_window_stamp_and_a_long_track_starts_a_new_landmark():
    unlimited = LandmarkTable(CAM, VisualConfig(), lag_s=1.0)
    stamps = _track_for(unlimited, 30, 0.1)
    assert len(unlimited) == 4  # one landmark per track, stamped with its latest keyframe
    assert all(np.allclose(list(s.values()), 0.1 * (k + 1)) for k, s in enumerate(stamps))

    capped = LandmarkTable(CAM, VisualConfig(max_landmark_span_s=0.5), lag_s=1.0)
    stamps = _track_for(capped, 30, 0.1)
    first = stamps[0]  # keyframe 1 made the landmarks from keyframes 0 and 1
    assert set(first) == {L(n) for n in range(4)} and np.allclose(list(first.values()), 0.1)
    # from keyframe 6 on the stamp stays at 0.0 + 0.5 s; after 0.5 + 1.0 s the landmarks leave the window
    assert len(stamps[6]) == 4 and np.allclose(list(stamps[6].values()), 0.5)
    assert len(capped) > 4 and len(capped) % 4 == 0  # each track restarted as new landmarks
    assert max(max(s.values(), default=0.0) for s in stamps) <= 0.1 * 29 + 1e-9
    for s in stamps:  # no landmark is ever stamped older than the lag behind its keyframe (it would be gone)
        t = max(s.values(), default=None)
        assert t is None or min(s.values()) >= t - 1.0 - 1e-9


def _lose_tracks(cfg: VisualConfig) -> tuple[list[dict[int, float]], list[int]]:
    """Four tracks over keyframes 0.1 s apart (lag 1 s); track 2 ends at keyframe 4, track 3 at keyframe 12.
    Returns each keyframe's landmark stamps and the landmarks in the window after it."""
    table = LandmarkTable(CAM, cfg, lag_s=1.0)
    p_W = _points_in_front(4, 3.0)
    T = np.eye(4)
    table.start(0, 0.0, _observe(0, np.arange(4), p_W, T))
    out, in_window = [{}], [0]  # indexed by keyframe
    for k in range(1, 30):
        t = 0.1 * k
        keep = (np.arange(4) != 2 if k >= 4 else np.ones(4, bool)) & (np.arange(4) != 3 if k >= 12 else True)
        graph, values, stamps = gtsam.NonlinearFactorGraph(), gtsam.Values(), {X(k): t}
        obs = _observe(int(t * 1e9), np.arange(4)[keep], p_W[keep], T)
        added = table.add_keyframe(k, obs, T, lambda j: T, graph, values, stamps)
        table.register_factors(added, list(range(10 * k, 10 * k + len(added))), 0)
        table.forget_marginalised(t)
        out.append({key: s for key, s in stamps.items() if key != X(k)})
        in_window.append(table.in_window(t))
    return out, in_window


def test_a_landmark_whose_track_ended_leaves_the_window_with_its_first_keyframe():
    stamps, in_window = _lose_tracks(VisualConfig(marginalise_ended_tracks=True))
    assert set(stamps[3]) == {L(0), L(1), L(2), L(3)}  # keyframe 3 saw all four landmarks (made at keyframe 1)
    # keyframe 4 no longer sees track 2: its landmark takes its first keyframe's time (0.0 s), so it leaves
    # with keyframe 0 (after 1.0 s) instead of 1.0 s after its last observation (0.3 s)
    assert stamps[4][L(2)] == 0.0 and all(np.isclose(stamps[4][L(n)], 0.4) for n in (0, 1, 3))
    assert in_window[10] == 4 and in_window[11] == 3
    # track 3 ends at keyframe 12, after its first keyframe left: it is stamped just behind the lag and goes at once
    assert stamps[12][L(3)] < 1.2 - 1.0 and in_window[12] == 2
    assert all(L(2) not in s for s in stamps[5:]) and all(L(3) not in s for s in stamps[13:])

    stamps_off, in_window_off = _lose_tracks(VisualConfig(marginalise_ended_tracks=False))
    assert L(2) not in stamps_off[4]  # without the knob they keep their last stamp (0.3 s, 1.1 s) for the lag
    assert in_window_off[12] == 4 and in_window_off[14] == 3  # landmark 2 leaves 0.3 + 1.0 s in
    assert in_window_off[20] == 3 and in_window_off[22] == 2  # landmark 3 1.1 + 1.0 s in
