"""Pose-covariance consistency: NEES of ``trajectory_cov.txt`` against the exact synthetic ground truth.

``python benchmarks/bench_nees.py [--out bench_nees] [--seconds N] [--loop-closure] [NAME ...]``
(NAME: ``vio bench`` sequence names, default ``synth-60 synth-60-seed1``), or
``python benchmarks/bench_nees.py --run RUN_DIR --gt DATASET`` for an existing run folder.

Each sequence runs once through ``vio run`` (odometry only unless ``--loop-closure``; a run folder
``OUT/NAME`` that already has ``trajectory_cov.txt`` is re-evaluated, not re-run). The NEES of
``trajectory_odom.txt`` (the poses the covariances belong to) is computed by :func:`vio.eval.nees.pose_nees`
for the three alignments (``posyaw``: whole trajectory, as ov_eval; ``first``: the first pose, the
estimator's own gauge; ``none``), and ``first`` counting only poses from 10 s on (after the
initialisation transient). A consistent estimator gives 3 for position and for orientation.
Prints a Markdown table and writes ``OUT/nees.json``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np


def evaluate_run(run: Path, dataset: Path) -> list[dict]:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.rosexport import read_pose_covariances
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.nees import ALIGNMENTS, pose_nees

    gt = open_euroc(dataset).ground_truth
    est = read_tum(run / "trajectory_odom.txt")
    covs = read_pose_covariances(run / "trajectory_cov.txt")
    t = np.array(sorted(covs), np.int64)
    C = np.stack([covs[int(k)].reshape(6, 6) for k in t])
    out = []
    for a in ALIGNMENTS:
        out.append(pose_nees(gt, est, t, C, alignment=a).summary() | {"run": str(run)})
    # without the initialisation transient (the static start's tilt error, unmodelled by the first prior)
    out.append(pose_nees(gt, est, t, C, alignment="first", since_s=10.0).summary() | {"run": str(run)})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", default=["synth-60", "synth-60-seed1"])
    ap.add_argument("--out", type=Path, default=Path("bench_nees"))
    ap.add_argument("--seconds", type=float, default=None)
    ap.add_argument("--loop-closure", action="store_true")
    ap.add_argument("--run", type=Path, default=None, help="evaluate this run folder (with --gt)")
    ap.add_argument("--gt", type=Path, default=None, help="the EuRoC folder whose ground truth --run is compared to")
    args = ap.parse_args()
    rows: list[dict] = []
    if args.run is not None:
        if args.gt is None:
            ap.error("--run needs --gt DATASET")
        rows += [r | {"sequence": args.run.name} for r in evaluate_run(args.run, args.gt)]
    else:
        from vio.runner import run_dataset
        from vio.sequences import SEQUENCES, bench_dataset, find_shared

        args.out.mkdir(parents=True, exist_ok=True)
        for name in args.names:
            data, _ = bench_dataset(SEQUENCES[name], find_shared(None))
            run = args.out / name
            if not (run / "trajectory_cov.txt").is_file():
                run_dataset(data, run, seconds=args.seconds, show_progress=False, loop_closure=args.loop_closure)
            rows += [r | {"sequence": name} for r in evaluate_run(run, data)]
        (args.out / "nees.json").write_text(json.dumps(rows, indent=2) + "\n", encoding="utf-8")
    print("| sequence | alignment | poses | NEES pos (3) | NEES rot (3) | pos err / sd RMS [cm] | rot err / sd RMS [deg] |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['sequence']} | {r['alignment']} | {r['poses']} | {r['nees_pos_mean']:.2f} | "
              f"{r['nees_rot_mean']:.2f} | {100 * r['err_pos_rms_m']:.2f} / {100 * r['sd_pos_rms_m']:.2f} | "
              f"{r['err_rot_rms_deg']:.3f} / {r['sd_rot_rms_deg']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
