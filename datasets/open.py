"""Open any dataset path with the right reader: an ASL/EuRoC folder or a ROS bag.

A ``.bag`` / ``.db3`` / ``.mcap`` path or a folder with ``metadata.yaml`` (rosbag2) is a bag
(:func:`vio.datasets.bag.open_bag`); anything else is an ASL folder
(:func:`vio.datasets.euroc.open_euroc`, which explains a missing ``mav0``).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

from vio.datasets.rosmsg import is_bag
from vio.errors import VioError

__all__ = ["BAG_OPTIONS", "add_bag_arguments", "bag_options", "open_dataset"]

BAG_OPTIONS = ("cam0", "cam1", "imu", "calib", "imu_calib", "gt_topic")


def open_dataset(path: str | Path, *, gt_tum: str | Path | None = None, **bag_options: Any) -> Any:
    """An EurocSequence or a BagSequence for ``path`` (both follow ``vio.pipeline.Sequence``).

    ``bag_options`` (``cam0``, ``cam1``, ``imu``, ``calib``, ``imu_calib``, ``gt_topic``; None
    means "detect") apply to bags only; giving one for an ASL folder is a VioError. ``gt_tum``
    replaces the ground truth with a TUM file (body frame) for either kind.
    """
    unknown = set(bag_options) - set(BAG_OPTIONS)
    if unknown:
        raise VioError(f"unknown dataset option(s) {sorted(unknown)}")
    given = {k: v for k, v in bag_options.items() if v is not None}
    if is_bag(path):
        from vio.datasets.bag import open_bag

        seq = open_bag(path, **given)
        if gt_tum is not None:
            from vio.datasets.trajectory_io import read_tum

            seq = replace(seq, ground_truth=read_tum(gt_tum, "B"), ground_truth_source=str(gt_tum))
        return seq
    if given:
        flags = ", ".join("--" + k.replace("_", "-") for k in sorted(given))
        raise VioError(f"{path}: {flags} appl{'y' if len(given) > 1 else 'ies'} to ROS bags, not to an ASL folder")
    from vio.datasets.euroc import open_euroc

    return open_euroc(path, gt_tum=gt_tum)


def add_bag_arguments(parser: Any) -> None:
    """The ``--cam0 --cam1 --imu --calib --imu-calib --gt-topic`` flags of commands that read datasets."""
    g = parser.add_argument_group("ROS bags (.bag, .db3, .mcap, rosbag2 folder)")
    g.add_argument("--cam0", default=None, metavar="TOPIC", help="left image topic; detected when not given")
    g.add_argument("--cam1", default=None, metavar="TOPIC", help="right image topic; detected when not given")
    g.add_argument("--imu", default=None, metavar="TOPIC", help="IMU topic; the one sensor_msgs/Imu topic when not given")
    g.add_argument("--calib", type=Path, default=None, metavar="FILE_OR_DIR",
                   help="Kalibr camchain-imucam.yaml, or an ASL folder whose sensor.yaml files to use "
                        "(default: the bag's CameraInfo + /tf_static)")
    g.add_argument("--imu-calib", type=Path, default=None, metavar="YAML",
                   help="Kalibr imu.yaml with the IMU noise densities (default: EuRoC's, with a warning)")
    g.add_argument("--gt-topic", default=None, metavar="TOPIC",
                   help="ground-truth TransformStamped/PoseStamped topic (default: detected by name)")


def bag_options(args: Any) -> dict[str, Any]:
    """The bag options of parsed :func:`add_bag_arguments` flags, for :func:`open_dataset`."""
    return {k: getattr(args, k, None) for k in BAG_OPTIONS}
