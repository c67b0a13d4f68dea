"""Benchmark: our ATE + RPE against evo on the same inputs, speed ratio in one run.

Run: ``python benchmarks/bench_eval.py [--no-evo-100k]`` (pins BLAS/OpenMP to one thread).
Cases: the shared V1_01 OpenVINS and KITTI 00 ORB pairs, and a synthetic 100k-pose
trajectory. Both sides do the same work: association, SE(3) Umeyama alignment,
ATE translation + rotation, RPE (1 frame and 1 m, consecutive) translation +
rotation. Ours additionally computes the 5 segment lengths. Also times the
plots + report folder for V1_01 and the 100k case.

``--processes [--run RUN_DIR]`` instead times what a user waits for: the
readers on 100k poses (TUM, EuRoC csv, KITTI), and whole processes, ``vio
eval --align se3 --delta 1 --delta-unit m --no-plots`` (with and without
``--no-segments``) against ``evo_ape tum
GT EST -a`` + ``evo_rpe tum GT EST -a --delta 1 --delta_unit m
--pairs_from_reference`` on a 100k-pose TUM pair, ``vio eval RUN_DIR`` with and
without its report against evo on the same files, and ``vio --help``. Each
figure is the minimum of ``--repeat`` runs, wall and CPU (user + system).
"""

from __future__ import annotations

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import copy  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import sys  # noqa: E402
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


def _best(fn, repeat: int) -> tuple[float, float]:
    """(min wall [s], min CPU [s]) of ``repeat`` calls of ``fn`` in this process."""
    walls, cpus = [], []
    for _ in range(repeat):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return min(walls), min(cpus)


def _best_process(cmd: list[str], repeat: int) -> tuple[float, float]:
    """(min wall [s], min CPU of the child, user + system [s]) of ``repeat`` runs of ``cmd``."""
    import resource
    import subprocess

    walls, cpus = [], []
    for _ in range(repeat):
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        w = time.perf_counter()
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        walls.append(time.perf_counter() - w)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpus.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return min(walls), min(cpus)


def _load() -> str:
    """The 1-minute load average: the machine may be shared, and load inflates even CPU time."""
    return f"(load {os.getloadavg()[0]:.1f})"


def processes(n: int, repeat: int, run_dir: Path | None) -> None:
    """Readers and whole processes, as a user runs them (see the module docstring)."""
    from vio.datasets.trajectory_io import read_euroc_csv, read_kitti, read_tum, write_euroc_csv, write_kitti, write_tum

    bindir = Path(sys.executable).parent
    vio_cmd, ape, rpe = str(bindir / "vio"), str(bindir / "evo_ape"), str(bindir / "evo_rpe")
    print(f"load average {os.getloadavg()[0]:.2f}; each figure: min of {repeat}, wall / CPU [s]")
    with tempfile.TemporaryDirectory() as d:
        d = Path(d)
        gt, est = synthetic(n)
        write_tum(d / "gt.txt", gt)
        write_tum(d / "est.txt", est)
        write_euroc_csv(d / "gt.csv", gt)
        write_kitti(d / "gt.kitti", gt, times_path=d / "times.txt")
        for name, fn in [("TUM", lambda: read_tum(d / "gt.txt")), ("EuRoC csv", lambda: read_euroc_csv(d / "gt.csv")),
                         ("KITTI", lambda: read_kitti(d / "gt.kitti")),
                         ("KITTI + times", lambda: read_kitti(d / "gt.kitti", d / "times.txt"))]:
            w, c = _best(fn, repeat)
            print(f"read {name:<20} {n:6d} poses   {w:7.3f} / {c:7.3f}   {_load()}")
        gt_s, est_s = str(d / "gt.txt"), str(d / "est.txt")
        cmd = [vio_cmd, "-q", "eval", "--gt", gt_s, "--est", est_s, "--align", "se3", "--delta", "1", "--delta-unit",
               "m", "--no-plots", "--out", str(d / "rep")]
        ours = _best_process(cmd, repeat)
        bare = _best_process(cmd + ["--no-segments"], repeat)
        evo_a = _best_process([ape, "tum", gt_s, est_s, "-a"], repeat)
        evo_r = _best_process([rpe, "tum", gt_s, est_s, "-a", "--delta", "1", "--delta_unit", "m",
                               "--pairs_from_reference"], repeat)
        evo_w, evo_c = evo_a[0] + evo_r[0], evo_a[1] + evo_r[1]
        print(f"vio eval --no-plots      {n:6d} poses   {ours[0]:7.3f} / {ours[1]:7.3f}   (+ 5 segment lengths) {_load()}")
        print(f"  ... --no-segments      {n:6d} poses   {bare[0]:7.3f} / {bare[1]:7.3f}   {_load()}")
        print(f"evo_ape + evo_rpe        {n:6d} poses   {evo_w:7.3f} / {evo_c:7.3f}   "
              f"(evo / vio: wall {evo_w / ours[0]:.1f}x, CPU {evo_c / ours[1]:.1f}x; "
              f"without segments {evo_w / bare[0]:.1f}x, {evo_c / bare[1]:.1f}x) {_load()}")
        if run_dir is not None:
            stats = json.loads((run_dir / "stats.json").read_text())
            gt_csv = Path(stats["dataset"]) / "mav0" / "state_groundtruth_estimate0" / "data.csv"
            n_run = sum(1 for line in (run_dir / "trajectory.txt").open() if not line.startswith("#"))
            base = [vio_cmd, "-q", "eval", str(run_dir), "--out", str(d / "rep_run")]
            for label, cmd in [("vio eval RUN --no-plots", base + ["--no-plots"]), ("vio eval RUN (report)", base),
                               ("evo_ape euroc -a", [ape, "euroc", str(gt_csv), str(run_dir / "trajectory.txt"), "-a"]),
                               ("evo_rpe euroc -a", [rpe, "euroc", str(gt_csv), str(run_dir / "trajectory.txt"), "-a",
                                                     "--delta", "1", "--delta_unit", "m", "--pairs_from_reference"])]:
                w, c = _best_process(cmd, repeat)
                print(f"{label:<24} {n_run:6d} poses   {w:7.3f} / {c:7.3f}   {_load()}")
    w, c = _best_process([vio_cmd, "--help"], repeat)
    print(f"vio --help                             {w:7.3f} / {c:7.3f}   {_load()}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--no-evo-100k", action="store_true", help="skip evo on the 100k case (slow)")
    ap.add_argument("-n", type=int, default=100_000, help="poses of the synthetic case")
    ap.add_argument("--processes", action="store_true", help="time readers and whole processes instead")
    ap.add_argument("--run", type=Path, default=None, metavar="RUN_DIR", help="with --processes: a `vio run` folder")
    ap.add_argument("--repeat", type=int, default=5, help="with --processes: runs per figure (the minimum is shown)")
    args = ap.parse_args()
    if args.processes:
        processes(args.n, args.repeat, args.run)
        return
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
