"""``vio convert SRC DST``: an ASL/EuRoC folder to a ROS bag, or a ROS bag to an ASL folder.

The direction follows SRC: a folder with ``mav0`` becomes a bag (``.bag`` ROS 1, ``.db3``
rosbag2 sqlite3, ``.mcap`` rosbag2 MCAP, or a rosbag2 folder with ``--storage``); a bag becomes
an ASL folder. Topics and frames: see :mod:`vio.datasets.bag_convert`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vio.datasets.open import add_bag_arguments

    p = sub.add_parser("convert", help="convert between an ASL/EuRoC folder and a ROS bag (.bag, .db3, .mcap)",
                       description=__doc__.split("\n\n")[0])
    p.add_argument("src", type=Path, help="ASL folder (containing mav0/) or a ROS bag")
    p.add_argument("dst", type=Path, help="output: OUT.bag / OUT.db3 / OUT.mcap / rosbag2 folder, or an ASL folder")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default=None,
                   help="rosbag2 storage when DST has no .bag/.db3/.mcap suffix (default mcap)")
    add_bag_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.datasets.bag_convert import asl_to_bag, bag_to_asl
    from vio.datasets.open import bag_options
    from vio.datasets.rosmsg import is_bag, kind_for_output, require_rosbags

    require_rosbags()
    if is_bag(args.src):
        out = bag_to_asl(args.src, args.dst, **{k: v for k, v in bag_options(args).items() if v is not None})
        print(f"ASL folder written to {out}")
    else:
        kind = kind_for_output(args.dst, args.storage)
        out = asl_to_bag(args.src, args.dst, kind)
        print(f"{kind} bag written to {out}")
    return 0
