"""Dense-map benchmark: accuracy, completeness, floor-plan IoU and fusion cost on a synthetic run.

    python benchmarks/bench_dense.py [--sequence synth-60 | --dataset DIR] [--run RUN_DIR]
                                     [--voxel 0.05] [--device cpu] [--out bench_dense]

Fuses the run's keyframes twice, both in the ground-truth world frame: along the estimated poses
SE3-aligned to the ground truth (the trajectory's own alignment), and along the ground-truth
poses; scores each mesh against the exact scene (``scene_mesh.ply``, else the room and boxes
of ``synth.json``) with :mod:`vio.eval.dense`. Times are CPU time (``time.process_time``) per
keyframe; run it under ``taskset -c 0`` for one core. Nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np


def _truth(dataset: Path) -> tuple[np.ndarray, dict]:
    """True triangles (T, 3, 3) in the ground-truth world frame and synth.json."""
    from vio.datasets.scene import Box
    from vio.datasets.scene_mesh import box_room_mesh

    info = json.loads((dataset / "synth.json").read_text())
    boxes = tuple(Box(tuple(b["lo"]), tuple(b["hi"])) for b in info["boxes"])
    V, T = box_room_mesh(np.array(info["room_lo"]), np.array(info["room_hi"]), boxes)
    return V[T], info


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sequence", default="synth-60", help="a `vio bench` synthetic sequence name (cached)")
    ap.add_argument("--dataset", type=Path, default=None, help="a synthetic EuRoC folder instead of --sequence")
    ap.add_argument("--run", type=Path, default=None, help="an existing run folder of that dataset")
    ap.add_argument("--voxel", type=float, default=0.05)
    ap.add_argument("--device", default="cpu", choices=["cpu", "cuda", "numpy"])
    ap.add_argument("--out", type=Path, default=Path("bench_dense"))
    ap.add_argument("--gt-only", action="store_true", help="only the ground-truth-pose map")
    ap.add_argument("--config", type=Path, default=None, help="YAML with a `dense:` section")
    args = ap.parse_args()

    from vio.dense import Device, build_dense_map, write_dense_map
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.align import align
    from vio.eval.config import Alignment, EvalConfig
    from scipy.spatial import cKDTree

    from vio.eval.dense import floor_plan, observed_cells, sample_surface, score_dense_map, visible
    from vio.eval.evaluate import associate_trajectories
    from vio.frontend.rectify import Rectifier
    from vio.trajectory import interpolate

    if args.dataset is None:
        from vio.sequences import SEQUENCES, synth_cached

        seq = SEQUENCES[args.sequence]
        dataset = synth_cached(seq.seconds, seq.seed, loop=seq.loop)
    else:
        dataset = args.dataset
    args.out.mkdir(parents=True, exist_ok=True)
    run_dir = args.run or args.out / "run"
    if not (run_dir / "keyframes.txt").is_file():
        subprocess.run([sys.executable, "-m", "vio", "-q", "run", str(dataset), "--out", str(run_dir)], check=True)
    tri, info = _truth(Path(dataset))
    seqd = open_euroc(dataset)
    gt = seqd.ground_truth
    cam = Rectifier(seqd.rig).camera
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    from vio.dense.config import load_dense_config

    cfg = replace(load_dense_config(args.config), voxel_m=args.voxel, device=Device(args.device))
    kfs = read_tum(run_dir / "keyframes.txt")
    est = read_tum(run_dir / "trajectory.txt")
    assoc = associate_trajectories(gt, est, EvalConfig())
    al = align(gt.subset(assoc.i_gt), est.subset(assoc.j_est), Alignment.SE3)
    variants = {"gt_poses": interpolate(gt, kfs.t_ns)}
    if not args.gt_only:
        variants = {"estimated_se3": al.apply(est)} | variants
    rows = {}
    for name, poses in variants.items():
        t0 = time.process_time()
        # along the true poses the floor is the room's (semi-real rooms do not start at z = 0)
        floor = float(info["room_lo"][2]) if name == "gt_poses" else None
        res = build_dense_map(run_dir, dataset, replace(cfg, floor_z_m=floor), poses=poses)
        total = time.process_time() - t0
        write_dense_map(args.out / name, res, poses)
        T_true = interpolate(gt, res.t_ns).matrices() @ cam.T_B_Rl
        g = res.grid2d
        true_labels = floor_plan(np.array(info["room_lo"]), np.array(info["room_hi"]),
                                 [(np.array(b["lo"]), np.array(b["hi"])) for b in info["boxes"]],
                                 g.origin_xy_m, g.resolution_m, g.labels.shape, g.band_m)
        size = (cam.width, cam.height)
        T_LR = np.eye(4)
        T_LR[0, 3] = cam.baseline_m  # rectified right camera in the rectified left one
        obs = observed_cells(true_labels, g.origin_xy_m, g.resolution_m, g.band_m, tri, T_true, K, size,
                             (cfg.stereo.min_depth_m, cfg.free_max_depth_m), T_C_C1=T_LR)
        score = score_dense_map(res.vertices, tri, T_W_C=T_true, K=K, size=size,
                                depth_range_m=(cfg.stereo.min_depth_m, cfg.integrate_max_depth_m),
                                grid_labels=g.labels, true_labels=true_labels, tolerance_m=2 * cfg.voxel_m,
                                T_C_C1=T_LR, observed=obs)
        # the same completeness with a point counted seen when the left camera alone sees it
        pts = sample_surface(tri, 20000, np.random.default_rng(0))
        left = visible(pts, tri, T_true, K, size, cfg.stereo.min_depth_m, cfg.integrate_max_depth_m)
        near = cKDTree(res.vertices).query(pts[left], distance_upper_bound=2 * cfg.voxel_m)[0]
        rows[name] = score.as_dict() | {"completeness_left_only": float(np.isfinite(near).mean())} | {
            k: res.stats[k] for k in (
            "keyframes_fused", "ms_depth_cpu_per_keyframe", "ms_fusion_cpu_per_keyframe", "ms_fusion_wall_per_keyframe",
            "ms_mesh_cpu", "volume_shape", "blocks_allocated", "floor_z_m")} | {"total_cpu_s": total}
        print(name, json.dumps(rows[name]), flush=True)
    out = {"dataset": str(dataset), "run": str(run_dir), "voxel_m": args.voxel, "device": args.device,
           "ate_alignment": {"R": al.rotation.tolist(), "t": al.translation.tolist()}, "results": rows}
    (args.out / "bench_dense.json").write_text(json.dumps(out, indent=2) + "\n")
    print(f"{'map':15s} {'mean cm':>8s} {'p95 cm':>7s} {'complete':>8s} {'(left)':>6s} {'free IoU':>8s} {'(seen)':>6s} "
          f"{'occ P/R':>11s} {'fuse ms':>8s} {'depth ms':>8s}")
    for name, r in rows.items():
        print(f"{name:15s} {100 * r['mean_distance_m']:8.2f} {100 * r['p95_distance_m']:7.2f} {r['completeness']:8.3f} "
              f"{r['completeness_left_only']:6.3f} {r['free_iou']:8.3f} {r['free_iou_observed']:6.3f} "
              f"{r['occupied_precision']:5.2f}/{r['occupied_recall']:4.2f} "
              f"{r['ms_fusion_cpu_per_keyframe']:8.1f} {r['ms_depth_cpu_per_keyframe']:8.1f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
