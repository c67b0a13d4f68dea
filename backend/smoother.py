"""Stereo-inertial fixed-lag smoother on GTSAM (keyframe states ``X(k) V(k) B(k)``).

Frames: W is the gravity-aligned world of the initialisation (z up; origin at
the static start, or at the first keyframe of a moving start), B the body
(= IMU), Rl the rectified left camera.

Per keyframe the smoother adds, in one ``update``:

* ``CombinedImuFactor(X(k-1), V(k-1), X(k), V(k), B(k-1), B(k))`` from the
  running preintegration (values predicted from it, never from ground truth);
* ``GenericStereoFactor3D`` on landmarks ``L(n)`` with ``Cal3_S2Stereo`` and
  ``body_P_sensor = T_B_Rl``, wrapped in a robust (Huber/Cauchy) noise. A track
  becomes a landmark once it has valid stereo (disparity and row limits) in
  ``min_keyframe_observations`` keyframes, initialised by stereo triangulation
  from the (optimised) pose of its first keyframe. Explicit landmarks were
  chosen over ``SmartStereoProjectionPoseFactor`` (not benchmarked): they give
  the map and per-factor outlier removal directly, and smart factors that
  reference marginalised poses break the fixed-lag smoother (gtsam#1976).

The window is an ``IncrementalFixedLagSmoother`` (lag ``lag_s``): variables
whose last timestamp is older than the lag are marginalised, so cost and memory
stay bounded. After each update, landmarks whose new factors reproject worse
than ``outlier_reproj_px`` lose all their factors (removed in the next update,
a weak prior keeps the variable determined until it is marginalised) and their
track is ignored from then on.

Every update is guarded: on any solver error (GTSAM's C++ exceptions such as
``IndeterminantLinearSystemException`` surface as ``RuntimeError``/``IndexError``/
``ValueError``) or a keyframe speed above ``max_speed_m_s`` (divergence), the
offending key is logged (decoded, e.g. ``l1000010``), the smoother is rebuilt
from the last good keyframe state with priors plus the new IMU factor (landmarks
are dropped and re-created from the next stereo observations), and the reset is
counted; ``max_consecutive_failures`` failures in a row raise
:class:`vio.errors.EstimatorError`.

While the IMU shows a standstill (see :class:`vio.backend.config.ZuptConfig`)
keyframes get a zero-velocity prior and a zero-motion factor to the previous
static keyframe. Frames without observations (tracking loss) simply propagate
with the IMU; keyframes are still created at least every ``max_keyframe_gap_s``.

Non-keyframe poses: the online estimate is the IMU prediction from the latest
optimised keyframe; :meth:`Smoother.trajectory` re-propagates the stored IMU
samples from the *final* estimate of the preceding keyframe (its final bias).
Once that keyframe leaves the window its state is final, so the frame's pose
is fixed then and its IMU samples are dropped (memory per frame: one pose).
"""

from __future__ import annotations

import dataclasses
import logging
import re
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.errors import EstimatorError, InitError
from vio.stats import summarize
from vio.types import FrameObservations, ImuBatch, ImuNoise, KeyframeState, RectifiedStereoCamera, Trajectory
from vio.warnings import warn

from .config import BackendConfig, InitMode, RobustKernel
from .imu import bias_from_arrays, integrate_batch, make_preintegration_params
from .init import InitialState, StaticInitializer, motion_reason, standstill_stats
from .moving_init import MovingInitializer
from .window import FixedLagWindow

logger = logging.getLogger("vio.backend.smoother")

_LANDMARK_CHR = "l"


def L(n: int) -> int:
    """Landmark key ``l<n>``."""
    return gtsam.symbol(_LANDMARK_CHR, n)


def describe_key(key: int) -> str:
    """Human-readable GTSAM key (``x12``, ``l305``) or the raw integer."""
    try:
        return str(gtsam.Symbol(key).string())
    except Exception:  # noqa: BLE001 - a key that is not a Symbol
        return str(key)


def offending_key(err: Exception) -> str | None:
    """The variable a GTSAM exception message names (decoded), if any."""
    msg = str(err)
    m = re.search(r"Symbol:\s*([A-Za-z]\d+)", msg) or re.search(r"variable\s+'?([A-Za-z]\d+)'?", msg)
    if m:
        return m.group(1)
    m = re.search(r"(\d{6,})", msg)
    if m:
        return describe_key(int(m.group(1)))
    return None


class _Diverged(RuntimeError):
    """The update succeeded but the new state is implausible (treated like a solver failure)."""


@dataclass(frozen=True)
class FrameEstimate:
    """Causal (online) estimate for one frame.

    Attributes:
        t_ns: frame time [ns].
        T_W_B: (4, 4) body -> world pose [m].
        v_W: (3,) velocity in W [m/s].
        is_keyframe: whether the frame created a state ``X(k)``.
        kf_index: the keyframe index if it did.
    """

    t_ns: int
    T_W_B: np.ndarray
    v_W: np.ndarray
    is_keyframe: bool
    kf_index: int | None = None


@dataclass
class _Keyframe:
    t_ns: int
    nav: gtsam.NavState
    bias: gtsam.imuBias.ConstantBias


@dataclass
class _FrameRecord:
    t_ns: int
    base_kf: int  # keyframe the IMU is propagated from (-1: before init)
    pieces: list[tuple[ImuBatch, int, int]] = field(default_factory=list)
    is_keyframe: bool = False
    T_W_B: np.ndarray | None = None  # final pose once the base keyframe left the window (pieces dropped)


def _nav_to_T(nav: gtsam.NavState) -> np.ndarray:
    return nav.pose().matrix()


class Smoother:
    """Stereo-inertial odometry backend.

    Usage per stereo frame (IMU first, then the frame's observations)::

        smoother.add_imu(batch)               # ImuBatch covering (t_prev_frame, t_frame]
        est = smoother.add_frame(obs)         # FrameEstimate, or None while initialising

    Args:
        camera: rectified stereo camera (intrinsics, baseline, ``T_B_Rl``).
        noise: IMU noise densities (sensor.yaml, continuous time).
        cfg: backend configuration.
    """

    def __init__(self, camera: RectifiedStereoCamera, noise: ImuNoise, cfg: BackendConfig | None = None) -> None:
        self.cfg = cfg or BackendConfig()
        self.camera = camera
        self.noise = noise
        self.params = make_preintegration_params(noise, self.cfg.imu)
        self._K = gtsam.Cal3_S2Stereo(camera.fx, camera.fy, 0.0, camera.cx, camera.cy, camera.baseline_m)
        self._T_B_Rl = np.asarray(camera.T_B_Rl, dtype=np.float64)
        self._body_P_cam = gtsam.Pose3(self._T_B_Rl)
        vc = self.cfg.visual
        base = gtsam.noiseModel.Isotropic.Sigma(3, vc.pixel_sigma_px)
        if vc.robust_kernel is RobustKernel.HUBER:
            self._pix_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(vc.robust_k), base)
        elif vc.robust_kernel is RobustKernel.CAUCHY:
            self._pix_noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(vc.robust_k), base)
        else:
            self._pix_noise = base
        self._lm_prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)

        self._initializer = StaticInitializer(self.cfg.init, self.cfg.imu.gravity_m_s2,
                                              log_waiting=self.cfg.init_mode is InitMode.STATIC)
        self._moving_init = (MovingInitializer(camera, self.params, self.cfg.moving_init, self.cfg.imu.gravity_m_s2)
                             if self.cfg.init_mode is not InitMode.STATIC else None)
        self._t_first_frame: int | None = None
        self._last_wait_log: int | None = None
        self._wait_reason = "no frame yet"
        self._init_state: InitialState | None = None
        self._t0_ns: int | None = None
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None
        self._t_imu_ns: int | None = None  # time the running PIM is integrated up to
        self._last_batch: ImuBatch | None = None
        self._pieces: list[tuple[ImuBatch, int, int]] = []  # IMU pieces since the last frame
        self._recent: list[ImuBatch] = []  # batches covering the last zupt.window_s (standstill test)
        self._last_kf_static = False
        self._zupt_cfg = dataclasses.replace(self.cfg.init, max_acc_std_m_s2=self.cfg.zupt.max_acc_std_m_s2,
                                             max_gyro_std_rad_s=self.cfg.zupt.max_gyro_std_rad_s)
        self._zupt_count = 0

        self._fls: FixedLagWindow | None = None
        self._kfs: list[_Keyframe] = []
        self._frames: list[_FrameRecord] = []
        self._preinit_frames: list[int] = []
        self._n_final = 0  # frames[:_n_final] hold final poses (or are keyframes)
        # landmarks
        self._next_lm = 0
        self._track_to_lm: dict[int, int] = {}  # track id -> landmark number (active or gone)
        self._lm_track: dict[int, int] = {}  # landmark number -> track id
        self._lm_t: dict[int, float] = {}  # landmark number -> window timestamp = last observation [s, relative]
        self._lm_factors: dict[int, list[int]] = {}  # landmark number -> factor indices in the smoother
        self._lm_pos: dict[int, np.ndarray] = {}  # landmark number -> latest (3,) position in W
        self._pending: dict[int, list[tuple[int, np.ndarray]]] = {}  # track id -> [(kf, (3,) uL uR v)]
        self._bad_tracks: set[int] = set()
        self._to_remove: list[int] = []
        self._new_factor_indices: list[int] = []
        self._extra_factors: list = []  # factors queued for the next update (priors on rejected landmarks)
        # statistics
        self._update_ms: list[float] = []
        self._update_cpu_ms: list[float] = []  # process CPU time (robust to a shared machine)
        self._frame_ms: list[float] = []
        self._resets = 0
        self._consecutive_failures = 0
        self._outliers = 0
        self._failed_keys: list[str] = []
        self._window_sizes: list[int] = []

    # ------------------------------------------------------------------ public API
    @property
    def initialised(self) -> bool:
        return self._init_state is not None

    @property
    def bias_gyro(self) -> np.ndarray:
        """(3,) latest gyroscope bias estimate [rad/s] (zero before initialisation)."""
        return np.asarray(self._kfs[-1].bias.gyroscope()) if self._kfs else np.zeros(3)

    def add_imu(self, batch: ImuBatch) -> None:
        """Add IMU samples (body frame) covering the interval since the previous frame."""
        if len(batch) == 0:
            return
        self._recent.append(batch)
        keep_from = int(batch.t_ns[-1]) - int((self.cfg.zupt.window_s + 0.1) * 1e9)
        while len(self._recent) > 1 and int(self._recent[0].t_ns[-1]) < keep_from:
            self._recent.pop(0)
        if self._init_state is None:
            self._initializer.add_imu(batch)
            if self._moving_init is not None:
                self._moving_init.add_imu(batch)
            self._last_batch = batch
            return
        t_end = int(batch.t_ns[-1])
        if self._t_imu_ns is not None and t_end <= self._t_imu_ns:
            return
        t_start = self._t_imu_ns if self._t_imu_ns is not None else int(batch.t_ns[0])
        integrate_batch(self._pim, batch, t_start, t_end)
        self._pieces.append((batch, t_start, t_end))
        self._t_imu_ns = t_end
        self._last_batch = batch

    def add_frame(self, obs: FrameObservations) -> FrameEstimate | None:
        """Process one frame's observations; returns the online body estimate (None while initialising)."""
        tic = time.perf_counter()
        try:
            return self._add_frame(obs)
        finally:
            self._frame_ms.append((time.perf_counter() - tic) * 1e3)

    def keyframes(self) -> list[KeyframeState]:
        """Best estimates of all keyframe states so far (final ones for marginalised keyframes)."""
        self._refresh_window()
        out = []
        for k, kf in enumerate(self._kfs):
            out.append(KeyframeState(
                kf_index=k, t_ns=kf.t_ns, T_W_B=_nav_to_T(kf.nav), v_W=np.asarray(kf.nav.velocity()),
                bias_acc=np.asarray(kf.bias.accelerometer()), bias_gyro=np.asarray(kf.bias.gyroscope()),
            ))
        return out

    def landmarks(self) -> np.ndarray:
        """(M, 3) landmark positions in W [m] (all landmarks ever created, latest estimates)."""
        self._refresh_window()
        if not self._lm_pos:
            return np.zeros((0, 3))
        return np.array([self._lm_pos[n] for n in sorted(self._lm_pos)])

    def trajectory(self) -> Trajectory:
        """Best final body poses, one per processed frame that has an estimate.

        Keyframes take their smoothed state; other frames re-propagate the IMU
        from the final state and bias of the preceding keyframe. Frames of the
        static initialisation window get the initial pose (the body stood still);
        frames before that window have no estimate and are left out.
        """
        self._refresh_window()
        t_out: list[int] = []
        T_out: list[np.ndarray] = []
        if self._init_state is not None:
            T0 = self._kf_T(0)
            for t in self._preinit_frames:
                if t >= self._init_state.window_start_ns:
                    t_out.append(t)
                    T_out.append(T0)
        pim = None
        base = -2
        for rec in self._frames:
            if rec.is_keyframe:
                t_out.append(rec.t_ns)
                T_out.append(self._kf_T(rec.base_kf))
                continue
            if rec.T_W_B is not None:
                t_out.append(rec.t_ns)
                T_out.append(rec.T_W_B)
                continue
            kf = self._kfs[rec.base_kf]
            if rec.base_kf != base:
                pim = gtsam.PreintegratedCombinedMeasurements(self.params, kf.bias)
                base = rec.base_kf
            for batch, t0, t1 in rec.pieces:
                integrate_batch(pim, batch, t0, t1)
            t_out.append(rec.t_ns)
            T_out.append(_nav_to_T(pim.predict(kf.nav, kf.bias)))
        if not t_out:
            return Trajectory.empty()
        order = np.argsort(np.asarray(t_out), kind="stable")
        T = np.asarray(T_out)[order]
        return Trajectory.from_matrices(np.asarray(t_out, np.int64)[order], T)

    def stats(self) -> dict:
        """JSON-serialisable statistics: resets, update times [ms] (wall and process CPU, per keyframe),
        add_frame wall time per frame [ms], landmark and window sizes, zero-velocity updates."""
        return {
            "initialised": self.initialised,
            "init_wait_reason": None if self.initialised else self._wait_reason,
            "keyframes": len(self._kfs),
            "frames": len(self._frames) + len(self._preinit_frames),
            "resets": self._resets,
            "failed_keys": list(self._failed_keys[-20:]),
            "outlier_landmarks": self._outliers,
            "zupt_keyframes": self._zupt_count,
            "landmarks_total": len(self._lm_pos),
            "landmarks_in_window": self._landmarks_in_window(),
            "window_keys_last": self._window_sizes[-1] if self._window_sizes else 0,
            "window_keys_max": max(self._window_sizes) if self._window_sizes else 0,
            "update_ms": summarize(self._update_ms),
            "update_cpu_ms": summarize(self._update_cpu_ms),
            "frame_ms": summarize(self._frame_ms),
        }

    def window_size(self) -> int:
        """Number of variables currently in the smoother."""
        return 0 if self._fls is None else self._fls.size()

    # ------------------------------------------------------------------ frames
    def _t_rel(self, t_ns: int) -> float:
        return (int(t_ns) - int(self._t0_ns)) * 1e-9

    def _add_frame(self, obs: FrameObservations) -> FrameEstimate | None:
        t = int(obs.t_ns)
        if self._init_state is None:
            state = self._try_initialize(obs)
            if state is None:
                self._preinit_frames.append(t)
                return None
            self._start(state, obs)
            return FrameEstimate(t, self._kf_T(0), np.asarray(self._kfs[0].nav.velocity()), True, 0)

        # bring the PIM to the frame time (hold the last sample over a short IMU gap)
        if self._t_imu_ns is not None and t > self._t_imu_ns and self._last_batch is not None:
            integrate_batch(self._pim, self._last_batch, self._t_imu_ns, t)
            self._pieces.append((self._last_batch, self._t_imu_ns, t))
            self._t_imu_ns = t
        last = self._kfs[-1]
        if t <= last.t_ns:
            warn(f"backend: frame at {t} ns is not after the last keyframe ({last.t_ns} ns); skipped")
            self._pieces = []
            return None
        nav_pred = self._pim.predict(last.nav, last.bias)
        gap = (t - last.t_ns) * 1e-9
        if not (obs.is_keyframe or gap >= self.cfg.max_keyframe_gap_s):
            self._frames.append(_FrameRecord(t, len(self._kfs) - 1, self._pieces))
            self._pieces = []
            return FrameEstimate(t, _nav_to_T(nav_pred), np.asarray(nav_pred.velocity()), False, None)
        k = self._add_keyframe(obs, nav_pred)
        self._frames.append(_FrameRecord(t, k, self._pieces, is_keyframe=True))
        self._pieces = []
        kf = self._kfs[k]
        return FrameEstimate(t, _nav_to_T(kf.nav), np.asarray(kf.nav.velocity()), True, k)

    def _try_initialize(self, obs: FrameObservations) -> InitialState | None:
        t = int(obs.t_ns)
        mode = self.cfg.init_mode
        if self._t_first_frame is None:
            self._t_first_frame = t
        state = None
        if mode is InitMode.STATIC:
            state = self._initializer.try_initialize(t)  # logs its reasons, raises InitError on timeout
            self._wait_reason = self._initializer.last_reason
            return state
        if mode is InitMode.AUTO:
            try:
                state = self._initializer.try_initialize(t)
            except InitError:
                state = None
        if state is None and obs.is_keyframe:
            state = self._moving_init.add_keyframe(obs)
        if state is not None:
            return state
        reason = self._moving_init.last_reason
        if mode is InitMode.AUTO:
            reason = f"{self._initializer.last_reason}; {reason}"
        self._wait_reason = reason
        if self._last_wait_log is None or t - self._last_wait_log >= 1_000_000_000:
            logger.info("initialisation waiting: %s", reason)
            self._last_wait_log = t
        if (t - self._t_first_frame) * 1e-9 > self.cfg.init.timeout_s:
            raise InitError(f"no initialisation within {self.cfg.init.timeout_s:.1f} s ({reason}); the sequence "
                            "needs a standstill or textured, well-excited motion at its start")
        return None

    def _start(self, state: InitialState, obs: FrameObservations) -> None:
        """Create keyframe 0 at the initial state with priors."""
        self._init_state = state
        self._t0_ns = int(obs.t_ns)
        pose = gtsam.Pose3(gtsam.Rot3(state.R_W_B), state.p_W)
        bias = bias_from_arrays(state.bias_acc, state.bias_gyro)
        nav = gtsam.NavState(pose, state.v_W)
        self._kfs.append(_Keyframe(int(obs.t_ns), nav, bias))
        self._frames.append(_FrameRecord(int(obs.t_ns), 0, [], is_keyframe=True))
        self._new_smoother()
        inflation = self.cfg.moving_init.prior_inflation if state.moving else 1.0
        graph, values = self._prior_graph(0, nav, bias, inflation=inflation)
        stamps = {X(0): 0.0, V(0): 0.0, B(0): 0.0}
        self._fls.update(graph, values, stamps, [])
        self._reset_pim(bias, int(obs.t_ns))
        self._remember_pending(0, obs, pose.matrix())
        self._window_sizes.append(self.window_size())

    def _new_smoother(self) -> None:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        p.relinearizeSkip = self.cfg.relinearize_skip
        self._fls = FixedLagWindow(self.cfg.lag_s, p)

    def _prior_graph(self, k: int, nav: gtsam.NavState, bias, inflation: float):
        pc = self.cfg.prior
        graph = gtsam.NonlinearFactorGraph()
        pose_sig = np.r_[np.full(3, pc.rot_sigma_rad), np.full(3, pc.pos_sigma_m)] * inflation
        graph.add(gtsam.PriorFactorPose3(X(k), nav.pose(), gtsam.noiseModel.Diagonal.Sigmas(pose_sig)))
        graph.add(gtsam.PriorFactorVector(V(k), np.asarray(nav.velocity()),
                                          gtsam.noiseModel.Isotropic.Sigma(3, pc.vel_sigma_m_s * inflation)))
        bias_sig = np.r_[np.full(3, pc.bias_acc_sigma_m_s2), np.full(3, pc.bias_gyro_sigma_rad_s)]
        graph.add(gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)))
        values = gtsam.Values()
        values.insert(X(k), nav.pose())
        values.insert(V(k), np.asarray(nav.velocity()))
        values.insert(B(k), bias)
        return graph, values

    def _reset_pim(self, bias, t_ns: int) -> None:
        if self._pim is None:
            self._pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        else:
            self._pim.resetIntegrationAndSetBias(bias)
        self._t_imu_ns = int(t_ns)

    # ------------------------------------------------------------------ keyframes
    def _add_keyframe(self, obs: FrameObservations, nav_pred: gtsam.NavState) -> int:
        k = len(self._kfs)
        prev = self._kfs[-1]
        t_rel = self._t_rel(obs.t_ns)
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        imu_factor = gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), self._pim)
        graph.add(imu_factor)
        values.insert(X(k), nav_pred.pose())
        values.insert(V(k), np.asarray(nav_pred.velocity()))
        values.insert(B(k), prev.bias)
        stamps = {X(k): t_rel, V(k): t_rel, B(k): t_rel}
        self._zupt_factors(k, int(obs.t_ns), prev, graph)
        n_before = graph.size()
        vis = self._visual_factors(k, obs, nav_pred.pose().matrix(), graph, values, stamps)
        for f in self._extra_factors:
            graph.add(f)
        self._extra_factors = []
        self._kfs.append(_Keyframe(int(obs.t_ns), nav_pred, prev.bias))
        remove = self._to_remove

        tic, tic_cpu = time.perf_counter(), time.process_time()
        est = self._guarded_update(graph, values, stamps, remove, k)
        self._to_remove = []
        if est is None:
            est = self._reset(k, prev, nav_pred, imu_factor, t_rel)
            vis = []
        else:
            idx = self._new_factor_indices
            for i, (n, _j, _m) in enumerate(vis):
                self._lm_factors.setdefault(n, []).append(int(idx[n_before + i]))
        self._update_ms.append((time.perf_counter() - tic) * 1e3)
        self._update_cpu_ms.append((time.process_time() - tic_cpu) * 1e3)

        self._store_estimates(est, k, [n for n, _, _ in vis])
        if vis:
            self._reject_outliers(est, vis)
        kf = self._kfs[k]
        self._reset_pim(kf.bias, int(obs.t_ns))
        self._window_sizes.append(int(est.size()))
        self._forget_marginalised(t_rel)
        return k

    def _forget_marginalised(self, t_rel: float) -> None:
        """Drop bookkeeping of landmarks that left the window (their last estimate stays in the map)."""
        t_min = t_rel - self.cfg.lag_s
        for n in [n for n, t in self._lm_t.items() if t < t_min]:
            del self._lm_t[n]
            self._lm_factors.pop(n, None)
            tid = self._lm_track.pop(n, None)
            if tid is not None and self._track_to_lm.get(tid) == n:
                del self._track_to_lm[tid]

    def _is_static(self, t_ns: int, bias_gyro: np.ndarray) -> bool:
        if not self._recent:
            return False
        t = np.concatenate([b.t_ns for b in self._recent])
        sel = (t >= t_ns - int(self.cfg.zupt.window_s * 1e9)) & (t <= t_ns)
        if (t_ns - t[0]) * 1e-9 < 0.95 * self.cfg.zupt.window_s:
            return False
        t, uniq = np.unique(t[sel], return_index=True)
        acc = np.concatenate([b.acc_m_s2 for b in self._recent])[sel][uniq]
        gyro = np.concatenate([b.gyro_rad_s for b in self._recent])[sel][uniq]
        st = standstill_stats(t, acc, gyro, self.cfg.init.average_s)
        return st is not None and motion_reason(st, self._zupt_cfg, abs(self.cfg.imu.gravity_m_s2), bias_gyro) is None

    def _zupt_factors(self, k: int, t_ns: int, prev: _Keyframe, graph: gtsam.NonlinearFactorGraph) -> None:
        zc = self.cfg.zupt
        static = zc.enabled and self._is_static(t_ns, np.asarray(prev.bias.gyroscope()))
        if static:
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, zc.vel_sigma_m_s)))
            if self._last_kf_static:
                sig = np.r_[np.full(3, zc.rot_sigma_rad), np.full(3, zc.pos_sigma_m)]
                graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(sig)))
            self._zupt_count += 1
        self._last_kf_static = static

    def _guarded_update(self, graph, values, stamps, remove, k: int) -> gtsam.Values | None:
        try:
            self._fls.update(graph, values, stamps, [int(i) for i in remove])
            self._new_factor_indices = list(self._fls.new_factor_indices)
            for _ in range(self.cfg.extra_iterations):
                self._fls.iterate()
            est = self._fls.estimate()
            speed = float(np.linalg.norm(est.atVector(V(k))))
            if not np.isfinite(speed) or speed > self.cfg.max_speed_m_s:
                raise _Diverged(f"speed {speed:.1f} m/s above max_speed_m_s {self.cfg.max_speed_m_s} "
                                f"(Symbol: v{k})")
        except (RuntimeError, IndexError, ValueError) as err:  # GTSAM's C++ exceptions as pybind maps them
            key = offending_key(err)
            self._resets += 1
            self._consecutive_failures += 1
            self._failed_keys.append(key or "?")
            first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
            warn(f"backend: smoother update failed near {key or 'an unknown key'} ({first[:160]}); "
                 f"rebuilding from the last good state (reset {self._resets}, "
                 f"{self._consecutive_failures} in a row)")
            if self._consecutive_failures >= self.cfg.max_consecutive_failures:
                raise EstimatorError(
                    f"backend: {self._consecutive_failures} consecutive solver failures (last near "
                    f"{key or 'an unknown key'}); the estimate cannot be trusted"
                ) from err
            return None
        self._consecutive_failures = 0
        return est

    def _reset(self, k: int, prev: _Keyframe, nav_pred: gtsam.NavState, imu_factor, t_rel: float) -> gtsam.Values:
        """Fresh smoother: priors on the last good keyframe state + the new IMU factor; no landmarks."""
        self._new_smoother()
        graph, values = self._prior_graph(k - 1, prev.nav, prev.bias, inflation=self.cfg.prior.reset_inflation)
        graph.add(imu_factor)
        values.insert(X(k), nav_pred.pose())
        values.insert(V(k), np.asarray(nav_pred.velocity()))
        values.insert(B(k), prev.bias)
        t_prev = self._t_rel(prev.t_ns)
        stamps = {X(k - 1): t_prev, V(k - 1): t_prev, B(k - 1): t_prev, X(k): t_rel, V(k): t_rel, B(k): t_rel}
        self._track_to_lm.clear()
        self._lm_track.clear()
        self._lm_factors.clear()
        self._lm_t.clear()
        self._pending.clear()
        self._to_remove = []
        try:
            self._fls.update(graph, values, stamps, [])
            return self._fls.estimate()
        except (RuntimeError, IndexError, ValueError) as err:
            raise EstimatorError(f"backend: rebuilding the smoother failed near {offending_key(err)}") from err

    def _store_estimates(self, est: gtsam.Values, k: int, landmarks: list[int]) -> None:
        j = k
        while j >= 0 and est.exists(X(j)):
            self._kfs[j] = _Keyframe(self._kfs[j].t_ns, gtsam.NavState(est.atPose3(X(j)), est.atVector(V(j))),
                                     est.atConstantBias(B(j)))
            j -= 1
        self._finalize_frames(j + 1)
        for n in set(landmarks):
            if est.exists(L(n)):
                self._lm_pos[n] = np.asarray(est.atPoint3(L(n)))

    def _finalize_frames(self, first_alive_kf: int) -> None:
        """Fix the poses of frames whose base keyframe was marginalised (its state is final) and
        drop their IMU samples, so memory per frame stays a pose."""
        frames = self._frames
        i = self._n_final
        pim = None
        base = -1
        while i < len(frames) and frames[i].base_kf < first_alive_kf:
            rec = frames[i]
            if not rec.is_keyframe:
                if rec.base_kf != base:
                    kf = self._kfs[rec.base_kf]
                    pim = gtsam.PreintegratedCombinedMeasurements(self.params, kf.bias)
                    base = rec.base_kf
                for batch, t0, t1 in rec.pieces:
                    integrate_batch(pim, batch, t0, t1)
                rec.T_W_B = _nav_to_T(pim.predict(self._kfs[base].nav, self._kfs[base].bias))
            rec.pieces = []
            i += 1
        self._n_final = i

    def _refresh_window(self) -> None:
        if self._fls is None or not self._kfs:
            return
        est = self._fls.estimate()
        self._store_estimates(est, len(self._kfs) - 1, [])
        for n in list(self._lm_t):
            if est.exists(L(n)):
                self._lm_pos[n] = np.asarray(est.atPoint3(L(n)))

    def _landmarks_in_window(self) -> int:
        if not self._lm_t or not self._kfs:
            return 0
        t_now = self._t_rel(self._kfs[-1].t_ns)
        return sum(1 for t in self._lm_t.values() if t >= t_now - self.cfg.lag_s)

    def _kf_T(self, k: int) -> np.ndarray:
        return _nav_to_T(self._kfs[k].nav)

    # ------------------------------------------------------------------ visual factors
    def _stereo_valid(self, obs: FrameObservations) -> np.ndarray:
        vc = self.cfg.visual
        uvl, uvr = obs.uv_left, obs.uv_right
        with np.errstate(invalid="ignore"):
            disp = uvl[:, 0] - uvr[:, 0]
            ok = np.isfinite(uvr).all(axis=1) & np.isfinite(uvl).all(axis=1)
            ok &= (disp >= vc.min_disparity_px) & (disp <= vc.max_disparity_px)
            ok &= np.abs(uvl[:, 1] - uvr[:, 1]) <= vc.max_row_diff_px
        return ok

    def _triangulate_W(self, meas: np.ndarray, T_W_B: np.ndarray) -> np.ndarray:
        """(N, 3) world points from (N, 3) stereo measurements uL uR v and a body pose."""
        p_C = self.camera.backproject(meas[:, [0, 2]], meas[:, 0] - meas[:, 1])
        T_W_C = T_W_B @ self._T_B_Rl
        return p_C @ T_W_C[:3, :3].T + T_W_C[:3, 3]

    def _remember_pending(self, k: int, obs: FrameObservations, T_W_B: np.ndarray) -> None:
        ok = self._stereo_valid(obs)
        meas = np.stack([obs.uv_left[:, 0], obs.uv_right[:, 0], 0.5 * (obs.uv_left[:, 1] + obs.uv_right[:, 1])], 1)
        pending: dict[int, list[tuple[int, np.ndarray]]] = {}
        for tid, m in zip(obs.track_ids[ok].tolist(), meas[ok]):
            if tid not in self._bad_tracks:
                pending[tid] = [(k, m)]
        self._pending = pending

    def _visual_factors(self, k: int, obs: FrameObservations, T_W_B_pred: np.ndarray,
                        graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
                        stamps: dict[int, float]) -> list[tuple[int, int, np.ndarray]]:
        """Add stereo factors for keyframe k; returns [(landmark number, keyframe, (3,) uL uR v)] in graph order."""
        vc = self.cfg.visual
        t_rel = stamps[X(k)]
        t_min = t_rel - self.cfg.lag_s + 1e-3  # landmarks last seen before this are (being) marginalised
        ok = self._stereo_valid(obs)
        uvl, uvr = obs.uv_left, obs.uv_right
        meas = np.stack([uvl[:, 0], uvr[:, 0], 0.5 * (uvl[:, 1] + uvr[:, 1])], axis=1)
        added: list[tuple[int, int, np.ndarray]] = []
        new_pending: dict[int, list[tuple[int, np.ndarray]]] = {}
        budget = vc.max_landmarks_per_keyframe
        rows_old: list[tuple[int, int]] = []
        rows_new: list[tuple[int, int]] = []
        for row in np.flatnonzero(ok).tolist():
            tid = int(obs.track_ids[row])
            if tid in self._bad_tracks:
                continue
            n = self._track_to_lm.get(tid)
            if n is not None and n in self._lm_factors and self._lm_t.get(n, -np.inf) >= t_min:
                rows_old.append((row, n))
            else:
                rows_new.append((row, tid))
        # existing landmarks first (they tie the new keyframe to the window), then new ones
        for row, n in rows_old[:budget]:
            m = meas[row]
            self._add_stereo(graph, k, n, m)
            added.append((n, k, m))
            self._lm_t[n] = t_rel
            stamps[L(n)] = t_rel
        budget -= min(budget, len(rows_old))
        for row, tid in rows_new:
            m = meas[row]
            hist = [(j, mm) for j, mm in self._pending.get(tid, []) if self._t_rel(self._kfs[j].t_ns) >= t_min]
            hist.append((k, m))
            if len(hist) < vc.min_keyframe_observations or budget <= 0:
                new_pending[tid] = hist
                continue
            j0, m0 = hist[0]
            T0 = T_W_B_pred if j0 == k else self._kf_T(j0)
            p_W = self._triangulate_W(m0[None, :], T0)[0]
            n = self._next_lm
            self._next_lm += 1
            self._track_to_lm[tid] = n
            self._lm_track[n] = tid
            values.insert(L(n), p_W)
            for j, mm in hist:
                self._add_stereo(graph, j, n, mm)
                added.append((n, j, mm))
            self._lm_factors[n] = []
            self._lm_t[n] = t_rel
            stamps[L(n)] = t_rel
            self._lm_pos[n] = p_W
            budget -= 1
        self._pending = new_pending
        return added

    def _add_stereo(self, graph: gtsam.NonlinearFactorGraph, k: int, n: int, m: np.ndarray) -> None:
        graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(float(m[0]), float(m[1]), float(m[2])),
                                              self._pix_noise, X(k), L(n), self._K, self._body_P_cam))

    def _reject_outliers(self, est: gtsam.Values, vis: list[tuple[int, int, np.ndarray]]) -> None:
        """Landmarks whose new factors reproject badly (or lie behind the camera) lose all their factors."""
        c = self.camera
        ns = np.array([n for n, _, _ in vis])
        ks = np.array([j for _, j, _ in vis])
        meas = np.array([m for _, _, m in vis])
        P = np.array([self._lm_pos.get(n, np.full(3, np.nan)) for n in ns.tolist()])
        T_C_W = {j: np.linalg.inv(self._kf_T(j) @ self._T_B_Rl) for j in set(ks.tolist())}
        R = np.array([T_C_W[j][:3, :3] for j in ks.tolist()])
        t = np.array([T_C_W[j][:3, 3] for j in ks.tolist()])
        p_C = np.einsum("nij,nj->ni", R, P) + t
        z = p_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = np.stack([c.fx * p_C[:, 0] / z + c.cx, c.fx * (p_C[:, 0] - c.baseline_m) / z + c.cx,
                             c.fy * p_C[:, 1] / z + c.cy], axis=1)
            err = np.abs(pred - meas).max(axis=1)
        good = np.isfinite(err) & (err <= self.cfg.visual.outlier_reproj_px) & (z > 0.05)
        for n in set(ns[~good].tolist()):
            if n not in self._lm_factors:
                continue
            self._to_remove.extend(self._lm_factors.pop(n))
            self._lm_t.pop(n, None)
            if est.exists(L(n)):  # keeps the variable determined until it is marginalised
                self._extra_factors.append(gtsam.PriorFactorPoint3(L(n), est.atPoint3(L(n)), self._lm_prior_noise))
            tid = self._lm_track.pop(n, None)
            if tid is not None:
                self._bad_tracks.add(tid)
                self._track_to_lm.pop(tid, None)
            self._outliers += 1
