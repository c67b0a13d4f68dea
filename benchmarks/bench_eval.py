"""Benchmark: our ATE + RPE against evo on the same inputs, speed ratio in one run.

Run: ``python benchmarks/bench_eval.py [--no-evo-100k]`` (pins BLAS/OpenMP to one thread).
Cases: the shared V1_01 OpenVINS and KITTI 00 ORB pairs, and a synthetic 100k-pose
trajectory. Both sides do the same work: association, SE(3) Umeyama alignment,
ATE translation + rotation, RPE (1 frame and 1 m, consecutive) translation +
rotation. Ours additionally computes the 5 segment lengths. Also times the
plots + report folder for V1_01 and the 100k case.
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import logging  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial.transform import Rotation  # noqa: E402

from vio.datasets.trajectory_io import read_trajectory  # noqa: E402
from vio.eval.config import Alignment, DeltaUnit, EvalConfig, RpeSpec  # noqa: E402
from vio.eval.evaluate import evaluate  # noqa: E402
from vio.eval.report import write_report  # noqa: E402
from vio.types import Trajectory  # noqa: E402

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data" / "reference_trajectories"
SPECS = (RpeSpec(1, DeltaUnit.FRAMES), RpeSpec(1.0, DeltaUnit.METRES))


def synthetic(n: int, seed: int = 0) -> tuple[Trajectory, Trajectory]:
    """A 100 Hz wiggly 3-D path and a noisy, rotated, shifted estimate of it."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 60 * np.pi, n)
    p = np.column_stack([20 * np.cos(s / 7) + np.cos(s), 15 * np.sin(s / 7) + np.sin(s), 2 + np.sin(s / 3)])
    R = Rotation.from_rotvec(np.column_stack([0.1 * np.sin(s), 0.1 * np.cos(2 * s), s / 7])).as_matrix()
    t = 1_400_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    gt = Trajectory(t, p, R)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec([0.05, -0.02, 1.0]).as_matrix()
    T[:3, 3] = [3, -1, 0.5]
    noisy = Trajectory(t, p + 0.05 * rng.standard_normal((n, 3)),
                       R @ Rotation.from_rotvec(0.01 * rng.standard_normal((n, 3))).as_matrix())
    return gt, noisy.transformed(T)


def _to_evo(tr: Trajectory):
    from evo.core.trajectory import PoseTrajectory3D

    return PoseTrajectory3D(tr.p_W_X.copy(), tr.quat_wxyz(), tr.t_ns.astype(np.float64) * 1e-9)


def ours(gt: Trajectory, est: Trajectory) -> tuple[float, dict]:
    cfg = EvalConfig(align=Alignment.SE3, rpe=SPECS)
    t0 = time.perf_counter()
    res = evaluate(gt, est, cfg)
    dt = time.perf_counter() - t0
    out = {"ate": res.ate_stats()["rmse"], "ate_rot": res.ate_rot_stats()["rmse"]}
    for r in res.rpe:
        out[f"rpe {r.spec.label}"] = float(np.sqrt(np.mean(r.trans_m**2)))
        out[f"rpe {r.spec.label} rot"] = float(np.sqrt(np.mean(r.rot_deg**2)))
    return dt, out | {"_res": res}


def evo_side(gt_e, est_e, kitti: bool = False) -> tuple[float, dict]:
    from evo import main_ape, main_rpe
    from evo.core import metrics, sync

    t0 = time.perf_counter()
    if not kitti:
        gt_e, est_e = sync.associate_trajectories(gt_e, est_e, max_diff=0.01)
    out = {}
    for key, rel in [("ate", metrics.PoseRelation.translation_part), ("ate_rot", metrics.PoseRelation.rotation_angle_deg)]:
        out[key] = main_ape.ape(copy.deepcopy(gt_e), copy.deepcopy(est_e), rel, align=True).stats["rmse"]
    for spec, unit in [(SPECS[0], metrics.Unit.frames), (SPECS[1], metrics.Unit.meters)]:
        for suffix, rel in [("", metrics.PoseRelation.translation_part), (" rot", metrics.PoseRelation.rotation_angle_deg)]:
            r = main_rpe.rpe(copy.deepcopy(gt_e), copy.deepcopy(est_e), rel, delta=spec.delta, delta_unit=unit,
                             align=True, pairs_from_reference=True)
            out[f"rpe {spec.label}{suffix}"] = r.stats["rmse"]
    return time.perf_counter() - t0, out


def _report_time(res) -> float:
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        write_report(res, Path(d) / "rep")
        return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-evo-100k", action="store_true", help="skip evo on the 100k case (slow)")
    ap.add_argument("-n", type=int, default=100_000, help="poses of the synthetic case")
    args = ap.parse_args()
    logging.getLogger("evo").setLevel(logging.ERROR)
    logging.getLogger("vio").setLevel(logging.ERROR)
    from evo.tools import file_interface as fi

    cases = []
    gt = read_trajectory(SHARED / "V1_01_groundtruth_tum.txt")
    est = read_trajectory(SHARED / "V1_01_openvins_tum.txt")
    cases.append(("V1_01 OpenVINS", gt, est, lambda: (fi.read_tum_trajectory_file(str(SHARED / "V1_01_groundtruth_tum.txt")),
                                                     fi.read_tum_trajectory_file(str(SHARED / "V1_01_openvins_tum.txt"))), False))
    gk = read_trajectory(SHARED / "kitti00_groundtruth.txt")
    ek = read_trajectory(SHARED / "kitti00_orb.txt")
    cases.append(("KITTI 00 ORB", gk, ek, lambda: (fi.read_kitti_poses_file(str(SHARED / "kitti00_groundtruth.txt")),
                                                  fi.read_kitti_poses_file(str(SHARED / "kitti00_orb.txt"))), True))
    gs, es = synthetic(args.n)
    cases.append((f"synthetic {args.n // 1000}k", gs, es, None if args.no_evo_100k else (lambda: (_to_evo(gs), _to_evo(es))), False))

    print(f"{'case':<16} {'poses':>7} {'ours [s]':>9} {'evo [s]':>9} {'ratio':>7} {'max rel diff':>13} {'report [s]':>10}")
    for name, g, e, evo_load, kitti in cases:
        ours(g, e)  # warm-up (imports, caches)
        t_ours, o = ours(g, e)
        t_rep = _report_time(o["_res"]) if name != "KITTI 00 ORB" else float("nan")
        if evo_load is None:
            print(f"{name:<16} {len(e):7d} {t_ours:9.3f} {'skipped':>9}")
            continue
        ge, ee = evo_load()
        t_evo, ev = evo_side(ge, ee, kitti)
        diff = max(abs(o[k] - ev[k]) / abs(ev[k]) for k in ev)
        print(f"{name:<16} {len(e):7d} {t_ours:9.3f} {t_evo:9.3f} {t_evo / t_ours:6.0f}x {diff:13.1e} {t_rep:10.2f}")
        if name.startswith("V1_01"):
            res_se3 = o["_res"]
            sim3 = evaluate(g, e, EvalConfig(align=Alignment.SIM3, rpe=SPECS))
            posyaw = evaluate(g, e, EvalConfig(align=Alignment.POSYAW, rpe=SPECS))
            v101 = (res_se3, sim3, posyaw, o, ev)
    res_se3, sim3, posyaw, o, ev = v101
    print("\nV1_01 OpenVINS vs ground truth (evo 1.38.1 numbers reproduced):")
    print(f"  ATE rmse se3 {res_se3.ate_stats()['rmse']:.6f} m, sim3 {sim3.ate_stats()['rmse']:.6f} m "
          f"(scale {sim3.alignment.scale:.6f}), posyaw {posyaw.ate_stats()['rmse']:.6f} m (no evo equivalent)")
    for k in ev:
        print(f"  {k:<22} ours {o[k]:.9f}  evo {ev[k]:.9f}")


if __name__ == "__main__":
    main()
