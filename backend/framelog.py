"""The frame log: each frame's IMU samples since its keyframe, preintegrated into the next IMU factor
and re-propagated into the poses of frames that are not keyframes.

Frames: W world (z up), B body (= IMU). Between keyframes the log keeps one
running ``PreintegratedCombinedMeasurements`` from the latest keyframe state (the
online prediction and, at the next keyframe, its ``CombinedImuFactor``) and, per
frame, the IMU pieces ``(batch, t0, t1)`` [ns] integrated for it. A frame's pose
is re-propagated from its base keyframe's state and bias by :class:`_Repropagation`,
the only place that does it: once for good when the base keyframe leaves the
window (then the pieces are dropped: memory per frame is one pose), and for the
frames still in the window whenever :meth:`FrameLog.trajectory` is asked.

IMU gaps: a step between samples, or from the last sample to a frame, longer than
``gap_ns`` breaks the running preintegration (:attr:`FrameLog.broken`) until the next
keyframe restarts it: nothing is integrated across the hole, and the smoother joins the
keyframes around it by vision. Frames posed by vision keep their pose relative to their
base keyframe (``FrameRecord.T_base_B``) instead of IMU pieces.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.types import ImuBatch, Trajectory

from .covariance import interpolate_keyframes, propagate, propagation_terms, ros_world_from_gtsam
from .imu import integrate_batch

ImuPiece = tuple[ImuBatch, int, int]  # a batch and the span [t0, t1] [ns] integrated from it


IMU_STATUSES = ("ok", "gap", "none", "uninitialised")  # per frame: IMU-propagated / in an IMU gap, posed by
# vision / stereo-only run (no IMU) / before the IMU initialised


@dataclass(frozen=True)
class FrameEstimate:
    """Causal (online) estimate for one frame.

    Attributes:
        t_ns: frame time [ns].
        T_W_B: (4, 4) body -> world pose [m].
        v_W: (3,) velocity in W [m/s].
        is_keyframe: whether the frame created a state ``X(k)``.
        kf_index: the keyframe index if it did.
        imu_status: one of :data:`IMU_STATUSES`.
    """

    t_ns: int
    T_W_B: np.ndarray
    v_W: np.ndarray
    is_keyframe: bool
    kf_index: int | None = None
    imu_status: str = "ok"


@dataclass
class KeyframeNav:
    """State of keyframe ``X(k)``: time [ns], navigation state in W (pose, velocity [m/s]) and IMU bias."""

    t_ns: int
    nav: gtsam.NavState
    bias: gtsam.imuBias.ConstantBias

    def T_W_B(self) -> np.ndarray:
        """(4, 4) body -> world pose [m]."""
        return self.nav.pose().matrix()


@dataclass
class FrameRecord:
    """One processed frame after initialisation.

    Attributes:
        t_ns: frame time [ns].
        base_kf: the keyframe its IMU is propagated from (its own index for a keyframe).
        pieces: IMU pieces from the base keyframe's time (emptied once the pose is final).
        is_keyframe: the frame is keyframe ``base_kf``.
        T_W_B: (4, 4) final pose once the base keyframe left the window (None before; keyframes keep None).
        T_base_B: (4, 4) pose relative to the base keyframe found by vision (a frame in an IMU gap), or None.
        cov_terms: with ``T_W_B``, the (G, Q) that carry the base keyframe's covariance to this frame
            (:func:`vio.backend.covariance.propagate`).
        pim: a copy of the running preintegration at this frame (IMU-propagated frames that are not
            keyframes; dropped with the pieces).
    """

    t_ns: int
    base_kf: int
    pieces: list[ImuPiece] = field(default_factory=list)
    is_keyframe: bool = False
    T_W_B: np.ndarray | None = None
    T_base_B: np.ndarray | None = None
    cov_terms: tuple[np.ndarray, np.ndarray] | None = None
    pim: gtsam.PreintegratedCombinedMeasurements | None = None


def _copy_preintegration(pim: gtsam.PreintegratedCombinedMeasurements) -> gtsam.PreintegratedCombinedMeasurements:
    """A copy of ``pim`` (the Python wrapper has no copy constructor; a factor holds a copy of it)."""
    return gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim).preintegratedMeasurements()


class _Repropagation:
    """Poses of non-keyframe records from their base keyframe's current state and bias.

    A record with its copy of the running preintegration is predicted from it (GTSAM's first-order bias
    correction from the keyframe's bias at the time to its current one, as the IMU factor itself does:
    integrating the pieces again with the final bias cost two thirds of the frame log's time and moved
    the poses by < 1e-5 m); without one, its IMU pieces (if any) are integrated, one preintegration per
    base keyframe, extended frame by frame.
    """

    def __init__(self, params: gtsam.PreintegrationCombinedParams, kfs: list[KeyframeNav]) -> None:
        self.params = params
        self.kfs = kfs
        self._base: int | None = None  # base keyframe of the preintegration extended over pieces
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None  # the latest record's preintegration
        self._base_of_pim: int | None = None

    def pose(self, rec: FrameRecord) -> np.ndarray:
        """(4, 4) T_W_B of ``rec`` from its base keyframe's current state and bias."""
        kf = self.kfs[rec.base_kf]
        if rec.T_base_B is not None:
            return kf.T_W_B() @ rec.T_base_B
        if rec.pim is not None:
            self._base, self._pim, self._base_of_pim = None, rec.pim, rec.base_kf
            return rec.pim.predict(kf.nav, kf.bias).pose().matrix()
        if rec.base_kf != self._base:
            self._pim = gtsam.PreintegratedCombinedMeasurements(self.params, kf.bias)
            self._base = rec.base_kf
        self._base_of_pim = rec.base_kf
        for batch, t0, t1 in rec.pieces:
            integrate_batch(self._pim, batch, t0, t1)
        return self._pim.predict(kf.nav, kf.bias).pose().matrix()

    def covariance_terms(self, rec: FrameRecord, T_W_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(G, Q) carrying the base keyframe's covariance to ``rec``, right after :meth:`pose` (a frame posed by
        vision takes its keyframe's covariance unchanged)."""
        if rec.T_base_B is not None or self._pim is None or rec.base_kf != self._base_of_pim:
            return np.eye(6), np.zeros((6, 6))
        R_i = self.kfs[rec.base_kf].T_W_B()[:3, :3]
        return propagation_terms(R_i, T_W_B[:3, :3], np.asarray(self._pim.deltaPij()),
                                 np.asarray(self._pim.preintMeasCov()))


class FrameLog:
    """Running preintegration since the latest keyframe plus the per-frame records.

    Per stereo frame: :meth:`add_imu` (the batch since the previous frame), then
    :meth:`extend_to` the frame time, :meth:`predict`, and :meth:`record` (with
    :meth:`imu_factor` and :meth:`restart` when the frame becomes a keyframe).

    Args:
        params: preintegration parameters (noise, gravity).
        gap_ns: a longer hole in the IMU breaks the running preintegration [ns] (None: never).
    """

    def __init__(self, params: gtsam.PreintegrationCombinedParams, gap_ns: int | None = None) -> None:
        self.params = params
        self.gap_ns = gap_ns
        self._broken = False  # the running preintegration has a hole (no IMU factor until restart)
        self._frame_hole = False  # the IMU since the previous frame has a hole
        self._frame_imu = False  # the IMU since the previous frame brought samples
        self._pim: gtsam.PreintegratedCombinedMeasurements | None = None
        self._t_imu_ns: int | None = None  # time the running preintegration is integrated up to
        self._last_batch: ImuBatch | None = None
        self._pieces: list[ImuPiece] = []  # IMU pieces since the last frame
        self._frames: list[FrameRecord] = []
        self._preinit: list[int] = []  # times of frames before initialisation [ns]
        self._preinit_T: dict[int, np.ndarray] = {}  # stereo-odometry poses of some of them, relative to keyframe 0
        self._n_final = 0  # _frames[:_n_final] hold final poses (or are keyframes)
        self._kf_cov: dict[int, np.ndarray] = {}  # keyframe -> (6, 6) Pose3 marginal (GTSAM order, body frame)

    @property
    def started(self) -> bool:
        return self._pim is not None

    @property
    def broken(self) -> bool:
        """The IMU since the latest keyframe has a gap (or there is none): no IMU factor, no prediction."""
        return self._broken

    @property
    def frame_imu_ok(self) -> bool:
        """The IMU since the previous frame covered it without a gap (call after :meth:`extend_to`)."""
        return self._frame_imu and not self._frame_hole

    def _is_hole(self, dt_ns: int) -> bool:
        return self.gap_ns is not None and dt_ns > self.gap_ns

    # ------------------------------------------------------------------ running preintegration
    def add_imu(self, batch: ImuBatch) -> None:
        """Integrate a non-empty batch from where the running preintegration stopped (before
        :meth:`restart`: only remember it, for holding its last sample over a gap)."""
        if self._pim is None:
            self._last_batch = batch
            return
        t_end = int(batch.t_ns[-1])
        if self._t_imu_ns is not None and t_end <= self._t_imu_ns:
            return
        t_start = self._t_imu_ns if self._t_imu_ns is not None else int(batch.t_ns[0])
        self._frame_imu = True
        if self.gap_ns is not None:
            t = batch.t_ns[batch.t_ns >= t_start]
            if self._is_hole(int(t[0]) - t_start) or (len(t) > 1 and int(np.diff(t).max()) > self.gap_ns):
                self._frame_hole = self._broken = True
        if self._broken:  # nothing is integrated across a gap; the pieces would be wrong
            self._t_imu_ns = t_end
            self._last_batch = batch
            return
        integrate_batch(self._pim, batch, t_start, t_end)
        self._pieces.append((batch, t_start, t_end))
        self._t_imu_ns = t_end
        self._last_batch = batch

    def extend_to(self, t_ns: int) -> None:
        """Bring the running preintegration to the frame time ``t_ns`` [ns] (a short IMU gap holds the last sample)."""
        if self._t_imu_ns is not None and self._is_hole(t_ns - self._t_imu_ns):
            self._frame_hole = self._broken = True
        if self._broken:
            return
        if self._t_imu_ns is not None and t_ns > self._t_imu_ns and self._last_batch is not None:
            integrate_batch(self._pim, self._last_batch, self._t_imu_ns, t_ns)
            self._pieces.append((self._last_batch, self._t_imu_ns, t_ns))
            self._t_imu_ns = t_ns

    def predict(self, kf: KeyframeNav) -> gtsam.NavState:
        """The state at the end of the running preintegration, propagated from keyframe ``kf``."""
        return self._pim.predict(kf.nav, kf.bias)

    def imu_factor(self, k: int) -> gtsam.CombinedImuFactor:
        """``CombinedImuFactor`` from keyframe ``k - 1`` to ``k`` holding a copy of the running preintegration."""
        return gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), self._pim)

    def restart(self, bias: gtsam.imuBias.ConstantBias, t_ns: int) -> None:
        """Start a new running preintegration at keyframe time ``t_ns`` [ns] with the keyframe's ``bias``."""
        if self._pim is None:
            self._pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
        else:
            self._pim.resetIntegrationAndSetBias(bias)
        self._t_imu_ns = int(t_ns)
        self._broken = False

    # ------------------------------------------------------------------ frame records
    def record_preinit(self, t_ns: int) -> None:
        """A frame before initialisation (posed inside the static window, or by :meth:`set_preinit_poses`)."""
        self._preinit.append(int(t_ns))
        self._next_frame()

    def set_preinit_poses(self, poses: Trajectory) -> None:
        """Poses ``T_B0_B`` relative to keyframe 0 of frames before initialisation, found by stereo odometry;
        they serve the frames before the static window (all of them after a moving start) and follow
        keyframe 0's estimate."""
        self._preinit_T = {int(t): T for t, T in zip(poses.t_ns.tolist(), poses.matrices())}

    def record(self, t_ns: int, base_kf: int, is_keyframe: bool, T_base_B: np.ndarray | None = None) -> None:
        """Log a frame with the IMU pieces integrated since the previous frame (or, for a frame posed by
        vision, its (4, 4) pose ``T_base_B`` relative to keyframe ``base_kf``)."""
        pieces = self._pieces if T_base_B is None else []
        # every IMU-propagated frame keeps a copy (after a hole the running preintegration stops where its
        # pieces stop); without a running preintegration there are no pieces either
        imu_frame = T_base_B is None and not is_keyframe and self._pim is not None
        pim = _copy_preintegration(self._pim) if imu_frame else None
        self._frames.append(FrameRecord(int(t_ns), base_kf, pieces, is_keyframe=is_keyframe, T_base_B=T_base_B,
                                        pim=pim))
        self._next_frame()

    def drop_pending(self) -> None:
        """Forget the IMU pieces of a frame that is skipped."""
        self._next_frame()

    def _next_frame(self) -> None:
        self._pieces = []
        self._frame_hole = self._frame_imu = False

    def finalize(self, first_alive_kf: int, kfs: list[KeyframeNav]) -> None:
        """Fix the poses of frames whose base keyframe is before ``first_alive_kf`` (marginalised: its
        state is final) and drop their IMU pieces."""
        frames = self._frames
        i = self._n_final
        prop = _Repropagation(self.params, kfs)
        while i < len(frames) and frames[i].base_kf < first_alive_kf:
            rec = frames[i]
            if not rec.is_keyframe:
                rec.T_W_B = prop.pose(rec)
                rec.cov_terms = prop.covariance_terms(rec, rec.T_W_B)
            rec.pieces = []
            rec.pim = None
            i += 1
        self._n_final = i

    def trajectory(self, kfs: list[KeyframeNav], window_start_ns: int | None) -> Trajectory:
        """Best body poses of every logged frame from the keyframe states ``kfs``.

        Keyframes take their state; final frames their fixed pose; the others are
        re-propagated. Frames before initialisation from ``window_start_ns`` [ns] on
        (the static window: the body stood still) take keyframe 0's pose; earlier ones,
        or all of them when ``window_start_ns`` is None, have no estimate.
        """
        t_out: list[int] = []
        T_out: list[np.ndarray] = []
        if window_start_ns is not None and kfs:
            T0 = kfs[0].T_W_B()
            for t in self._preinit:
                if t >= window_start_ns:
                    t_out.append(t)
                    T_out.append(T0)
                elif t in self._preinit_T:
                    t_out.append(t)
                    T_out.append(T0 @ self._preinit_T[t])
        prop = _Repropagation(self.params, kfs)
        for rec in self._frames:
            t_out.append(rec.t_ns)
            if rec.is_keyframe:
                T_out.append(kfs[rec.base_kf].T_W_B())
            elif rec.T_W_B is not None:
                T_out.append(rec.T_W_B)
            else:
                T_out.append(prop.pose(rec))
        if not t_out:
            return Trajectory.empty()
        order = np.argsort(np.asarray(t_out), kind="stable")
        return Trajectory.from_matrices(np.asarray(t_out, np.int64)[order], np.asarray(T_out)[order])

    # ------------------------------------------------------------------ covariances
    def set_keyframe_covariance(self, k: int, cov: np.ndarray) -> None:
        """Keyframe ``k``'s (6, 6) ``Pose3`` marginal (GTSAM tangent order rot, trans; body frame)."""
        self._kf_cov[int(k)] = np.asarray(cov, np.float64)

    def keyframe_covariance(self, k: int) -> np.ndarray | None:
        """The (6, 6) marginal of :meth:`set_keyframe_covariance`, or None."""
        return self._kf_cov.get(int(k))

    def covariances(self, kfs: list[KeyframeNav], window_start_ns: int | None) -> tuple[np.ndarray, np.ndarray]:
        """((N,) t_ns, (N, 6, 6)) pose covariances (ROS order, world frame) of the frames :meth:`trajectory`
        poses, in time order: keyframes without a marginal are interpolated between those with one, other
        frames carry their keyframe's; frames before initialisation other than the static window's (stereo
        odometry before a moving start) are left out. Empty without any marginal."""
        known = {k: ros_world_from_gtsam(c, kfs[k].T_W_B()[:3, :3]) for k, c in self._kf_cov.items() if k < len(kfs)}
        C_kf = interpolate_keyframes(known, [kf.t_ns for kf in kfs])
        if not known:
            return np.zeros(0, np.int64), np.zeros((0, 6, 6))
        t_out: list[int] = []
        C_out: list[np.ndarray] = []
        if window_start_ns is not None:
            t_out += [t for t in self._preinit if t >= window_start_ns]
            C_out += [C_kf[0]] * len(t_out)
        prop = _Repropagation(self.params, kfs)
        for rec in self._frames:
            t_out.append(rec.t_ns)
            if rec.is_keyframe:
                C_out.append(C_kf[rec.base_kf])
            elif rec.T_W_B is not None:
                C_out.append(propagate(C_kf[rec.base_kf], rec.cov_terms))
            else:
                C_out.append(propagate(C_kf[rec.base_kf], prop.covariance_terms(rec, prop.pose(rec))))
        order = np.argsort(np.asarray(t_out), kind="stable")
        return np.asarray(t_out, np.int64)[order], np.asarray(C_out)[order]

    def __len__(self) -> int:
        """Frames logged, before and after initialisation."""
        return len(self._frames) + len(self._preinit)

    def held_imu_pieces(self) -> int:
        """IMU pieces still held by frames whose pose is not final (memory check)."""
        return sum(len(r.pieces) for r in self._frames)
