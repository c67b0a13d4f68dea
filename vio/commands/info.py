"""``vio info DATASET``: validate a EuRoC folder and print what it holds.

Prints duration, frame and IMU counts and rates (measured vs nominal),
unpaired and dropped frames, IMU gaps, image size, the calibration summary
(intrinsics, distortion, baseline, camera positions in the body frame, IMU
noise) and the ground-truth coverage of the frames. Problems that make the
data unusable are one-line errors (exit 2); tolerated ones are listed as
warnings. ``--check-images`` also decodes every image.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    from vio.datasets.open import add_bag_arguments

    p = sub.add_parser(
        "info",
        help="validate a EuRoC dataset folder and summarise it",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("dataset", help="EuRoC folder (ROOT containing mav0/, or ROOT/mav0) "
                                   "or a ROS bag (.bag, .db3, .mcap, rosbag2 folder)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON instead of text")
    p.add_argument("--gt", type=Path, default=None, metavar="TUM",
                   help="ground truth from this TUM file (body frame) instead of the folder's")
    p.add_argument("--check-images", action="store_true",
                   help="decode every stereo image (errors name the first bad file); slow on long sequences")
    add_bag_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from vio.datasets.info import format_info, summarize
    from vio.datasets.open import bag_options, open_dataset

    seq = open_dataset(args.dataset, gt_tum=args.gt, **bag_options(args))  # ASL folder or ROS bag
    summary = summarize(seq)
    if args.check_images:
        for _ in seq.frames():  # DatasetError naming the file (or bag and topic) on the first bad image
            pass
        summary["images_checked"] = 2 * len(seq)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(format_info(summary))
        if args.check_images:
            print(f"images       {summary['images_checked']} decoded, all readable and {seq.rig.left.width}x"
                  f"{seq.rig.left.height} px")
    return 0
