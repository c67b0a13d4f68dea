"""Dense map of a run: stereo depth at the keyframes fused along the final poses, then occupancy.

``build_dense_map`` reads a run folder (``keyframes.txt`` for the keyframe stamps,
``trajectory.txt`` for their final, loop-corrected poses, ``stats.json`` for the dataset),
re-reads each keyframe's stereo pair from the dataset by timestamp, rectifies it
(``vio.frontend.rectify``), computes SGBM depth (``vio.frontend.dense_depth``) and fuses it
into a TSDF: Open3D on the CPU, or the array kernels of :mod:`vio.dense.kernels` on CuPy
(``device: cuda``) or NumPy. All outputs are in the run's world frame W.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vio.dense.config import DenseConfig, Device
from vio.dense.occupancy import (OccupancyGrid2D, OccupancyGrid3D, classify, estimate_floor_z, footprint_mask,
                                  project_band)
from vio.errors import DatasetError, VioError
from vio.types import RectifiedStereoCamera, Trajectory


@dataclass(frozen=True)
class DenseMapResult:
    """Everything ``write_dense_map`` writes (world frame W, metres).

    Attributes:
        vertices: (V, 3) mesh vertices; triangles: (T, 3) int64 vertex indices.
        points: (M, 3) surface points.
        grid3d, grid2d: occupancy (see :mod:`vio.dense.occupancy`).
        T_W_B: (K, 4, 4) body poses of the fused keyframes; t_ns: (K,) their stamps [ns].
        stats: counts, timings (ms per keyframe), volume size, device.
    """

    vertices: np.ndarray
    triangles: np.ndarray
    points: np.ndarray
    grid3d: OccupancyGrid3D
    grid2d: OccupancyGrid2D
    T_W_B: np.ndarray
    t_ns: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)


def _read_run(run_dir: Path) -> tuple[Trajectory, Path | None]:
    """Keyframe stamps with their final poses, and the dataset path recorded in stats.json."""
    from vio.datasets.trajectory_io import read_tum

    kf_path = run_dir / "keyframes.txt"
    if not run_dir.is_dir():
        raise VioError(f"{run_dir}: run folder not found")
    if not kf_path.is_file():
        raise DatasetError(kf_path, "not found (is this a 'vio run' folder?)")
    kfs = read_tum(kf_path)
    if len(kfs) == 0:
        raise DatasetError(kf_path, "no keyframes")
    traj_path = run_dir / "trajectory.txt"
    if traj_path.is_file():
        traj = read_tum(traj_path)
        j = np.clip(np.searchsorted(traj.t_ns, kfs.t_ns), 0, max(len(traj) - 1, 0))
        same = len(traj) > 0
        same = same and bool(np.all(traj.t_ns[j] == kfs.t_ns))
        if same:  # the final (loop-corrected) poses at the keyframe stamps
            kfs = Trajectory(kfs.t_ns, traj.p_W_X[j], traj.R_W_X[j])
    dataset = None
    stats_path = run_dir / "stats.json"
    if stats_path.is_file():
        try:
            dataset = json.loads(stats_path.read_text(encoding="utf-8")).get("dataset")
        except json.JSONDecodeError as err:
            raise DatasetError(stats_path, f"not valid JSON ({err.msg})", row=err.lineno) from None
    return kfs, (Path(dataset) if dataset else None)


def _body_path(run_dir: Path, poses: Trajectory | None, keyframes: Trajectory, t0_ns: int, t1_ns: int) -> np.ndarray:
    """(N, 3) body positions [m] in W between the first and last fused keyframe, in time order: the given
    poses, else the run's trajectory.txt (every frame), else the keyframes."""
    from vio.datasets.trajectory_io import read_tum

    path = poses
    if path is None:
        traj_path = run_dir / "trajectory.txt"
        path = read_tum(traj_path) if traj_path.is_file() else keyframes
    sel = (path.t_ns >= t0_ns) & (path.t_ns <= t1_ns)
    return path.p_W_X[sel]


def _matrices(traj: Trajectory) -> np.ndarray:
    T = np.tile(np.eye(4), (len(traj), 1, 1))
    T[:, :3, :3] = traj.R_W_X
    T[:, :3, 3] = traj.p_W_X
    return T


def volume_bounds(T_W_C: np.ndarray, camera: RectifiedStereoCamera, depth_m: float,
                  voxel_m: float) -> tuple[np.ndarray, tuple[int, int, int]]:
    """Lattice origin index (3,) and shape of the box holding every camera frustum up to ``depth_m``."""
    w, h = camera.width - 1, camera.height - 1
    corners = np.array([[(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0]
                        for u in (0, w) for v in (0, h)]) * depth_m
    pts = np.concatenate([T_W_C[:, None, :3, 3], np.einsum("kij,nj->kni", T_W_C[:, :3, :3], corners)
                          + T_W_C[:, None, :3, 3]], axis=1).reshape(-1, 3)
    lo = np.floor(pts.min(0) / voxel_m).astype(np.int64) - 1
    hi = np.ceil(pts.max(0) / voxel_m).astype(np.int64) + 1
    return lo, tuple(int(n) for n in hi - lo + 1)


class _ArrayBackend:
    """Dense volume on NumPy or CuPy updated by :mod:`vio.dense.kernels`."""

    def __init__(self, xp: Any, origin: np.ndarray, shape: tuple[int, int, int], cfg: DenseConfig) -> None:
        self.xp, self.origin, self.cfg = xp, origin, cfg
        self.tsdf = xp.ones(shape, xp.float32)
        self.weight = xp.zeros(shape, xp.float32)
        self.hits = xp.zeros(shape, xp.int32)

    def integrate(self, depth: np.ndarray, K: np.ndarray, T_W_C: np.ndarray) -> None:
        from vio.dense.kernels import free_space_hits, tsdf_update

        xp, cfg = self.xp, self.cfg
        d = xp.asarray(depth)
        tsdf_update(xp, self.tsdf, self.weight, self.origin, cfg.voxel_m, d, K, np.linalg.inv(T_W_C),
                    cfg.trunc_m, cfg.integrate_max_depth_m, cfg.near_depth_m, cfg.near_weight)
        free_space_hits(xp, self.hits, self.origin, cfg.voxel_m, d, K, T_W_C, cfg.trunc_m,
                        cfg.free_max_depth_m, cfg.ray_stride_px)

    def synchronize(self) -> None:
        if self.xp is not np:
            self.xp.cuda.Device().synchronize()

    def dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        get = (lambda a: a) if self.xp is np else (lambda a: a.get())
        return get(self.tsdf), get(self.weight), get(self.hits)


class _Open3DBackend:
    """Open3D VoxelBlockGrid TSDF plus the NumPy free-space ray count."""

    def __init__(self, origin: np.ndarray, shape: tuple[int, int, int], cfg: DenseConfig) -> None:
        from vio.dense.tsdf_open3d import Open3DTSDF

        self.origin, self.shape, self.cfg = origin, shape, cfg
        self.tsdf = Open3DTSDF(cfg.voxel_m, cfg.trunc_m, cfg.integrate_max_depth_m, cfg.near_depth_m,
                               cfg.near_weight)
        self.hits = np.zeros(shape, np.int32)

    def integrate(self, depth: np.ndarray, K: np.ndarray, T_W_C: np.ndarray) -> None:
        from vio.dense.kernels import free_space_hits

        cfg = self.cfg
        self.tsdf.integrate(depth, K, np.linalg.inv(T_W_C))
        free_space_hits(np, self.hits, self.origin, cfg.voxel_m, depth, K, T_W_C, cfg.trunc_m,
                        cfg.free_max_depth_m, cfg.ray_stride_px)

    def synchronize(self) -> None:
        pass

    def dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t, w = self.tsdf.to_dense(self.origin, self.shape)
        return t, w, self.hits


def _backend(cfg: DenseConfig, origin: np.ndarray, shape: tuple[int, int, int]) -> Any:
    if cfg.device is Device.CPU:
        return _Open3DBackend(origin, shape, cfg)
    if cfg.device is Device.NUMPY:
        return _ArrayBackend(np, origin, shape, cfg)
    try:
        import cupy
    except ImportError:
        raise VioError("dense.device cuda needs CuPy and a CUDA GPU: pip install cupy-cuda12x") from None
    try:
        cupy.cuda.runtime.getDeviceCount()
    except cupy.cuda.runtime.CUDARuntimeError as err:
        raise VioError(f"dense.device cuda: no usable CUDA device ({err})") from None
    return _ArrayBackend(cupy, origin, shape, cfg)


def build_dense_map(run_dir: str | Path, dataset: str | Path | None = None, cfg: DenseConfig = DenseConfig(),
                    progress: Callable[[int, int], None] | None = None,
                    poses: Trajectory | None = None) -> DenseMapResult:
    """Fuse the keyframes of the run at ``run_dir`` into a dense map.

    Args:
        dataset: the EuRoC folder (None: the path in the run's stats.json).
        cfg: dense parameters.
        progress: called with (keyframes done, total).
        poses: body poses to fuse along instead of the run's (e.g. ground truth, or the estimate
            aligned to it for scoring); must hold every fused keyframe stamp.
    """
    from vio.datasets.euroc import open_euroc
    from vio.frontend.dense_depth import StereoDepth
    from vio.frontend.rectify import Rectifier

    run_dir = Path(run_dir)
    kfs, recorded = _read_run(run_dir)
    ds = Path(dataset) if dataset is not None else recorded
    if ds is None:
        raise DatasetError(run_dir / "stats.json", "no 'dataset' recorded; pass the dataset folder")
    seq = open_euroc(ds)
    sel = np.arange(0, len(kfs), cfg.keyframe_stride)
    t_ns = kfs.t_ns[sel]
    T_W_B = _matrices(kfs)[sel]
    if poses is not None:
        j = np.clip(np.searchsorted(poses.t_ns, t_ns), 0, len(poses) - 1)
        if not np.all(poses.t_ns[j] == t_ns):
            raise VioError("dense map: the given poses do not hold every keyframe stamp")
        T_W_B = _matrices(poses)[j]
    idx = np.clip(np.searchsorted(seq.frame_t_ns, t_ns), 0, len(seq) - 1)
    missing = np.flatnonzero(seq.frame_t_ns[idx] != t_ns)
    if len(missing):
        raise DatasetError(seq.mav0 / "cam0" / "data.csv",
                           f"no stereo frame at keyframe stamp {int(t_ns[missing[0]])} ns of {run_dir / 'keyframes.txt'}")
    rect = Rectifier(seq.rig)
    cam = rect.camera
    stereo = StereoDepth(cam, cfg.stereo)
    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
    T_W_C = T_W_B @ cam.T_B_Rl
    origin, shape = volume_bounds(T_W_C, cam, max(cfg.integrate_max_depth_m, cfg.free_max_depth_m), cfg.voxel_m)
    backend = _backend(cfg, origin, shape)
    ms_depth, ms_fuse, ms_fuse_wall = [], [], []
    valid = []
    for n, (i, T) in enumerate(zip(idx, T_W_C)):
        frame = seq.frame(int(i))
        if frame.right is None:  # a left-only frame made a keyframe by the backend's time-gap rule: no stereo
            continue
        left, right = rect.rectify_pair(frame.left, frame.right)
        c0 = time.process_time()
        depth = stereo.depth(left, right)
        c1 = time.process_time()
        w0 = time.perf_counter()
        backend.integrate(depth, K, T)
        backend.synchronize()
        w1 = time.perf_counter()
        c2 = time.process_time()
        ms_depth.append(1e3 * (c1 - c0))
        ms_fuse.append(1e3 * (c2 - c1))
        ms_fuse_wall.append(1e3 * (w1 - w0))
        valid.append(float((depth > 0).mean()))
        if progress is not None:
            progress(n + 1, len(idx))
    tsdf, weight, hits = backend.dense()
    path = _body_path(run_dir, poses, kfs, int(t_ns[0]), int(t_ns[-1]))
    foot = footprint_mask(path, origin, shape, cfg.voxel_m, cfg.footprint_radius_m)
    grid3d = classify(tsdf, weight, hits, origin, cfg.voxel_m, cfg.occupied_min_weight, cfg.free_min_hits,
                      footprint=foot)
    floor = cfg.floor_z_m if cfg.floor_z_m is not None else estimate_floor_z(grid3d)
    grid2d = project_band(grid3d, floor, cfg.band_min_m, cfg.band_max_m)
    c0 = time.process_time()
    if cfg.device is Device.CPU:
        vertices, triangles = backend.tsdf.mesh(cfg.mesh_min_weight)
        points = backend.tsdf.points(cfg.mesh_min_weight)
        blocks = backend.tsdf.block_count()
    else:
        from vio.dense.tsdf_open3d import mesh_from_dense, points_from_dense

        vertices, triangles = mesh_from_dense(tsdf, weight, origin, cfg.voxel_m, cfg.mesh_min_weight)
        points = points_from_dense(tsdf, weight, origin, cfg.voxel_m, cfg.mesh_min_weight)
        blocks = None
    ms_mesh = 1e3 * (time.process_time() - c0)
    stats = {
        "device": cfg.device.value,
        "keyframes_fused": int(len(idx)),
        "voxel_m": cfg.voxel_m,
        "trunc_m": cfg.trunc_m,
        "volume_shape": list(shape),
        "volume_origin_m": (origin * cfg.voxel_m).tolist(),
        "blocks_allocated": blocks,
        "valid_depth_fraction_mean": float(np.mean(valid)) if valid else 0.0,
        "ms_depth_cpu_per_keyframe": float(np.mean(ms_depth)) if ms_depth else 0.0,
        "ms_fusion_cpu_per_keyframe": float(np.mean(ms_fuse)) if ms_fuse else 0.0,
        "ms_fusion_wall_per_keyframe": float(np.mean(ms_fuse_wall)) if ms_fuse_wall else 0.0,
        "ms_mesh_cpu": ms_mesh,
        "mesh_vertices": int(len(vertices)),
        "mesh_triangles": int(len(triangles)),
        "floor_z_m": float(floor),
        "floor_estimated": cfg.floor_z_m is None,
        "occupied_voxels": int((grid3d.labels == 1).sum()),
        "free_voxels": int((grid3d.labels == 0).sum()),
        "footprint_voxels": int(foot.sum()),
        "dataset": str(Path(ds).resolve()),
        "thresholds": [cfg.occupied_thresh, cfg.free_thresh],
    }
    return DenseMapResult(vertices, triangles, points, grid3d, grid2d, T_W_B, t_ns, stats)


def write_dense_map(out_dir: str | Path, result: DenseMapResult, trajectory: Trajectory | None = None) -> Path:
    """Write ``mesh.ply``, ``points.ply``, ``map.pgm`` + ``map.yaml``, ``occupancy.npz``, ``occupancy.png``
    and ``dense.json`` into ``out_dir`` (atomically); ``trajectory`` is drawn on the picture."""
    from vio.dense.occupancy import plot_grid, write_map_server, write_occupancy_npz
    from vio.dense.tsdf_open3d import _o3d
    from vio.fsutil import atomic_output_dir

    o3d, _ = _o3d()
    out_dir = Path(out_dir)
    cfg_thresh = result.stats.get("thresholds", (0.65, 0.196))
    with atomic_output_dir(out_dir) as tmp:
        mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(result.vertices),
                                         o3d.utility.Vector3iVector(result.triangles.astype(np.int32)))
        mesh.compute_vertex_normals()
        if not o3d.io.write_triangle_mesh(str(tmp / "mesh.ply"), mesh):
            raise VioError(f"{out_dir / 'mesh.ply'}: cannot write")
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(result.points))
        if not o3d.io.write_point_cloud(str(tmp / "points.ply"), pcd):
            raise VioError(f"{out_dir / 'points.ply'}: cannot write")
        write_map_server(tmp, result.grid2d, float(cfg_thresh[0]), float(cfg_thresh[1]))
        write_occupancy_npz(tmp / "occupancy.npz", result.grid3d, result.grid2d.floor_z_m)
        traj_xy = trajectory.p_W_X[:, :2] if trajectory is not None and len(trajectory) else None
        plot_grid(tmp / "occupancy.png", result.grid2d, traj_xy, result.T_W_B[:, :2, 3])
        (tmp / "dense.json").write_text(json.dumps(result.stats, indent=2) + "\n", encoding="utf-8")
    return out_dir
