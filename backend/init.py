"""Initialisation: the static start from the IMU, and the choice between it and the moving start.

While the body stands still the accelerometer reads the reaction to gravity,
``f_B = R_W_B^T (0, 0, g)``: its direction gives roll and pitch (yaw is
unobservable: a fixed gauge, see gravity_aligned_rotation; the position is 0), the mean gyro gives the gyro
bias and the velocity is 0. The accelerometer bias cannot be separated from
gravity here and starts at 0.

The moving start (stereo-only relative poses, then gravity/velocity/bias
alignment) lives in :mod:`vio.backend.moving_init`; :class:`Initializer` runs
whichever the ``InitMode`` asks for (both in ``AUTO``: the first to succeed wins),
logs why it is still waiting and gives up after ``timeout_s``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from vio.errors import InitError
from vio.types import FrameObservations, ImuBatch

from .config import InitMode, StaticInitConfig

if TYPE_CHECKING:  # moving_init imports this module
    from .moving_init import MovingInitializer

logger = logging.getLogger("vio.backend.init")


@dataclass(frozen=True)
class InitialState:
    """The navigation state the estimator starts from.

    Attributes:
        t_ns: time of the state [ns] (end of the standstill window).
        R_W_B: (3, 3) body -> world rotation (gravity-aligned, yaw gauge fixed).
        p_W: (3,) position [m] (zero).
        v_W: (3,) velocity [m/s] (zero).
        bias_acc: (3,) accelerometer bias [m/s^2] (zero).
        bias_gyro: (3,) gyroscope bias [rad/s] (mean gyro over the window).
        window_start_ns: first IMU time of the standstill window [ns].
        acc_std_m_s2: largest per-axis accelerometer std in the window [m/s^2].
        gyro_norm_rad_s: norm of the mean gyro in the window [rad/s].
        moving: True when found by the moving start (looser priors).
        map_start: with poses in a prior map: ``used`` (True: W is the map's frame), checks and refusals.
    """

    t_ns: int
    R_W_B: np.ndarray
    p_W: np.ndarray
    v_W: np.ndarray
    bias_acc: np.ndarray
    bias_gyro: np.ndarray
    window_start_ns: int
    acc_std_m_s2: float
    gyro_norm_rad_s: float
    moving: bool = False
    map_start: dict | None = None


def gravity_aligned_rotation(acc_mean_B: np.ndarray) -> np.ndarray:
    """(3, 3) R_W_B whose world z is along the measured (3,) specific force ``acc_mean_B`` in B.

    Roll and pitch follow from gravity; the yaw gauge (unobservable) is fixed so that
    the body axis most orthogonal to gravity projects onto world +x. Unlike a ZYX-Euler
    "yaw 0" this is well defined at any attitude (EuRoC's body x points up: pitch 90 deg).
    """
    z_B = np.asarray(acc_mean_B, dtype=np.float64)
    z_B = z_B / np.linalg.norm(z_B)
    e = np.eye(3)[int(np.argmin(np.abs(z_B)))]
    x_B = e - (e @ z_B) * z_B
    x_B /= np.linalg.norm(x_B)
    y_B = np.cross(z_B, x_B)
    return np.vstack([x_B, y_B, z_B])  # rows: world axes expressed in B


@dataclass(frozen=True)
class StandstillStats:
    """IMU statistics over a window (block means reject vibration).

    Attributes:
        acc_std: largest per-axis std of block-mean accelerations [m/s^2].
        gyro_std: largest per-axis std of block-mean gyro rates [rad/s].
        acc_mean: (3,) mean specific force in B [m/s^2].
        gyro_mean: (3,) mean angular rate in B [rad/s].
        gyro_norm: norm of ``gyro_mean`` [rad/s].
    """

    acc_std: float
    gyro_std: float
    acc_mean: np.ndarray
    gyro_mean: np.ndarray
    gyro_norm: float


def standstill_stats(t_ns: np.ndarray, acc: np.ndarray, gyro: np.ndarray, average_s: float) -> StandstillStats | None:
    """Statistics of (N,) int64 times, (N, 3) accelerations [m/s^2] and rates [rad/s]; None if < 3 blocks.

    Rotor vibration (EuRoC's standing drone: ~1 m/s^2 raw accelerometer std)
    averages out in block means of ``average_s``; real motion does not.
    """
    if len(t_ns) < 3:
        return None
    dt = float(np.median(np.diff(t_ns))) * 1e-9
    m = max(1, int(round(average_s / max(dt, 1e-6))))
    nb = len(acc) // m
    if nb < 3:
        return None
    acc_b = acc[: nb * m].reshape(nb, m, 3).mean(axis=1)
    gyro_b = gyro[: nb * m].reshape(nb, m, 3).mean(axis=1)
    gyro_mean = gyro.mean(axis=0)
    return StandstillStats(
        acc_std=float(np.max(np.std(acc_b, axis=0))), gyro_std=float(np.max(np.std(gyro_b, axis=0))),
        acc_mean=acc.mean(axis=0), gyro_mean=gyro_mean, gyro_norm=float(np.linalg.norm(gyro_mean)),
    )


def motion_reason(st: StandstillStats, cfg: StaticInitConfig, g: float,
                  bias_gyro: np.ndarray | None = None) -> str | None:
    """Why the window is not a standstill (None if it is).

    With a known ``bias_gyro`` [rad/s] the gyro test uses the bias-corrected mean rate.
    """
    if st.acc_std > cfg.max_acc_std_m_s2:
        return f"moving: accel std {st.acc_std:.3f} > thresh {cfg.max_acc_std_m_s2} m/s^2"
    rate = st.gyro_norm if bias_gyro is None else float(np.linalg.norm(st.gyro_mean - bias_gyro))
    limit = cfg.max_gyro_norm_rad_s if bias_gyro is None else cfg.max_gyro_std_rad_s
    if rate > limit or st.gyro_std > cfg.max_gyro_std_rad_s:
        return (f"rotating: gyro norm {rate:.3f} (thresh {limit}) / std {st.gyro_std:.3f} "
                f"(thresh {cfg.max_gyro_std_rad_s}) rad/s")
    ratio = float(np.linalg.norm(st.acc_mean)) / g
    if not (cfg.min_gravity_ratio <= ratio <= cfg.max_gravity_ratio):
        return f"|mean accel| is {ratio:.3f} g, expected ~1 (units? accelerometer in g?)"
    return None


class StaticInitializer:
    """Collects IMU samples until a standstill window is found.

    ``add_imu`` feeds samples, ``try_initialize(t_ns)`` returns an
    :class:`InitialState` once the last ``window_s`` seconds are static, logs why
    it is still waiting at most once per second of data, and raises
    :class:`InitError` when ``timeout_s`` of IMU data passed without a standstill.
    """

    def __init__(self, cfg: StaticInitConfig, gravity_m_s2: float, log_waiting: bool = True) -> None:
        self.cfg = cfg
        self.log_waiting = log_waiting
        self.g = abs(float(gravity_m_s2))
        self._t: list[np.ndarray] = []
        self._gyro: list[np.ndarray] = []
        self._acc: list[np.ndarray] = []
        self._t_first: int | None = None
        self._last_log_ns: int | None = None
        self.last_reason = "no IMU data yet"

    def add_imu(self, batch: ImuBatch) -> None:
        """Append a (N,) batch; samples at or before the last stored time are skipped."""
        if len(batch) == 0:
            return
        t = batch.t_ns
        keep = np.ones(len(t), bool) if not self._t else t > self._t[-1][-1]
        if not np.any(keep):
            return
        self._t.append(t[keep])
        self._gyro.append(batch.gyro_rad_s[keep])
        self._acc.append(batch.acc_m_s2[keep])
        if self._t_first is None:
            self._t_first = int(t[keep][0])
        # keep only what a window needs (bounded memory while waiting)
        t_all = np.concatenate(self._t)
        start = int(np.searchsorted(t_all, t_all[-1] - int(2 * self.cfg.window_s * 1e9)))
        if start > 0:
            self._t = [t_all[start:]]
            self._gyro = [np.concatenate(self._gyro)[start:]]
            self._acc = [np.concatenate(self._acc)[start:]]

    def _wait(self, t_ns: int, reason: str) -> None:
        self.last_reason = reason
        if self.log_waiting and (self._last_log_ns is None or t_ns - self._last_log_ns >= 1_000_000_000):
            logger.info("initialisation waiting: %s", reason)
            self._last_log_ns = t_ns
        if self._t_first is not None and (t_ns - self._t_first) * 1e-9 > self.cfg.timeout_s:
            raise InitError(
                f"no standstill found in {self.cfg.timeout_s:.1f} s of IMU data ({reason}); the static "
                "initialisation needs the sequence to start at rest (try --start at a static part, or raise "
                "backend.init thresholds)"
            )

    def try_initialize(self, t_ns: int) -> InitialState | None:
        """Initial state at ``t_ns`` [ns] if the window ending there is static, else None."""
        if not self._t:
            self._wait(t_ns, "no IMU data yet")
            return None
        t = np.concatenate(self._t)
        gyro = np.concatenate(self._gyro)
        acc = np.concatenate(self._acc)
        w0 = t_ns - int(self.cfg.window_s * 1e9)
        if t[0] > w0 + int(0.02e9):
            self._wait(t_ns, f"collecting a {self.cfg.window_s:.2f} s standstill window "
                             f"({(t_ns - t[0]) * 1e-9:.2f} s so far)")
            return None
        sel = (t >= w0) & (t <= t_ns)
        if np.count_nonzero(sel) < 10:
            self._wait(t_ns, f"only {np.count_nonzero(sel)} IMU samples in the window")
            return None
        st = standstill_stats(t[sel], acc[sel], gyro[sel], self.cfg.average_s)
        if st is None:
            self._wait(t_ns, "too few IMU samples in the window for block statistics")
            return None
        reason = motion_reason(st, self.cfg, self.g)
        if reason is not None:
            self._wait(t_ns, reason)
            return None
        acc_std, gyro_norm, gyro_mean, acc_mean = st.acc_std, st.gyro_norm, st.gyro_mean, st.acc_mean
        R_W_B = gravity_aligned_rotation(acc_mean)
        logger.info("static initialisation at t=%d ns: accel std %.3f m/s^2, gyro norm %.4f rad/s",
                    t_ns, acc_std, gyro_norm)
        return InitialState(
            t_ns=int(t_ns), R_W_B=R_W_B, p_W=np.zeros(3), v_W=np.zeros(3), bias_acc=np.zeros(3),
            bias_gyro=gyro_mean.copy(), window_start_ns=int(w0), acc_std_m_s2=acc_std,
            gyro_norm_rad_s=gyro_norm,
        )


class Initializer:
    """Finds the first state per ``InitMode`` from the IMU and the frontend's keyframes.

    Args:
        mode: static only, moving only, or both (``AUTO``: the first to succeed).
        static: the standstill detector (also consulted, without its timeout, in ``AUTO``).
        moving: the moving-start aligner (None in ``STATIC`` mode).
        timeout_s: give up (``InitError``) after this much frame time without a state [s].
    """

    def __init__(self, mode: InitMode, static: StaticInitializer, moving: MovingInitializer | None,
                 timeout_s: float) -> None:
        if moving is None and mode is not InitMode.STATIC:
            raise ValueError(f"init mode {mode.value} needs a moving-start initializer")
        self.mode = mode
        self.static = static
        self.moving = moving
        self.timeout_s = timeout_s
        self.wait_reason = "no frame yet"
        self._t_first_frame: int | None = None
        self._last_wait_log: int | None = None

    def add_imu(self, batch: ImuBatch) -> None:
        """IMU samples (body frame) since the previous frame."""
        self.static.add_imu(batch)
        if self.moving is not None:
            self.moving.add_imu(batch)

    def try_initialize(self, obs: FrameObservations) -> InitialState | None:
        """The initial state at this frame, or None (``wait_reason`` says why); InitError after the timeout."""
        t = int(obs.t_ns)
        mode = self.mode
        if self._t_first_frame is None:
            self._t_first_frame = t
        state = None
        if mode is InitMode.STATIC:
            state = self.static.try_initialize(t)  # logs its reasons, raises InitError on timeout
            self.wait_reason = self.static.last_reason
            return state
        if mode is InitMode.AUTO:
            try:
                state = self.static.try_initialize(t)
            except InitError:
                state = None
        if state is None and obs.is_keyframe:
            state = self.moving.add_keyframe(obs)
        if state is not None:
            return state
        reason = self.moving.last_reason
        if mode is InitMode.AUTO:
            reason = f"{self.static.last_reason}; {reason}"
        self.wait_reason = reason
        if self._last_wait_log is None or t - self._last_wait_log >= 1_000_000_000:
            logger.info("initialisation waiting: %s", reason)
            self._last_wait_log = t
        if (t - self._t_first_frame) * 1e-9 > self.timeout_s:
            raise InitError(f"no initialisation within {self.timeout_s:.1f} s ({reason}); the sequence "
                            "needs a standstill or textured, well-excited motion at its start")
        return None
