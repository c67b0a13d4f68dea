"""Small typed data passed between the stages of vio.

Conventions (the whole package follows them):

* Timestamps are ``int64`` nanoseconds; seconds appear only in file formats.
* ``T_A_B`` is a 4x4 homogeneous transform mapping B-coordinates into frame A,
  so ``T_W_C = T_W_B @ T_B_C``. ``p_A_X`` is the position of X in frame A.
* The body frame ``B`` is the IMU frame. EuRoC's ``T_BS`` is sensor -> body,
  i.e. ``T_B_S``.
* Quaternion order is always in the name: ``_xyzw`` (TUM, scipy) or ``_wxyz``
  (EuRoC csv, GTSAM constructors).

Camera models and stereo rigs live in :mod:`vio.camera` and are re-exported here, so
``from vio.types import CameraModel`` keeps working.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import VioError

from vio.camera import (  # noqa: F401  (re-exported)
    FISHEYE_RECTIFIED_HFOV_DEG,
    CameraModel,
    DistortionModel,
    RectifiedStereoCamera,
    StereoRectification,
    StereoRig,
)
from vio.checks import as_transform as _as_transform
from vio.checks import frozen_array as _frozen


@dataclass(frozen=True)
class ImuNoise:
    """Continuous-time IMU noise densities (EuRoC / Kalibr ``sensor.yaml``).

    Attributes:
        gyro_noise_density: white noise [rad / s / sqrt(Hz)].
        gyro_random_walk: bias diffusion [rad / s^2 / sqrt(Hz)].
        acc_noise_density: white noise [m / s^2 / sqrt(Hz)].
        acc_random_walk: bias diffusion [m / s^3 / sqrt(Hz)].
        rate_hz: nominal sample rate [Hz].
        T_B_S: (4, 4) IMU -> body transform (identity for EuRoC: body = IMU).
    """

    gyro_noise_density: float
    gyro_random_walk: float
    acc_noise_density: float
    acc_random_walk: float
    rate_hz: float = 200.0
    T_B_S: np.ndarray = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        object.__setattr__(self, "T_B_S", _as_transform(self.T_B_S, "imu T_B_S"))
        for name in ("gyro_noise_density", "gyro_random_walk", "acc_noise_density", "acc_random_walk", "rate_hz"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise VioError(f"imu noise: {name} must be positive and finite, got {v}")


@dataclass(frozen=True)
class ImuBatch:
    """IMU samples in the body (= IMU) frame.

    Attributes:
        t_ns: (N,) int64 timestamps [ns], strictly increasing.
        gyro_rad_s: (N, 3) angular rate of B w.r.t. the world, in B [rad/s].
        acc_m_s2: (N, 3) specific force in B [m/s^2] (reads +g upwards at rest).
    """

    t_ns: np.ndarray
    gyro_rad_s: np.ndarray
    acc_m_s2: np.ndarray

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.t_ns, dtype=np.int64)
        if t.ndim != 1:
            raise VioError(f"imu batch: t_ns must be 1-D, got shape {t.shape}")
        t.setflags(write=False)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "gyro_rad_s", _frozen(self.gyro_rad_s, np.float64, (3,), "imu gyro_rad_s"))
        object.__setattr__(self, "acc_m_s2", _frozen(self.acc_m_s2, np.float64, (3,), "imu acc_m_s2"))
        if not (len(t) == len(self.gyro_rad_s) == len(self.acc_m_s2)):
            raise VioError("imu batch: t_ns, gyro and acc lengths differ")
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0)) + 1
            raise VioError(f"imu batch: timestamps not strictly increasing at sample {i}")
        if not (np.all(np.isfinite(self.gyro_rad_s)) and np.all(np.isfinite(self.acc_m_s2))):
            raise VioError("imu batch: NaN or inf in samples")

    def __len__(self) -> int:
        return len(self.t_ns)

    def interpolate(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Linearly interpolate (gyro, acc), each (M, 3), at (M,) int64 times inside the span."""
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        base = self.t_ns[0]
        x = (self.t_ns - base).astype(np.float64)
        q = (t_ns - base).astype(np.float64)
        gyro = np.stack([np.interp(q, x, self.gyro_rad_s[:, k]) for k in range(3)], axis=1)
        acc = np.stack([np.interp(q, x, self.acc_m_s2[:, k]) for k in range(3)], axis=1)
        return gyro, acc

    def slice(self, t0_ns: int, t1_ns: int) -> "ImuBatch":
        """Samples covering [t0_ns, t1_ns] exactly.

        Interior samples are kept; the two end samples are interpolated at t0 and
        t1 (Kimera's interpolated borders), so integrating the batch covers the
        interval with no gap or overlap. Requires the batch to span [t0, t1].
        """
        if t1_ns <= t0_ns:
            raise VioError(f"imu slice: empty interval [{t0_ns}, {t1_ns}]")
        if len(self.t_ns) == 0 or t0_ns < self.t_ns[0] or t1_ns > self.t_ns[-1]:
            raise VioError(f"imu slice: [{t0_ns}, {t1_ns}] ns not covered by IMU samples")
        inner = (self.t_ns > t0_ns) & (self.t_ns < t1_ns)
        ends = np.array([t0_ns, t1_ns], dtype=np.int64)
        g_end, a_end = self.interpolate(ends)
        t = np.concatenate([ends[:1], self.t_ns[inner], ends[1:]])
        g = np.concatenate([g_end[:1], self.gyro_rad_s[inner], g_end[1:]])
        a = np.concatenate([a_end[:1], self.acc_m_s2[inner], a_end[1:]])
        return ImuBatch(t, g, a)

    def between(self, t0_ns: int, t1_ns: int, gap_ns: float) -> "ImuBatch | None":
        """The IMU for the frame interval [t0_ns, t1_ns]: :meth:`ImuBatch.slice` where the stream covers it and
        both ends lie between samples closer than ``gap_ns``; else only the real samples inside, with an end
        interpolated only where that is honest (None when nothing is left), so the estimator sees the hole."""
        t = self.t_ns
        if len(t) == 0:
            return None

        def honest(x: int) -> bool:  # x lies inside the stream, between two samples closer than gap_ns
            i = int(np.searchsorted(t, x, side="right"))
            return (0 < i < len(t) and t[i] - t[i - 1] <= gap_ns) or (i > 0 and t[i - 1] == x)

        ok0, ok1 = honest(int(t0_ns)), honest(int(t1_ns))
        if ok0 and ok1:
            return self.slice(t0_ns, t1_ns)
        inner = (t >= t0_ns) & (t <= t1_ns)
        ts, g, a = t[inner], self.gyro_rad_s[inner], self.acc_m_s2[inner]
        ends = [x for x, ok in ((int(t0_ns), ok0), (int(t1_ns), ok1)) if ok and (len(ts) == 0 or x not in (ts[0], ts[-1]))]
        if ends:
            ge, ae = self.interpolate(np.asarray(ends, np.int64))
            ts, g, a = np.concatenate([ts, ends]), np.concatenate([g, ge]), np.concatenate([a, ae])
            order = np.argsort(ts, kind="stable")
            ts, g, a = ts[order], g[order], a[order]
        return ImuBatch(ts, g, a) if len(ts) and ts[-1] > t0_ns else None  # a lone sample at t0 covers nothing


# ----------------------------------------------------------------------------- frames


class _DeferredImage:
    """An image field that may be given as a zero-argument callable (its decoder): the first read
    calls it and keeps the image, so an image nobody reads is never decoded."""

    def __set_name__(self, owner: type, name: str) -> None:
        self.slot = f"_{name}_value"

    def __get__(self, obj: object, owner: type | None = None) -> np.ndarray | None:
        if obj is None:
            return None  # read on the class: the field's default
        value = obj.__dict__[self.slot]
        if callable(value):
            value = value()
            obj.__dict__[self.slot] = value
        return value

    def __set__(self, obj: object, value: object) -> None:
        obj.__dict__[self.slot] = value


@dataclass(frozen=True)
class StereoFrame:
    """One synchronised stereo pair (or a left image whose right partner is missing).

    Attributes:
        index: 0-based index among the frames of the sequence.
        t_ns: timestamp [ns].
        left, right: (H, W) uint8 grayscale images (cam0, cam1), distorted as recorded; ``right`` is
            None for a left image without a right one (tracked on the left only, never a keyframe).
            ``right`` may be given as a zero-argument callable returning the image: it is decoded at
            its first read (the frontend reads it on stereo frames only), and :attr:`has_right` tells
            whether there is one without decoding it.
    """

    index: int
    t_ns: int
    left: np.ndarray
    right: np.ndarray | None = _DeferredImage()  # type: ignore[assignment]

    @property
    def has_right(self) -> bool:
        """Whether the frame has a right image (decoded or still deferred), without decoding it."""
        return self.__dict__["_right_value"] is not None

    def decode_right(self) -> None:
        """Decode a deferred right image now (a decoding thread ahead of the tracker); an error is kept and
        raised where ``right`` is first read, as it would be without this call."""
        value = self.__dict__["_right_value"]
        if not callable(value):
            return
        try:
            self.__dict__["_right_value"] = value()
        except Exception as err:  # noqa: BLE001  (raised again at the first read)
            def fail(err: Exception = err) -> np.ndarray:
                raise err
            self.__dict__["_right_value"] = fail


class TrackingStatus(enum.Enum):
    """Frontend health for one frame."""

    OK = "ok"
    FEW_FEATURES = "few_features"
    LOST = "lost"


@dataclass(frozen=True)
class FrameObservations:
    """Frontend -> backend contract for one frame (struct of arrays).

    Attributes:
        t_ns: frame timestamp [ns].
        track_ids: (N,) int64 stable landmark ids.
        uv_left: (N, 2) pixel coordinates in the *rectified* left image [px]
            (see :class:`RectifiedStereoCamera`).
        uv_right: (N, 2) pixel coordinates in the rectified right image [px], NaN
            where unmatched; same row as uv_left up to noise.
        is_keyframe: whether the backend should create a state for this frame.
        status: tracking health.
        R_Cprev_Ccur: optional (3, 3) frontend rotation estimate, rectified left camera.
        image_left: optional (H, W) uint8 rectified left image these pixels refer to (loop
            closure describes it at keyframes); never modified after it is handed out.
    """

    t_ns: int
    track_ids: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    is_keyframe: bool = False
    status: TrackingStatus = TrackingStatus.OK
    R_Cprev_Ccur: np.ndarray | None = None
    image_left: np.ndarray | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        ids = np.ascontiguousarray(self.track_ids, dtype=np.int64).reshape(-1)
        object.__setattr__(self, "track_ids", ids)
        object.__setattr__(self, "uv_left", np.asarray(self.uv_left, dtype=np.float64).reshape(-1, 2))
        object.__setattr__(self, "uv_right", np.asarray(self.uv_right, dtype=np.float64).reshape(-1, 2))
        if not (len(ids) == len(self.uv_left) == len(self.uv_right)):
            raise VioError("frame observations: track_ids, uv_left and uv_right lengths differ")

    def __len__(self) -> int:
        return len(self.track_ids)


@dataclass(frozen=True)
class KeyframeState:
    """Estimated navigation state at a keyframe (numpy only, no GTSAM types).

    Attributes:
        kf_index: 0-based keyframe number.
        t_ns: timestamp [ns].
        T_W_B: (4, 4) body -> world pose [m].
        v_W: (3,) body velocity in the world frame [m/s].
        bias_acc: (3,) accelerometer bias [m/s^2].
        bias_gyro: (3,) gyroscope bias [rad/s].
        covariance: optional (6, 6) marginal pose covariance (GTSAM ``Pose3`` tangent order: rotation,
            translation, both body-frame perturbations).
    """

    kf_index: int
    t_ns: int
    T_W_B: np.ndarray
    v_W: np.ndarray
    bias_acc: np.ndarray
    bias_gyro: np.ndarray
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class LoopConstraint:
    """A verified loop closure between two keyframes.

    Attributes:
        query_kf, match_kf: keyframe indices (query is the newer one).
        T_match_query: (4, 4) pose of the query body in the match body frame [m].
        num_inliers: PnP/3D-3D inlier count.
        score: appearance similarity score.
        covariance: (6, 6) covariance of T_match_query (GTSAM tangent order rot, trans).
    """

    query_kf: int
    match_kf: int
    T_match_query: np.ndarray
    num_inliers: int
    score: float
    covariance: np.ndarray | None = None


# ----------------------------------------------------------------------------- trajectory


@dataclass(frozen=True)
class Trajectory:
    """Timestamped poses of a frame X (default the body B) in a world frame W.

    Attributes:
        t_ns: (N,) int64 timestamps [ns], strictly increasing.
        p_W_X: (N, 3) positions of X in W [m].
        R_W_X: (N, 3, 3) rotations X -> W.
        frame: name of the moving frame ("B" = body/IMU, "C0" = cam0, ...).

    Methods return new objects; arrays are read-only, nothing mutates in place.
    """

    t_ns: np.ndarray
    p_W_X: np.ndarray
    R_W_X: np.ndarray
    frame: str = "B"

    def __post_init__(self) -> None:
        t = np.ascontiguousarray(self.t_ns, dtype=np.int64).reshape(-1)
        t.setflags(write=False)
        object.__setattr__(self, "t_ns", t)
        object.__setattr__(self, "p_W_X", _frozen(self.p_W_X, np.float64, (3,), "trajectory positions"))
        object.__setattr__(self, "R_W_X", _frozen(self.R_W_X, np.float64, (3, 3), "trajectory rotations"))
        if not (len(t) == len(self.p_W_X) == len(self.R_W_X)):
            raise VioError("trajectory: t_ns, positions and rotations lengths differ")
        if len(t) > 1 and np.any(np.diff(t) <= 0):
            i = int(np.argmax(np.diff(t) <= 0)) + 1
            raise VioError(f"trajectory: timestamps not strictly increasing at pose {i}")

    # -- construction / conversion
    @classmethod
    def from_quat_xyzw(cls, t_ns: np.ndarray, p_W_X: np.ndarray, q_W_X_xyzw: np.ndarray, frame: str = "B") -> "Trajectory":
        """Build from (N, 4) quaternions in x y z w order (need not be normalised)."""
        q = np.asarray(q_W_X_xyzw, dtype=np.float64).reshape(-1, 4)
        R = Rotation.from_quat(q).as_matrix() if len(q) else np.zeros((0, 3, 3))
        return cls(t_ns, p_W_X, R, frame)

    @classmethod
    def empty(cls, frame: str = "B") -> "Trajectory":
        """A trajectory with no poses."""
        return cls(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)), frame)

    @classmethod
    def from_matrices(cls, t_ns: np.ndarray, T_W_X: np.ndarray, frame: str = "B") -> "Trajectory":
        """Build from (N, 4, 4) poses."""
        T = np.asarray(T_W_X, dtype=np.float64).reshape(-1, 4, 4)
        return cls(t_ns, T[:, :3, 3], T[:, :3, :3], frame)

    def quat_xyzw(self) -> np.ndarray:
        """(N, 4) unit quaternions, x y z w order, w >= 0."""
        if len(self) == 0:
            return np.zeros((0, 4))
        q = Rotation.from_matrix(self.R_W_X).as_quat()
        return q * np.where(q[:, 3:4] < 0, -1.0, 1.0)

    def quat_wxyz(self) -> np.ndarray:
        """(N, 4) unit quaternions, w x y z order, w >= 0."""
        return self.quat_xyzw()[:, [3, 0, 1, 2]]

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) poses T_W_X."""
        T = np.zeros((len(self), 4, 4))
        T[:, :3, :3] = self.R_W_X
        T[:, :3, 3] = self.p_W_X
        T[:, 3, 3] = 1.0
        return T

    # -- queries
    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        return float(self.t_ns[-1] - self.t_ns[0]) * 1e-9 if len(self) > 1 else 0.0

    def path_length_m(self) -> float:
        """Total travelled distance [m]."""
        return float(np.linalg.norm(np.diff(self.p_W_X, axis=0), axis=1).sum()) if len(self) > 1 else 0.0

    # -- new trajectories
    def subset(self, index: np.ndarray | slice) -> "Trajectory":
        """Poses at an index array, boolean mask or slice."""
        return Trajectory(self.t_ns[index], self.p_W_X[index], self.R_W_X[index], self.frame)

    def transformed(self, T_V_W: np.ndarray, scale: float = 1.0) -> "Trajectory":
        """Express in another world frame V: p' = s R p + t, R' = R R_W_X."""
        T_V_W = np.asarray(T_V_W, dtype=np.float64)
        R, t = T_V_W[:3, :3], T_V_W[:3, 3]
        return Trajectory(self.t_ns, scale * self.p_W_X @ R.T + t, R @ self.R_W_X, self.frame)

    def with_frame(self, T_X_Y: np.ndarray, frame: str) -> "Trajectory":
        """Poses of another rigidly attached frame Y: T_W_Y = T_W_X @ T_X_Y."""
        T_X_Y = np.asarray(T_X_Y, dtype=np.float64)
        p = self.p_W_X + self.R_W_X @ T_X_Y[:3, 3]
        return Trajectory(self.t_ns, p, self.R_W_X @ T_X_Y[:3, :3], frame)

    def time_shifted(self, offset_ns: int) -> "Trajectory":
        """Same poses with every timestamp moved by ``offset_ns``."""
        return Trajectory(self.t_ns + np.int64(offset_ns), self.p_W_X, self.R_W_X, self.frame)


@dataclass(frozen=True)
class RunResult:
    """Everything one VIO run produced (numpy only).

    Attributes:
        trajectory: best final body poses, one per processed stereo frame.
        trajectory_online: causal estimate at each frame as it was emitted.
        keyframes: keyframe states in order.
        landmarks_W: (M, 3) map points in the world frame [m].
        loops: accepted loop closures.
        stats: JSON-serialisable statistics.
        trajectory_odom: odometry-only final poses (before loop closure; None: same as ``trajectory``).
        saved_map: this run's map to save (a ``vio.mapstore.VioMap``; None without loop closure).
        health: the per-frame health record (a ``vio.health.HealthLog``; None when not recorded).
        pose_covariance: ((N,) t_ns, (N, 6, 6)) covariances of the odometry poses, ROS order
            ``[dp_W, dtheta_W]`` (world-frame perturbations), or None (``trajectory_cov.txt``).
    """

    trajectory: Trajectory
    trajectory_online: Trajectory
    keyframes: list[KeyframeState]
    landmarks_W: np.ndarray
    loops: list[LoopConstraint] = field(default_factory=list)
    stats: dict[str, Any] = field(default_factory=dict)
    trajectory_odom: Trajectory | None = None
    saved_map: Any = None
    health: Any = None
    pose_covariance: Any = None
