"""IMU preintegration parameters and integration of the backend (exact analytic IMU)."""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backend_scenario import EUROC_NOISE, Motion  # noqa: E402

from vio.backend.config import ImuConfig  # noqa: E402
from vio.backend.imu import integrate_batch, make_preintegration_params  # noqa: E402
from vio.types import ImuBatch, ImuNoise  # noqa: E402


def test_preintegration_params_carry_the_sensor_yaml_densities_squared():
    p = make_preintegration_params(EUROC_NOISE, ImuConfig())
    I3 = np.eye(3)
    np.testing.assert_allclose(p.getGyroscopeCovariance(), 1.6968e-04**2 * I3, rtol=1e-12)
    np.testing.assert_allclose(p.getAccelerometerCovariance(), 2.0e-3**2 * I3, rtol=1e-12)
    np.testing.assert_allclose(p.getBiasOmegaCovariance(), 1.9393e-05**2 * I3, rtol=1e-12)
    np.testing.assert_allclose(p.getBiasAccCovariance(), 3.0e-3**2 * I3, rtol=1e-12)
    np.testing.assert_allclose(p.n_gravity, [0.0, 0.0, -9.81])


def test_no_default_identity_covariance_survives_in_the_preintegration_params():
    p = make_preintegration_params(EUROC_NOISE, ImuConfig())
    for get in (p.getGyroscopeCovariance, p.getAccelerometerCovariance, p.getBiasOmegaCovariance,
                p.getBiasAccCovariance, p.getIntegrationCovariance):
        assert not np.allclose(get(), np.eye(3)), get.__name__


def test_noise_inflation_factors_scale_the_covariances_quadratically():
    p = make_preintegration_params(EUROC_NOISE, ImuConfig(acc_noise_inflation=3.0, gyro_walk_inflation=2.0))
    np.testing.assert_allclose(p.getAccelerometerCovariance(), (3 * 2.0e-3) ** 2 * np.eye(3), rtol=1e-12)
    np.testing.assert_allclose(p.getBiasOmegaCovariance(), (2 * 1.9393e-05) ** 2 * np.eye(3), rtol=1e-12)


def test_a_non_identity_imu_to_body_transform_becomes_body_p_sensor():
    T = np.eye(4)
    T[:3, 3] = [0.1, 0.0, 0.0]
    noise = ImuNoise(1e-4, 1e-5, 1e-3, 1e-3, T_B_S=T)
    p = make_preintegration_params(noise, ImuConfig())
    np.testing.assert_allclose(p.getBodyPSensor().matrix(), T)


def _exact_imu(motion: Motion, t0: float, seconds: float, rate: int = 200):
    t = t0 + np.arange(int(round(seconds * rate)) + 1) / rate
    R, p, v, a, om = motion.state(t)
    f = np.einsum("nji,nj->ni", R, a + np.array([0.0, 0.0, 9.81]))
    batch = ImuBatch(np.round(t * 1e9).astype(np.int64), om, f)
    return batch, R, p, v


@pytest.mark.parametrize("t0", [3.0, 5.0, 7.5])
def test_noise_free_preintegration_reproduces_the_analytic_motion(t0):
    motion = Motion()
    batch, R, p, v = _exact_imu(motion, t0, 0.2)
    pim = gtsam.PreintegratedCombinedMeasurements(make_preintegration_params(EUROC_NOISE, ImuConfig()),
                                                  gtsam.imuBias.ConstantBias())
    integrate_batch(pim, batch)
    pred = pim.predict(gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R[0]), p[0]), v[0]), gtsam.imuBias.ConstantBias())
    assert abs(pim.deltaTij() - 0.2) < 1e-9
    assert np.linalg.norm(pred.pose().translation() - p[-1]) < 5e-6
    assert np.linalg.norm(pred.velocity() - v[-1]) < 5e-6
    dR = pred.pose().rotation().matrix().T @ R[-1]
    assert np.linalg.norm(gtsam.Rot3.Logmap(gtsam.Rot3(dR))) < 1e-6


def test_integrating_a_batch_in_frame_pieces_equals_integrating_it_at_once():
    batch, *_ = _exact_imu(Motion(), 4.0, 0.3)
    params = make_preintegration_params(EUROC_NOISE, ImuConfig())
    whole = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    integrate_batch(whole, batch)
    parts = gtsam.PreintegratedCombinedMeasurements(params, gtsam.imuBias.ConstantBias())
    t = batch.t_ns
    cuts = [int(t[0]), int(t[0]) + 50_000_000, int(t[0]) + 175_000_000, int(t[-1])]
    for a, b in zip(cuts[:-1], cuts[1:]):
        integrate_batch(parts, batch.slice(a, b))
    np.testing.assert_allclose(parts.deltaPij(), whole.deltaPij(), atol=1e-9)
    np.testing.assert_allclose(parts.deltaVij(), whole.deltaVij(), atol=1e-9)


def test_a_wrong_gravity_sign_breaks_the_prediction():
    motion = Motion()
    batch, R, p, v = _exact_imu(motion, 5.0, 0.2)
    errs = []
    for g in (9.81, -9.81):
        pim = gtsam.PreintegratedCombinedMeasurements(
            make_preintegration_params(EUROC_NOISE, ImuConfig(gravity_m_s2=g)), gtsam.imuBias.ConstantBias())
        integrate_batch(pim, batch)
        pred = pim.predict(gtsam.NavState(gtsam.Pose3(gtsam.Rot3(R[0]), p[0]), v[0]), gtsam.imuBias.ConstantBias())
        errs.append(np.linalg.norm(pred.pose().translation() - p[-1]))
    assert errs[0] < 1e-5
    assert errs[1] > 0.3  # 2 g over 0.2 s: 0.5 * 19.6 * 0.04 = 0.39 m


def _reference_integration(pim, batch: ImuBatch, t0: int, t1: int) -> None:
    """The midpoint rule written plainly: ends interpolated (held outside the span), every interval's mean
    acceleration rotated by half its mean bias-corrected gyro rotation (scipy), then GTSAM's update."""
    from scipy.spatial.transform import Rotation

    t = batch.t_ns
    inner = (t > t0) & (t < t1)
    ends = np.clip([t0, t1], t[0], t[-1])
    g_end, a_end = batch.interpolate(ends)
    ts = np.r_[t0, t[inner], t1]
    gs = np.vstack([g_end[:1], batch.gyro_rad_s[inner], g_end[1:]])
    accs = np.vstack([a_end[:1], batch.acc_m_s2[inner], a_end[1:]])
    b = pim.biasHat()
    for k in range(len(ts) - 1):
        dt = (ts[k + 1] - ts[k]) * 1e-9
        if dt <= 0:
            continue
        gm, am = 0.5 * (gs[k] + gs[k + 1]), 0.5 * (accs[k] + accs[k + 1])
        am = Rotation.from_rotvec((gm - b.gyroscope()) * 0.5 * dt).apply(am - b.accelerometer()) + b.accelerometer()
        pim.integrateMeasurement(am, gm, dt)


@pytest.mark.parametrize("rate", [1e-4, 2.0, 60.0])  # rad/s: tiny, ordinary, and half-steps above 0.05 rad
def test_integrate_batch_equals_the_plain_midpoint_rule(rate: float):
    rng = np.random.default_rng(11)
    params = make_preintegration_params(EUROC_NOISE, ImuConfig())
    bias = gtsam.imuBias.ConstantBias(np.array([0.05, -0.02, 0.1]), np.array([0.01, 0.003, -0.02]))
    for _ in range(20):
        n = int(rng.integers(1, 12))
        t = (10**9 + np.cumsum(rng.integers(3_000_000, 7_000_000, n))).astype(np.int64)
        batch = ImuBatch(t, rng.normal(size=(n, 3)) * rate, rng.normal(size=(n, 3)) + [0.0, 0.0, 9.81])
        t0 = int(t[0]) - int(rng.integers(0, 4_000_000))  # before, at or inside the span
        t1 = int(t[-1]) + int(rng.integers(-1_000_000, 4_000_000))
        if t1 <= t0:
            continue
        fast = gtsam.PreintegratedCombinedMeasurements(params, bias)
        ref = gtsam.PreintegratedCombinedMeasurements(params, bias)
        assert integrate_batch(fast, batch, t0, t1) == t1
        _reference_integration(ref, batch, t0, t1)
        assert ref.deltaTij() > 0
        np.testing.assert_allclose(fast.deltaRij().matrix(), ref.deltaRij().matrix(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.deltaPij(), ref.deltaPij(), rtol=0, atol=1e-12)
        np.testing.assert_allclose(fast.deltaVij(), ref.deltaVij(), rtol=0, atol=1e-12)
