"""``vio convert``: an ASL/EuRoC folder to a bag and a bag to an ASL folder.

Folder -> bag topics (EuRoC's own bag names where EuRoC has them)::

    /cam0/image_raw, /cam1/image_raw     sensor_msgs/msg/Image, mono8, frame_id cam0 / cam1
    /cam0/camera_info, /cam1/camera_info sensor_msgs/msg/CameraInfo, one per image (same stamp)
    /imu0                                sensor_msgs/msg/Imu, frame_id imu0 (no orientation:
                                         orientation_covariance[0] = -1)
    /tf_static                           imu0 -> cam0, imu0 -> cam1 (T_B_C, the cameras' T_BS)
    /state_groundtruth_estimate0         geometry_msgs/msg/TransformStamped world -> imu0, the
                                         body pose T_W_B (only when the folder has ground truth)

Ground truth is written as TransformStamped like EuRoC's ``/vicon0`` (which, unlike EuRoC's,
is already the body pose); velocities and biases of a 17-column ground truth are not carried.
Only the paired stereo frames are written; the bag's log time of every message is its stamp.
Bag -> folder writes ``cam0``/``cam1`` PNGs (gray, lossless), ``imu0``, the calibration as
``sensor.yaml`` files and ground truth (if any) as ``vicon0`` (8 columns, body frame).
"""

from __future__ import annotations

import heapq
from pathlib import Path
from typing import Any

import numpy as np

from vio.datasets.rosmsg import build, header, kind_for_output, open_bag_writer
from vio.errors import VioError
from vio.types import CameraModel, DistortionModel

__all__ = ["asl_to_bag", "bag_to_asl", "camera_info_msg", "image_msg", "imu_msg", "transform_msg"]

IMU_FRAME, CAM_FRAMES, WORLD_FRAME = "imu0", ("cam0", "cam1"), "world"
GT_TOPIC = "/state_groundtruth_estimate0"


def _vector3(ts: Any, v: Any) -> Any:
    return build(ts, "geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _quat(ts: Any, R: np.ndarray) -> Any:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()  # scipy and ROS both use x y z w
    return build(ts, "geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w))


def transform_msg(ts: Any, t_ns: int, parent: str, child: str, T_parent_child: np.ndarray) -> Any:
    """``geometry_msgs/msg/TransformStamped`` of (4, 4) ``T_parent_child`` [m]."""
    tr = build(ts, "geometry_msgs/msg/Transform", translation=_vector3(ts, T_parent_child[:3, 3]),
               rotation=_quat(ts, T_parent_child[:3, :3]))
    return build(ts, "geometry_msgs/msg/TransformStamped", header=header(ts, t_ns, parent), child_frame_id=child,
                 transform=tr)


def camera_info_msg(ts: Any, t_ns: int, frame: str, cam: CameraModel) -> Any:
    """CameraInfo of an unrectified camera (R = I, P = [K | 0]); plumb_bob or equidistant."""
    K = cam.K.ravel()
    P = np.hstack([cam.K, np.zeros((3, 1))]).ravel()
    if cam.distortion_model is DistortionModel.EQUIDISTANT:
        model, D = "equidistant", list(cam.distortion)
    else:
        model, D = "plumb_bob", [*cam.dist_coeffs.tolist(), 0.0]
    names = {n for n, _ in ts.fielddefs["sensor_msgs/msg/CameraInfo"][1]}
    k, d, r, p = ("k", "d", "r", "p") if "k" in names else ("K", "D", "R", "P")
    return build(ts, "sensor_msgs/msg/CameraInfo", header=header(ts, t_ns, frame), height=cam.height, width=cam.width,
                 distortion_model=model, **{d: np.asarray(D, np.float64), k: K, r: np.eye(3).ravel(), p: P})


def image_msg(ts: Any, t_ns: int, frame: str, img: np.ndarray, seq: int) -> Any:
    """mono8 ``sensor_msgs/msg/Image`` of an (H, W) uint8 array."""
    h, w = img.shape
    return build(ts, "sensor_msgs/msg/Image", header=header(ts, t_ns, frame, seq), height=h, width=w,
                 encoding="mono8", is_bigendian=0, step=w, data=np.ascontiguousarray(img).reshape(-1))


def imu_msg(ts: Any, t_ns: int, gyro: np.ndarray, acc: np.ndarray, seq: int) -> Any:
    """``sensor_msgs/msg/Imu`` without orientation (orientation_covariance[0] = -1, ROS convention)."""
    ocov = np.zeros(9)
    ocov[0] = -1.0
    return build(ts, "sensor_msgs/msg/Imu", header=header(ts, t_ns, IMU_FRAME, seq),
                 orientation=build(ts, "geometry_msgs/msg/Quaternion", w=1.0), orientation_covariance=ocov,
                 angular_velocity=_vector3(ts, gyro), linear_acceleration=_vector3(ts, acc))


def asl_to_bag(src: str | Path, dst: str | Path, storage: str | None = None) -> Path:
    """Write the ASL folder ``src`` as a bag ``dst`` (kind from its suffix or ``storage``); returns ``dst``."""
    from vio.datasets.euroc import open_euroc

    seq = open_euroc(src)
    kind = kind_for_output(dst, storage)
    imu, gt = seq.imu, seq.ground_truth
    t_first = int(min(seq.frame_t_ns[0], imu.t_ns[0]))
    # One time-ordered stream of (t_ns, order, kind, index): images, IMU, ground truth.
    streams = [((int(t), 1, "frame", i) for i, t in enumerate(seq.frame_t_ns)),
               ((int(t), 0, "imu", i) for i, t in enumerate(imu.t_ns))]
    if gt is not None:
        streams.append((int(t), 2, "gt", i) for i, t in enumerate(gt.t_ns))
    with open_bag_writer(dst, kind) as w:
        ts = w.ts
        for name in CAM_FRAMES:
            w.topic(f"/{name}/image_raw", "sensor_msgs/msg/Image")
            w.topic(f"/{name}/camera_info", "sensor_msgs/msg/CameraInfo")
        w.topic("/imu0", "sensor_msgs/msg/Imu")
        w.topic("/tf_static", "tf2_msgs/msg/TFMessage")
        if gt is not None:
            w.topic(GT_TOPIC, "geometry_msgs/msg/TransformStamped")
        tfs = [transform_msg(ts, t_first, IMU_FRAME, f, c.T_B_C) for f, c in zip(CAM_FRAMES, (seq.rig.left, seq.rig.right))]
        w.write("/tf_static", t_first, build(ts, "tf2_msgs/msg/TFMessage", transforms=tfs))
        T_gt = gt.matrices() if gt is not None else None
        for t, _, what, i in heapq.merge(*streams):
            if what == "imu":
                w.write("/imu0", t, imu_msg(ts, t, imu.gyro_rad_s[i], imu.acc_m_s2[i], i))
            elif what == "gt":
                w.write(GT_TOPIC, t, transform_msg(ts, t, WORLD_FRAME, IMU_FRAME, T_gt[i]))  # type: ignore[index]
            else:
                frame = seq.frame(i)
                for name, cam, img in zip(CAM_FRAMES, (seq.rig.left, seq.rig.right), (frame.left, frame.right)):
                    if img is None:  # a left image without its right partner: the bag keeps it unpaired too
                        continue
                    w.write(f"/{name}/image_raw", t, image_msg(ts, t, name, img, i))
                    w.write(f"/{name}/camera_info", t, camera_info_msg(ts, t, name, cam))
    return Path(dst)


def bag_to_asl(src: str | Path, dst: str | Path, **bag_options: Any) -> Path:
    """Write the bag ``src`` as an ASL folder ``dst`` (``dst/mav0/...``); returns ``dst``.

    ``bag_options`` are those of :func:`vio.datasets.bag.open_bag` (topics, calibration).
    """
    import cv2

    from vio.datasets.bag import open_bag
    from vio.datasets.sensor_yaml import write_body_yaml, write_camera_yaml, write_generic_yaml, write_imu_yaml
    from vio.datasets.synthetic import CAMERA_CSV_HEADER, IMU_CSV_HEADER
    from vio.datasets.trajectory_io import write_euroc_csv
    from vio.fsutil import atomic_output_dir, atomic_write_text

    seq = open_bag(src, **bag_options)
    with atomic_output_dir(dst) as root:
        mav = root / "mav0"
        for k, cam in enumerate((seq.rig.left, seq.rig.right)):
            (mav / f"cam{k}" / "data").mkdir(parents=True)
            write_camera_yaml(mav / f"cam{k}" / "sensor.yaml", cam, comment=f"from {seq.topics.cam0 if k == 0 else seq.topics.cam1} "
                              f"of {Path(src).name}; calibration: {seq.calibration_source}")
        for frame in seq.frames():
            for k, img in enumerate((frame.left, frame.right)):
                path = mav / f"cam{k}" / "data" / f"{frame.t_ns}.png"
                if not cv2.imwrite(str(path), img):
                    raise VioError(f"{path}: cannot write image")
        rows = [f"{t},{t}.png" for t in seq.frame_t_ns.tolist()]
        for k in (0, 1):
            atomic_write_text(mav / f"cam{k}" / "data.csv", "\n".join([CAMERA_CSV_HEADER, *rows]) + "\n")
        (mav / "imu0").mkdir()
        imu = seq.imu
        rows = [f"{t}," + ",".join(repr(float(x)) for x in (*g, *a))
                for t, g, a in zip(imu.t_ns.tolist(), imu.gyro_rad_s.tolist(), imu.acc_m_s2.tolist())]
        atomic_write_text(mav / "imu0" / "data.csv", "\n".join([IMU_CSV_HEADER, *rows]) + "\n")
        write_imu_yaml(mav / "imu0" / "sensor.yaml", seq.imu_noise, comment=f"from {seq.topics.imu} of {Path(src).name}")
        if seq.ground_truth is not None:
            (mav / "vicon0").mkdir()
            write_euroc_csv(mav / "vicon0" / "data.csv", seq.ground_truth)
            write_generic_yaml(mav / "vicon0" / "sensor.yaml", "visual-inertial", np.eye(4),
                               comment=f"body (IMU) pose from {seq.topics.ground_truth} of {Path(src).name}")
        write_body_yaml(mav / "body.yaml", comment=f"converted from {Path(src).name} by vio convert")
    return Path(dst)

