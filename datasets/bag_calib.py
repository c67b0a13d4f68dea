"""Stereo and IMU calibration for a bag: Kalibr files, an ASL folder, or CameraInfo + /tf_static.

Sources, in the order :func:`resolve_calibration` tries them:

1. ``--calib FILE``: a Kalibr ``camchain-imucam.yaml`` (see :mod:`vio.datasets.kalibr`);
2. ``--calib DIR``: an ASL/EuRoC folder's ``cam0``/``cam1``/``imu0`` ``sensor.yaml`` files (its IMU
   noise too);
3. the bag's ``sensor_msgs/msg/CameraInfo`` topics (intrinsics, distortion) and ``/tf_static``
   (the camera optical frames relative to the IMU message's ``frame_id``).

IMU noise: ``--imu-calib`` (Kalibr imu.yaml), else the ASL folder's, else the EuRoC ADIS16448
densities with a warning. Frames: ``T_B_C`` is camera -> body, body = IMU.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import DatasetError
from vio.types import CameraModel, DistortionModel, ImuNoise, StereoRig

__all__ = ["Calibration", "camera_from_info", "resolve_calibration", "static_transform", "tf_edges"]

# EuRoC's ADIS16448 (the values of its imu0/sensor.yaml), used when nothing else is given.
EUROC_NOISE = ImuNoise(1.6968e-04, 1.9393e-05, 2.0000e-3, 3.0000e-3, 200.0)


@dataclass(frozen=True)
class Calibration:
    """What a bag needs besides its messages.

    Attributes:
        rig: left/right cameras, ``T_B_C`` camera -> body (IMU) [m].
        imu_noise: continuous-time densities.
        source: one line saying where the calibration came from.
        timeshift_cam_imu_s: Kalibr's (cam0, cam1) ``timeshift_cam_imu`` [s], None if not given.
        rostopics: image topics named by the calibration (cam0, cam1), None where unknown.
        imu_rostopic: IMU topic named by the calibration, or None.
        warnings: tolerated problems, one line each.
    """

    rig: StereoRig
    imu_noise: ImuNoise
    source: str
    timeshift_cam_imu_s: tuple[float, float] | None = None
    rostopics: tuple[str | None, str | None] = (None, None)
    imu_rostopic: str | None = None
    warnings: tuple[str, ...] = ()


def tf_edges(tf_messages: list[Any]) -> dict[tuple[str, str], np.ndarray]:
    """(parent, child) -> (4, 4) ``T_parent_child`` of every transform in tf2 TFMessages (later wins)."""
    edges: dict[tuple[str, str], np.ndarray] = {}
    for msg in tf_messages:
        for tr in msg.transforms:
            t, q = tr.transform.translation, tr.transform.rotation
            T = np.eye(4)
            T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()  # ROS quaternions are x y z w
            T[:3, 3] = (t.x, t.y, t.z)
            edges[(tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))] = T
    return edges


def static_transform(edges: dict[tuple[str, str], np.ndarray], target: str, source: str) -> np.ndarray | None:
    """``T_target_source`` through the tf tree (edges walked both ways), or None if not connected."""
    target, source = target.lstrip("/"), source.lstrip("/")
    graph: dict[str, list[tuple[str, np.ndarray]]] = defaultdict(list)
    for (parent, child), T in edges.items():
        graph[parent].append((child, T))                   # T_parent_child
        graph[child].append((parent, np.linalg.inv(T)))    # T_child_parent
    best = {target: np.eye(4)}                             # frame -> T_target_frame
    todo = [target]
    while todo:
        frame = todo.pop()
        for nxt, T in graph[frame]:
            if nxt not in best:
                best[nxt] = best[frame] @ T
                todo.append(nxt)
    return best.get(source)


def camera_from_info(info: Any, T_B_C: np.ndarray, rate_hz: float, where: str) -> CameraModel:
    """CameraModel from a ``sensor_msgs/msg/CameraInfo`` (ROS 1 ``K``/``D`` or ROS 2 ``k``/``d``)."""
    K = np.asarray(getattr(info, "k", getattr(info, "K", None)), dtype=np.float64).reshape(3, 3)
    D = [float(v) for v in np.asarray(getattr(info, "d", getattr(info, "D", [])), dtype=np.float64)]
    name = str(info.distortion_model).lower()
    if name in ("plumb_bob", "radtan", "") and len(D) in (0, 4, 5):
        if len(D) == 5 and D[4] != 0.0:
            raise DatasetError(where, f"CameraInfo plumb_bob k3 = {D[4]} is not supported (k1 k2 p1 p2 only)")
        model, coeffs = (DistortionModel.RADTAN if D else DistortionModel.NONE), (D[:4] or [0.0] * 4)
    elif name in ("equidistant", "fisheye") and len(D) == 4:
        model, coeffs = DistortionModel.EQUIDISTANT, D
    else:
        raise DatasetError(where, f"CameraInfo distortion_model {info.distortion_model!r} with {len(D)} coefficients "
                           "is not supported (plumb_bob k1 k2 p1 p2, equidistant k1..k4)")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise DatasetError(where, "CameraInfo K has no focal length (an uncalibrated camera); pass --calib")
    return CameraModel(int(info.width), int(info.height), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                       float(K[1, 2]), model, tuple(coeffs), T_B_C, rate_hz)


def _asl_calibration(folder: Path, rate_hz: float) -> Calibration:
    from vio.datasets.euroc import find_mav0
    from vio.datasets.sensor_yaml import read_camera_yaml, read_imu_yaml

    mav0 = find_mav0(folder)
    left = read_camera_yaml(mav0 / "cam0" / "sensor.yaml")
    right = read_camera_yaml(mav0 / "cam1" / "sensor.yaml")
    noise = read_imu_yaml(mav0 / "imu0" / "sensor.yaml")
    T_B_I = np.asarray(noise.T_B_S)
    if not np.allclose(T_B_I, np.eye(4), atol=1e-12):
        T_I_B = np.linalg.inv(T_B_I)  # re-express in the IMU frame, as the ASL reader does
        left, right = replace(left, T_B_C=T_I_B @ left.T_B_C), replace(right, T_B_C=T_I_B @ right.T_B_C)
        noise = replace(noise, T_B_S=np.eye(4))
    return Calibration(StereoRig(left, right), noise, f"ASL sensor.yaml files of {mav0}")


def resolve_calibration(
    bag: Path,
    calib: Path | None,
    imu_calib: Path | None,
    camera_infos: tuple[Any | None, Any | None],
    tf_messages: list[Any],
    imu_frame: str,
    rate_hz: float,
) -> Calibration:
    """Calibration of a bag from ``--calib``/``--imu-calib`` or the bag's CameraInfo + /tf_static.

    ``camera_infos``: the first CameraInfo of (cam0, cam1) or None; ``imu_frame``: the IMU
    messages' frame_id. Raises DatasetError when no source gives both cameras and extrinsics.
    """
    from vio.datasets.kalibr import read_camchain, read_kalibr_imu

    warnings: list[str] = []
    noise: ImuNoise | None = None
    imu_topic = None
    if calib is not None and Path(calib).is_dir():
        cal = _asl_calibration(Path(calib), rate_hz)
        noise = cal.imu_noise
        rig, source, shift, topics = cal.rig, cal.source, None, (None, None)
    elif calib is not None:
        kr = read_camchain(calib, rate_hz)
        rig, source, shift, topics = kr.rig, f"Kalibr camchain {kr.path}", kr.timeshift_cam_imu_s, kr.rostopics
        if any(shift):
            warnings.append(
                f"{kr.path}: timeshift_cam_imu {shift[0]:+.6f} s (cam0), {shift[1]:+.6f} s (cam1) recorded on the "
                "sequence (timeshift_cam_imu_s), NOT applied to the image stamps; `vio run` starts its camera-IMU "
                "offset estimate from cam0's value unless --time-offset is given")
    else:
        rig = _rig_from_bag(bag, camera_infos, tf_messages, imu_frame, rate_hz)
        source, shift, topics = f"CameraInfo + /tf_static of {bag}", None, (None, None)
    if imu_calib is not None:
        noise, imu_topic = read_kalibr_imu(imu_calib)
    if noise is None:
        noise = EUROC_NOISE
        warnings.append(f"{bag}: no IMU noise given (--imu-calib Kalibr imu.yaml or --calib ASL_DIR); "
                        "using the EuRoC ADIS16448 densities")
    return Calibration(rig, noise, source, shift, topics, imu_topic, tuple(warnings))


def _rig_from_bag(bag: Path, infos: tuple[Any | None, Any | None], tf_messages: list[Any], imu_frame: str,
                  rate_hz: float) -> StereoRig:
    if infos[0] is None or infos[1] is None:
        which = " and ".join(n for n, i in zip(("cam0", "cam1"), infos) if i is None)
        raise DatasetError(bag, f"no calibration: no CameraInfo topic for {which}; pass --calib "
                           "camchain-imucam.yaml (Kalibr) or --calib ASL_DIR")
    edges = tf_edges(tf_messages)
    cams = []
    for name, info in zip(("cam0", "cam1"), infos):
        frame = info.header.frame_id
        T_B_C = static_transform(edges, imu_frame, frame)
        if T_B_C is None:
            raise DatasetError(bag, f"no calibration: /tf_static does not connect the IMU frame '{imu_frame}' to the "
                               f"{name} frame '{frame}'; pass --calib camchain-imucam.yaml or --calib ASL_DIR")
        cams.append(camera_from_info(info, T_B_C, rate_hz, f"{bag}: {name} CameraInfo"))
    if (cams[0].width, cams[0].height) != (cams[1].width, cams[1].height):
        raise DatasetError(bag, f"cam1 CameraInfo is {cams[1].width}x{cams[1].height}, cam0's {cams[0].width}x{cams[0].height}")
    return StereoRig(cams[0], cams[1])
