"""``vio export RUN_DIR --bag OUT.mcap``: a run folder as ROS messages (odometry, TF, path, map, loops).

Writes nav_msgs/Odometry, TF map -> odom -> base_link, nav_msgs/Path, a PointCloud2 of the
landmarks and loop-closure markers into a ROS 1 ``.bag``, rosbag2 ``.db3`` or ``.mcap`` (see
:mod:`vio.datasets.rosexport` for topics, frames and the covariance convention).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="write a run folder as ROS messages into a bag (.mcap, .db3, .bag)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("run_dir", type=Path, help="a run folder of `vio run`")
    p.add_argument("--bag", type=Path, required=True, metavar="OUT",
                   help="output bag: OUT.mcap, OUT.db3, OUT.bag (ROS 1) or a rosbag2 folder")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default=None,
                   help="rosbag2 storage when OUT has no suffix (default mcap)")
    p.add_argument("--map-frame", default="map", help="frame id of the loop-corrected world")
    p.add_argument("--odom-frame", default="odom", help="frame id of the odometry world")
    p.add_argument("--base-frame", default="base_link", help="frame id of the body (= IMU)")
    p.add_argument("--prefix", default="/vio", help="topic prefix of odometry, path, landmarks, loop_closures")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.datasets.rosexport import ExportFrames, export_run
    from vio.datasets.rosmsg import require_rosbags

    require_rosbags()
    frames = ExportFrames(args.map_frame, args.odom_frame, args.base_frame, args.prefix)
    s = export_run(args.run_dir, args.bag, args.storage, frames)
    counts = ", ".join(f"{t} {n}" for t, n in s.counts.items())
    print(f"{s.kind} bag written to {s.path}: {counts}")
    if s.covariance == "unknown":
        print("odometry covariance: unknown (no trajectory_cov.txt in the run folder; ROS convention, element 0 = -1)")
    return 0
