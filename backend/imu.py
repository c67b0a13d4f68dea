"""IMU preintegration helpers (GTSAM ``PreintegratedCombinedMeasurements``).

Frames: measurements are in the body (= IMU) frame B; the world W has z up and
gravity ``(0, 0, -g)`` (``MakeSharedU``).
"""

from __future__ import annotations

import gtsam
import numpy as np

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


def _sample_at(t: np.ndarray, x: np.ndarray, t_q: int) -> np.ndarray:
    """(D,) row of the (N, D) samples ``x`` at stamps (N,) ``t`` [ns] linearly interpolated at ``t_q`` [ns],
    which lies inside the span (the same arithmetic as ``np.interp`` on times relative to the first stamp)."""
    i = int(np.searchsorted(t, t_q, side="right")) - 1
    if i >= len(t) - 1:
        return x[-1]
    base = int(t[0])
    lo, hi, q = float(int(t[i]) - base), float(int(t[i + 1]) - base), float(t_q - base)
    return x[i] + (q - lo) * ((x[i + 1] - x[i]) / (hi - lo))


def _rotate(rotvec: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(M, 3) vectors ``v`` rotated by ``Exp(rotvec)`` row by row: Rodrigues,
    ``v + a (r x v) + b (r (r.v) - th^2 v)`` with ``a = sin(th)/th``, ``b = (1 - cos(th))/th^2`` (their
    Taylor series to ``th^4`` while every angle is below 0.05 rad: error below 1e-11)."""
    th2 = (rotvec * rotvec).sum(axis=1)
    if th2.max() < 2.5e-3:
        a = 1.0 - th2 * (1.0 / 6.0 - th2 / 120.0)
        b = 0.5 - th2 * (1.0 / 24.0 - th2 / 720.0)
    else:
        th = np.sqrt(th2)
        safe = np.where(th < 1e-4, 1.0, th)
        a = np.where(th < 1e-4, 1.0 - th2 / 6.0, np.sin(safe) / safe)
        b = np.where(th < 1e-4, 0.5 - th2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    r0, r1, r2 = rotvec[:, 0], rotvec[:, 1], rotvec[:, 2]
    v0, v1, v2 = v[:, 0], v[:, 1], v[:, 2]
    cross = np.stack([r1 * v2 - r2 * v1, r2 * v0 - r0 * v2, r0 * v1 - r1 * v0], axis=1)
    dot = (rotvec * v).sum(axis=1)
    return v * (1.0 - b * th2)[:, None] + a[:, None] * cross + (b * dot)[:, None] * rotvec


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
    i0 = int(np.searchsorted(t, t0, side="right"))  # samples strictly inside (t0, t1)
    i1 = int(np.searchsorted(t, t1, side="left"))
    q0, q1 = max(t0, int(t[0])), min(t1, int(t[-1]))  # the ends clamp to the span
    ga = np.hstack([batch.gyro_rad_s, batch.acc_m_s2])  # (N, 6): one interpolation for both
    ts = np.concatenate([[t0], t[i0:i1], [t1]])
    samples = np.vstack([_sample_at(t, ga, q0), ga[i0:i1], _sample_at(t, ga, q1)])
    dts = np.diff(ts) * 1e-9
    mid = 0.5 * (samples[:-1] + samples[1:])
    gm, am = mid[:, :3], mid[:, 3:]
    # GTSAM rotates each interval's acceleration with the rotation at its start
    # (first order in omega*dt); pre-rotating the bias-corrected mean acceleration
    # by half the interval's rotation makes the velocity/position update a midpoint rule.
    bias = pim.biasHat()
    b_a, b_g = np.asarray(bias.accelerometer()), np.asarray(bias.gyroscope())
    am = _rotate((gm - b_g) * (0.5 * dts[:, None]), am - b_a) + b_a
    for a_k, g_k, dt in zip(am, gm, dts.tolist()):
        if dt > 0:
            pim.integrateMeasurement(a_k, g_k, dt)
    return t1
