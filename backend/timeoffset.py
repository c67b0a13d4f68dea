"""Camera-IMU time offset ``t_d``: estimated online from visual vs gyro rotations, applied to the IMU stamps.

Sign (Kalibr's ``timeshift_cam_imu``): ``t_imu = t_cam + t_d``. An image stamped ``t_cam`` was taken
when the IMU clock read ``t_cam + t_d``, so an IMU stamp becomes camera time as ``t_imu - t_d``
(``t_d > 0``: the IMU stamps run late).

* :class:`TimeOffsetEstimator` keeps the raw gyro of the last ``window_s`` and the frontend's
  frame-to-frame rotations (stereo PnP RANSAC: no gyro enters them; KLT is only *started* at the
  gyro prediction, the tracked pixels and so the rotation do not depend on it), both in the body
  frame, and solves by Gauss-Newton for ``(t_d, b_g)`` minimising
  ``sum_i rho(|Log(R_vis_i^T R_gyro_i(t_d, b_g))|^2)``, where ``R_gyro_i`` integrates the linearly
  interpolated, bias-corrected gyro over ``[t_{i-1} + t_d, t_i + t_d]`` (IMU clock). The shift's
  Jacobian is ``w(t_i + t_d) - R_gyro_i^T w(t_{i-1} + t_d)`` (body rates at the ends), the bias'
  about ``-dt I``; ``rho`` is Huber at 1.345 robust sigmas. ``sigma`` is the ``t_d`` entry of the
  sandwich covariance ``H^-1 S H^-1`` (``S``: Newey-West over neighbouring pairs). An estimate is used
  only once its sigma is below ``max_sigma_s`` and it differs from the applied one by more than
  ``max(min_change_s, 3 sigma)``: a synchronised sequence keeps ``t_d = 0`` exactly (bit-identical to
  the estimation switched off). Solutions come every ``update_interval_s`` of data; each one that agrees
  with the applied offset doubles the wait, up to ``max_update_interval_s`` (a settled offset costs few
  solves), and any other one brings it back.
  When the first applied estimate comes within ``replay_s`` of the start, the backend is rebuilt and the
  frames so far (their observations and raw IMU, kept until then) are replayed with it (:meth:`replay`):
  the biases, velocities and drift estimated with the wrong offset do not linger. The replayed backend is
  kept only when it made the same keyframes (the loop closer and the online output refer to them).
* :class:`ImuRetimer` wraps a ``frames_with_imu`` iterator: it hands each frame the IMU covering
  ``[t_prev, t_frame]`` in camera time, i.e. raw ``[t_prev + t_d, t_frame + t_d]`` with the ends
  interpolated, reading frames ahead when ``t_d > 0`` (the samples are in the next batches: an online
  system waits for them the same way). With ``t_d = 0`` the batches pass through unchanged.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

import numpy as np
from scipy.spatial.transform import Rotation

from vio.types import FrameObservations, ImuBatch, StereoFrame
from vio.warnings import warn

from .config import TimeOffsetConfig

if TYPE_CHECKING:
    from .smoother import Smoother

logger = logging.getLogger("vio.backend.timeoffset")

_SUBSTEPS = 8  # rotation integration steps per frame interval (piecewise-linear gyro, midpoint rule)
_HUBER = 1.345
_GN_ITERATIONS = 8
_HAC_LAG = 5


class TimeOffsetEstimator:
    """Online ``t_d`` [s] (``t_imu = t_cam + t_d``) from frame rotations against the raw gyro.

    Args:
        R_B_C: (3, 3) rotation of the camera the rotations refer to (rectified left) into the body.
        cfg: knobs (``initial_s`` is the applied value until an estimate replaces it).
    """

    def __init__(self, R_B_C: np.ndarray, cfg: TimeOffsetConfig | None = None) -> None:
        self.cfg = cfg or TimeOffsetConfig()
        self.R_B_C = np.asarray(R_B_C, np.float64)
        self.applied_ns = int(round(self.cfg.initial_s * 1e9))
        self.estimate_s: float | None = None  # latest solution (applied or not)
        self.sigma_s: float | None = None
        self.bias_gyro = np.zeros(3)
        self.solves = 0
        self.solve_cpu_s = 0.0  # process CPU time of the solves [s]
        self.changes = 0
        self._t: list[np.ndarray] = []  # raw gyro (IMU clock)
        self._w: list[np.ndarray] = []
        self._t_last: int | None = None  # last raw gyro stamp kept
        self._pairs: deque[tuple[int, int, np.ndarray]] = deque()  # (t0, t1) camera clock [ns], R_Bprev_Bcur
        self._t_frame: int | None = None
        self._next_solve_ns: int | None = None
        self._interval_ns = int(self.cfg.update_interval_s * 1e9)  # grows while solutions agree
        self.pairs_used = 0
        # what a replay needs: every frame's observations (no image) and the raw IMU since the start
        self._log: list[FrameObservations] | None = [] if self.cfg.estimate and self.cfg.replay_s > 0 else None
        self._raw_log: list[ImuBatch] = []
        self.replay_due = False
        self.replayed: bool | None = None  # None: no replay; True: replayed backend kept; False: discarded

    # ------------------------------------------------------------------ inputs
    def add_imu(self, batch: ImuBatch) -> None:
        """Raw IMU (its own clock); samples not after the last one kept are ignored."""
        if not self.cfg.estimate or batch is None or len(batch) == 0:
            return
        t = batch.t_ns
        keep = t > self._t_last if self._t_last is not None else np.ones(len(t), bool)
        if self._log is not None:
            self._raw_log.append(batch)
        if keep.any():
            self._t.append(t[keep])
            self._w.append(batch.gyro_rad_s[keep])
            self._t_last = int(t[keep][-1])

    def add_frame(self, obs: FrameObservations) -> None:
        """A frame's visual rotation since the previous frame (when the frontend gave one); solves when due."""
        t = int(obs.t_ns)
        prev, self._t_frame = self._t_frame, t
        if self._log is not None:
            if self._log and t - int(self._log[0].t_ns) > self.cfg.replay_s * 1e9:
                self._log, self._raw_log = None, []  # too late for a replay: stop keeping
            else:
                self._log.append(dataclasses.replace(obs, image_left=None))
        if not self.cfg.estimate or prev is None or obs.R_Cprev_Ccur is None or t <= prev:
            return
        R = self.R_B_C @ np.asarray(obs.R_Cprev_Ccur, np.float64) @ self.R_B_C.T
        self._pairs.append((prev, t, R))
        horizon = t - int(self.cfg.window_s * 1e9)
        while self._pairs and self._pairs[0][0] < horizon:
            self._pairs.popleft()
        if self._next_solve_ns is None:
            self._next_solve_ns = t + self._interval_ns
        if t >= self._next_solve_ns:
            self._trim_gyro(horizon - int(self.cfg.max_abs_s * 1e9) - 10**8)
            settled = self._solve_and_apply()
            base = int(self.cfg.update_interval_s * 1e9)
            most = max(int(self.cfg.max_update_interval_s * 1e9), base)
            self._interval_ns = min(2 * self._interval_ns, most) if settled else base
            self._next_solve_ns = t + self._interval_ns

    # ------------------------------------------------------------------ solution
    def _trim_gyro(self, t_min: int) -> None:
        if len(self._t) > 1:
            self._t, self._w = [np.concatenate(self._t)], [np.concatenate(self._w)]
        if self._t:
            keep = self._t[0] >= t_min
            self._t, self._w = [self._t[0][keep]], [self._w[0][keep]]

    def _solve_and_apply(self) -> bool:
        """Solve and apply a significant change; True when the solution is certain and agrees with the
        applied offset (the next solve may wait longer)."""
        if len(self._pairs) < self.cfg.min_pairs or not self._t:
            return False
        t_g = np.concatenate(self._t)
        w_g = np.concatenate(self._w)
        if len(t_g) < 2:
            return False
        pairs = list(self._pairs)
        t0 = np.array([p[0] for p in pairs], np.int64)
        t1 = np.array([p[1] for p in pairs], np.int64)
        R_vis = Rotation.from_matrix(np.stack([p[2] for p in pairs]))
        td0 = self.estimate_s if self.estimate_s is not None else self.applied_ns * 1e-9
        tic = time.process_time()
        sol = solve_time_offset(t_g, w_g, t0, t1, R_vis, td0, self.bias_gyro, self.cfg.max_abs_s)
        self.solve_cpu_s += time.process_time() - tic
        self.solves += 1
        if sol is None:
            return False
        td, sigma, bias, used = sol
        self.estimate_s, self.sigma_s, self.bias_gyro, self.pairs_used = td, sigma, bias, used
        if sigma > self.cfg.max_sigma_s:
            return False
        if abs(td - self.applied_ns * 1e-9) <= max(self.cfg.min_change_s, 3.0 * sigma):
            return True
        self.applied_ns = int(round(td * 1e6)) * 1000  # microseconds: stable, deterministic stamps
        self.changes += 1
        self.replay_due = self._log is not None
        logger.info("camera-IMU time offset t_d = %+.3f ms ± %.3f (t_imu = t_cam + t_d; %d frame pairs)",
                    self.applied_ns * 1e-6, sigma * 1e3, used)
        return False

    def replay(self, backend: "Smoother") -> "Smoother":
        """A new backend that processed every frame so far with the applied offset, or ``backend`` itself
        when the new one made other keyframes; the kept frames are dropped either way (one replay per run)."""
        from .smoother import Smoother

        log, raw_log = self._log or [], self._raw_log
        self._log, self._raw_log, self.replay_due = None, [], False
        if not log or not raw_log:
            return backend
        raw = raw_log[0]
        for b in raw_log[1:]:
            keep = b.t_ns > raw.t_ns[-1]
            raw = ImuBatch(np.concatenate([raw.t_ns, b.t_ns[keep]]), np.concatenate([raw.gyro_rad_s, b.gyro_rad_s[keep]]),
                           np.concatenate([raw.acc_m_s2, b.acc_m_s2[keep]]))
        new = Smoother(backend.camera, backend.noise, backend.cfg, max_keyframe_gap_s=backend.max_keyframe_gap_s)
        for t_map, T_map_B in backend.map_poses().items():  # a start in a prior map starts there again
            new.add_map_pose(t_map, T_map_B)
        td = self.applied_ns
        for i, obs in enumerate(log):
            if i > 0:
                batch = camera_time_batch(raw, int(log[i - 1].t_ns), int(obs.t_ns), td, backend.cfg.imu_gap_s * 1e9)
                if batch is not None:
                    new.add_imu(batch)
            new.add_frame(obs)
        same = [k.t_ns for k in new.keyframes()] == [k.t_ns for k in backend.keyframes()]
        self.replayed = same
        logger.info("backend replayed over %d frames with t_d = %+.3f ms: %s", len(log), td * 1e-6,
                    "kept" if same else "discarded (other keyframes)")
        return new if same else backend

    @property
    def offset_ns(self) -> int:
        """The applied ``t_d`` [ns]."""
        return self.applied_ns

    def finish(self) -> dict:
        """:meth:`stats`, with a warning when the estimated offset exceeds 5 ms (clocks not synchronised)."""
        if self.cfg.estimate and abs(self.applied_ns) > 5_000_000:
            sig = "" if self.sigma_s is None else f" ± {self.sigma_s * 1e3:.2f}"
            warn(f"camera-IMU time offset estimated at {self.applied_ns * 1e-6:+.2f} ms{sig} "
                 "(t_imu = t_cam + offset): check synchronisation")
        return self.stats()

    def stats(self) -> dict:
        """``time_offset_s`` (applied), ``time_offset_sigma_s`` (of the latest estimate; None before one)."""
        return {
            "time_offset_s": self.applied_ns * 1e-9,
            "time_offset_sigma_s": self.sigma_s,
            "time_offset_estimate_s": self.estimate_s,
            "time_offset_initial_s": self.cfg.initial_s,
            "time_offset_estimated": self.cfg.estimate,
            "time_offset_solves": self.solves,
            "time_offset_solve_cpu_s": self.solve_cpu_s,
            "time_offset_changes": self.changes,
            "time_offset_pairs": self.pairs_used,
            "time_offset_replayed": self.replayed,
        }


def _interp(t_s: np.ndarray, tg_s: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(M, 3) linearly interpolated gyro at (M,) times [s] (inside the samples' span)."""
    return np.stack([np.interp(t_s, tg_s, w[:, k]) for k in range(3)], axis=1)


def solve_time_offset(t_gyro_ns: np.ndarray, w_gyro: np.ndarray, t0_ns: np.ndarray, t1_ns: np.ndarray,
                      R_vis: Rotation, td0_s: float, bias0: np.ndarray, max_abs_s: float
                      ) -> tuple[float, float, np.ndarray, int] | None:
    """Gauss-Newton for ``(t_d, b_g)`` over frame pairs.

    Args:
        t_gyro_ns, w_gyro: (G,) raw IMU stamps [ns] and (G, 3) body angular rates [rad/s].
        t0_ns, t1_ns: (M,) camera times of each pair's previous / current frame [ns].
        R_vis: M visual rotations ``R_Bprev_Bcur`` (body frame).
        td0_s, bias0: start [s] and (3,) gyro bias [rad/s].
        max_abs_s: bound on ``|t_d|`` [s].
    Returns:
        (t_d [s], sigma [s], (3,) bias, pairs used) or None (too few covered pairs, no excitation, diverged).
    """
    base = int(t_gyro_ns[0])
    tg = (t_gyro_ns - base) * 1e-9
    a = (t0_ns - base) * 1e-9
    b = (t1_ns - base) * 1e-9
    dt = b - a
    td, bias = float(td0_s), np.asarray(bias0, np.float64).copy()
    frac = (np.arange(_SUBSTEPS) + 0.5) / _SUBSTEPS
    H = None
    for _ in range(_GN_ITERATIONS):
        ok = (a + td >= tg[0]) & (b + td <= tg[-1])
        if ok.sum() < 10:
            return None
        aa, bb, ddt = a[ok] + td, b[ok] + td, dt[ok]
        R = Rotation.identity(int(ok.sum()))
        h = (ddt / _SUBSTEPS)[:, None]
        for f in frac:
            R = R * Rotation.from_rotvec((_interp(aa + f * ddt, tg, w_gyro) - bias) * h)
        r = (R_vis[ok].inv() * R).as_rotvec()  # (M, 3)
        w0 = _interp(aa, tg, w_gyro) - bias
        w1 = _interp(bb, tg, w_gyro) - bias
        J_td = w1 - R.inv().apply(w0)  # (M, 3)
        # robust weights per pair from the residual norm (MAD scale)
        norm = np.linalg.norm(r, axis=1)
        scale = max(1.4826 * float(np.median(norm)), 1e-12)
        wgt = np.where(norm <= _HUBER * scale, 1.0, _HUBER * scale / np.maximum(norm, 1e-300))
        # normal equations of x = (td, bg): J = [J_td, -dt I]
        H = np.zeros((4, 4))
        g = np.zeros(4)
        H[0, 0] = np.sum(wgt * np.einsum("ij,ij->i", J_td, J_td))
        H[0, 1:] = H[1:, 0] = -np.sum((wgt * ddt)[:, None] * J_td, axis=0)
        H[1:, 1:] = np.eye(3) * np.sum(wgt * ddt ** 2)
        g[0] = np.sum(wgt * np.einsum("ij,ij->i", J_td, r))
        g[1:] = -np.sum((wgt * ddt)[:, None] * r, axis=0)
        try:
            dx = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return None
        td += float(dx[0])
        bias += dx[1:]
        if not np.isfinite(td) or abs(td) > max_abs_s:
            return None
        if abs(dx[0]) < 1e-6:
            break
    m = int(ok.sum())
    # sandwich covariance H^-1 S H^-1 with a Newey-West S (Bartlett weights over _HAC_LAG neighbours): the
    # residual noise is neither white (consecutive PnP rotations share a reference frame) nor of one size
    # (it grows with the motion), and the plain s^2 H^-1 was measured 2-3x too optimistic
    score = np.hstack([(wgt[:, None] * J_td * r).sum(axis=1, keepdims=True), -(wgt * ddt)[:, None] * r])  # (M, 4)
    S = score.T @ score
    for lag in range(1, min(_HAC_LAG, m - 1) + 1):
        c = score[lag:].T @ score[:-lag]
        S += (1.0 - lag / (_HAC_LAG + 1)) * (c + c.T)
    try:
        Hi = np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    cov = Hi @ S @ Hi
    sigma = float(np.sqrt(max(cov[0, 0], 0.0)))
    if not np.isfinite(sigma):
        return None
    return td, sigma, bias, m


def camera_time_batch(raw: ImuBatch, t0_ns: int, t1_ns: int, td_ns: int, gap_ns: float) -> ImuBatch | None:
    """The IMU of camera interval ``[t0, t1]`` [ns]: raw ``[t0 + td, t1 + td]`` (ends interpolated, never across
    an IMU gap longer than ``gap_ns``: :meth:`ImuBatch.between`) restamped by ``-td``. A start before the raw samples holds the first one (the IMU of a first frame with ``td < 0``
    began before the first batch the reader gives); an end past them stops there (the frame log holds it)."""
    if len(raw) == 0:
        return None
    start = max(t0_ns + td_ns, int(raw.t_ns[0]))
    end = min(t1_ns + td_ns, int(raw.t_ns[-1]))
    if end <= start:
        return None
    s = raw.between(start, end, gap_ns)
    if s is None:
        return None
    t, g, a = s.t_ns - td_ns, s.gyro_rad_s, s.acc_m_s2
    if t[0] > t0_ns:
        t, g, a = np.r_[t0_ns, t], np.vstack([g[:1], g]), np.vstack([a[:1], a])
    return ImuBatch(t, g, a)


class ImuRetimer:
    """``(frame, IMU since the previous frame)`` pairs with the IMU in camera time (``t_imu - t_d``).

    Args:
        source: a ``frames_with_imu`` iterator (raw IMU clock; None as the first batch).
        offset_ns: the ``t_d`` [ns] to apply, asked before each frame.
        on_raw_imu: called with every raw batch as it is read (the estimator's gyro).
    """

    def __init__(self, source: Iterator[tuple[StereoFrame, ImuBatch | None]], offset_ns: Callable[[], int],
                 on_raw_imu: Callable[[ImuBatch], None] | None = None, gap_ns: float = 25e6) -> None:
        self._gap_ns = float(gap_ns)
        self._source = source
        self._offset_ns = offset_ns
        self._on_raw = on_raw_imu
        self._queue: deque[StereoFrame] = deque()
        self._raw: ImuBatch | None = None  # recent raw samples (IMU clock)
        self._t_prev: int | None = None  # camera time of the previous frame handed out
        self._exhausted = False
        self._synced = True  # everything so far passed through unchanged (t_d was 0)
        self._last_batch: ImuBatch | None = None  # the source's batch of the newest frame read

    def __iter__(self) -> "ImuRetimer":
        return self

    def _pull(self) -> bool:
        """Read one more pair from the source into the queue and the raw buffer; False at its end."""
        if self._exhausted:
            return False
        try:
            frame, batch = next(self._source)
        except StopIteration:
            self._exhausted = True
            return False
        self._queue.append(frame)
        self._last_batch = batch
        if batch is not None and len(batch):
            if self._on_raw is not None:
                self._on_raw(batch)
            self._append(batch)
        return True

    def _append(self, batch: ImuBatch) -> None:
        if self._raw is None or len(self._raw) == 0:
            self._raw = batch
            return
        keep = batch.t_ns > self._raw.t_ns[-1]
        self._raw = ImuBatch(np.concatenate([self._raw.t_ns, batch.t_ns[keep]]),
                             np.concatenate([self._raw.gyro_rad_s, batch.gyro_rad_s[keep]]),
                             np.concatenate([self._raw.acc_m_s2, batch.acc_m_s2[keep]]))

    def _trim(self, t_min: int) -> None:
        raw = self._raw
        if raw is None or len(raw) < 2:
            return
        i = max(int(np.searchsorted(raw.t_ns, t_min, side="right")) - 1, 0)
        if i > 0:
            self._raw = ImuBatch(raw.t_ns[i:], raw.gyro_rad_s[i:], raw.acc_m_s2[i:])

    def __next__(self) -> tuple[StereoFrame, ImuBatch | None]:
        td = int(self._offset_ns())
        if td == 0 and self._synced and not self._queue:
            # nothing shifted so far: hand out exactly the source's pair (bit-identical to no retiming)
            if not self._pull():
                raise StopIteration
            frame = self._queue.popleft()
            self._t_prev = int(frame.t_ns)
            self._trim(self._t_prev - 10**9)
            return frame, self._last_batch
        self._synced = False
        if not self._queue and not self._pull():
            raise StopIteration
        frame = self._queue[0]
        t = int(frame.t_ns)
        while (self._raw is None or len(self._raw) == 0 or self._raw.t_ns[-1] < t + td) and self._pull():
            pass
        self._queue.popleft()
        out = None
        if self._t_prev is not None and self._raw is not None:
            out = camera_time_batch(self._raw, self._t_prev, t, td, self._gap_ns)
        self._t_prev = t
        self._trim(t + td - 10**9)
        return frame, out
