"""Camera-IMU time offset benchmark: the estimate and the ATE with the IMU clock shifted.

``python benchmarks/bench_timeoffset.py [--out bench_timeoffset] [--seconds N] [--shifts-ms 0 20 -20]
[--loop-closure] [NAME ...]`` (NAME: ``vio bench`` sequence names, default ``synth-60 semireal-v101-60``).

For each sequence (cached in ``~/.cache/vio``) and shift ``s``, a hard-linked copy of the folder gets
``imu0/data.csv`` rewritten with every stamp plus ``s`` (so the true ``t_d`` of ``t_imu = t_cam + t_d``
is ``+s``), then ``vio run`` (odometry only unless ``--loop-closure``) runs with the estimation on; shift 0
also runs with it off (``backend.time_offset.estimate: false``) and, for every shift, with it off
(the damage the estimation repairs). ATE: SE(3)-aligned RMSE against the folder's exact ground truth.
Prints a Markdown table and writes ``OUT/results.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np


def shifted_copy(src: Path, dst: Path, shift_s: float) -> Path:
    """``dst``: ``src`` hard-linked file by file, with ``mav0/imu0/data.csv`` rewritten (stamps + ``shift_s``)."""
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, copy_function=os.link)
    csv = dst / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text(encoding="utf-8").splitlines()
    shift_ns = int(round(shift_s * 1e9))
    out = []
    for line in lines:
        if line.startswith("#") or not line.strip():
            out.append(line)
            continue
        t, rest = line.split(",", 1)
        out.append(f"{int(t) + shift_ns},{rest}")
    csv.unlink()  # a new inode: the cached original stays untouched
    csv.write_text("\n".join(out) + "\n", encoding="utf-8")
    return dst


def ate_rmse(gt_folder: Path, traj: Path) -> float:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import evaluate

    gt = open_euroc(gt_folder).ground_truth
    res = evaluate(gt, read_tum(traj), EvalConfig(align=Alignment.SE3, rpe=()))
    return float(np.sqrt(np.mean(res.ate_trans_m ** 2)))


def run_one(dataset: Path, out: Path, estimate: bool, seconds: float | None, loop: bool) -> dict:
    from vio.runner import run_dataset

    cfg = out.parent / f"{out.name}.yaml"
    cfg.write_text(f"backend:\n  time_offset:\n    estimate: {str(estimate).lower()}\n", encoding="utf-8")
    tic = time.process_time()
    run_dataset(dataset, out, config_path=cfg, seconds=seconds, show_progress=False, loop_closure=loop)
    cpu = time.process_time() - tic
    stats = json.loads((out / "stats.json").read_text(encoding="utf-8"))
    return {"ate_cm": 100 * ate_rmse(dataset, out / "trajectory_odom.txt"), "cpu_s": cpu,
            "time_offset_s": stats.get("time_offset_s"), "time_offset_sigma_s": stats.get("time_offset_sigma_s"),
            "time_offset_estimate_s": stats.get("time_offset_estimate_s"), "resets": stats["backend"].get("resets")}


def main() -> int:
    from vio.sequences import SEQUENCES, bench_dataset, find_shared

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", default=["synth-60", "semireal-v101-60"])
    ap.add_argument("--out", type=Path, default=Path("bench_timeoffset"))
    ap.add_argument("--seconds", type=float, default=None, help="process the first N seconds only")
    ap.add_argument("--shifts-ms", type=float, nargs="+", default=[0.0, 20.0, -20.0])
    ap.add_argument("--loop-closure", action="store_true")
    ap.add_argument("--no-baselines", action="store_true", help="skip the runs with the estimation off")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for name in args.names:
        src, _ = bench_dataset(SEQUENCES[name], find_shared(None))
        for shift_ms in args.shifts_ms:
            data = shifted_copy(src, args.out / f"data-{name}-{shift_ms:+g}ms", shift_ms * 1e-3)
            for estimate in ([True] if args.no_baselines else [True, False]):
                tag = f"{name}-{shift_ms:+g}ms-{'est' if estimate else 'off'}"
                r = run_one(data, args.out / tag, estimate, args.seconds, args.loop_closure)
                r |= {"sequence": name, "shift_ms": shift_ms, "estimate": estimate}
                results.append(r)
                print(json.dumps(r), flush=True)
            shutil.rmtree(data)
    (args.out / "results.json").write_text(json.dumps(results, indent=2) + "\n", encoding="utf-8")
    print("\n| sequence | IMU shift [ms] | estimation | t_d applied [ms] | sigma [ms] | ATE [cm] | CPU [s] |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        sig = "-" if r["time_offset_sigma_s"] is None else f"{1e3 * r['time_offset_sigma_s']:.3f}"
        print(f"| {r['sequence']} | {r['shift_ms']:+g} | {'on' if r['estimate'] else 'off'} | "
              f"{1e3 * r['time_offset_s']:+.3f} | {sig} | {r['ate_cm']:.2f} | {r['cpu_s']:.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
