"""``vio run DATASET``: stereo-inertial odometry over a EuRoC-format folder, written to a run folder.

Argument parsing only; the work is :func:`vio.runner.run_dataset`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vio.datasets.open import add_bag_arguments

    p = sub.add_parser("run", help="run the VIO on a EuRoC-format folder",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dataset", type=Path, help="EuRoC folder (the one containing mav0/) "
                                              "or a ROS bag (.bag, .db3, .mcap, rosbag2 folder)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<dataset name>)")
    p.add_argument("--config", type=Path, default=None, help="YAML overrides (see `vio config`)")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--seconds", type=float, default=None, metavar="N", help="process N seconds only")
    p.add_argument("--dense", action="store_true",
                   help="also build the dense map (TSDF mesh, occupancy grid) into RUN_DIR/dense, as `vio map` does")
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="CPU threads: 1 = all in one thread, 2+ = decode ahead in a worker (default: config, 0 = auto)")
    p.add_argument("--viz", nargs="?", const="spawn", default=None, metavar="DEST",
                   help="stream the run to Rerun: a viewer (default), a .rrd file, or a rerun+http:// address")
    p.add_argument("--loop-closure", action=argparse.BooleanOptionalAction, default=True,
                   help="place recognition + pose-graph loop closure (trajectory_odom.txt keeps the odometry)")
    p.add_argument("--no-imu", action="store_true",
                   help="stereo-only odometry (the IMU is ignored; world = first body pose, no gravity alignment)")
    p.add_argument("--time-offset", type=float, default=None, metavar="S",
                   help="camera-IMU time offset t_d [s] to start from, Kalibr's sign: t_imu = t_cam + t_d "
                        "(default: backend.time_offset.initial_s, or a Kalibr camchain's timeshift_cam_imu); "
                        "estimated online unless backend.time_offset.estimate is false")
    add_bag_arguments(p)
    p.add_argument("--map", type=Path, default=None, metavar="RUN_OR_MAP_DIR",
                   help="localise in a saved map (a run folder or its map/): output in the map's frame")
    p.add_argument("--require-map", action="store_true", help="fail (exit 2) if the run never relocalises in --map")
    p.add_argument("--update-map", action="store_true",
                   help="the run's map/ is --map extended by this run's keyframes")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.datasets.open import bag_options
    from vio.maprun import MapOptions
    from vio.runner import run_dataset

    src = Path(args.dataset).resolve()
    out = args.out or Path("runs") / (src.stem if src.is_file() else src.name)  # a bag file: its name without suffix
    result_dir = run_dataset(args.dataset, out, config_path=args.config, start_s=args.start, seconds=args.seconds,
                             loop_closure=args.loop_closure, show_progress=not args.quiet, viz=args.viz,
                             use_imu=False if args.no_imu else None, time_offset_s=args.time_offset,
                             threads=args.threads, dense=args.dense,
                             bag_options=bag_options(args), map_options=MapOptions(args.map, args.require_map,
                                                                                   args.update_map))
    print(f"run written to {result_dir}")
    return 0
