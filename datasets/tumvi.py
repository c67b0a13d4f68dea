"""TUM-VI specifics: its stereo rig (512x512 equidistant fisheye pair, BMI160 IMU) for the synthetic
generator, and the calibration files a TUM-VI download keeps in ``ROOT/dso`` (:func:`read_dso_calibration`).

Calibration copied from TUM-VI's 512x512 ``camchain-imucam`` (Kalibr: ``pinhole`` camera,
``equidistant`` distortion k1..k4, ``T_cam_imu``; ``T_BS`` = its inverse) and ``imu_config``.
TUM-VI's IMU has z up and its cameras look along IMU -y, unlike the generator's EuRoC-like body
(x up, cam0 along +z): :class:`MountedMotion` re-expresses a generator trajectory in a body turned
so that cam0 looks where the EuRoC cam0 would (same room coverage, upright images) while the IMU,
ground truth and ``T_BS`` are TUM-VI's.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vio.geometry import rigid_inverse
from vio.types import CameraModel, DistortionModel, ImuNoise, StereoRig

TUMVI_RESOLUTION = (512, 512)
TUMVI_CAM0_INTRINSICS = (190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504)
TUMVI_CAM0_DISTORTION = (0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182)
TUMVI_CAM0_T_CAM_IMU = np.array([
    [-0.9995250378696743, 0.029615343885863205, -0.008522328211654736, 0.04727988224914392],
    [0.0075019185074052044, -0.03439736061393144, -0.9993800792498829, -0.047443232143367084],
    [-0.02989013031643309, -0.998969345370175, 0.03415885127385616, -0.0681999605066297],
    [0.0, 0.0, 0.0, 1.0],
])
TUMVI_CAM1_INTRINSICS = (190.44236969414825, 190.4344384721956, 252.59949716835982, 254.91723064636983)
TUMVI_CAM1_DISTORTION = (0.0034003170790442797, 0.001766278153469831, -0.00266312569781606, 0.0003299517423931039)
TUMVI_CAM1_T_CAM_IMU = np.array([
    [-0.9995110484978581, 0.030299116376600627, -0.0077218830287333565, -0.053697434688869734],
    [0.008104079263822521, 0.012511643720192351, -0.9998888851620987, -0.046131737923635924],
    [-0.030199136245891378, -0.9994625667418545, -0.012751072573940885, -0.07149261284195751],
    [0.0, 0.0, 0.0, 1.0],
])
TUMVI_CAMERA_RATE_HZ = 20.0
TUMVI_GYRO_NOISE_DENSITY = 0.00016  # [rad / s / sqrt(Hz)]
TUMVI_GYRO_RANDOM_WALK = 0.000022  # [rad / s^2 / sqrt(Hz)]
TUMVI_ACC_NOISE_DENSITY = 0.0028  # [m / s^2 / sqrt(Hz)]
TUMVI_ACC_RANDOM_WALK = 0.00086  # [m / s^3 / sqrt(Hz)]

# The generator's nominal cam0 orientation in its body (motion.py: body x up, cam0 along body +z):
# camera x (image right) = body +y, camera y (image down) = body -x, camera z = body +z.
_R_B_CAM_NOMINAL = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def tumvi_rig(rate_hz: float = TUMVI_CAMERA_RATE_HZ) -> StereoRig:
    """The TUM-VI 512x512 equidistant stereo rig (cam0 left, cam1 right) at ``rate_hz``."""
    w, h = TUMVI_RESOLUTION
    c0 = CameraModel(w, h, *TUMVI_CAM0_INTRINSICS, DistortionModel.EQUIDISTANT, TUMVI_CAM0_DISTORTION,
                     rigid_inverse(TUMVI_CAM0_T_CAM_IMU), rate_hz)
    c1 = CameraModel(w, h, *TUMVI_CAM1_INTRINSICS, DistortionModel.EQUIDISTANT, TUMVI_CAM1_DISTORTION,
                     rigid_inverse(TUMVI_CAM1_T_CAM_IMU), rate_hz)
    return StereoRig(c0, c1)


def tumvi_imu_noise(rate_hz: float = 200.0) -> ImuNoise:
    """TUM-VI's BMI160 noise model (body = IMU, T_B_S = I) at ``rate_hz``."""
    return ImuNoise(TUMVI_GYRO_NOISE_DENSITY, TUMVI_GYRO_RANDOM_WALK, TUMVI_ACC_NOISE_DENSITY, TUMVI_ACC_RANDOM_WALK, rate_hz)


def mount_rotation(rig: StereoRig) -> np.ndarray:
    """(3, 3) ``R_Bgen_B``: the rig's body in the generator's body, so that cam0 gets the nominal attitude."""
    return _R_B_CAM_NOMINAL @ rig.left.T_B_C[:3, :3].T


class MountedMotion:
    """A generator trajectory re-expressed in a body turned by a constant ``R_Bgen_B`` (same origin).

    ``R_W_B = R_W_Bgen R_Bgen_B``; positions and their derivatives are unchanged; the body rate
    becomes ``R_Bgen_B^T omega_Bgen``. Everything the generator asks of a motion is forwarded.
    """

    def __init__(self, motion, R_Bgen_B: np.ndarray) -> None:
        self.motion = motion
        self.R = np.asarray(R_Bgen_B, dtype=np.float64)

    def __getattr__(self, name: str):
        return getattr(self.motion, name)

    def rotation(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3, 3) ``R_W_B``."""
        return self.motion.rotation(t_ns) @ self.R

    def pose(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """((N, 3, 3) ``R_W_B``, (N, 3) ``p_W_B`` [m])."""
        R, p = self.motion.pose(t_ns)
        return R @ self.R, p

    def angular_velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) body rate in the turned body [rad/s]."""
        return self.motion.angular_velocity(t_ns) @ self.R


def read_dso_calibration(root: Path) -> tuple[StereoRig, ImuNoise | None, Path] | None:
    """TUM-VI's own calibration: ``ROOT/dso/camchain.yaml`` (Kalibr camchain: ``T_cam_imu``, equidistant
    k1..k4) and ``ROOT/dso/imu_config.yaml`` (Kalibr IMU noise; None if absent) -> (rig, noise, dso folder),
    or None when ``ROOT/dso/camchain.yaml`` does not exist. Cameras at TUM-VI's 20 Hz; body = IMU."""
    from vio.datasets.kalibr import read_camchain, read_kalibr_imu

    dso = Path(root) / "dso"
    if not (dso / "camchain.yaml").is_file():
        return None
    rig = read_camchain(dso / "camchain.yaml", rate_hz=TUMVI_CAMERA_RATE_HZ).rig
    noise = read_kalibr_imu(dso / "imu_config.yaml")[0] if (dso / "imu_config.yaml").is_file() else None
    return rig, noise, dso
