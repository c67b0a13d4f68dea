"""Typed configuration of the GTSAM backend (EuRoC defaults).

Calibration (intrinsics, ``T_B_Rl``, IMU noise densities) is data, not config:
it comes from the dataset. This module only holds tuning values and scale
factors on the sensor.yaml noise, for the smoother (``BackendConfig``) and the
global pose graph (``PoseGraphConfig``).

Validation: every dataclass checks its ranges in ``__post_init__``, so an
invalid configuration cannot be built at all (from YAML or in code, including
``dataclasses.replace``); the error is one ``ConfigError`` naming the dotted key.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from vio.errors import ConfigError

from .map_start import MapStartConfig


def _require(ok: bool, key: str, rule: str, value: object) -> None:
    """Raise ConfigError naming the dotted ``key`` when ``ok`` is false."""
    if not ok:
        raise ConfigError(f"{key}: {rule}, got {value!r}")


def _positive(obj: object, section: str, *names: str) -> None:
    """Every named attribute of ``obj`` must be > 0 (NaN fails too)."""
    for name in names:
        value = getattr(obj, name)
        _require(value > 0, f"{section}.{name}", "must be > 0", value)


class RobustKernel(enum.Enum):
    """M-estimator wrapped around the pixel noise of visual factors."""

    HUBER = "huber"
    CAUCHY = "cauchy"
    NONE = "none"


class InitMode(enum.Enum):
    """How the first state is found."""

    STATIC = "static"  # IMU standstill only
    MOVING = "moving"  # stereo-only poses + IMU alignment only
    AUTO = "auto"  # whichever succeeds first (a standstill usually does)


@dataclass(frozen=True)
class ImuConfig:
    """IMU preintegration settings.

    Attributes:
        gravity_m_s2: gravity magnitude [m/s^2]; world z points up (``MakeSharedU``).
            A negative value flips the sign (only useful to prove tests can fail).
        gyro_noise_inflation, acc_noise_inflation: factors on the white-noise densities.
        gyro_walk_inflation, acc_walk_inflation: factors on the bias random walks.
        integration_sigma: continuous-time position integration noise [m/s/sqrt(Hz)]
            (covers discretisation error; squared into ``IntegrationCovariance``).
    """

    gravity_m_s2: float = 9.81
    gyro_noise_inflation: float = 1.0
    acc_noise_inflation: float = 1.0
    gyro_walk_inflation: float = 1.0
    acc_walk_inflation: float = 1.0
    integration_sigma: float = 1e-4

    def __post_init__(self) -> None:
        _require(abs(self.gravity_m_s2) >= 1.0, "backend.imu.gravity_m_s2", "must be a plausible gravity (|g| >= 1)",
                 self.gravity_m_s2)
        _positive(self, "backend.imu", "gyro_noise_inflation", "acc_noise_inflation", "gyro_walk_inflation",
                  "acc_walk_inflation", "integration_sigma")


@dataclass(frozen=True)
class StaticInitConfig:
    """Static-start detection from the IMU.

    Attributes:
        window_s: length of the standstill window [s].
        average_s: the std tests use means over blocks of this length [s], so that
            vibration (EuRoC's standing drone: ~1 m/s^2 raw accelerometer std) is not motion.
        max_acc_std_m_s2: largest per-axis std of block-mean accelerations accepted as static [m/s^2].
        max_gyro_norm_rad_s: largest mean gyro norm accepted as static [rad/s]
            (includes the gyro bias, so not too tight).
        max_gyro_std_rad_s: largest per-axis std of block-mean gyro rates accepted as static [rad/s].
        timeout_s: give up (``InitError``) after this much IMU time without a standstill [s].
        min_gravity_ratio, max_gravity_ratio: accepted |mean acc| / g range (units check).
    """

    window_s: float = 1.0
    average_s: float = 0.1
    max_acc_std_m_s2: float = 0.25
    max_gyro_norm_rad_s: float = 0.2
    max_gyro_std_rad_s: float = 0.02
    timeout_s: float = 30.0
    min_gravity_ratio: float = 0.9
    max_gravity_ratio: float = 1.1

    def __post_init__(self) -> None:
        _positive(self, "backend.init", "window_s", "max_acc_std_m_s2", "max_gyro_norm_rad_s", "max_gyro_std_rad_s")
        _require(self.timeout_s >= self.window_s, "backend.init.timeout_s", "must be >= window_s", self.timeout_s)
        _require(0 < self.average_s <= self.window_s / 3, "backend.init.average_s",
                 "must be > 0 and at most window_s / 3", self.average_s)
        _require(0 < self.min_gravity_ratio < self.max_gravity_ratio, "backend.init.min_gravity_ratio",
                 "must be > 0 and below max_gravity_ratio", self.min_gravity_ratio)


@dataclass(frozen=True)
class MovingInitConfig:
    """Moving start (see ``vio.backend.moving_init``).

    Attributes:
        keyframes: fewest keyframes aligned at once (more while they span less than ``min_span_s``).
        min_span_s: smallest time they must span [s].
        min_tracks: stereo tracks shared by consecutive keyframes.
        min_disparity_px: disparity limit for the points used [px].
        max_row_diff_px: largest |v_left - v_right| of the points used (rectified images) [px].
        max_depth_m: farthest stereo point used [m].
        min_gravity_ratio, max_gravity_ratio: accepted |g estimate| / g.
        prior_inflation: factor on the first-state prior sigmas (a moving start is less certain).
        map_start: with ``vio run --map``, the start in the map's frame (:mod:`vio.backend.map_start`).
    """

    keyframes: int = 6
    min_span_s: float = 1.0
    min_tracks: int = 12
    min_disparity_px: float = 3.0
    max_row_diff_px: float = 2.0
    max_depth_m: float = 15.0
    min_gravity_ratio: float = 0.9
    max_gravity_ratio: float = 1.1
    prior_inflation: float = 10.0
    map_start: MapStartConfig = field(default_factory=MapStartConfig)

    def __post_init__(self) -> None:
        _require(self.keyframes >= 2, "backend.moving_init.keyframes", "must be >= 2", self.keyframes)
        _require(self.min_tracks >= 3, "backend.moving_init.min_tracks", "must be >= 3 (a rigid fit)", self.min_tracks)
        _positive(self, "backend.moving_init", "min_span_s", "min_disparity_px", "max_row_diff_px", "max_depth_m",
                  "prior_inflation")
        _require(0 < self.min_gravity_ratio < self.max_gravity_ratio, "backend.moving_init.min_gravity_ratio",
                 "must be > 0 and below max_gravity_ratio", self.min_gravity_ratio)


@dataclass(frozen=True)
class ZuptConfig:
    """Zero-velocity updates while the IMU says the body stands still.

    At a keyframe whose last ``window_s`` of IMU is static (block-mean std tests
    of :class:`StaticInitConfig`, with these tighter thresholds and the gyro
    rate corrected by the current bias estimate), a zero-velocity prior is added,
    and a zero-motion pose factor to the previous keyframe if it was static too.
    The thresholds fit EuRoC's standing drone (block-mean std up to 0.15 m/s^2 and
    0.012 rad/s from rotor vibration); the first ~0.1 s of a very gentle motion onset
    passes them too, which biased the synthetic noise-free run by up to 2 mm (its quintic
    smoothstep start): disable it where sub-millimetre accuracy matters more.

    Attributes:
        enabled: add the factors.
        window_s: IMU span tested [s].
        max_acc_std_m_s2: block-mean accelerometer std limit [m/s^2].
        max_gyro_std_rad_s: block-mean gyro std limit, and limit on |mean gyro - bias| [rad/s].
        vel_sigma_m_s: zero-velocity prior std [m/s].
        rot_sigma_rad, pos_sigma_m: zero-motion factor std [rad], [m].
    """

    enabled: bool = True
    window_s: float = 0.3
    max_acc_std_m_s2: float = 0.15
    max_gyro_std_rad_s: float = 0.015
    vel_sigma_m_s: float = 0.01
    rot_sigma_rad: float = 1e-3
    pos_sigma_m: float = 2e-3

    def __post_init__(self) -> None:
        _positive(self, "backend.zupt", "window_s", "max_acc_std_m_s2", "max_gyro_std_rad_s", "vel_sigma_m_s",
                  "rot_sigma_rad", "pos_sigma_m")


@dataclass(frozen=True)
class PriorConfig:
    """Priors on the first state (and on the state a reset restarts from).

    Attributes:
        rot_sigma_rad: roll/pitch/yaw prior [rad] (yaw is the gauge: 0 at start).
        pos_sigma_m: position prior [m] (the gauge: 0 at start).
        vel_sigma_m_s: velocity prior [m/s] (static start: 0).
        bias_acc_sigma_m_s2: accelerometer bias prior [m/s^2].
        bias_gyro_sigma_rad_s: gyroscope bias prior [rad/s].
        reset_inflation: factor on these sigmas when a reset restarts from the last good state.
    """

    rot_sigma_rad: float = 1e-3
    pos_sigma_m: float = 1e-3
    vel_sigma_m_s: float = 1e-2
    bias_acc_sigma_m_s2: float = 0.1
    bias_gyro_sigma_rad_s: float = 5e-3
    reset_inflation: float = 10.0

    def __post_init__(self) -> None:
        _positive(self, "backend.prior", "rot_sigma_rad", "pos_sigma_m", "vel_sigma_m_s", "bias_acc_sigma_m_s2",
                  "bias_gyro_sigma_rad_s", "reset_inflation")


@dataclass(frozen=True)
class VisualConfig:
    """Stereo factors and landmark management.

    Attributes:
        pixel_sigma_px: measurement std of uL, uR and v [px].
        robust_kernel: M-estimator around the pixel noise.
        robust_k: kernel width in whitened units (sigmas).
        min_disparity_px, max_disparity_px: accepted disparity (depth limits
            fx*b/d: 48 m .. 0.3 m for EuRoC).
        max_row_diff_px: largest |v_left - v_right| accepted on rectified images [px].
        min_keyframe_observations: stereo keyframes a track needs before it becomes a landmark
            (2: a landmark always constrains a relative pose).
        max_landmarks_per_keyframe: cap on stereo factors per keyframe, existing landmarks
            first. The fixed-lag marginal couples the landmarks of a marginalised keyframe
            densely, so the update cost grows faster than linearly with it (CPU per keyframe,
            `vio synth --seconds 20` through the real frontend, ~250 tracks/frame: 70 -> 24 ms,
            100 -> 30 ms, 150 -> 40 ms; ATE 1.2 / 1.0 / 0.9 cm).
        max_landmark_span_s: a landmark's window stamp follows its observations for at most this long after
            its first one [s], so it leaves the window at most ``max_landmark_span_s + lag_s`` after it was
            first seen and its track starts a new landmark (0: no limit, the stamp is the last observation).
            Shorter spans keep the marginal factors sparser (process CPU of the iSAM2 updates, recorded
            frontends of synth-60 / semireal-v101-60: no limit 4.0 / 1.6 s, 1 s span 3.0 / 0.8 s, 0.5 s
            span 1.7 / 0.7 s) at an accuracy cost that depends on the sequence (see the README).
        marginalise_ended_tracks: a landmark whose track a keyframe no longer has (the frontend lost it) takes
            its first keyframe's time as window stamp: it leaves with that keyframe (at once if it has left)
            instead of ``lag_s`` after its last observation, and so stays out of the dense prior a leaving
            keyframe puts on the landmarks it saw (iSAM2 update CPU, recorded frontends of synth-60 /
            semireal-v101-60: 3.6 / 1.4 s -> 0.8 / 0.7 s; odometry ATE within 0.5 %). Off: GTSAM then orders part
            of the marginalisation by heap address, so runs agree to 1e-8 m, not bit for bit.
        outlier_reproj_px: post-optimisation reprojection error that removes a landmark [px].
        outlier_min_depth_m: a landmark closer than this in front of a camera that observes it is removed
            too (behind the camera, or implausibly near) [m].
        removed_prior_sigma_m: std of the prior that keeps a removed landmark's variable determined
            until it is marginalised (its factors are gone; the prior holds it where it was) [m].
    """

    pixel_sigma_px: float = 0.5
    robust_kernel: RobustKernel = RobustKernel.HUBER
    robust_k: float = 1.345
    min_disparity_px: float = 1.0
    max_disparity_px: float = 160.0
    max_row_diff_px: float = 2.0
    min_keyframe_observations: int = 2
    max_landmarks_per_keyframe: int = 100
    max_landmark_span_s: float = 0.0
    marginalise_ended_tracks: bool = False
    outlier_reproj_px: float = 5.0
    outlier_min_depth_m: float = 0.05
    removed_prior_sigma_m: float = 1.0

    def __post_init__(self) -> None:
        _require(0 < self.min_disparity_px < self.max_disparity_px, "backend.visual.min_disparity_px",
                 "must be > 0 and below max_disparity_px", self.min_disparity_px)
        _require(self.min_keyframe_observations >= 1, "backend.visual.min_keyframe_observations", "must be >= 1",
                 self.min_keyframe_observations)
        _require(self.max_landmarks_per_keyframe >= 0, "backend.visual.max_landmarks_per_keyframe", "must be >= 0",
                 self.max_landmarks_per_keyframe)
        _positive(self, "backend.visual", "pixel_sigma_px", "robust_k", "max_row_diff_px", "outlier_reproj_px",
                  "removed_prior_sigma_m")
        _require(self.max_landmark_span_s >= 0, "backend.visual.max_landmark_span_s", "must be >= 0",
                 self.max_landmark_span_s)
        _require(self.outlier_min_depth_m >= 0, "backend.visual.outlier_min_depth_m", "must be >= 0",
                 self.outlier_min_depth_m)


@dataclass(frozen=True)
class VisualLinkConfig:
    """The link between two keyframes when no IMU factor can join them (an IMU gap, no IMU at all).

    Such a keyframe is tied to the previous one by its stereo landmarks plus weak factors
    that keep every variable determined when tracking is thin: a ``BetweenFactorPose3``
    holding the relative pose found by a motion-only stereo fit (or a constant-velocity
    guess), a ``BetweenFactorVector`` on the velocities and a ``BetweenFactorConstantBias``
    with the IMU random walk grown by the link's length (the bias survives the gap).

    Attributes:
        rot_sigma_rad, pos_sigma_m: std of the relative-pose factor (weak next to the stereo
            factors: it matters only where few landmarks are seen).
        accel_sigma_m_s2: velocity change allowed per second of link, std [m/s^2]
            (the velocity factor's std is this times the link length).
        min_points: stereo points with a known 3-D position a frame needs for the motion-only fit.
        fit_iterations: Levenberg-Marquardt iterations of that fit.
    """

    rot_sigma_rad: float = 0.05
    pos_sigma_m: float = 0.1
    accel_sigma_m_s2: float = 5.0
    min_points: int = 8
    fit_iterations: int = 10

    def __post_init__(self) -> None:
        _positive(self, "backend.visual_link", "rot_sigma_rad", "pos_sigma_m", "accel_sigma_m_s2")
        _require(self.min_points >= 3, "backend.visual_link.min_points", "must be >= 3", self.min_points)
        _require(self.fit_iterations >= 1, "backend.visual_link.fit_iterations", "must be >= 1",
                 self.fit_iterations)


@dataclass(frozen=True)
class TimeOffsetConfig:
    """Camera-IMU time offset ``t_d`` (Kalibr's sign: ``t_imu = t_cam + t_d``), see :mod:`vio.backend.timeoffset`.

    Attributes:
        initial_s: offset applied from the first frame [s] (``vio run --time-offset S``; a Kalibr
            camchain's ``timeshift_cam_imu`` when this is 0).
        estimate: estimate it online from the frontend's rotations against the gyro.
        window_s: frame pairs used per solution (the most recent) [s].
        update_interval_s: solve this often [s of data].
        max_update_interval_s: once a solution agrees with the applied offset (sigma below ``max_sigma_s``,
            nothing to change), the next one comes twice as late, up to this [s of data] (never below
            ``update_interval_s``); a change or an uncertain solution goes back to ``update_interval_s``.
        min_pairs: frame pairs with a visual rotation needed before a solution.
        max_sigma_s: apply an estimate only when its standard deviation is below this [s].
        min_change_s: change the applied offset only by more than ``max(min_change_s, 3 sigma)`` [s].
        max_abs_s: offsets beyond this are rejected as divergence [s].
        replay_s: when the first applied estimate comes this soon after the start [s], the backend is
            rebuilt and replays the frames so far with it (0: never; the frames are kept until then).
    """

    initial_s: float = 0.0
    estimate: bool = True
    window_s: float = 30.0
    update_interval_s: float = 1.0
    max_update_interval_s: float = 8.0
    min_pairs: int = 40
    max_sigma_s: float = 0.001
    min_change_s: float = 0.001
    max_abs_s: float = 0.2
    replay_s: float = 10.0

    def __post_init__(self) -> None:
        _positive(self, "backend.time_offset", "window_s", "update_interval_s", "max_update_interval_s",
                  "max_sigma_s", "min_change_s", "max_abs_s")
        _require(self.replay_s >= 0, "backend.time_offset.replay_s", "must be >= 0", self.replay_s)
        _require(self.min_pairs >= 10, "backend.time_offset.min_pairs", "must be >= 10", self.min_pairs)
        _require(abs(self.initial_s) <= self.max_abs_s, "backend.time_offset.initial_s", "must be within max_abs_s",
                 self.initial_s)


@dataclass(frozen=True)
class BackendConfig:
    """Everything the :class:`vio.backend.smoother.Smoother` needs besides calibration.

    Attributes:
        lag_s: fixed-lag smoother horizon [s] (states older than this are marginalised).
        relinearize_threshold: iSAM2 relinearisation threshold (tangent-space units).
        relinearize_skip: iSAM2 checks relinearisation every this many updates.
        extra_iterations: additional iSAM2 ``update()`` calls per keyframe.
        max_consecutive_failures: solver failures in a row before ``EstimatorError``.
        max_speed_m_s: a keyframe velocity above this counts as a solver failure (divergence).
        init_mode: how the first state is found.
        use_imu: False: stereo-only odometry (``vio run --no-imu``; also chosen when the dataset
            has no IMU): world = the first body pose, no gravity alignment, every keyframe link visual.
        imu_gap_s: a step between IMU samples (or from the last sample to a frame) longer than this
            is a gap [s]: no IMU factor spans it, the keyframes around it are joined by vision
            (``visual_link``). Shorter holes hold the last sample.
        time_offset: camera-IMU time offset (given and/or estimated online).
        pose_covariance_every: the marginal pose covariance of every this many keyframes (interpolated
            between; :class:`vio.backend.covariance.KeyframeCovariances`) for ``trajectory_cov.txt``; 0: none.
    """

    lag_s: float = 2.0
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_iterations: int = 0
    max_consecutive_failures: int = 3
    max_speed_m_s: float = 30.0
    init_mode: InitMode = InitMode.AUTO
    use_imu: bool = True
    imu_gap_s: float = 0.025
    imu: ImuConfig = field(default_factory=ImuConfig)
    init: StaticInitConfig = field(default_factory=StaticInitConfig)
    moving_init: MovingInitConfig = field(default_factory=MovingInitConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    zupt: ZuptConfig = field(default_factory=ZuptConfig)
    visual: VisualConfig = field(default_factory=VisualConfig)
    visual_link: VisualLinkConfig = field(default_factory=VisualLinkConfig)
    time_offset: TimeOffsetConfig = field(default_factory=TimeOffsetConfig)
    pose_covariance_every: int = 4

    def __post_init__(self) -> None:
        _positive(self, "backend", "lag_s", "relinearize_threshold", "max_speed_m_s",
                  "imu_gap_s")
        _require(self.relinearize_skip >= 1, "backend.relinearize_skip", "must be >= 1", self.relinearize_skip)
        _require(self.extra_iterations >= 0, "backend.extra_iterations", "must be >= 0", self.extra_iterations)
        _require(self.pose_covariance_every >= 0, "backend.pose_covariance_every", "must be >= 0",
                 self.pose_covariance_every)
        _require(self.max_consecutive_failures >= 1, "backend.max_consecutive_failures", "must be >= 1",
                 self.max_consecutive_failures)


class RobustMode(enum.Enum):
    """How loop-closure outliers are handled in the pose graph."""

    GNC_TLS = "gnc_tls"
    HUBER = "huber"
    NONE = "none"


@dataclass(frozen=True)
class PoseGraphConfig:
    """Pose-graph parameters (``vio.backend.posegraph``).

    Attributes:
        odom_rot_sigma_rad: rotation std of every odometry edge [rad] ...
        odom_rot_sigma_per_rad: ... plus this times the edge's rotation angle.
        odom_trans_sigma_m: translation std of every odometry edge [m] ...
        odom_trans_sigma_per_m: ... plus this times the edge's length.
        prior_sigma: std of the prior on the first keyframe (rad and m).
        robust: outlier handling of loop factors.
        inlier_probability: GNC-TLS inlier threshold as a chi-square probability (6 dof).
        huber_k: Huber threshold (whitened units) for ``RobustMode.HUBER``.
        max_iterations: Levenberg-Marquardt iterations (per GNC step).
        online_min_keyframes: online, the graph is re-optimised when a loop is accepted and at
            least this many keyframes passed since the last optimisation (loops accepted in
            between wait for the next one; the final optimisation takes all).
        default_loop_rot_var_rad2, default_loop_trans_var_m2: diagonal covariance of a loop
            constraint that carries none (rotation [rad^2], translation [m^2]).
    """

    odom_rot_sigma_rad: float = 0.001
    odom_rot_sigma_per_rad: float = 0.02
    odom_trans_sigma_m: float = 0.002
    odom_trans_sigma_per_m: float = 0.02
    prior_sigma: float = 1e-6
    robust: RobustMode = RobustMode.GNC_TLS
    inlier_probability: float = 0.99
    huber_k: float = 1.345
    max_iterations: int = 100
    online_min_keyframes: int = 10
    default_loop_rot_var_rad2: float = 1e-4
    default_loop_trans_var_m2: float = 1e-3

    def __post_init__(self) -> None:
        _positive(self, "posegraph", "odom_rot_sigma_rad", "odom_trans_sigma_m", "prior_sigma", "huber_k",
                  "max_iterations", "default_loop_rot_var_rad2", "default_loop_trans_var_m2")
        for name in ("odom_rot_sigma_per_rad", "odom_trans_sigma_per_m"):
            _require(getattr(self, name) >= 0, f"posegraph.{name}", "must be >= 0", getattr(self, name))
        _require(0 < self.inlier_probability < 1, "posegraph.inlier_probability", "must be in (0, 1)",
                 self.inlier_probability)
        _require(self.online_min_keyframes >= 0, "posegraph.online_min_keyframes", "must be >= 0",
                 self.online_min_keyframes)
