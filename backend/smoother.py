"""Stereo-inertial fixed-lag smoother on GTSAM (keyframe states ``X(k) V(k) B(k)``): the orchestration.

Frames: W is the gravity-aligned world of the initialisation (z up; origin at the static
start, or at the first keyframe of a moving start; without an IMU the first body pose),
B the body (= IMU), Rl the rectified left camera. This module only wires the parts and
guards the update: :mod:`~vio.backend.init` / :mod:`~vio.backend.moving_init` (the first
state), :mod:`~vio.backend.framelog` (running preintegration, the
``CombinedImuFactor(X(k-1), V(k-1), X(k), V(k), B(k-1), B(k))`` of each keyframe, frame
poses), :mod:`~vio.backend.landmarks` (stereo landmarks ``L(n)``), :mod:`~vio.backend.zupt`
(zero-velocity factors), :mod:`~vio.backend.window` (the ``IncrementalFixedLagSmoother``),
:mod:`~vio.backend.visual_link` and :mod:`~vio.backend.streams` (IMU gaps, no IMU, frames
before the IMU initialisation: posed by a motion-only stereo fit, keyframes joined by vision).

Every update is guarded: on a solver error (GTSAM's C++ exceptions surface as
``RuntimeError``/``IndexError``/``ValueError``) or a keyframe speed above ``max_speed_m_s``,
the offending key is logged (decoded, e.g. ``l1000010``), the smoother is rebuilt from the
last good keyframe state with priors plus the new IMU (or visual link) factors (landmarks are
re-created from the next observations) and the reset is counted;
``max_consecutive_failures`` in a row raise :class:`vio.errors.EstimatorError`.

Keyframes come at least every ``max_keyframe_gap_s`` (handed over by the pipeline). A non-keyframe's
online estimate is the IMU prediction from the latest optimised keyframe, re-propagated from the final
estimate by :meth:`Smoother.trajectory`.
"""

from __future__ import annotations

import logging
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.errors import EstimatorError
from vio.stats import summarize
from vio.types import FrameObservations, ImuBatch, ImuNoise, KeyframeState, RectifiedStereoCamera, Trajectory
from vio.warnings import warn

from .config import BackendConfig, InitMode
from .covariance import KeyframeCovariances
from .framelog import IMU_STATUSES, FrameEstimate, FrameLog, KeyframeNav
from .imu import bias_from_arrays, make_preintegration_params
from .init import InitialState, Initializer, StaticInitializer
from .landmarks import LandmarkTable
from .moving_init import MovingInitializer
from .reset import rebuild_window
from .streams import NOMINAL_NOISE, PreinitOdometry, StreamLog, stereo_only_state
from .visual_link import fit_pose, link_factors
from .window import Diverged, FixedLagWindow, offending_key, prior_graph
from .zupt import ZeroVelocityUpdater

logger = logging.getLogger("vio.backend.smoother")

class Smoother:
    """Stereo-inertial odometry backend.

    Usage per stereo frame (IMU first, then the frame's observations)::

        smoother.add_imu(batch)               # ImuBatch covering (t_prev_frame, t_frame]
        est = smoother.add_frame(obs)         # FrameEstimate, or None while initialising

    Args:
        camera: rectified stereo camera (intrinsics, baseline, ``T_B_Rl``).
        noise: IMU noise densities (sensor.yaml, continuous time); None: no IMU (stereo only).
        cfg: backend configuration.
        landmark_table: the landmark table to use (default: a :class:`LandmarkTable` from ``cfg``).
        nested: this smoother poses the frames before another one's IMU initialisation (no warnings
            of its own about the stereo-only mode).
        max_keyframe_gap_s: the frontend's keyframe time gap [s]; None: only ``obs.is_keyframe`` decides.

    Attributes:
        frames: the frame log (IMU per frame, preintegration, frame poses).
        landmark_table: the landmarks of the window and the map.
    """

    def __init__(self, camera: RectifiedStereoCamera, noise: ImuNoise | None, cfg: BackendConfig | None = None, *,
                 landmark_table: LandmarkTable | None = None, nested: bool = False,
                 max_keyframe_gap_s: float | None = None) -> None:
        self.cfg = cfg or BackendConfig()
        self.max_keyframe_gap_s = max_keyframe_gap_s  # frontend.kf_max_gap_s, from the pipeline (None: flags decide)
        self.camera = camera
        self.noise = noise
        self.uses_imu = noise is not None and self.cfg.use_imu
        self.params = make_preintegration_params(noise or NOMINAL_NOISE, self.cfg.imu)
        c = self.cfg
        g = c.imu.gravity_m_s2
        self._init = Initializer(
            c.init_mode, StaticInitializer(c.init, g, log_waiting=c.init_mode is InitMode.STATIC),
            MovingInitializer(camera, self.params, c.moving_init, g) if c.init_mode is not InitMode.STATIC else None,
            c.init.timeout_s)
        self._zupt = ZeroVelocityUpdater(c.zupt, c.init, g)
        self.frames = FrameLog(self.params, int(round(c.imu_gap_s * 1e9)))
        self.landmark_table = (landmark_table if landmark_table is not None  # an empty table has len 0
                               else LandmarkTable(camera, c.visual, c.lag_s))
        self._init_state: InitialState | None = None
        self._t0_ns: int | None = None
        self._fls: FixedLagWindow | None = None
        self._kfs: list[KeyframeNav] = []
        # statistics
        self._update_ms: list[float] = []
        self._update_cpu_ms: list[float] = []  # process CPU time (robust to a shared machine)
        self._frame_ms: list[float] = []
        self._resets = 0
        self._consecutive_failures = 0
        self._failed_keys: list[str] = []
        self._window_sizes: list[int] = []
        self._covs = KeyframeCovariances(c.pose_covariance_every)
        # real sensor streams
        self._nested = nested
        self._pre = PreinitOdometry(camera, c, max_keyframe_gap_s) if self.uses_imu and not nested else None
        self._streams = StreamLog(self.uses_imu)
        self._last_est: FrameEstimate | None = None

    # ------------------------------------------------------------------ public API
    @property
    def initialised(self) -> bool:
        return self._init_state is not None

    @property
    def resets(self) -> int:
        """How many times the smoother was rebuilt after a solver failure so far."""
        return self._resets

    @property
    def initial_state(self) -> InitialState | None:
        """The state the estimator started from (None before initialisation)."""
        return self._init_state

    @property
    def bias_gyro(self) -> np.ndarray:
        """(3,) latest gyroscope bias estimate [rad/s] (zero before initialisation)."""
        return np.asarray(self._kfs[-1].bias.gyroscope()) if self._kfs else np.zeros(3)

    @property
    def imu_status(self) -> str:
        """The IMU status (:data:`IMU_STATUSES`) of the latest frame, also before initialisation."""
        return self._streams.status

    def add_imu(self, batch: ImuBatch) -> None:
        """Add IMU samples (body frame) covering the interval since the previous frame (ignored without IMU)."""
        if len(batch) == 0 or not self.uses_imu:
            return
        self._zupt.add_imu(batch)
        if self._init_state is None:
            self._init.add_imu(batch)
        self.frames.add_imu(batch)

    def add_map_pose(self, t_ns: int, T_map_B: np.ndarray) -> None:
        """A frame's (4, 4) body pose in a prior map [m], before initialisation (a moving start may use it)."""
        if self._init_state is None and self._init.moving is not None:
            self._init.moving.add_map_pose(t_ns, T_map_B)

    def map_poses(self) -> dict[int, np.ndarray]:
        """The frame poses given by :meth:`add_map_pose` (t_ns -> (4, 4) T_map_B)."""
        return {} if self._init.moving is None else dict(self._init.moving.map_poses)

    def add_frame(self, obs: FrameObservations) -> FrameEstimate | None:
        """Process one frame's observations; returns the online body estimate (None while initialising)."""
        tic = time.perf_counter()
        try:
            est = self._add_frame(obs)
            self._streams.count()
            if est is not None:
                self._last_est = est
            return est
        finally:
            self._frame_ms.append((time.perf_counter() - tic) * 1e3)

    def keyframes(self) -> list[KeyframeState]:
        """Best estimates of all keyframe states so far (final ones for marginalised keyframes)."""
        self._refresh_window()
        return [KeyframeState(kf_index=k, t_ns=kf.t_ns, T_W_B=kf.T_W_B(), v_W=np.asarray(kf.nav.velocity()),
                              bias_acc=np.asarray(kf.bias.accelerometer()), bias_gyro=np.asarray(kf.bias.gyroscope()),
                              covariance=self.frames.keyframe_covariance(k))
                for k, kf in enumerate(self._kfs)]

    def landmarks(self) -> np.ndarray:
        """(M, 3) landmark positions in W [m] (all landmarks ever created, latest estimates)."""
        self._refresh_window()
        return self.landmark_table.positions()

    def trajectory(self) -> Trajectory:
        """Best final body poses, one per processed frame that has an estimate.

        Keyframes take their smoothed state; other frames re-propagate the IMU
        from the final state and bias of the preceding keyframe. Frames of the
        static initialisation window get the initial pose (the body stood still);
        earlier ones their stereo-odometry pose relative to keyframe 0 (:mod:`vio.backend.streams`);
        frames in an IMU gap their visual pose relative to their keyframe.
        """
        self._refresh_window()
        window_start = None if self._init_state is None else self._init_state.window_start_ns
        return self.frames.trajectory(self._kfs, window_start)

    def pose_covariances(self) -> tuple[np.ndarray, np.ndarray] | None:
        """((N,) t_ns, (N, 6, 6)) covariances of :meth:`trajectory`'s poses, ROS order ``[dp_W, dtheta_W]``
        (world-frame perturbations, :mod:`vio.backend.covariance`); None when ``pose_covariance_every`` is 0."""
        if not self._covs.enabled or self._fls is None or not self._kfs:
            return None
        self._refresh_window()
        self._covs.finish(self._fls, self._fls.estimate(), len(self._kfs) - 1, self.frames)
        window_start = None if self._init_state is None else self._init_state.window_start_ns
        t_ns, cov = self.frames.covariances(self._kfs, window_start)
        return (t_ns, cov) if len(t_ns) else None

    def stats(self) -> dict:
        """JSON-serialisable statistics: resets, update times [ms] (wall and process CPU, per keyframe),
        add_frame wall time per frame [ms], landmark and window sizes, zero-velocity updates."""
        lms = self.landmark_table
        return {
            "initialised": self.initialised,
            "init_wait_reason": None if self.initialised else self._init.wait_reason,
            "keyframes": len(self._kfs),
            "frames": len(self.frames),
            "resets": self._resets,
            "imu_mode": "inertial" if self.uses_imu else "stereo-only",
            **self._streams.stats(IMU_STATUSES),
            "failed_keys": list(self._failed_keys[-20:]),
            "outlier_landmarks": lms.outliers,
            "zupt_keyframes": self._zupt.count,
            "landmarks_total": len(lms),
            "landmarks_in_window": lms.in_window(self._t_rel(self._kfs[-1].t_ns)) if self._kfs else 0,
            "window_keys_last": (self._window_sizes or [0])[-1], "window_keys_max": max(self._window_sizes or [0]),
            "update_ms": summarize(self._update_ms), "update_cpu_ms": summarize(self._update_cpu_ms),
            "frame_ms": summarize(self._frame_ms),
            "pose_covariance": self._covs.stats(),
        }

    def window_size(self) -> int:
        """Number of variables currently in the smoother."""
        return 0 if self._fls is None else self._fls.size()

    def window_history(self) -> list[int]:
        """Variables in the smoother after each keyframe update (keyframe 0 first)."""
        return list(self._window_sizes)

    # ------------------------------------------------------------------ frames
    def _t_rel(self, t_ns: int) -> float:
        return (int(t_ns) - int(self._t0_ns)) * 1e-9

    def _kf_T(self, k: int) -> np.ndarray:
        return self._kfs[k].T_W_B()

    def _add_frame(self, obs: FrameObservations) -> FrameEstimate | None:
        t = int(obs.t_ns)
        self._streams.frame(t)
        if self._init_state is None:
            state = self._first_state(obs)
            if state is None:
                self.frames.record_preinit(t)
                return None
            self._start(state, obs)
            if self._pre is not None:
                self.frames.set_preinit_poses(self._pre.finish(state, self._streams.t_first_ns))
                self._pre = None
            elif not self.uses_imu and not self._nested:
                why = "backend.use_imu is false" if self.noise is not None else "the dataset has no IMU"
                warn("backend: stereo-only mode (no IMU): world frame = the first body pose, no gravity "
                     f"alignment; every keyframe is joined by vision ({why})", t_ns=t)
            self._streams.status = "ok" if self.uses_imu else "none"
            return FrameEstimate(t, self._kf_T(0), np.asarray(self._kfs[0].nav.velocity()), True, 0,
                                 self._streams.status)

        self.frames.extend_to(t)
        last = self._kfs[-1]
        if t <= last.t_ns:
            warn(f"backend: frame at {t} ns is not after the last keyframe ({last.t_ns} ns); skipped", t_ns=t)
            self.frames.drop_pending()
            return None
        if not self.uses_imu or self.frames.broken:
            return self._add_visual_frame(obs, last)
        self._streams.imu_ok(t)
        nav_pred = self.frames.predict(last)
        gap = (t - last.t_ns) * 1e-9
        if not (obs.is_keyframe or gap >= (self.max_keyframe_gap_s or np.inf)):
            self.frames.record(t, len(self._kfs) - 1, is_keyframe=False)
            return FrameEstimate(t, nav_pred.pose().matrix(), np.asarray(nav_pred.velocity()), False, None)
        k = self._add_keyframe(obs, nav_pred)
        self.frames.record(t, k, is_keyframe=True)
        kf = self._kfs[k]
        return FrameEstimate(t, kf.T_W_B(), np.asarray(kf.nav.velocity()), True, k)

    # ------------------------------------------------------------------ streams: no IMU, gaps, pre-init
    def _first_state(self, obs: FrameObservations) -> InitialState | None:
        """The initial state at this frame, or None: from the IMU, or (stereo only) the identity once
        the frame has enough stereo points."""
        if not self.uses_imu:
            n_stereo = int(np.count_nonzero(self.landmark_table.stereo_valid(obs)))
            return stereo_only_state(obs.t_ns) if n_stereo >= self.cfg.visual_link.min_points else None
        self._streams.status = "uninitialised"
        if self._pre is not None:
            self._pre.add_frame(obs)
        return self._init.try_initialize(obs)

    def _add_visual_frame(self, obs: FrameObservations, last: KeyframeNav) -> FrameEstimate:
        """A frame without IMU since the last keyframe: posed by vision; a keyframe gets a visual link."""
        t = int(obs.t_ns)
        if self.uses_imu:
            self._streams.open_gap(t)
        prev = self._last_est
        dt_prev = max((t - prev.t_ns) * 1e-9, 1e-6)
        T_guess = prev.T_W_B.copy()
        T_guess[:3, 3] += np.asarray(prev.v_W) * dt_prev  # constant velocity, rotation held
        fit = fit_pose(self.landmark_table, obs, self._kf_T, T_guess, self.cfg.visual_link)
        T = fit[0] if fit is not None else T_guess
        v = (T[:3, 3] - prev.T_W_B[:3, 3]) / dt_prev if fit is not None else np.asarray(prev.v_W)
        gap = (t - last.t_ns) * 1e-9
        resume = self.uses_imu and self.frames.frame_imu_ok  # the IMU is whole again: restart it here
        if not (obs.is_keyframe or gap >= (self.max_keyframe_gap_s or np.inf) or resume):
            self.frames.record(t, len(self._kfs) - 1, is_keyframe=False, T_base_B=np.linalg.inv(last.T_W_B()) @ T)
            return FrameEstimate(t, T, v, False, None, self._streams.status)
        k = len(self._kfs)
        link = link_factors(k, gap, last.T_W_B(), T, self.params, self.cfg.visual_link)
        k = self._add_keyframe(obs, gtsam.NavState(gtsam.Pose3(T), v), link)
        self._streams.visual_keyframe()
        self.frames.record(t, k, is_keyframe=True)
        kf = self._kfs[k]
        return FrameEstimate(t, kf.T_W_B(), np.asarray(kf.nav.velocity()), True, k, self._streams.status)

    def _start(self, state: InitialState, obs: FrameObservations) -> None:
        """Create keyframe 0 at the initial state with priors."""
        self._init_state = state
        t = int(obs.t_ns)
        self._t0_ns = t
        pose = gtsam.Pose3(gtsam.Rot3(state.R_W_B), state.p_W)
        bias = bias_from_arrays(state.bias_acc, state.bias_gyro)
        nav = gtsam.NavState(pose, state.v_W)
        self._kfs.append(KeyframeNav(t, nav, bias))
        self.frames.record(t, 0, is_keyframe=True)  # nothing was integrated before initialisation
        self._new_smoother()
        inflation = self.cfg.moving_init.prior_inflation if state.moving else 1.0
        graph, values = prior_graph(0, nav, bias, self.cfg.prior, inflation)
        self._fls.update(graph, values, {X(0): 0.0, V(0): 0.0, B(0): 0.0}, [])
        self.frames.restart(bias, t)
        self.landmark_table.start(0, 0.0, obs)
        self._window_sizes.append(self.window_size())

    def _new_smoother(self) -> None:
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        p.relinearizeSkip = self.cfg.relinearize_skip
        self._fls = FixedLagWindow(self.cfg.lag_s, p)

    # ------------------------------------------------------------------ keyframes
    def _add_keyframe(self, obs: FrameObservations, nav_pred: gtsam.NavState, link: list | None = None) -> int:
        """One guarded update for a new keyframe: IMU (or the visual ``link`` factors), zero-velocity and stereo
        factors; returns its index."""
        k = len(self._kfs)
        prev = self._kfs[-1]
        t = int(obs.t_ns)
        t_rel = self._t_rel(t)
        lms = self.landmark_table
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        visual = link is not None
        if link is None:
            link = [self.frames.imu_factor(k)]
        for f in link:
            graph.add(f)
        values.insert(X(k), nav_pred.pose())
        values.insert(V(k), np.asarray(nav_pred.velocity()))
        values.insert(B(k), prev.bias)
        stamps = {X(k): t_rel, V(k): t_rel, B(k): t_rel}
        if visual:
            self._zupt.skip()  # no IMU window to test
        else:
            self._zupt.add_factors(k, t, np.asarray(prev.bias.gyroscope()), graph)
        n_before = graph.size()
        vis = lms.add_keyframe(k, obs, nav_pred.pose().matrix(), self._kf_T, graph, values, stamps)
        for f in lms.take_extra_factors():
            graph.add(f)
        self._kfs.append(KeyframeNav(t, nav_pred, prev.bias))
        remove = lms.take_removals()

        tic, tic_cpu = time.perf_counter(), time.process_time()
        est = self._guarded_update(graph, values, stamps, remove, k)
        if est is None:
            est = self._reset(k, prev, nav_pred, link, t_rel)
            vis = []
        else:
            lms.register_factors(vis, self._fls.new_factor_indices, n_before)
        self._update_ms.append((time.perf_counter() - tic) * 1e3)
        self._update_cpu_ms.append((time.process_time() - tic_cpu) * 1e3)

        self._store_estimates(est, k, [n for n, _, _ in vis])
        self._covs.after_update(self._fls, est, k, self.frames)
        if vis:
            lms.reject_outliers(est, vis, self._kf_T)
        self.frames.restart(self._kfs[k].bias, t)
        self._window_sizes.append(int(est.size()))
        lms.forget_marginalised(t_rel)
        return k

    def _guarded_update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, stamps: dict[int, float],
                        remove: list[int], k: int) -> gtsam.Values | None:
        """The window's update; None (the failure counted and logged) on a solver error or divergence."""
        try:
            self._fls.update(graph, values, stamps, [int(i) for i in remove])
            for _ in range(self.cfg.extra_iterations):
                self._fls.iterate()
            est = self._fls.estimate()
            speed = float(np.linalg.norm(est.atVector(V(k))))
            if not np.isfinite(speed) or speed > self.cfg.max_speed_m_s:
                raise Diverged(f"speed {speed:.1f} m/s above max_speed_m_s {self.cfg.max_speed_m_s} "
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

    def _reset(self, k: int, prev: KeyframeNav, nav_pred: gtsam.NavState, link: list, t_rel: float) -> gtsam.Values:
        """Fresh smoother from the last good keyframe state and the new factors (:mod:`~vio.backend.reset`)."""
        self._new_smoother()
        self.landmark_table.clear_window()
        return rebuild_window(self._fls, k, prev, nav_pred, link, self._t_rel(prev.t_ns), t_rel, self.cfg.prior)

    def _store_estimates(self, est: gtsam.Values, k: int, landmarks: list[int]) -> None:
        """Take keyframe states ``k, k-1, ...`` still in the window and ``landmarks`` from ``est``; keyframes
        before them are final, so the frames they carry are fixed."""
        j = k
        while j >= 0 and est.exists(X(j)):
            self._kfs[j] = KeyframeNav(self._kfs[j].t_ns, gtsam.NavState(est.atPose3(X(j)), est.atVector(V(j))),
                                       est.atConstantBias(B(j)))
            j -= 1
        self.frames.finalize(j + 1, self._kfs)
        self.landmark_table.store(est, landmarks)

    def _refresh_window(self) -> None:
        if self._fls is None or not self._kfs:
            return
        est = self._fls.estimate()
        self._store_estimates(est, len(self._kfs) - 1, [])
        self.landmark_table.store(est)
