"""The ground truth of a EuRoC/ASL folder, read without the cameras and IMU (``vio eval RUN_DIR`` needs no more)."""

from __future__ import annotations

import os
import re
from pathlib import Path

import numpy as np

from vio.datasets import trajectory_io
from vio.datasets.sensor_yaml import read_body_T_BS
from vio.errors import DatasetError
from vio.types import Trajectory
from vio.warnings import warn

_PLACEHOLDER = re.compile(r"PATH_TO_\w+|\$\{?[A-Za-z_]\w*\}?|%[A-Za-z_]\w*%|<[^<>]+>|\bYOUR_\w+|\bTODO\b")


def find_mav0(root: str | Path) -> Path:
    """Resolve a user path (ROOT or ROOT/mav0) to the ``mav0`` folder, with clear errors."""
    text = str(root)
    path = Path(os.path.expanduser(text))
    if not path.exists():
        m = _PLACEHOLDER.search(text)
        if m:
            raise DatasetError(
                text, f"path contains the unexpanded placeholder '{m.group(0)}'; replace it with the dataset folder"
            )
        raise DatasetError(path, "dataset folder not found")
    if not path.is_dir():
        raise DatasetError(path, "is a file, expected a EuRoC dataset folder (ROOT containing mav0/)")
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or (path / "cam0").is_dir() or (path / "imu0").is_dir():
        return path
    raise DatasetError(path / "mav0", "folder not found: expected the EuRoC layout ROOT/mav0/{cam0,cam1,imu0}")


def read_ground_truth_files(mav0: Path, gt_tum: Path | None, warnings: list[str]) -> tuple[Trajectory | None, Path | None]:
    """The body pose T_W_B of the folder's ground truth (or of the TUM file ``gt_tum``) and its source file.

    Body here is the ground truth's own ``T_BS`` body; :func:`read_ground_truth` and ``open_euroc`` then
    re-express it in the IMU frame. (None, None): the folder has no usable ground truth (said in ``warnings``).
    """

    if gt_tum is not None:
        path = Path(gt_tum)
        if not path.is_file():
            raise DatasetError(path, "ground-truth TUM file not found")
        return trajectory_io.read_tum(path, "B"), path
    for name in ("state_groundtruth_estimate0", "vicon0", "mocap0"):
        folder = mav0 / name
        csv = folder / "data.csv"
        if not csv.is_file():
            continue
        traj = trajectory_io.read_euroc_csv(csv)
        yaml_path = folder / "sensor.yaml"
        if yaml_path.is_file():
            T_B_S = read_body_T_BS(yaml_path)
        else:
            T_B_S = np.eye(4)
            msg = f"{yaml_path}: not found; assuming the ground truth is the body frame (T_BS = identity)"
            warnings.append(msg)
            warn(msg)
        # The file holds T_W_S; the body pose is T_W_B = T_W_S @ T_S_B.
        return traj.with_frame(np.linalg.inv(T_B_S), "B"), csv
    if (mav0 / "leica0" / "data.csv").is_file():
        msg = f"{mav0 / 'leica0'}: position-only ground truth is not used (no orientation); pass --gt TUM"
        warnings.append(msg)
        warn(msg)
    return None, None


def read_ground_truth(root: str | Path) -> Trajectory | None:
    """The ground truth T_W_B (body = IMU) of the folder ``root`` (ROOT or ROOT/mav0); None if it has none.

    The same trajectory as ``open_euroc(root).ground_truth`` for the EuRoC layout (cam0 and imu0 with
    their sensor.yaml). Any other layout (TUM-VI's dso/ calibration, no imu0/sensor.yaml) goes through
    ``open_euroc``, which knows it and names what is wrong.
    """
    mav0 = find_mav0(root)
    imu_yaml = mav0 / "imu0" / "sensor.yaml"
    if not (mav0 / "cam0" / "sensor.yaml").is_file() or ((mav0 / "imu0").is_dir() and not imu_yaml.is_file()):
        from vio.datasets.euroc import open_euroc

        return open_euroc(root).ground_truth
    gt, _ = read_ground_truth_files(mav0, None, [])
    if gt is not None and imu_yaml.is_file():
        T_B_I = read_body_T_BS(imu_yaml)
        if not np.allclose(T_B_I, np.eye(4), atol=1e-12):
            gt = gt.with_frame(T_B_I, "B")  # T_W_I = T_W_B @ T_B_I
    return gt
