"""The GTSAM stereo-inertial smoother on exact synthetic tracks and IMU.

Scenario (tests/backend_scenario.py): 1.5 s standstill, then smooth 6-DoF
motion (up to ~1 m/s, ~2.6 m/s^2, ~0.3 rad/s), EuRoC rectified stereo geometry
(fx 436.24, baseline 0.110 m, T_B_Rl = EuRoC cam0 T_BS), 120 tracks per frame,
20 Hz frames, a keyframe every 4th frame, 200 Hz IMU. Errors are measured after
aligning the first pose (no fitting), so they include drift.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backend_scenario import EUROC_NOISE, euroc_camera, make_scenario, pose_errors  # noqa: E402

from vio.backend.config import BackendConfig, ImuConfig, VisualConfig, ZuptConfig  # noqa: E402
from vio.backend.landmarks import L, LandmarkTable  # noqa: E402
from vio.backend.smoother import FrameEstimate, Smoother  # noqa: E402
from vio.configtools import from_mapping  # noqa: E402
from vio.errors import ConfigError, EstimatorError  # noqa: E402
from vio.types import FrameObservations  # noqa: E402

NOISY = dict(pixel_sigma=0.5, imu_noise=True, bias_acc=(0.05, -0.03, 0.04), bias_gyro=(0.003, -0.002, 0.004))


@pytest.fixture(scope="module")
def exact():
    return make_scenario(seconds=8.0)


@pytest.fixture(scope="module")
def noisy():
    return make_scenario(seconds=8.0, seed=3, **NOISY)


EXACT_CFG = BackendConfig(zupt=ZuptConfig(enabled=False))  # ZUPT fires on the first 0.1 s of the gentle start


@pytest.fixture(scope="module")
def exact_run(exact):
    sm = Smoother(exact.camera, EUROC_NOISE, EXACT_CFG)
    online = exact.feed(sm)
    return sm, online


def _errors(sm: Smoother, sc):
    tr = sm.trajectory()
    return pose_errors(tr.t_ns, tr.matrices(), sc)


def test_noise_free_inputs_recover_every_frame_pose_to_a_tenth_of_a_millimetre(exact_run, exact):
    sm, _ = exact_run
    tr = sm.trajectory()
    dp, ang = pose_errors(tr.t_ns, tr.matrices(), exact)
    assert len(tr) >= len(exact.obs) - 12  # frames before the 1 s init window have no pose
    assert dp.max() < 1.5e-4, dp.max()
    assert ang.max() < 1e-3, ang.max()
    assert sm.stats()["resets"] == 0


def test_the_online_estimate_is_none_until_initialised_then_one_per_frame(exact_run, exact):
    sm, online = exact_run
    first = next(i for i, o in enumerate(online) if o is not None)
    assert exact.frame_t_ns[first] - exact.frame_t_ns[0] == pytest.approx(1e9, abs=6e7)
    assert all(isinstance(o, FrameEstimate) for o in online[first:])
    good = online[first:]
    dp, ang = pose_errors(np.array([o.t_ns for o in good]), np.array([o.T_W_B for o in good]), exact)
    assert dp.max() < 3e-4 and ang.max() < 2e-3
    assert sum(o.is_keyframe for o in good) == len(sm.keyframes())


def test_keyframe_states_carry_velocity_and_bias_estimates(exact_run, exact):
    sm, _ = exact_run
    kfs = sm.keyframes()
    idx = np.searchsorted(exact.frame_t_ns, [k.t_ns for k in kfs])
    R_align = kfs[0].T_W_B[:3, :3] @ exact.T_W_B_true[idx[0]][:3, :3].T
    v_err = [np.linalg.norm(k.v_W - R_align @ exact.v_W_true[i]) for k, i in zip(kfs, idx)]
    assert max(v_err) < 1e-3
    assert max(np.abs(k.bias_gyro).max() for k in kfs) < 1e-4
    assert [k.kf_index for k in kfs] == list(range(len(kfs)))


def test_landmarks_are_in_the_world_frame_where_the_truth_is(exact_run, exact):
    sm, _ = exact_run
    lm = sm.landmarks()
    assert lm.shape[1] == 3 and len(lm) > 100
    kf0 = sm.keyframes()[0]
    idx0 = np.searchsorted(exact.frame_t_ns, kf0.t_ns)
    A = kf0.T_W_B @ np.linalg.inv(exact.T_W_B_true[idx0])
    truth = exact.landmarks_W @ A[:3, :3].T + A[:3, 3]
    d = np.min(np.linalg.norm(lm[:, None, :] - truth[None, :, :], axis=2), axis=1)
    assert np.median(d) < 1e-3 and d.max() < 1e-2


def test_noisy_pixels_and_imu_with_biases_keep_the_error_bounded(noisy):
    """Bound: 2 cm position, 0.5 deg rotation over 6.5 s (first-pose aligned, drift included)."""
    sm = Smoother(noisy.camera, EUROC_NOISE, BackendConfig())
    noisy.feed(sm)
    dp, ang = _errors(sm, noisy)
    assert dp.max() < 0.02, dp.max()
    assert ang.max() < 0.5, ang.max()
    # the gyro bias is estimated (truth 0.003 -0.002 0.004 rad/s)
    np.testing.assert_allclose(sm.keyframes()[-1].bias_gyro, noisy.bias_gyro, atol=1e-3)


def test_an_identity_extrinsic_instead_of_T_B_Rl_makes_the_error_large(noisy):
    assert not np.allclose(noisy.camera.T_B_Rl, np.eye(4))
    sm = Smoother(euroc_camera(np.eye(4)), EUROC_NOISE, BackendConfig())
    noisy.feed(sm)
    dp, _ = _errors(sm, noisy)
    assert dp.max() > 0.3, dp.max()


def test_a_wrong_gravity_sign_makes_the_error_large(noisy):
    sm = Smoother(noisy.camera, EUROC_NOISE, BackendConfig(imu=ImuConfig(gravity_m_s2=-9.81)))
    noisy.feed(sm)
    dp, _ = _errors(sm, noisy)
    assert dp.max() > 1.0, dp.max()


class _DegenerateTable(LandmarkTable):
    """Adds, at chosen keyframes, a landmark seen once from behind the camera (an indeterminant system)."""

    bad_keyframes: set[int] = set()

    def add_keyframe(self, k, obs, T_W_B_pred, kf_pose, graph, values, stamps):
        added = super().add_keyframe(k, obs, T_W_B_pred, kf_pose, graph, values, stamps)
        if k in self.bad_keyframes:
            key = L(10**6 + k)
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(300.0, 290.0, 200.0),
                                                  gtsam.noiseModel.Isotropic.Sigma(3, 1.0), X(k), key,
                                                  self.K, self.body_P_cam))
            T_W_C = T_W_B_pred @ np.asarray(self.camera.T_B_Rl)
            values.insert(key, T_W_C[:3, 3] - 5.0 * T_W_C[:3, 2])  # 5 m behind the camera
            stamps[key] = stamps[X(k)]
        return added


def _degenerate_smoother(sc, cfg: BackendConfig, bad_keyframes: set[int]) -> Smoother:
    table = _DegenerateTable(sc.camera, cfg.visual, cfg.lag_s)
    table.bad_keyframes = bad_keyframes
    return Smoother(sc.camera, EUROC_NOISE, cfg, landmark_table=table)


def test_a_solver_failure_is_recovered_counted_and_names_the_offending_key(noisy, caplog):
    sm = _degenerate_smoother(noisy, BackendConfig(), {10, 20})
    with caplog.at_level("WARNING", logger="vio"):
        online = noisy.feed(sm)
    st = sm.stats()
    assert st["resets"] == 2
    assert st["failed_keys"] == ["l1000010", "l1000020"]
    assert any("l1000010" in r.getMessage() for r in caplog.records)
    assert all(o is not None for o in online[25:])
    dp, ang = _errors(sm, noisy)
    assert dp.max() < 0.05 and ang.max() < 1.0


def test_consecutive_solver_failures_raise_estimator_error(noisy):
    sm = _degenerate_smoother(noisy, BackendConfig(max_consecutive_failures=3), set(range(5, 100)))
    with pytest.raises(EstimatorError, match="3 consecutive solver failures"):
        noisy.feed(sm)
    assert sm.stats()["resets"] == 3


def test_frames_without_observations_propagate_with_the_imu_and_never_crash(noisy):
    def blank(i, o):
        if 80 <= i < 110:  # 1.5 s of lost tracking, keyframes still requested
            assert len(o) > 0
            return FrameObservations(o.t_ns, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)),
                                     o.is_keyframe)
        return o

    sm = Smoother(noisy.camera, EUROC_NOISE, BackendConfig())
    online = noisy.feed(sm, obs_override=blank)
    assert all(o is not None for o in online[80:])
    dp, ang = _errors(sm, noisy)
    assert dp.max() < 0.03 and ang.max() < 0.5
    assert sm.stats()["resets"] == 0


def test_gross_outlier_tracks_are_removed_after_optimisation(noisy):
    def corrupt(i, o):
        if i <= 60:
            return o
        bad = (o.track_ids % 10) == 3
        uvl, uvr = o.uv_left.copy(), o.uv_right.copy()
        uvl[bad, 0] += 15.0
        uvr[bad, 0] += 15.0
        return FrameObservations(o.t_ns, o.track_ids, uvl, uvr, o.is_keyframe)

    results = {}
    for name, vis in (("rejecting", VisualConfig()), ("keeping", VisualConfig(outlier_reproj_px=1e9))):
        sm = Smoother(noisy.camera, EUROC_NOISE, BackendConfig(visual=vis))
        noisy.feed(sm, obs_override=corrupt)
        results[name] = (_errors(sm, noisy)[0].max(), sm.stats()["outlier_landmarks"])
    assert results["keeping"][1] == 0
    assert results["rejecting"][1] >= 5
    assert results["rejecting"][0] < 0.6 * results["keeping"][0]
    assert results["rejecting"][0] < 0.02


def test_the_window_stays_bounded_on_a_long_run():
    """40 s: states in the smoother and the update time must not grow with the run length.

    This also exercises the fixed-lag smoother's marginalisation of landmarks and
    poses in non-leaf cliques and of landmarks whose factors were removed on every
    keyframe, without a reset.
    """
    sc = make_scenario(seconds=40.0, seed=5, **NOISY)
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig(lag_s=1.5))
    sc.feed(sm)
    st = sm.stats()
    w = np.array(sm.window_history())
    q = len(w) // 4
    assert st["keyframes"] > 180
    assert w[-q:].max() <= 1.2 * w[q:2 * q].max()
    assert st["window_keys_max"] < 300
    assert st["landmarks_total"] > 3 * st["landmarks_in_window"]
    assert sm.window_size() == w[-1]
    # frames behind the window keep a final pose, not their IMU samples (memory flat per frame)
    assert sm.frames.held_imu_pieces() < 100 < len(sm.frames)
    assert st["resets"] == 0
    dp, _ = _errors(sm, sc)
    assert dp.max() < 0.05


def test_stats_report_timings_and_counts(exact_run):
    sm, _ = exact_run
    st = sm.stats()
    for key in ("keyframes", "frames", "resets", "landmarks_total", "landmarks_in_window", "update_ms", "frame_ms",
                "outlier_landmarks", "window_keys_max"):
        assert key in st
    assert st["update_ms"]["count"] == st["keyframes"] - 1
    assert st["update_ms"]["mean"] > 0


def test_backend_config_comes_from_a_mapping_and_rejects_unknown_keys():
    cfg = from_mapping(BackendConfig, {"lag_s": 3.0, "visual": {"robust_kernel": "cauchy"}})
    assert cfg.lag_s == 3.0 and cfg.visual.robust_kernel.value == "cauchy"
    with pytest.raises(ConfigError, match="did you mean 'lag_s'"):
        from_mapping(BackendConfig, {"lag": 3.0})


def _real_head_run(v101_head, cfg: BackendConfig):
    """The real V1_01 head IMU (standing drone), 40 frames, no visual observations."""
    import itertools

    mav = v101_head / "mav0"
    with open(mav / "imu0" / "data.csv") as fh:
        raw = np.loadtxt(itertools.islice((ln for ln in fh if not ln.startswith("#")), 1000), delimiter=",")
    with open(mav / "cam0" / "data.csv") as fh:
        t_cam = np.array([int(ln.split(",")[0]) for ln in fh if ln.strip() and not ln.startswith("#")], np.int64)
    from vio.types import ImuBatch

    imu = ImuBatch(raw[:, 0].astype(np.int64), raw[:, 1:4], raw[:, 4:7])
    sm = Smoother(euroc_camera(), EUROC_NOISE, cfg)
    for i, t in enumerate(t_cam):
        if i > 0:
            sm.add_imu(imu.slice(int(t_cam[i - 1]), int(t)))
        sm.add_frame(FrameObservations(int(t), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)),
                                       is_keyframe=(i % 4 == 0)))
    return sm


def test_the_real_standing_drone_stays_within_millimetres_of_its_start_with_zero_velocity_updates(v101_head):
    sm = _real_head_run(v101_head, BackendConfig())
    tr = sm.trajectory()
    assert len(tr) == 40  # init window frames get the initial pose
    drift = np.linalg.norm(tr.p_W_X - tr.p_W_X[0], axis=1).max()
    assert drift < 0.005, drift
    assert sm.stats()["zupt_keyframes"] >= 4
    # without them the IMU alone drifts (measured ~1.5 cm in this 1 s): the test can fail
    sm_off = _real_head_run(v101_head, BackendConfig(zupt=ZuptConfig(enabled=False)))
    drift_off = np.linalg.norm(sm_off.trajectory().p_W_X - tr.p_W_X[0], axis=1).max()
    assert drift_off > 2 * drift


def test_an_implausible_speed_counts_as_a_failure_and_repeated_ones_raise(noisy):
    sm = Smoother(noisy.camera, EUROC_NOISE, BackendConfig(max_speed_m_s=0.2))  # the scenario reaches ~1 m/s
    with pytest.raises(EstimatorError, match="consecutive solver failures"):
        noisy.feed(sm)
    assert sm.stats()["resets"] == 3
    assert sm.stats()["failed_keys"][0].startswith("v")


def test_landmarks_of_ended_tracks_leave_the_window_at_once_without_costing_accuracy(noisy):
    """Tracks end as landmarks leave the 120-track view: marginalised at once they no longer fill the window."""
    runs = {}
    for on in (True, False):
        sm = Smoother(noisy.camera, EUROC_NOISE, BackendConfig(visual=VisualConfig(marginalise_ended_tracks=on)))
        noisy.feed(sm)
        dp, _ = _errors(sm, noisy)
        runs[on] = (np.mean(sm.window_history()), np.sqrt(np.mean(dp ** 2)))
    assert runs[True][0] < 0.95 * runs[False][0]  # fewer variables in the window after each keyframe
    assert runs[True][1] < 1.05 * runs[False][1] and runs[True][1] < 0.01  # the same accuracy (RMS position)
