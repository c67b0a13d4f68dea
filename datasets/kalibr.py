"""Kalibr calibration files: ``camchain-imucam.yaml`` (stereo rig) and ``imu.yaml`` (IMU noise).

camchain (one block per camera, ``cam0`` = left, ``cam1`` = right)::

    cam0:
      camera_model: pinhole
      intrinsics: [fu, fv, pu, pv]            # [px]
      distortion_model: radtan | equidistant
      distortion_coeffs: [k1, k2, r1, r2]     # or k1..k4 for equidistant
      resolution: [width, height]             # [px]
      T_cam_imu: 4x4 nested list              # IMU -> camera (maps IMU coordinates into the camera)
      timeshift_cam_imu: 0.0                  # [s], t_imu = t_cam + shift
      rostopic: /cam0/image_raw

vio's body frame is the IMU, so a camera's ``T_B_C = inv(T_cam_imu)``. The time shift is read
and returned, never applied to any timestamp.

imu.yaml: ``accelerometer_noise_density``, ``accelerometer_random_walk``,
``gyroscope_noise_density``, ``gyroscope_random_walk`` (continuous time, Kalibr's units, same
as EuRoC's), ``update_rate`` [Hz], ``rostopic``; flat or nested under ``imu0`` (imu-chain files).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vio.datasets.sensor_yaml import parse_distortion_model, read_sensor_yaml
from vio.errors import DatasetError
from vio.types import CameraModel, DistortionModel, ImuNoise, StereoRig

__all__ = ["KalibrRig", "read_camchain", "read_kalibr_imu"]


@dataclass(frozen=True)
class KalibrRig:
    """A stereo rig from a camchain file.

    Attributes:
        rig: cam0 / cam1 models, ``T_B_C = inv(T_cam_imu)`` (body = IMU) [m].
        timeshift_cam_imu_s: (cam0, cam1) ``timeshift_cam_imu`` [s] (0 where absent); not applied.
        rostopics: (cam0, cam1) image topics named in the file (None where absent).
        path: the camchain file.
    """

    rig: StereoRig
    timeshift_cam_imu_s: tuple[float, float]
    rostopics: tuple[str | None, str | None]
    path: Path


def _numbers(path: Path, where: str, value: Any, count: int | tuple[int, ...]) -> list[float]:
    counts = (count,) if isinstance(count, int) else count
    if isinstance(value, np.ndarray):
        value = value.ravel().tolist()
    if not isinstance(value, list) or len(value) not in counts:
        raise DatasetError(path, f"{where}: expected a list of {' or '.join(map(str, counts))} numbers, got {value!r}")
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise DatasetError(path, f"{where}: expected numbers, got {value!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise DatasetError(path, f"{where}: NaN or inf in {value!r}")
    return out


def _camera(path: Path, name: str, block: Any, rate_hz: float) -> tuple[CameraModel, float, str | None]:
    if not isinstance(block, dict):
        raise DatasetError(path, f"{name}: expected a mapping of camera parameters")
    model = str(block.get("camera_model", "pinhole")).lower()
    if model != "pinhole":
        raise DatasetError(path, f"{name}.camera_model {model!r} is not supported (only 'pinhole')")
    fx, fy, cx, cy = _numbers(path, f"{name}.intrinsics", block.get("intrinsics"), 4)
    res = _numbers(path, f"{name}.resolution", block.get("resolution"), 2)
    if not all(r > 0 and r == int(r) for r in res):
        raise DatasetError(path, f"{name}.resolution: expected 2 positive integers, got {block.get('resolution')!r}")
    dname = block.get("distortion_model", "none")
    try:
        dmodel = parse_distortion_model(dname)
    except ValueError:
        raise DatasetError(path, f"{name}.distortion_model {dname!r} is not supported (radtan, equidistant, none)") from None
    coeffs = [0.0] * 4
    if dmodel is not DistortionModel.NONE or "distortion_coeffs" in block:
        coeffs = _numbers(path, f"{name}.distortion_coeffs", block.get("distortion_coeffs", []), 4)
    rows = block.get("T_cam_imu")
    if rows is None:
        raise DatasetError(path, f"{name}: missing T_cam_imu (run Kalibr's camera-IMU calibration, or use --calib ASL_DIR)")
    T_cam_imu = np.array(_numbers(path, f"{name}.T_cam_imu", [v for r in rows for v in r] if isinstance(rows, list)
                                  and all(isinstance(r, list) for r in rows) else rows, 16)).reshape(4, 4)
    R = T_cam_imu[:3, :3]
    if not (np.allclose(T_cam_imu[3], [0, 0, 0, 1], atol=1e-9) and np.allclose(R.T @ R, np.eye(3), atol=1e-4)
            and np.linalg.det(R) > 0):
        raise DatasetError(path, f"{name}.T_cam_imu: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    shift = block.get("timeshift_cam_imu", 0.0)
    try:
        shift = float(shift)
    except (TypeError, ValueError):
        raise DatasetError(path, f"{name}.timeshift_cam_imu: expected seconds, got {shift!r}") from None
    topic = block.get("rostopic")
    cam = CameraModel(
        width=int(res[0]), height=int(res[1]), fx=fx, fy=fy, cx=cx, cy=cy, distortion_model=dmodel,
        distortion=tuple(coeffs), T_B_C=np.linalg.inv(T_cam_imu), rate_hz=rate_hz,
    )
    return cam, shift, None if topic is None else str(topic)


def read_camchain(path: str | Path, rate_hz: float = 20.0) -> KalibrRig:
    """Read a Kalibr ``camchain-imucam.yaml`` -> :class:`KalibrRig` (cam0 left, cam1 right).

    ``rate_hz`` is the nominal frame rate to record on the cameras (Kalibr does not store it).
    Raises DatasetError naming the file and key for anything missing or malformed.
    """
    path = Path(path)
    data = read_sensor_yaml(path)
    missing = [k for k in ("cam0", "cam1") if k not in data]
    if missing:
        raise DatasetError(path, f"missing {' and '.join(missing)}: a stereo camchain needs cam0 and cam1 blocks")
    c0, s0, t0 = _camera(path, "cam0", data["cam0"], rate_hz)
    c1, s1, t1 = _camera(path, "cam1", data["cam1"], rate_hz)
    if (c0.width, c0.height) != (c1.width, c1.height):
        raise DatasetError(path, f"cam1 resolution {c1.width}x{c1.height} differs from cam0's {c0.width}x{c0.height}")
    return KalibrRig(StereoRig(c0, c1), (s0, s1), (t0, t1), path)


def read_kalibr_imu(path: str | Path) -> tuple[ImuNoise, str | None]:
    """Read a Kalibr ``imu.yaml`` -> (noise densities, rostopic or None).

    ``T_B_S`` is identity: the IMU is vio's body frame.
    """
    path = Path(path)
    data = read_sensor_yaml(path)
    if "imu0" in data and isinstance(data["imu0"], dict):
        data = data["imu0"]
    values = {}
    for key in ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                "gyroscope_random_walk", "update_rate"):
        if key not in data:
            raise DatasetError(path, f"missing key '{key}' (Kalibr imu.yaml)")
        try:
            v = float(data[key])
        except (TypeError, ValueError):
            v = float("nan")
        if not (math.isfinite(v) and v > 0):
            raise DatasetError(path, f"{key}: expected a positive number, got {data[key]!r}")
        values[key] = v
    noise = ImuNoise(
        gyro_noise_density=values["gyroscope_noise_density"], gyro_random_walk=values["gyroscope_random_walk"],
        acc_noise_density=values["accelerometer_noise_density"], acc_random_walk=values["accelerometer_random_walk"],
        rate_hz=values["update_rate"],
    )
    topic = data.get("rostopic")
    return noise, None if topic is None else str(topic)
