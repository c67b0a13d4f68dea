"""pycolmap access: version check, log level, camera models, poses read from a reconstruction.

pycolmap's ``Image.cam_from_world()`` is ``T_C_W`` (world -> camera); it is read as a 3x4
matrix (``Rigid3d.matrix()``), so no quaternion order is ever involved. Image names carry
the timestamp (``cam0/<t_ns>.png``); the name -> ``t_ns`` map is kept, never inferred from order.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import DatasetError, VioError
from vio.eval.colmapref.config import REF_SENSOR
from vio.types import CameraModel, DistortionModel, Trajectory

PYCOLMAP_MIN_VERSION = (4, 0)


def require_pycolmap() -> Any:
    """Import pycolmap and check it is a 4.x build with the features used here."""
    try:
        import pycolmap
    except ImportError as err:  # pragma: no cover - pycolmap is a declared dependency
        raise VioError("colmap: pycolmap is not installed (pip install 'pycolmap>=4')") from err
    version = tuple(int(p) for p in pycolmap.__version__.split(".")[:2] if p.isdigit())
    if version < PYCOLMAP_MIN_VERSION:
        raise VioError(
            f"colmap: pycolmap {pycolmap.__version__} is too old; need >= "
            f"{'.'.join(map(str, PYCOLMAP_MIN_VERSION))} (Image.cam_from_world() method, rigs, frames)"
        )
    needed = ("extract_features", "match_sequential", "match_exhaustive", "incremental_mapping",
              "RigConfig", "apply_rig_config", "VisualIndex", "Reconstruction")
    missing = [n for n in needed if not hasattr(pycolmap, n)]
    if missing:
        raise VioError(f"colmap: pycolmap {pycolmap.__version__} lacks {', '.join(missing)}")
    return pycolmap


class ColmapLogLevel:
    """Temporarily set glog's minimum level (pycolmap logs every step at INFO)."""

    def __init__(self, pycolmap: Any, level: int) -> None:
        self._logging = pycolmap.logging
        self._level = level

    def __enter__(self) -> None:
        self._old = self._logging.minloglevel
        self._logging.minloglevel = self._level

    def __exit__(self, *exc: object) -> None:
        self._logging.minloglevel = self._old


def colmap_camera(cam: CameraModel) -> tuple[str, str]:
    """COLMAP camera model name and parameter string for a calibrated camera.

    ``OPENCV`` (radtan: fx fy cx cy k1 k2 p1 p2), ``OPENCV_FISHEYE`` (equidistant) or ``PINHOLE``.
    """
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5) (its SIFT keypoints too);
    # OpenCV/Kalibr/EuRoC at (0, 0): the principal point shifts by half a pixel.
    k = ",".join(repr(float(v)) for v in (cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5))
    d = ",".join(repr(float(v)) for v in cam.distortion)
    if cam.distortion_model is DistortionModel.RADTAN:
        return "OPENCV", f"{k},{d}"
    if cam.distortion_model is DistortionModel.EQUIDISTANT:
        return "OPENCV_FISHEYE", f"{k},{d}"
    return "PINHOLE", k


def rigid3d_matrix(rigid: Any) -> np.ndarray:
    """(4, 4) homogeneous matrix of a pycolmap Rigid3d."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix(), dtype=np.float64)
    return T


def camera_poses(reconstruction: Any, name_to_t_ns: Mapping[str, int], sensor: str = REF_SENSOR) -> Trajectory:
    """Poses ``T_W_C`` of the registered images of one sensor, sorted by time.

    Args:
        reconstruction: a ``pycolmap.Reconstruction``.
        name_to_t_ns: exact image name -> timestamp [ns]; images not in it are ignored.
        sensor: image-name folder (``"cam0"``) of the camera whose poses are wanted.
    Returns:
        Trajectory of frame ``"C0"`` (cam0) or ``"C1"``, in COLMAP's world frame.
    """
    t, T = [], []
    prefix = f"{sensor}/"
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        if not image.name.startswith(prefix) or image.name not in name_to_t_ns:
            continue
        T_C_W = rigid3d_matrix(image.cam_from_world())
        t.append(int(name_to_t_ns[image.name]))
        T.append(np.linalg.inv(T_C_W))
    order = np.argsort(np.asarray(t, dtype=np.int64), kind="stable")
    t_ns = np.asarray(t, dtype=np.int64)[order]
    mats = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)[order]
    frame = "C" + sensor.removeprefix("cam") if sensor.startswith("cam") else sensor
    return Trajectory.from_matrices(t_ns, mats, frame=frame)


def registered_count(reconstruction: Any, sensor: str = REF_SENSOR) -> int:
    """Number of registered images of ``sensor`` in a reconstruction."""
    return sum(reconstruction.image(i).name.startswith(sensor + "/") for i in reconstruction.reg_image_ids())


def load_model(model_dir: str | Path) -> Any:
    """Read a COLMAP binary model folder into a ``pycolmap.Reconstruction``."""
    pycolmap = require_pycolmap()
    model_dir = Path(model_dir)
    if not (model_dir / "images.bin").is_file():
        raise DatasetError(model_dir, "not a COLMAP binary model (images.bin missing)")
    rec = pycolmap.Reconstruction()
    rec.read_binary(str(model_dir))
    return rec
