"""``vio map RUN_DIR``: dense map of a run (SGBM depth at the keyframes fused into a TSDF), with
mesh, points, a map_server occupancy grid, a 3-D occupancy grid and a top-down picture."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("map", help="dense TSDF map, mesh and occupancy grid of a run",
                       description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("run_dir", type=Path, help="run folder of `vio run`")
    p.add_argument("--out", type=Path, default=None, help="output folder (default RUN_DIR/dense)")
    p.add_argument("--dataset", type=Path, default=None, help="the EuRoC folder (default: the one in stats.json)")
    p.add_argument("--voxel", type=float, default=None, metavar="M", help="TSDF voxel edge [m] (default dense.voxel_m)")
    p.add_argument("--device", choices=["cpu", "cuda", "numpy"], default=None,
                   help="TSDF integration: cpu (Open3D), cuda (CuPy), numpy (the CuPy code on the CPU)")
    p.add_argument("--config", type=Path, default=None, help="vio configuration YAML; its `dense:` section is used (see `vio config`)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from vio.datasets.trajectory_io import read_tum
    from vio.dense import Device, build_dense_map, write_dense_map
    from vio.dense.config import load_dense_config
    from vio.errors import ConfigError
    from vio.progress import progress_bar

    cfg = load_dense_config(args.config)
    if args.voxel is not None:
        if not args.voxel > 0:
            raise ConfigError(f"--voxel: must be > 0, got {args.voxel}")
        cfg = replace(cfg, voxel_m=args.voxel)
    if args.device is not None:
        cfg = replace(cfg, device=Device(args.device))
    bar = progress_bar(f"vio map {Path(args.run_dir).name}", unit="keyframe", quiet=args.quiet)

    def progress(done: int, total: int) -> None:
        bar.total = total
        bar.update(done - bar.n)

    try:
        result = build_dense_map(args.run_dir, args.dataset, cfg, progress)
    finally:
        bar.close()
    traj_path = Path(args.run_dir) / "trajectory.txt"
    traj = read_tum(traj_path) if traj_path.is_file() else None
    out = write_dense_map(args.out or Path(args.run_dir) / "dense", result, traj)
    s = result.stats
    print(f"{s['keyframes_fused']} keyframes fused ({s['device']}, {s['voxel_m'] * 100:g} cm voxels): "
          f"{s['mesh_vertices']} mesh vertices, depth {s['ms_depth_cpu_per_keyframe']:.0f} ms + fusion "
          f"{s['ms_fusion_cpu_per_keyframe']:.0f} ms CPU per keyframe; floor at z = {s['floor_z_m']:.2f} m")
    print(f"dense map written to {out}")
    return 0
