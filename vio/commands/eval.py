"""``vio eval``: ATE/RPE/segment errors of an estimate against ground truth, with a report folder.

Inputs (``--gt``/``--est``): a TUM file, a EuRoC ground-truth csv, a KITTI file
(``--times`` for its stamps), a EuRoC dataset folder (its ground truth) or a run
folder of ``vio run`` (its ``trajectory.txt``). ``vio eval RUN_DIR`` takes the
estimate from the run, the ground truth from the dataset named in its
``stats.json`` and writes ``RUN_DIR/eval/``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

RUN_FILES = ("stats.json", "run.json")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "eval",
        help="evaluate a trajectory against ground truth (ATE, RPE, segments, report)",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("run_dir", nargs="?", type=Path, help="run folder of `vio run` (estimate + its dataset's ground truth)")
    p.add_argument("--gt", type=Path, help="ground truth: TUM / EuRoC csv / KITTI file, EuRoC folder, or run folder")
    p.add_argument("--est", type=Path, help="estimate: TUM / EuRoC csv / KITTI file, or run folder")
    p.add_argument("--align", choices=["se3", "sim3", "posyaw", "none"], default="posyaw",
                   help="alignment of the estimate (posyaw: 4-DoF, the VIO default)")
    p.add_argument("--align-from", type=Path, default=None, metavar="RUN_A",
                   help="apply the alignment of run A onto its ground truth (fitted as --align says) instead of "
                        "fitting one: for a run localised in A's map (`vio run --map RUN_A`)")
    p.add_argument("--align-first-s", type=float, default=None, metavar="S",
                   help="align on the poses of the first S seconds only")
    p.add_argument("--t-max-diff", type=float, default=0.01, metavar="S", help="association tolerance [s]")
    p.add_argument("--t-offset", type=float, default=0.0, metavar="S", help="added to the estimate's stamps [s]")
    p.add_argument("--delta", type=float, nargs="+", default=None,
                   help="RPE pair distance(s) in --delta-unit (default: 1 m and 1 s)")
    p.add_argument("--delta-unit", choices=["f", "m", "s"], default="m", help="frames, metres or seconds")
    p.add_argument("--all-pairs", action="store_true", help="RPE over all pairs instead of consecutive ones")
    p.add_argument("--rel-delta-tol", type=float, default=0.1, help="relative delta tolerance of --all-pairs")
    p.add_argument("--pairs-from-estimate", action="store_true",
                   help="choose RPE pairs on the aligned estimate (evo's default) instead of the ground truth")
    p.add_argument("--segments", type=float, nargs="+", default=None, metavar="L",
                   help="sub-trajectory lengths [m] (default 7 14 21 28 35, EuRoC)")
    p.add_argument("--no-segments", action="store_true",
                   help="no sub-trajectory errors (ATE and RPE only, the work of evo_ape + evo_rpe)")
    p.add_argument("--segments-pct", type=float, nargs="*", default=None, metavar="P",
                   help="lengths in %% of the ground-truth path (no value: 10 20 30 40 50, rpg)")
    p.add_argument("--times", type=Path, default=None, help="KITTI times.txt for KITTI pose files")
    p.add_argument("--drop-duplicates", action="store_true",
                   help="drop rows repeating the previous timestamp (with a warning) instead of failing")
    p.add_argument("--out", type=Path, default=None, help="report folder (default RUN_DIR/eval or ./eval_report)")
    p.add_argument("--no-plots", action="store_true", help="skip the plots (json, csv and tables only)")
    p.set_defaults(func=run)


def _is_run_dir(path: Path) -> bool:
    return path.is_dir() and (path / "trajectory.txt").is_file() and any((path / f).is_file() for f in RUN_FILES)


def _run_stats(run_dir: Path) -> dict[str, Any]:
    from vio.errors import DatasetError

    for name in RUN_FILES:
        f = run_dir / name
        if f.is_file():
            try:
                data = json.loads(f.read_text(encoding="utf-8"))
            except (OSError, ValueError) as err:
                raise DatasetError(f, f"not valid JSON: {err}") from err
            if isinstance(data, dict) and "dataset" in data:
                return data
    return {}


def _dataset_of_run(run_dir: Path, stats: dict[str, Any]) -> Path:
    from vio.errors import DatasetError

    ds = stats.get("dataset")
    if not ds:
        raise DatasetError(run_dir / "stats.json", "names no 'dataset'; pass the ground truth with --gt")
    p = Path(str(ds)).expanduser()
    if not p.is_absolute() and not p.exists() and (run_dir / p).exists():
        p = run_dir / p
    return p


def _load(path: Path, role: str, times: Path | None, drop_duplicates: bool):
    """A Trajectory from a file, a EuRoC folder (ground truth) or a run folder."""
    from vio.datasets.trajectory_io import DuplicatePolicy, read_trajectory
    from vio.errors import DatasetError

    policy = DuplicatePolicy.KEEP_FIRST if drop_duplicates else DuplicatePolicy.ERROR
    if not path.exists():
        raise DatasetError(path, "not found")
    from vio.datasets.rosmsg import is_bag

    if role == "gt" and is_bag(path):  # a run made from a ROS bag: its ground-truth topic
        from vio.datasets.bag import read_bag_ground_truth

        gt = read_bag_ground_truth(path)
        if gt is None or len(gt) == 0:
            raise DatasetError(path, "this bag has no ground-truth topic (TransformStamped/PoseStamped named like "
                                     "vicon or groundtruth); pass --gt FILE")
        return gt
    if path.is_dir():
        if _is_run_dir(path):
            if role == "est":
                return read_trajectory(path / "trajectory.txt", duplicates=policy)
            return _load(_dataset_of_run(path, _run_stats(path)), role, times, drop_duplicates)
        if role == "gt":
            from vio.datasets.groundtruth import read_ground_truth

            gt = read_ground_truth(path)
            if gt is None or len(gt) == 0:
                raise DatasetError(path, "this EuRoC folder has no ground truth "
                                         "(mav0/state_groundtruth_estimate0/data.csv); pass --gt FILE")
            return gt
        raise DatasetError(path, "is a folder but not a run folder of `vio run` (no trajectory.txt + stats.json)")
    try:
        return read_trajectory(path, times=times, duplicates=policy)
    except DatasetError as err:
        if "duplicate timestamp" in err.reason and not drop_duplicates:
            raise DatasetError(err.path, err.reason + "; pass --drop-duplicates to keep the first pose of each "
                               "timestamp", err.row) from err
        raise


def _config(args: argparse.Namespace):
    from vio.eval.config import EUROC_SEGMENTS_M, RPG_SEGMENTS_PCT, Alignment, DeltaUnit, EvalConfig, RpeSpec

    unit = DeltaUnit(args.delta_unit)
    if args.delta is None:
        specs = (RpeSpec(1.0, DeltaUnit.METRES, args.all_pairs), RpeSpec(1.0, DeltaUnit.SECONDS, args.all_pairs))
    else:
        specs = tuple(RpeSpec(float(d), unit, args.all_pairs) for d in args.delta)
    pct = None
    if args.segments_pct is not None:
        pct = tuple(args.segments_pct) or RPG_SEGMENTS_PCT
    return EvalConfig(
        align=Alignment(args.align),
        align_first_s=args.align_first_s,
        t_max_diff_s=args.t_max_diff,
        t_offset_s=args.t_offset,
        rpe=specs,
        rel_delta_tol=args.rel_delta_tol,
        pairs_from_reference=not args.pairs_from_estimate,
        segments_m=() if args.no_segments else tuple(args.segments) if args.segments else EUROC_SEGMENTS_M,
        segments_pct=None if args.no_segments else pct,
    )


def run(args: argparse.Namespace) -> int:
    from vio.errors import ConfigError, DatasetError
    from vio.eval.evaluate import alignment_of, evaluate
    from vio.eval.report import summary_table, write_report

    cfg = _config(args)
    loops = None
    inputs: dict[str, Any] = {}
    run_dir = args.run_dir
    if run_dir is not None:
        if not _is_run_dir(run_dir):
            raise DatasetError(run_dir, "not a run folder of `vio run` (expected trajectory.txt and stats.json)")
        stats = _run_stats(run_dir)
        est_path = args.est or run_dir
        gt_path = args.gt or _dataset_of_run(run_dir, stats)
        lc = stats.get("loop_closures")
        loops = lc if isinstance(lc, list) else None
        out = args.out or run_dir / "eval"
        inputs["run_dir"] = str(run_dir)
    else:
        if args.gt is None or args.est is None:
            raise ConfigError("vio eval needs RUN_DIR, or both --gt and --est")
        gt_path, est_path = args.gt, args.est
        out = args.out or Path("eval_report")
        if _is_run_dir(est_path):
            lc = _run_stats(est_path).get("loop_closures")
            loops = lc if isinstance(lc, list) else None
    gt = _load(Path(gt_path), "gt", args.times, args.drop_duplicates)
    est = _load(Path(est_path), "est", args.times, args.drop_duplicates)
    inputs.update({"gt": str(gt_path), "est": str(est_path)})
    if args.times is not None:
        inputs["times"] = str(args.times)
    fixed = None
    if args.align_from is not None:
        if not _is_run_dir(args.align_from):
            raise DatasetError(args.align_from, "--align-from needs a run folder of `vio run`")
        fixed = alignment_of(_load(args.align_from, "gt", None, args.drop_duplicates),
                             _load(args.align_from, "est", None, args.drop_duplicates), cfg)
        inputs["align_from"] = str(args.align_from)
    res = evaluate(gt, est, cfg, alignment=fixed)
    events = None
    if _is_run_dir(run_dir or est_path):
        from vio.health import read_events

        events = read_events(Path(run_dir or est_path) / "frames.csv")
    picture = Path(run_dir or est_path) / "dense" / "occupancy.png"
    images = {"occupancy": picture.read_bytes()} if picture.is_file() else None
    rep = write_report(res, out, inputs=inputs, loops=loops, plots=not args.no_plots, events=events, images=images)
    print(summary_table(res, rep))
    print(f"report: {out}")
    return 0
