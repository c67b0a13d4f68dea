"""Moving-start initialisation (stereo-only poses + IMU alignment) on exact synthetic inputs.

The scenario starts moving at t = 0 (quintic ramp to ~0.5 m/s within 0.5 s), so
no standstill window exists and the AUTO mode must take the moving start.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backend_scenario import EUROC_NOISE, Motion, make_scenario, pose_errors  # noqa: E402

from vio.backend.config import BackendConfig, InitMode, MovingInitConfig, StaticInitConfig  # noqa: E402
from vio.backend.moving_init import kabsch, stereo_points  # noqa: E402
from vio.backend.smoother import Smoother  # noqa: E402
from vio.errors import InitError  # noqa: E402
from vio.types import FrameObservations  # noqa: E402

MOVING = Motion(static_s=0.0, ramp_s=0.5)
NOISY = dict(pixel_sigma=0.5, imu_noise=True, bias_acc=(0.05, -0.03, 0.04), bias_gyro=(0.003, -0.002, 0.004))


def _init_checks(sm: Smoother, online, sc):
    i0 = next(i for i, o in enumerate(online) if o is not None)
    st = sm.initial_state
    R_true = sc.T_W_B_true[i0][:3, :3]
    z_err = np.degrees(np.arccos(np.clip((R_true.T @ [0, 0, 1]) @ (st.R_W_B.T @ [0, 0, 1]), -1, 1)))
    v_err = np.linalg.norm(R_true.T @ sc.v_W_true[i0] - st.R_W_B.T @ st.v_W)
    return i0, st, z_err, v_err


def test_a_moving_start_recovers_gravity_velocity_and_then_every_pose_noise_free():
    sc = make_scenario(seconds=6.0, motion=MOVING)
    assert np.linalg.norm(sc.v_W_true[20]) > 0.3  # really moving when it initialises
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    online = sc.feed(sm)
    i0, st, z_err, v_err = _init_checks(sm, online, sc)
    assert st.moving and i0 == 20  # 6 keyframes, one every 4 frames
    assert z_err < 0.02 and v_err < 1e-3
    tr = sm.trajectory()
    assert tr.t_ns[0] == sc.frame_t_ns[0]  # the frames before the initialisation are posed by stereo odometry
    dp, ang = pose_errors(tr.t_ns, tr.matrices(), sc)
    assert dp.max() < 2e-4 and ang.max() < 0.01


def test_a_moving_start_with_noise_and_biases_stays_bounded_and_finds_the_gyro_bias():
    """Bound: gravity 0.5 deg (acc bias 0.05 m/s^2 alone tilts it ~0.3 deg), velocity 5 cm/s, poses 2 cm."""
    sc = make_scenario(seconds=6.0, seed=4, motion=MOVING, **NOISY)
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    online = sc.feed(sm)
    _, st, z_err, v_err = _init_checks(sm, online, sc)
    assert st.moving
    assert z_err < 0.5 and v_err < 0.05
    np.testing.assert_allclose(st.bias_gyro, sc.bias_gyro, atol=1e-3)
    dp, ang = pose_errors(*(lambda t: (t.t_ns, t.matrices()))(sm.trajectory()), sc)
    assert dp.max() < 0.02 and ang.max() < 0.6


def test_a_short_count_keeps_collecting_keyframes_until_they_span_min_span_s():
    """Keyframes every 0.2 s: 3 of them span only 0.4 s, so the buffer grows to 5 (0.8 s) before aligning."""
    sc = make_scenario(seconds=3.0, motion=MOVING)
    cfg = BackendConfig(moving_init=MovingInitConfig(keyframes=3, min_span_s=0.8))
    sm = Smoother(sc.camera, EUROC_NOISE, cfg)
    online = sc.feed(sm)
    i0, st, z_err, v_err = _init_checks(sm, online, sc)
    assert st.moving and i0 == 16  # frames 0, 4, 8, 12, 16
    assert z_err < 0.02 and v_err < 1e-3


def test_auto_mode_prefers_the_standstill_when_there_is_one():
    sc = make_scenario(seconds=3.0)
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig(init_mode=InitMode.AUTO))
    sc.feed(sm)
    assert sm.initialised and not sm.initial_state.moving


def test_static_mode_never_takes_the_moving_start():
    sc = make_scenario(seconds=3.0, motion=MOVING)
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig(init_mode=InitMode.STATIC,
                                                        init=StaticInitConfig(timeout_s=10.0)))
    sc.feed(sm)
    assert not sm.initialised
    assert "thresh" in sm.stats()["init_wait_reason"]


def test_moving_without_tracks_gives_up_with_both_reasons_once_per_second(caplog):
    sc = make_scenario(seconds=4.0, motion=MOVING)

    def blank(i, o):
        return FrameObservations(o.t_ns, np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)), o.is_keyframe)

    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig(init=StaticInitConfig(timeout_s=3.0)))
    with caplog.at_level(logging.INFO, logger="vio"), pytest.raises(InitError, match="no initialisation within 3.0 s"):
        sc.feed(sm, obs_override=blank)
    waits = [r.getMessage() for r in caplog.records if "waiting" in r.getMessage()]
    assert 3 <= len(waits) <= 5
    assert "stereo tracks" in waits[-1] and "thresh" in waits[-1]


def test_kabsch_and_stereo_points_invert_a_known_motion():
    rng = np.random.default_rng(0)
    P = rng.uniform([-2, -1, 2], [2, 1, 8], (30, 3))
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
    T[:3, 3] = [0.1, -0.2, 0.3]
    Q = (P - T[:3, 3]) @ T[:3, :3]  # P = R Q + t
    np.testing.assert_allclose(kabsch(P, Q), T, atol=1e-12)
    sc = make_scenario(seconds=0.1)
    o = sc.obs[0]
    pts = stereo_points(sc.camera, o.uv_left, o.uv_right)
    T_W_C = sc.T_W_B_true[0] @ np.asarray(sc.camera.T_B_Rl)
    np.testing.assert_allclose(pts @ T_W_C[:3, :3].T + T_W_C[:3, 3], sc.landmarks_W[o.track_ids], atol=1e-9)
