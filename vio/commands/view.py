"""``vio view RUN_DIR``: a Rerun recording (``.rrd``) of a finished run."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("view", help="write a Rerun recording (.rrd) of a run folder",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", type=Path, help="a folder written by `vio run`")
    p.add_argument("--out", type=Path, default=None, help="recording file (default RUN_DIR/recording.rrd)")
    p.add_argument("--dataset", type=Path, default=None, help="the dataset (default: the path in stats.json)")
    p.add_argument("--every", type=int, default=1, metavar="N", help="log every N-th image")
    p.add_argument("--no-images", action="store_true", help="map and trajectories only")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.errors import VioError
    from vio.progress import progress_bar
    from vio.viewer import record_run

    if args.every < 1:
        raise VioError(f"--every {args.every}: must be >= 1")
    out = args.out or Path(args.run_dir) / "recording.rrd"
    bar = progress_bar("vio view", quiet=args.quiet)
    try:
        record_run(args.run_dir, out, dataset=args.dataset, every=args.every, images=not args.no_images,
                   progress=lambda i: bar.update(1))
    finally:
        bar.close()
    print(f"recording written to {out} (open it with `rerun {out}`)")
    return 0
