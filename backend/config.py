"""Typed configuration of the GTSAM backend (EuRoC defaults).

Calibration (intrinsics, ``T_B_Rl``, IMU noise densities) is data, not config:
it comes from the dataset. This module only holds tuning values and scale
factors on the sensor.yaml noise.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from vio.errors import ConfigError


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
        if abs(self.gravity_m_s2) < 1.0:
            raise ConfigError(f"backend.imu.gravity_m_s2: {self.gravity_m_s2} is not a plausible gravity")
        for name in ("gyro_noise_inflation", "acc_noise_inflation", "gyro_walk_inflation",
                     "acc_walk_inflation", "integration_sigma"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"backend.imu.{name}: must be > 0, got {getattr(self, name)}")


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
        if not (self.window_s > 0 and self.timeout_s >= self.window_s):
            raise ConfigError("backend.init: need window_s > 0 and timeout_s >= window_s")
        if not (0 < self.average_s <= self.window_s / 3):
            raise ConfigError("backend.init.average_s: must be > 0 and at most window_s / 3")


@dataclass(frozen=True)
class MovingInitConfig:
    """Moving start (see ``vio.backend.moving_init``).

    Attributes:
        keyframes: keyframes aligned at once.
        min_span_s: smallest time they must span [s].
        min_tracks: stereo tracks shared by consecutive keyframes.
        min_disparity_px: disparity limit for the points used [px].
        max_depth_m: farthest stereo point used [m].
        min_gravity_ratio, max_gravity_ratio: accepted |g estimate| / g.
        prior_inflation: factor on the first-state prior sigmas (a moving start is less certain).
    """

    keyframes: int = 6
    min_span_s: float = 1.0
    min_tracks: int = 12
    min_disparity_px: float = 3.0
    max_depth_m: float = 15.0
    min_gravity_ratio: float = 0.9
    max_gravity_ratio: float = 1.1
    prior_inflation: float = 10.0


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
        outlier_reproj_px: post-optimisation reprojection error that removes a landmark [px].
    """

    pixel_sigma_px: float = 0.5
    robust_kernel: RobustKernel = RobustKernel.HUBER
    robust_k: float = 1.345
    min_disparity_px: float = 1.0
    max_disparity_px: float = 160.0
    max_row_diff_px: float = 2.0
    min_keyframe_observations: int = 2
    max_landmarks_per_keyframe: int = 100
    outlier_reproj_px: float = 5.0

    def __post_init__(self) -> None:
        if not (0 < self.min_disparity_px < self.max_disparity_px):
            raise ConfigError("backend.visual: need 0 < min_disparity_px < max_disparity_px")
        if self.min_keyframe_observations < 1:
            raise ConfigError("backend.visual.min_keyframe_observations: must be >= 1")


@dataclass(frozen=True)
class BackendConfig:
    """Everything the :class:`vio.backend.smoother.Smoother` needs besides calibration.

    Attributes:
        lag_s: fixed-lag smoother horizon [s] (states older than this are marginalised).
        relinearize_threshold: iSAM2 relinearisation threshold (tangent-space units).
        relinearize_skip: iSAM2 checks relinearisation every this many updates.
        extra_iterations: additional iSAM2 ``update()`` calls per keyframe.
        max_keyframe_gap_s: create a keyframe at least this often, even without
            the frontend asking (bounds IMU-only propagation) [s].
        max_consecutive_failures: solver failures in a row before ``EstimatorError``.
        max_speed_m_s: a keyframe velocity above this counts as a solver failure (divergence).
        init_mode: how the first state is found.
    """

    lag_s: float = 2.0
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    extra_iterations: int = 0
    max_keyframe_gap_s: float = 0.5
    max_consecutive_failures: int = 3
    max_speed_m_s: float = 30.0
    init_mode: InitMode = InitMode.AUTO
    imu: ImuConfig = field(default_factory=ImuConfig)
    init: StaticInitConfig = field(default_factory=StaticInitConfig)
    moving_init: MovingInitConfig = field(default_factory=MovingInitConfig)
    prior: PriorConfig = field(default_factory=PriorConfig)
    zupt: ZuptConfig = field(default_factory=ZuptConfig)
    visual: VisualConfig = field(default_factory=VisualConfig)

    def __post_init__(self) -> None:
        if not self.lag_s > 0:
            raise ConfigError(f"backend.lag_s: must be > 0, got {self.lag_s}")
        if self.max_consecutive_failures < 1:
            raise ConfigError("backend.max_consecutive_failures: must be >= 1")
