"""Zero-velocity updates: detect an IMU standstill at a keyframe and add the factors that hold it still.

Settings: :class:`vio.backend.config.ZuptConfig` (its docstring gives the
thresholds' reasons). A keyframe whose last ``window_s`` of IMU passes the
block-mean standstill test of :mod:`vio.backend.init` (the ZUPT's tighter
accelerometer and gyro limits, the gyro rate corrected by the current bias
estimate) gets a zero-velocity prior on ``V(k)``, and a zero-motion
``BetweenFactorPose3(X(k-1), X(k))`` when the previous keyframe was static too.
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
from gtsam.symbol_shorthand import V, X

from vio.types import ImuBatch

from .config import StaticInitConfig, ZuptConfig
from .init import motion_reason, standstill_stats

# IMU kept beyond the tested window [s], so a window that ends between two batches is complete
_KEEP_MARGIN_S = 0.1


class ZeroVelocityUpdater:
    """Recent IMU buffer, standstill test and zero-velocity factors.

    Args:
        cfg: zero-velocity settings.
        init: static-start settings (block length and gravity-ratio limits of the standstill test).
        gravity_m_s2: gravity magnitude [m/s^2].
    """

    def __init__(self, cfg: ZuptConfig, init: StaticInitConfig, gravity_m_s2: float) -> None:
        self.cfg = cfg
        self.average_s = init.average_s
        self.g = abs(gravity_m_s2)
        self._test_cfg = dataclasses.replace(init, max_acc_std_m_s2=cfg.max_acc_std_m_s2,
                                             max_gyro_std_rad_s=cfg.max_gyro_std_rad_s)
        self._recent: list[ImuBatch] = []  # batches covering the last window_s
        self._last_kf_static = False
        self.count = 0  # keyframes that got the factors

    def add_imu(self, batch: ImuBatch) -> None:
        """Keep the (non-empty) batch and drop those that ended before the window of the newest one."""
        self._recent.append(batch)
        keep_from = int(batch.t_ns[-1]) - int((self.cfg.window_s + _KEEP_MARGIN_S) * 1e9)
        while len(self._recent) > 1 and int(self._recent[0].t_ns[-1]) < keep_from:
            self._recent.pop(0)

    def is_static(self, t_ns: int, bias_gyro: np.ndarray) -> bool:
        """Whether the IMU window ending at ``t_ns`` [ns] is a standstill, given the (3,) gyro bias [rad/s]."""
        if not self._recent:
            return False
        t = np.concatenate([b.t_ns for b in self._recent])
        sel = (t >= t_ns - int(self.cfg.window_s * 1e9)) & (t <= t_ns)
        if (t_ns - t[0]) * 1e-9 < 0.95 * self.cfg.window_s:
            return False
        t, uniq = np.unique(t[sel], return_index=True)
        acc = np.concatenate([b.acc_m_s2 for b in self._recent])[sel][uniq]
        gyro = np.concatenate([b.gyro_rad_s for b in self._recent])[sel][uniq]
        st = standstill_stats(t, acc, gyro, self.average_s)
        return st is not None and motion_reason(st, self._test_cfg, self.g, bias_gyro) is None

    def skip(self) -> None:
        """A keyframe without an IMU window (an IMU gap): no factors; the next one has no static predecessor."""
        self._last_kf_static = False

    def add_factors(self, k: int, t_ns: int, bias_gyro: np.ndarray, graph: gtsam.NonlinearFactorGraph) -> None:
        """Add the zero-velocity factors of keyframe ``k`` at ``t_ns`` [ns] to ``graph`` if it is static."""
        zc = self.cfg
        static = zc.enabled and self.is_static(t_ns, bias_gyro)
        if static:
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, zc.vel_sigma_m_s)))
            if self._last_kf_static:
                sig = np.r_[np.full(3, zc.rot_sigma_rad), np.full(3, zc.pos_sigma_m)]
                graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig)))
            self.count += 1
        self._last_kf_static = static
