"""IMU preintegration helpers (GTSAM ``PreintegratedCombinedMeasurements``).

Frames: measurements are in the body (= IMU) frame B; the world W has z up and
gravity ``(0, 0, -g)`` (``MakeSharedU``).
"""

from __future__ import annotations

import gtsam
import numpy as np
from scipy.spatial.transform import Rotation

from vio.types import ImuBatch, ImuNoise

from .config import ImuConfig


def make_preintegration_params(noise: ImuNoise, cfg: ImuConfig) -> gtsam.PreintegrationCombinedParams:
    """Combined-IMU preintegration parameters with every covariance set from ``noise``.

    GTSAM takes continuous-time covariances: the sensor.yaml densities squared
    (times the configured inflation squared). ``noise.T_B_S`` becomes ``body_P_sensor``
    when it is not the identity.
    """
    params = gtsam.PreintegrationCombinedParams.MakeSharedU(cfg.gravity_m_s2)
    I3 = np.eye(3)
    params.setGyroscopeCovariance((noise.gyro_noise_density * cfg.gyro_noise_inflation) ** 2 * I3)
    params.setAccelerometerCovariance((noise.acc_noise_density * cfg.acc_noise_inflation) ** 2 * I3)
    params.setBiasOmegaCovariance((noise.gyro_random_walk * cfg.gyro_walk_inflation) ** 2 * I3)
    params.setBiasAccCovariance((noise.acc_random_walk * cfg.acc_walk_inflation) ** 2 * I3)
    params.setIntegrationCovariance(cfg.integration_sigma**2 * I3)
    if not np.allclose(noise.T_B_S, np.eye(4), atol=1e-12):
        params.setBodyPSensor(gtsam.Pose3(np.asarray(noise.T_B_S)))
    return params


def bias_from_arrays(bias_acc: np.ndarray, bias_gyro: np.ndarray) -> gtsam.imuBias.ConstantBias:
    """ConstantBias from (3,) accelerometer [m/s^2] and (3,) gyroscope [rad/s] biases."""
    return gtsam.imuBias.ConstantBias(np.asarray(bias_acc, float), np.asarray(bias_gyro, float))


def integrate_batch(pim: gtsam.PreintegratedCombinedMeasurements, batch: ImuBatch,
                    t_start_ns: int | None = None, t_end_ns: int | None = None) -> int:
    """Integrate ``batch`` into ``pim`` over [t_start_ns, t_end_ns] (defaults: the batch span).

    Each interval between consecutive samples uses the mean of its two end
    samples, the acceleration rotated to the middle of the interval (a midpoint
    rule: second-order accurate for smooth motion, GTSAM's own update is first order). Parts of the requested
    span outside the batch hold the nearest sample (used when a batch stops short
    of the frame time). Returns the time actually integrated up to [ns].
    """
    t = batch.t_ns
    if len(t) == 0:
        return t_start_ns if t_start_ns is not None else 0
    t0 = int(t[0]) if t_start_ns is None else int(t_start_ns)
    t1 = int(t[-1]) if t_end_ns is None else int(t_end_ns)
    if t1 <= t0:
        return t0
    keep = (t > t0) & (t < t1)
    g0, a0 = batch.interpolate(np.array([max(t0, int(t[0]))]))  # clamps outside the span
    g1, a1 = batch.interpolate(np.array([min(t1, int(t[-1]))]))
    ts = np.concatenate([[t0], t[keep], [t1]])
    gs = np.concatenate([g0, batch.gyro_rad_s[keep], g1])
    accs = np.concatenate([a0, batch.acc_m_s2[keep], a1])
    dts = np.diff(ts) * 1e-9
    gm = 0.5 * (gs[:-1] + gs[1:])
    am = 0.5 * (accs[:-1] + accs[1:])
    # GTSAM rotates each interval's acceleration with the rotation at its start
    # (first order in omega*dt); pre-rotating the bias-corrected mean acceleration
    # by half the interval's rotation makes the velocity/position update a midpoint rule.
    bias = pim.biasHat()
    b_a, b_g = np.asarray(bias.accelerometer()), np.asarray(bias.gyroscope())
    am = Rotation.from_rotvec((gm - b_g) * (0.5 * dts[:, None])).apply(am - b_a) + b_a
    for k in range(len(dts)):
        if dts[k] > 0:
            pim.integrateMeasurement(am[k], gm[k], float(dts[k]))
    return t1
