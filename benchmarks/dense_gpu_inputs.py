"""Write the inputs of the GPU fusion check (``benchmarks/bench_dense_gpu.py``) for a run.

    python benchmarks/dense_gpu_inputs.py RUN_DIR OUT_DIR [--stride 1] [--voxel 0.05]

``OUT_DIR/inputs.npz``: SGBM depth maps (K, H, W) float16 [m] of every ``stride``-th keyframe,
their camera poses T_W_C (K, 4, 4), the intrinsics K and the dense config's numbers;
``OUT_DIR/cpu_reference.npz``: the Open3D CPU fusion of the same depths (mesh vertices, the
surface band of its TSDF, CPU time per keyframe), so a machine without Open3D can be compared.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--stride", type=int, default=1)
    ap.add_argument("--voxel", type=float, default=0.05)
    args = ap.parse_args()

    from vio.datasets.euroc import open_euroc
    from vio.dense import DenseConfig
    from vio.dense.mapping import _read_run, _matrices, volume_bounds
    from vio.dense.kernels import free_space_hits
    from vio.dense.tsdf_open3d import Open3DTSDF
    from vio.frontend.dense_depth import StereoDepth
    from vio.frontend.rectify import Rectifier

    cfg = DenseConfig(voxel_m=args.voxel)
    kfs, ds = _read_run(args.run_dir)
    seq = open_euroc(ds)
    rect = Rectifier(seq.rig)
    cam = rect.camera
    stereo = StereoDepth(cam, cfg.stereo)
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    sel = np.arange(0, len(kfs), args.stride)
    idx = np.searchsorted(seq.frame_t_ns, kfs.t_ns[sel])
    depths, kept = [], []
    for n, i in enumerate(idx):
        f = seq.frame(int(i))
        if f.right is None:  # a left-only keyframe has no stereo depth (as in build_dense_map)
            continue
        depths.append(stereo.depth(*rect.rectify_pair(f.left, f.right)))
        kept.append(sel[n])
    T_W_C = _matrices(kfs)[np.array(kept)] @ cam.T_B_Rl
    depths = np.stack(depths)
    origin, shape = volume_bounds(T_W_C, cam, max(cfg.integrate_max_depth_m, cfg.free_max_depth_m), cfg.voxel_m)
    args.out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out_dir / "inputs.npz", depth=depths.astype(np.float16), T_W_C=T_W_C, K=K,
                        origin=origin, shape=np.array(shape), voxel_m=cfg.voxel_m, trunc_m=cfg.trunc_m,
                        depth_max_m=cfg.integrate_max_depth_m, free_max_m=cfg.free_max_depth_m,
                        ray_stride=cfg.ray_stride_px, near_depth_m=cfg.near_depth_m, near_weight=cfg.near_weight,
                        mesh_min_weight=cfg.mesh_min_weight)
    d16 = depths.astype(np.float16).astype(np.float32)  # fuse exactly what the GPU gets
    o3 = Open3DTSDF(cfg.voxel_m, cfg.trunc_m, cfg.integrate_max_depth_m, cfg.near_depth_m, cfg.near_weight)
    hits = np.zeros(shape, np.int32)
    ms, ms_rays = [], []
    for z, T in zip(d16, T_W_C):
        c0 = time.process_time()
        o3.integrate(z, K, np.linalg.inv(T))
        c1 = time.process_time()
        free_space_hits(np, hits, origin, cfg.voxel_m, z, K, T, cfg.trunc_m, cfg.free_max_depth_m, cfg.ray_stride_px)
        c2 = time.process_time()
        ms.append(1e3 * (c1 - c0))
        ms_rays.append(1e3 * (c2 - c1))
    v, _ = o3.mesh(cfg.mesh_min_weight)
    t, w = o3.to_dense(origin, shape)
    band = np.flatnonzero(((w > 0) & (np.abs(t) < 1)).ravel())
    np.savez_compressed(args.out_dir / "cpu_reference.npz", vertices=v, band=band, tsdf=t.ravel()[band],
                        weight=w.ravel()[band], hits_sum=hits.sum(), ms_tsdf=np.array(ms), ms_rays=np.array(ms_rays))
    print(f"{len(depths)} keyframes; Open3D TSDF {np.median(ms):.1f} ms, rays {np.median(ms_rays):.1f} ms CPU per keyframe "
          f"(median); {len(v)} vertices")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
