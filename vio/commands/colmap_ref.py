"""``vio colmap-ref``: a pycolmap reference reconstruction of a EuRoC sequence.

Argument parsing only; the work and the output folder are described in
:mod:`vio.colmap_reference` (``write_colmap_reference``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "colmap-ref",
        help="pycolmap SfM reference trajectory of a EuRoC sequence",
        description="Build a bundle-adjusted pycolmap reconstruction of selected frames and write it as a "
        "reference trajectory (TUM, body frame) with a report; optionally compare with a VIO run.",
    )
    p.add_argument("dataset", type=Path, help="EuRoC folder (ROOT or ROOT/mav0)")
    p.add_argument("--out", type=Path, required=True, help="output folder (replaced atomically)")
    sel = p.add_mutually_exclusive_group()
    sel.add_argument("--every", type=int, default=None, help="use every N-th cam0 frame (default 5)")
    sel.add_argument("--keyframes", type=Path, metavar="RUN_DIR",
                     help="use the keyframe stamps of RUN_DIR/keyframes.txt")
    p.add_argument("--start", type=float, default=0.0, help="start offset from the first frame [s]")
    p.add_argument("--seconds", type=float, default=None, help="span length [s] (default: to the end)")
    p.add_argument("--matcher", choices=["sequential", "exhaustive"], default="sequential")
    p.add_argument("--mapper", choices=["incremental", "global"], default="incremental",
                   help="incremental SfM (default) or global SfM (GLOMAP)")
    p.add_argument("--overlap", type=int, default=10, help="sequential matching: neighbours per image")
    p.add_argument("--no-loop-detection", action="store_true", help="sequential matching without loop detection")
    p.add_argument("--stereo", action="store_true", help="add cam1 as a rig with the known extrinsics (metric scale)")
    p.add_argument("--refine-intrinsics", action="store_true", help="let BA refine focal length and distortion")
    p.add_argument("--max-features", type=int, default=4096, help="SIFT features per image")
    p.add_argument("--sift-upsample", action="store_true",
                   help="SIFT from an upsampled image (first octave -1: more features, ~5x slower extraction)")
    p.add_argument("--threads", type=int, default=-1, help="pycolmap threads (-1: all cores)")
    p.add_argument("--seed", type=int, default=0, help="pycolmap random seed")
    p.add_argument("--gt", type=Path, default=None, help="ground truth TUM file (body frame) overriding the dataset's")
    p.add_argument("--run", type=Path, metavar="RUN_DIR", help="compare RUN_DIR/trajectory.txt with COLMAP (and GT)")
    p.add_argument("--refine-from", type=Path, metavar="RUN_DIR",
                   help="pose-prior BA with RUN_DIR/trajectory.txt as position priors; report per-pose shifts")
    p.add_argument("--prior-sigma", type=float, default=0.05, help="position prior std for --refine-from [m]")
    p.add_argument("--keep-work", action="store_true", help="keep images/ links and database.db in --out")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.colmap_reference import ReferenceRequest, summary_lines, write_colmap_reference
    from vio.eval.colmapref import ColmapConfig, Mapper, Matcher

    config = ColmapConfig(
        matcher=Matcher(args.matcher), mapper=Mapper(args.mapper), overlap=args.overlap,
        loop_detection=not args.no_loop_detection,
        refine_intrinsics=args.refine_intrinsics, max_num_features=args.max_features,
        sift_first_octave=-1 if args.sift_upsample else 0,
        num_threads=args.threads, seed=args.seed,
    )
    request = ReferenceRequest(
        dataset=args.dataset, out=args.out, every=args.every, keyframes_run=args.keyframes, start_s=args.start,
        seconds=args.seconds, stereo=args.stereo, gt_tum=args.gt, run=args.run, refine_from=args.refine_from,
        prior_sigma_m=args.prior_sigma, keep_work=args.keep_work,
    )
    report = write_colmap_reference(request, config)
    print("\n".join(summary_lines(args.out, report)))
    return 0
