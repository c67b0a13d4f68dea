"""Static-start initialisation from the IMU (synthetic and the real EuRoC V1_01 head)."""

from __future__ import annotations

import itertools
import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.backend.config import StaticInitConfig
from vio.backend.init import StaticInitializer, gravity_aligned_rotation
from vio.errors import InitError
from vio.types import ImuBatch

G = 9.81


def _static_imu(R_W_B: np.ndarray, seconds: float, bias_gyro=(0.0, 0.0, 0.0), seed: int = 0,
                acc_sigma: float = 0.0, t0_ns: int = 10**12) -> ImuBatch:
    rng = np.random.default_rng(seed)
    n = int(seconds * 200) + 1
    t = t0_ns + np.arange(n, dtype=np.int64) * 5_000_000
    f = R_W_B.T @ np.array([0.0, 0.0, G])
    acc = np.tile(f, (n, 1)) + rng.normal(0, acc_sigma, (n, 3))
    gyro = np.tile(np.asarray(bias_gyro, float), (n, 1))
    return ImuBatch(t, gyro, acc)


def _run(init: StaticInitializer, batch: ImuBatch, frame_dt_ns: int = 50_000_000):
    t = batch.t_ns
    for tf in range(int(t[0]) + frame_dt_ns, int(t[-1]) + 1, frame_dt_ns):
        init.add_imu(batch.slice(tf - frame_dt_ns, tf))
        state = init.try_initialize(tf)
        if state is not None:
            return state
    return None


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_static_start_recovers_roll_and_pitch_from_gravity_and_the_gyro_bias(seed):
    R_true = Rotation.random(random_state=seed).as_matrix()
    bias_gyro = np.array([0.002, -0.02, 0.07])
    batch = _static_imu(R_true, 2.0, bias_gyro=bias_gyro, seed=seed, acc_sigma=0.02)
    state = _run(StaticInitializer(StaticInitConfig(), G), batch)
    assert state is not None
    # world z seen from the body agrees (roll/pitch); yaw is a free gauge
    z_true = R_true.T @ [0, 0, 1]
    z_est = state.R_W_B.T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(z_true @ z_est, -1, 1))) < 0.1
    np.testing.assert_allclose(state.bias_gyro, bias_gyro, atol=1e-9)
    np.testing.assert_allclose(state.v_W, 0)
    np.testing.assert_allclose(state.p_W, 0)
    assert np.allclose(state.R_W_B @ state.R_W_B.T, np.eye(3)) and np.linalg.det(state.R_W_B) > 0


def test_a_wrong_attitude_would_be_detected_by_the_roll_pitch_check():
    """The check above can fail: a start tilted by 5 deg gives a 5 deg gravity error."""
    R_true = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    state = _run(StaticInitializer(StaticInitConfig(), G), _static_imu(R_true, 2.0))
    R_tilted = Rotation.from_euler("x", 5, degrees=True).as_matrix() @ state.R_W_B
    z_true = R_true.T @ [0, 0, 1]
    assert np.degrees(np.arccos(np.clip(z_true @ (R_tilted.T @ [0, 0, 1]), -1, 1))) > 4.9


def test_gravity_aligned_rotation_works_at_euroc_attitude_with_body_x_up():
    R = gravity_aligned_rotation(np.array([9.78, 0.1, -0.3]))
    np.testing.assert_allclose(R @ (np.array([9.78, 0.1, -0.3]) / np.linalg.norm([9.78, 0.1, -0.3])),
                               [0, 0, 1], atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_motion_keeps_it_waiting_with_a_reason_logged_at_most_once_per_second(caplog):
    n = 5 * 200 + 1
    t = 10**12 + np.arange(n, dtype=np.int64) * 5_000_000
    ts = (t - t[0]) * 1e-9
    gyro = np.column_stack([0.8 * np.sin(2 * ts), 0.5 * np.cos(3 * ts), 0.2 * np.sin(ts)])
    acc = np.column_stack([np.zeros(n), np.zeros(n), np.full(n, G)]) + np.column_stack(
        [2 * np.sin(3 * ts), np.cos(2 * ts), np.zeros(n)])
    batch = ImuBatch(t, gyro, acc)
    init = StaticInitializer(StaticInitConfig(timeout_s=30.0), G)
    with caplog.at_level(logging.INFO, logger="vio.backend.init"):
        assert _run(init, batch) is None
    waits = [r for r in caplog.records if "waiting" in r.getMessage()]
    assert 4 <= len(waits) <= 6  # 5 s of data, 20 frames/s: one line per second, not per frame
    assert any("thresh" in r.getMessage() for r in waits)
    assert "thresh" in init.last_reason


def test_no_standstill_gives_up_with_init_error_after_the_timeout():
    n = 4 * 200 + 1
    t = 10**12 + np.arange(n, dtype=np.int64) * 5_000_000
    ts = (t - t[0]) * 1e-9
    gyro = np.column_stack([0.8 * np.sin(2 * ts), np.zeros(n), np.zeros(n)])
    acc = np.tile([0.0, 0.0, G], (n, 1))
    init = StaticInitializer(StaticInitConfig(timeout_s=2.0), G)
    with pytest.raises(InitError, match="no standstill found in 2.0 s"):
        _run(init, ImuBatch(t, gyro, acc))


def test_accelerations_in_g_units_are_not_taken_for_a_standstill():
    batch = _static_imu(np.eye(3), 2.0)
    batch_g = ImuBatch(batch.t_ns, batch.gyro_rad_s, batch.acc_m_s2 / G)
    init = StaticInitializer(StaticInitConfig(), G)
    assert _run(init, batch_g) is None
    assert "units" in init.last_reason


def test_the_real_euroc_standing_drone_initialises_despite_rotor_vibration(v101_head):
    with open(v101_head / "mav0" / "imu0" / "data.csv") as fh:
        raw = np.loadtxt(itertools.islice((ln for ln in fh if not ln.startswith("#")), 600), delimiter=",")
    t = raw[:, 0].astype(np.int64)
    batch = ImuBatch(t, raw[:, 1:4], raw[:, 4:7])
    assert np.max(np.std(batch.acc_m_s2[:200], axis=0)) > 0.25  # raw vibration exceeds the threshold
    state = _run(StaticInitializer(StaticInitConfig(), G), batch)
    assert state is not None
    assert (state.t_ns - t[0]) * 1e-9 == pytest.approx(1.0, abs=0.06)
    # EuRoC's body x points up (the IMU reads +g on x at rest)
    assert (state.R_W_B.T @ [0, 0, 1])[0] > 0.9
    # V1_01's known gyro bias is about (-0.002, 0.021, 0.077) rad/s
    np.testing.assert_allclose(state.bias_gyro, [-0.002, 0.021, 0.077], atol=0.005)
