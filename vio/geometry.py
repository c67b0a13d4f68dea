"""Rotation and rigid-transform helpers on numpy arrays (scipy ``Rotation`` underneath)."""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation

from vio.types import ImuBatch


def integrate_gyro(imu: ImuBatch, bias_gyro: np.ndarray | None = None) -> np.ndarray:
    """Rotation of the body between the first and last sample of ``imu``.

    Midpoint integration of the bias-corrected rates.

    Args:
        imu: samples covering the interval, gyro in the body frame [rad/s].
        bias_gyro: (3,) gyroscope bias [rad/s] (zero if None).
    Returns:
        (3, 3) ``R_Bstart_Bend`` (maps end-body coordinates into start-body ones).
    """
    if len(imu) < 2:
        return np.eye(3)
    w = imu.gyro_rad_s - (np.zeros(3) if bias_gyro is None else np.asarray(bias_gyro))
    dt = np.diff(imu.t_ns).astype(np.float64) * 1e-9
    steps = Rotation.from_rotvec(0.5 * (w[1:] + w[:-1]) * dt[:, None]).as_matrix()  # (n-1, 3, 3), time order
    # composed as matrices: a Rotation product per sample cost ten times more (it runs every frame)
    return functools.reduce(np.matmul, steps)


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Inverse of a (4, 4) rigid transform ``T_A_B`` -> ``T_B_A`` (rotation transposed, no general matrix inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def rotation_angle_rad(R: np.ndarray) -> float:
    """Angle [rad] of a (3, 3) rotation matrix (from its trace, clipped against rounding)."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))
