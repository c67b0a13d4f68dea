"""Synthetic EuRoC sequences with exact ground truth (the embedded default of ``vio demo``).

:func:`generate` writes a complete EuRoC/ASL folder ``OUT/mav0/...`` exactly as
EuRoC ships it: ``cam0``/``cam1`` (PNGs named ``<t_ns>.png``, ``data.csv``,
``sensor.yaml``), ``imu0`` (``data.csv`` gyro then accelerometer, ``sensor.yaml``),
``state_groundtruth_estimate0`` (17-column csv: position, quaternion **w x y z**,
velocity, the true gyro and accelerometer biases; ``sensor.yaml``) and
``body.yaml``, plus ``OUT/README.md`` and ``OUT/synth.json`` describing the run.
Output is written atomically: an interrupted or failed run leaves nothing.

Two modes (:class:`SynthMode`):

* ``SIMULATED``: a smooth analytic flight (:mod:`vio.datasets.motion`) through a
  textured room (:mod:`vio.datasets.scene`); the IMU is exact specific force
  ``R_W_B^T (a_W - g_W)`` and body rate plus white noise and bias random walk
  from the IMU noise model (:func:`simulate_imu`). Ground truth is exact.
* ``SEMI_REAL`` (``trajectory_tum`` + ``imu_csv``): images are rendered along a
  real ground-truth trajectory (body frame, e.g. EuRoC V1_01 at 20 Hz) in a room
  enclosing it, and the real IMU rows covering the span are copied verbatim.
  Frame stamps are the TUM stamps. Ground-truth velocity is the derivative of a
  cubic spline through the positions; the biases are **unknown and written as
  zeros** (the README says so).

Frames: world z up, gravity ``(0, 0, -9.81)`` m/s^2; body = IMU; EuRoC's default
V1_01 calibration (752x480 radtan cameras, ``T_BS`` extrinsics, ADIS16448 noise); ``rig="tumvi"``:
TUM-VI's 512x512 equidistant fisheye pair and BMI160 noise (:mod:`vio.datasets.tumvi`).
Randomness: ``np.random.SeedSequence(seed).spawn(k)``, one stream per sensor.
"""

from __future__ import annotations

import enum
import functools
import json
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vio.configtools import to_mapping
from vio.datasets.motion import MIN_LOOP_LAP_S, SmoothMotion, SplineMotion, make_motion, min_loop_seconds
from vio.datasets.scene import Scene
from vio.datasets.scene_mesh import write_mesh_ply
from vio.datasets.tumvi import MountedMotion, mount_rotation, tumvi_imu_noise, tumvi_rig
from vio.errors import ConfigError, DatasetError, VioError
from vio.fsutil import atomic_output_dir, atomic_write_text
from vio.types import CameraModel, DistortionModel, ImuBatch, ImuNoise, StereoRig, Trajectory

# ----------------------------------------------------------------------------- EuRoC V1_01 calibration
# Copied from EuRoC V1_01_easy mav0/cam0, cam1, imu0 sensor.yaml.
EUROC_RESOLUTION = (752, 480)
EUROC_CAM0_INTRINSICS = (458.654, 457.296, 367.215, 248.375)  # fu, fv, cu, cv [px]
EUROC_CAM0_DISTORTION = (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)  # radtan k1 k2 p1 p2
EUROC_CAM0_T_BS = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])
EUROC_CAM1_INTRINSICS = (457.587, 456.134, 379.999, 255.238)
EUROC_CAM1_DISTORTION = (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05)
EUROC_CAM1_T_BS = np.array([
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0],
])
EUROC_CAMERA_RATE_HZ = 20.0
EUROC_IMU_RATE_HZ = 200.0
EUROC_GYRO_NOISE_DENSITY = 1.6968e-04  # [rad / s / sqrt(Hz)]
EUROC_GYRO_RANDOM_WALK = 1.9393e-05  # [rad / s^2 / sqrt(Hz)]
EUROC_ACC_NOISE_DENSITY = 2.0000e-3  # [m / s^2 / sqrt(Hz)]
EUROC_ACC_RANDOM_WALK = 3.0000e-3  # [m / s^3 / sqrt(Hz)]
GRAVITY_M_S2 = 9.81
GENERATOR_VERSION = 2  # bump when the output of a given config changes (cache keys, synth.json)

IMU_CSV_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
CAMERA_CSV_HEADER = "#timestamp [ns],filename"
# PNGs as EuRoC ships them: stored (uncompressed) deflate blocks, SUB row filter; lossless like any PNG.
# They decode about as fast as real EuRoC files (1.0 vs 1.7 ms here), so benchmarks stay representative.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 0, cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]

Progress = Callable[[int, int], None]
"""``progress(done, total)``: called after each written stereo frame."""


def euroc_rig(rate_hz: float = EUROC_CAMERA_RATE_HZ) -> StereoRig:
    """The EuRoC V1_01 stereo rig (cam0 left, cam1 right) at ``rate_hz``."""
    w, h = EUROC_RESOLUTION
    c0 = CameraModel(w, h, *EUROC_CAM0_INTRINSICS, DistortionModel.RADTAN, EUROC_CAM0_DISTORTION, EUROC_CAM0_T_BS, rate_hz)
    c1 = CameraModel(w, h, *EUROC_CAM1_INTRINSICS, DistortionModel.RADTAN, EUROC_CAM1_DISTORTION, EUROC_CAM1_T_BS, rate_hz)
    return StereoRig(c0, c1)


def euroc_imu_noise(rate_hz: float = EUROC_IMU_RATE_HZ) -> ImuNoise:
    """The EuRoC ADIS16448 noise model (body = IMU, T_B_S = I) at ``rate_hz``."""
    return ImuNoise(EUROC_GYRO_NOISE_DENSITY, EUROC_GYRO_RANDOM_WALK, EUROC_ACC_NOISE_DENSITY, EUROC_ACC_RANDOM_WALK, rate_hz)


class SynthMode(enum.Enum):
    """Where motion and IMU come from."""

    SIMULATED = "simulated"  # analytic flight, simulated IMU, exact ground truth
    SEMI_REAL = "semi_real"  # real ground-truth trajectory, real IMU copied as-is


@dataclass(frozen=True)
class SynthConfig:
    """Synthetic sequence parameters (EuRoC defaults).

    Attributes:
        seconds: sequence length [s] (semi-real: span of GT stamps used from its start).
        seed: master seed; each sensor gets its own stream.
        scene_seed: seed of the room's textures and boxes (None: drawn from ``seed``). Sessions
            with the same scene seed and different ``seed`` fly different paths through the same
            room, in the same ground-truth world frame (semi-real: the room then encloses the
            whole ``trajectory_tum``, so every time window of it shares one room).
        start_s: semi-real mode: skip the first ``start_s`` seconds of the trajectory [s].
        loop: closed path revisiting its start pose at least twice.
        static_start_s: standstill at the start [s] (simulated mode).
        ramp_s: smooth speed-up after the standstill [s].
        motion_blur: average ``blur_samples`` renders over ``exposure_s`` [s].
        camera_rate_hz, imu_rate_hz: sensor rates [Hz].
        t0_ns: first timestamp (start of the standstill) [ns].
        imu_noise_scale: multiplies the EuRoC noise densities (0: noise-free IMU, constant biases).
        bias_gyro_sigma: std of the initial gyro bias per axis [rad/s].
        bias_acc_sigma: std of the initial accelerometer bias per axis [m/s^2].
        read_noise_dn, shot_noise_dn: image noise std = read + shot * I/255 [DN].
        vignetting: relative brightness loss in the image corners [-].
        psf_sigma_px: Gaussian optical blur [px] (0: none).
        cam1_gain: brightness of cam1 relative to cam0 [-].
        texel_m: scene texture resolution [m].
        trajectory_tum, imu_csv: semi-real mode inputs (both or neither).
        rig: ``"euroc"`` (V1_01 radtan pair, ground truth in ``state_groundtruth_estimate0``) or
            ``"tumvi"`` (TUM-VI 512x512 equidistant fisheye pair and BMI160 noise, ground truth as
            TUM-VI ships it: ``mocap0``, 8 columns, IMU pose; simulated mode only).
    """

    seconds: float = 30.0
    seed: int = 0
    scene_seed: int | None = None
    start_s: float = 0.0
    loop: bool = False
    static_start_s: float = 2.0
    ramp_s: float = 1.0
    motion_blur: bool = False
    exposure_s: float = 0.006
    blur_samples: int = 4
    camera_rate_hz: float = EUROC_CAMERA_RATE_HZ
    imu_rate_hz: float = EUROC_IMU_RATE_HZ
    t0_ns: int = 1_600_000_000_000_000_000
    imu_noise_scale: float = 1.0
    bias_gyro_sigma: float = 0.01
    bias_acc_sigma: float = 0.05
    read_noise_dn: float = 1.2
    shot_noise_dn: float = 2.0
    vignetting: float = 0.25
    psf_sigma_px: float = 0.5
    cam1_gain: float = 0.96
    texel_m: float = 0.004
    trajectory_tum: str | None = None
    imu_csv: str | None = None
    rig: str = "euroc"

    def __post_init__(self) -> None:
        if self.rig not in ("euroc", "tumvi"):
            raise ConfigError(f"synth: rig must be 'euroc' or 'tumvi', got {self.rig!r}")
        if self.rig == "tumvi" and self.trajectory_tum is not None:
            raise ConfigError("synth: the tumvi rig renders simulated flights only (semi-real copies a EuRoC IMU)")
        if not (self.seconds > 0 and np.isfinite(self.seconds)):
            raise ConfigError(f"synth: seconds must be positive, got {self.seconds}")
        if self.static_start_s < 0 or self.ramp_s <= 0:
            raise ConfigError("synth: static_start_s must be >= 0 and ramp_s > 0")
        if self.camera_rate_hz <= 0 or self.imu_rate_hz <= 0:
            raise ConfigError("synth: sensor rates must be positive")
        if (self.trajectory_tum is None) != (self.imu_csv is None):
            raise ConfigError("synth: semi-real mode needs both trajectory_tum and imu_csv")
        if self.seed < 0:
            raise ConfigError(f"synth: seed must be >= 0, got {self.seed}")
        if self.scene_seed is not None and self.scene_seed < 0:
            raise ConfigError(f"synth: scene_seed must be >= 0, got {self.scene_seed}")
        if self.start_s < 0 or (self.start_s > 0 and self.trajectory_tum is None):
            raise ConfigError("synth: start_s must be >= 0 and applies to semi-real mode only")
        if self.blur_samples < 1 or self.exposure_s < 0:
            raise ConfigError("synth: blur_samples must be >= 1 and exposure_s >= 0")
        if self.imu_noise_scale < 0:
            raise ConfigError("synth: imu_noise_scale must be >= 0")
        if self.loop and self.trajectory_tum is None:
            need = min_loop_seconds(self.static_start_s, self.ramp_s)
            if self.seconds < need:
                raise ConfigError(f"synth: --loop needs --seconds >= {need:g} (two {MIN_LOOP_LAP_S:g} s laps), got {self.seconds:g}")

    @property
    def mode(self) -> SynthMode:
        return SynthMode.SIMULATED if self.trajectory_tum is None else SynthMode.SEMI_REAL


# ----------------------------------------------------------------------------- IMU


def simulate_imu(
    motion: SmoothMotion | SplineMotion,
    t_ns: np.ndarray,
    noise: ImuNoise | None,
    rng: np.random.Generator,
    *,
    gravity_m_s2: float = GRAVITY_M_S2,
    bias_gyro0: np.ndarray | None = None,
    bias_acc0: np.ndarray | None = None,
) -> tuple[ImuBatch, np.ndarray, np.ndarray]:
    """IMU samples of ``motion`` at (N,) int64 stamps ``t_ns`` [ns].

    ``acc = R_W_B^T (a_W - g_W) + b_a + n_a`` with ``g_W = (0, 0, -gravity)``,
    ``gyro = omega_B + b_g + n_g``. White noise std per sample is
    ``density * sqrt(1 / dt)``; biases follow a random walk with std
    ``random_walk * sqrt(dt)`` per step, starting at ``bias_*0`` (default 0).
    ``noise=None`` gives exact, noise-free samples with constant biases.

    Returns:
        (ImuBatch in the body frame, bias_gyro (N, 3) [rad/s], bias_acc (N, 3) [m/s^2]),
        the biases being the true values at each sample.
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    n = len(t_ns)
    R = motion.rotation(t_ns)
    a_W = motion.acceleration(t_ns)
    g_W = np.array([0.0, 0.0, -gravity_m_s2])
    f_B = np.einsum("nji,nj->ni", R, a_W - g_W)
    w_B = motion.angular_velocity(t_ns)
    bg0 = np.zeros(3) if bias_gyro0 is None else np.asarray(bias_gyro0, dtype=np.float64)
    ba0 = np.zeros(3) if bias_acc0 is None else np.asarray(bias_acc0, dtype=np.float64)
    if noise is None:
        bg = np.tile(bg0, (n, 1))
        ba = np.tile(ba0, (n, 1))
        return ImuBatch(t_ns, w_B + bg, f_B + ba), bg, ba
    dt = np.diff(t_ns).astype(np.float64) * 1e-9
    dt_white = np.concatenate([dt[:1], dt]) if n > 1 else np.array([1.0 / noise.rate_hz])
    # one child stream per noise process: a longer run starts with the same samples
    r_wg, r_wa, r_ng, r_na = rng.spawn(4)
    sq = np.sqrt(np.concatenate([[0.0], dt]))[:, None]
    bg = bg0 + np.cumsum(r_wg.standard_normal((n, 3)) * noise.gyro_random_walk * sq, axis=0)
    ba = ba0 + np.cumsum(r_wa.standard_normal((n, 3)) * noise.acc_random_walk * sq, axis=0)
    ng = r_ng.standard_normal((n, 3)) * (noise.gyro_noise_density / np.sqrt(dt_white))[:, None]
    na = r_na.standard_normal((n, 3)) * (noise.acc_noise_density / np.sqrt(dt_white))[:, None]
    return ImuBatch(t_ns, w_B + bg + ng, f_B + ba + na), bg, ba


def _scaled_noise(noise: ImuNoise, scale: float) -> ImuNoise | None:
    if scale == 0:
        return None
    return ImuNoise(noise.gyro_noise_density * scale, noise.gyro_random_walk * scale,
                    noise.acc_noise_density * scale, noise.acc_random_walk * scale, noise.rate_hz)


# ----------------------------------------------------------------------------- image sensor


class _ImageSensor:
    """Vignetting, optical blur, signal-dependent noise and 8-bit quantisation for one camera."""

    def __init__(self, cam: CameraModel, cfg: SynthConfig, rng: np.random.Generator, gain: float) -> None:
        H, W = cam.height, cam.width
        uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
        r2 = ((uu - cam.cx) / (0.5 * W)) ** 2 + ((vv - cam.cy) / (0.5 * H)) ** 2
        self.gain_map = (gain * (1.0 - cfg.vignetting * r2 / r2.max())).astype(np.float32)
        self.psf = cfg.psf_sigma_px
        self.read, self.shot = float(cfg.read_noise_dn), float(cfg.shot_noise_dn) / 255.0
        self.rng = rng
        self.n = H * W
        self.shape = (H, W)
        self.bank = rng.standard_normal(4 * self.n, dtype=np.float32)
        self.sigma = np.empty((H, W), np.float32)

    def expose(self, radiance: np.ndarray) -> np.ndarray:
        """(H, W) float32 ideal image [0..255] -> (H, W) uint8 recorded image (modifies ``radiance``)."""
        img = radiance
        img *= self.gain_map
        if self.psf > 0:
            cv2.GaussianBlur(img, (0, 0), self.psf, dst=img)
        np.multiply(img, self.shot, out=self.sigma)
        self.sigma += self.read
        off = int(self.rng.integers(0, len(self.bank) - self.n))
        self.sigma *= self.bank[off : off + self.n].reshape(self.shape)
        img += self.sigma
        return cv2.convertScaleAbs(img)


# ----------------------------------------------------------------------------- generation


@functools.lru_cache(maxsize=1)
def _default_room(seed: int, texel_m: float) -> Scene:
    """The last default room, kept for the next run with the same scene seed (texturing costs ~1 s)."""
    return Scene.default_room(seed, texel_m=texel_m)


def _scene_seed(cfg: SynthConfig, s_scene: np.random.SeedSequence) -> int:
    """The room's seed: ``cfg.scene_seed``, else drawn from the master seed's scene stream."""
    drawn = int(np.random.default_rng(s_scene).integers(2**31))
    return drawn if cfg.scene_seed is None else int(cfg.scene_seed)


def _T(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def _read_imu_stamps(src: Path):
    """(table, t_ns) of a EuRoC IMU csv, validated (7 columns, int ns, numbers, increasing)."""
    from vio.datasets.table import float_columns, int_ns_column, read_table

    table = read_table(src, 7)
    t = int_ns_column(table, 0)
    float_columns(table, slice(1, 7))  # every value a finite number (row named otherwise)
    bad = np.flatnonzero(np.diff(t) <= 0)
    if len(bad):
        raise DatasetError(src, f"timestamp {t[bad[0] + 1]} not after the previous one", row=int(table.line_numbers[bad[0] + 1]))
    return table, t


def _copy_imu_rows(src: Path, table, t: np.ndarray, dst: Path, t0_ns: int, t1_ns: int) -> int:
    """Copy EuRoC's IMU header and the rows of ``src`` with t in [t0, t1] verbatim; returns the row count."""
    keep = (t >= t0_ns) & (t <= t1_ns)
    rows = set(int(x) for x in table.line_numbers[keep])
    lines = src.read_text(encoding="utf-8-sig").splitlines()
    out = [IMU_CSV_HEADER] + [ln.strip() for i, ln in enumerate(lines, start=1) if i in rows]
    atomic_write_text(dst, "\n".join(out) + "\n")
    return len(rows)


def _write_csv(path: Path, header: str, rows: list[str]) -> None:
    atomic_write_text(path, "\n".join([header, *rows]) + "\n")


def generate(out_dir: str | Path, cfg: SynthConfig = SynthConfig(), progress: Progress | None = None) -> Path:
    """Write the synthetic EuRoC sequence of ``cfg`` to ``out_dir`` (atomically); returns ``out_dir``.

    ``out_dir/mav0`` holds the EuRoC folders. An existing ``out_dir`` is replaced
    only once the new sequence is complete, and only if it is empty or an earlier
    synth output (it holds ``synth.json``); any other existing path is a VioError.
    """
    from vio.datasets.sensor_yaml import write_body_yaml, write_camera_yaml, write_generic_yaml, write_imu_yaml
    from vio.datasets.trajectory_io import write_euroc_csv

    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or (any(out_dir.iterdir()) and not (out_dir / "synth.json").is_file())):
        raise VioError(f"{out_dir}: exists and is not an earlier 'vio synth' output; choose a new folder "
                       "(an earlier synth folder is replaced, anything else is never overwritten)")
    ss = np.random.SeedSequence(cfg.seed)
    s_traj, s_scene, s_imu, s_cam0, s_cam1, s_bias = ss.spawn(6)
    tumvi = cfg.rig == "tumvi"
    rig = tumvi_rig(cfg.camera_rate_hz) if tumvi else euroc_rig(cfg.camera_rate_hz)
    noise = tumvi_imu_noise(cfg.imu_rate_hz) if tumvi else euroc_imu_noise(cfg.imu_rate_hz)
    gt_folder = "mocap0" if tumvi else "state_groundtruth_estimate0"
    frame_dt_ns = int(round(1e9 / cfg.camera_rate_hz))
    imu_dt_ns = int(round(1e9 / cfg.imu_rate_hz))
    notes: list[str] = []

    if cfg.mode is SynthMode.SIMULATED:
        motion: SmoothMotion | SplineMotion = make_motion(
            np.random.default_rng(s_traj), t0_ns=cfg.t0_ns, seconds=cfg.seconds,
            static_s=cfg.static_start_s, loop=cfg.loop, ramp_s=cfg.ramp_s,
        )
        if tumvi:  # TUM-VI's IMU axes, cam0 still looking where the EuRoC cam0 would
            motion = MountedMotion(motion, mount_rotation(rig))  # type: ignore[assignment]
        n_frames = max(1, int(np.floor(cfg.seconds * cfg.camera_rate_hz + 1e-9)))
        frame_t = cfg.t0_ns + frame_dt_ns * np.arange(n_frames, dtype=np.int64)
        # IMU covers the frames with 0.1 s of margin on each side (as in EuRoC).
        k0 = -int(round(0.1 * cfg.imu_rate_hz))
        k1 = int((frame_t[-1] - cfg.t0_ns) // imu_dt_ns) + int(round(0.1 * cfg.imu_rate_hz))
        imu_t = cfg.t0_ns + imu_dt_ns * np.arange(k0, k1 + 1, dtype=np.int64)
        brng = np.random.default_rng(s_bias)
        bg0 = brng.normal(0.0, cfg.bias_gyro_sigma, 3)
        ba0 = brng.normal(0.0, cfg.bias_acc_sigma, 3)
        imu, bias_g, bias_a = simulate_imu(
            motion, imu_t, _scaled_noise(noise, cfg.imu_noise_scale), np.random.default_rng(s_imu),
            bias_gyro0=bg0, bias_acc0=ba0,
        )
        R_gt, p_gt = motion.pose(imu_t)
        gt = Trajectory(imu_t, p_gt, R_gt)
        v_gt = motion.velocity(imu_t)
        scene_seed = _scene_seed(cfg, s_scene)
        scene = _default_room(scene_seed, cfg.texel_m)
        notes.append("Simulated flight: exact ground truth (pose, velocity, true IMU biases at every IMU sample).")
    else:
        from vio.datasets.trajectory_io import read_tum

        tum = read_tum(cfg.trajectory_tum)
        imu_table, imu_stamps = _read_imu_stamps(Path(cfg.imu_csv))
        # Frames: the GT stamps within `seconds` of the first one that the IMU covers.
        inside = (tum.t_ns >= imu_stamps[0]) & (tum.t_ns <= imu_stamps[-1])
        if inside.sum() < 4:
            raise DatasetError(
                cfg.imu_csv, f"IMU spans [{imu_stamps[0]}, {imu_stamps[-1]}] ns, which covers fewer than 4 poses of "
                f"{cfg.trajectory_tum} ([{tum.t_ns[0]}, {tum.t_ns[-1]}] ns)")
        first = int(tum.t_ns[inside][0]) + int(round(cfg.start_s * 1e9))
        inside &= tum.t_ns >= first
        span = inside & (tum.t_ns - first <= int(round(cfg.seconds * 1e9)))
        sub = tum.subset(np.flatnonzero(span))
        if len(sub) < 4:
            raise DatasetError(cfg.trajectory_tum, f"fewer than 4 poses within {cfg.seconds:g} s")
        motion = SplineMotion.from_trajectory(sub)
        frame_t = sub.t_ns.copy()
        gt = sub
        v_gt = motion.velocity(sub.t_ns)
        bias_g = bias_a = np.zeros((len(sub), 3))
        scene_seed = _scene_seed(cfg, s_scene)
        room_p = sub.p_W_X if cfg.scene_seed is None else tum.p_W_X
        scene = Scene.enclosing(room_p, seed=scene_seed, texel_m=cfg.texel_m)
        notes.append(
            "Semi-real: poses from " + os.path.basename(str(cfg.trajectory_tum)) + ", IMU rows copied verbatim from "
            + os.path.basename(str(cfg.imu_csv)) + ". Ground-truth velocity = derivative of a cubic spline through "
            "the positions. IMU biases are UNKNOWN: the ground-truth csv holds zeros in the bias columns."
        )

    sensors = [
        _ImageSensor(rig.left, cfg, np.random.default_rng(s_cam0), 1.0),
        _ImageSensor(rig.right, cfg, np.random.default_rng(s_cam1), cfg.cam1_gain),
    ]
    if cfg.motion_blur and cfg.blur_samples > 1 and cfg.exposure_s > 0:
        offs = np.linspace(-0.5, 0.5, cfg.blur_samples) * cfg.exposure_s * 1e9
    else:
        offs = np.zeros(1)
    offs_ns = np.round(offs).astype(np.int64)

    with atomic_output_dir(out_dir) as tmp:
        mav = tmp / "mav0"
        for c, cam in enumerate((rig.left, rig.right)):
            (mav / f"cam{c}" / "data").mkdir(parents=True)
            write_camera_yaml(mav / f"cam{c}" / "sensor.yaml", cam, comment=f"synthetic cam{c} (TUM-VI 512 calibration)"
                              if tumvi else f"synthetic VI-Sensor cam{c} (EuRoC V1_01 calibration)")
        (mav / "imu0").mkdir()
        write_imu_yaml(mav / "imu0" / "sensor.yaml", noise, comment="synthetic IMU (TUM-VI BMI160 noise model)"
                       if tumvi else "synthetic IMU (EuRoC ADIS16448 noise model)")
        (mav / gt_folder).mkdir()
        write_generic_yaml(mav / gt_folder / "sensor.yaml", "visual-inertial", np.eye(4),
                           comment="synthetic ground truth of the body (= IMU) frame")
        write_body_yaml(mav / "body.yaml", comment="synthetic MAV")

        if cfg.mode is SynthMode.SIMULATED:
            rows = [f"{t}," + ",".join(repr(float(x)) for x in (*g, *a))
                    for t, g, a in zip(imu.t_ns.tolist(), imu.gyro_rad_s, imu.acc_m_s2)]
            _write_csv(mav / "imu0" / "data.csv", IMU_CSV_HEADER, rows)
        else:
            margin = int(0.5e9)
            _copy_imu_rows(Path(cfg.imu_csv), imu_table, imu_stamps, mav / "imu0" / "data.csv",
                           int(frame_t[0]) - margin, int(frame_t[-1]) + margin)
        if tumvi:
            write_euroc_csv(mav / gt_folder / "data.csv", gt)
        else:
            write_euroc_csv(mav / gt_folder / "data.csv", gt, v_gt, bias_g, bias_a)

        # Camera poses of every exposure sample, then render frame by frame.
        all_t = (frame_t[:, None] + offs_ns[None, :]).ravel()
        R_all, p_all = motion.pose(all_t)
        R_all = R_all.reshape(len(frame_t), len(offs_ns), 3, 3)
        p_all = p_all.reshape(len(frame_t), len(offs_ns), 3)
        names = [f"{t}.png" for t in frame_t.tolist()]
        total = len(frame_t)
        for i in range(total):
            for c, cam in enumerate((rig.left, rig.right)):
                acc = None
                for s in range(len(offs_ns)):
                    T_W_C = _T(R_all[i, s], p_all[i, s]) @ cam.T_B_C
                    img = scene.render_float(T_W_C, cam)
                    acc = img if acc is None else cv2.add(acc, img, dst=acc)
                if len(offs_ns) > 1:
                    acc *= 1.0 / len(offs_ns)
                out = sensors[c].expose(acc)
                if not cv2.imwrite(str(mav / f"cam{c}" / "data" / names[i]), out, _PNG_PARAMS):
                    raise VioError(f"{mav / f'cam{c}' / 'data' / names[i]}: cannot write image")
            if progress is not None:
                progress(i + 1, total)
        for c in (0, 1):
            _write_csv(mav / f"cam{c}" / "data.csv", CAMERA_CSV_HEADER, [f"{t},{n}" for t, n in zip(frame_t.tolist(), names)])

        info = {
            "generator": "vio synth",
            "generator_version": GENERATOR_VERSION,
            "mode": cfg.mode.value,
            "config": to_mapping(cfg),
            "frames": int(total),
            "imu_samples": int(len(imu.t_ns)) if cfg.mode is SynthMode.SIMULATED else None,
            "gravity_W": [0.0, 0.0, -GRAVITY_M_S2],
            "room_lo": scene.room_lo.tolist(),
            "room_hi": scene.room_hi.tolist(),
            "boxes": [{"lo": list(b.lo), "hi": list(b.hi)} for b in scene.boxes],
            "texel_m": scene.texel_m,
            "scene_seed": scene_seed,
            "markers_W": scene.markers_W.tolist(),
            "loop_period_s": getattr(motion, "period_s", None),
        }
        atomic_write_text(tmp / "synth.json", json.dumps(info, indent=1) + "\n")
        write_mesh_ply(tmp / "scene_mesh.ply", *scene.surface_mesh(),
                       comment="vio synth exact scene geometry (room inside + boxes), ground-truth world frame, metres")
        readme = [
            "# Synthetic EuRoC sequence (vio synth)",
            "",
            f"Mode: {cfg.mode.value}; seed {cfg.seed}; {total} stereo frames at {cfg.camera_rate_hz:g} Hz; "
            f"IMU {cfg.imu_rate_hz:g} Hz.",
            "",
            *notes,
            "",
            f"Layout: mav0/ exactly as {'TUM-VI' if tumvi else 'EuRoC'} ships it (cam0, cam1, imu0, {gt_folder}, body.yaml)"
            + (": 512x512 equidistant fisheye pair, mocap0 = IMU pose (8 columns: no velocity or biases)." if tumvi else "."),
            "World frame: z up, gravity (0, 0, -9.81) m/s^2. Body frame = IMU frame. Ground-truth quaternion order: w x y z.",
            "synth.json: the full configuration, room, boxes and checker-marker positions (world frame, m).",
            "scene_mesh.ply: the exact rendered geometry (room faces and boxes) as a triangle mesh (world frame, m).",
            "",
        ]
        atomic_write_text(tmp / "README.md", "\n".join(readme))
    return out_dir
