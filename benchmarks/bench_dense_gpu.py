"""GPU (CuPy) TSDF fusion: time per keyframe and agreement with the Open3D CPU fusion.

    python benchmarks/bench_dense_gpu.py INPUT_DIR OUT_DIR

``INPUT_DIR`` holds ``inputs.npz`` and ``cpu_reference.npz`` of ``benchmarks/dense_gpu_inputs.py``
(so the GPU machine needs neither the dataset nor Open3D). Fuses every depth map with the array
kernels of ``vio.dense.kernels`` on CuPy (after a warm-up pass), timing each keyframe with CUDA
events; compares the fused TSDF with the CPU reference on the reference's surface band and meshes
it with scikit-image's marching cubes (vertices returned for the surface comparison on the CPU
side). Also times the same kernels on NumPy on a few keyframes. Writes ``OUT_DIR/gpu_result.npz``
and ``OUT_DIR/gpu_timing.json``. Nothing here asserts a time.
"""

from __future__ import annotations

import importlib.util
import json
import sys
import time
from pathlib import Path

import numpy as np


def _import_vio(root: Path) -> None:
    """Make ``vio.frontend`` etc. importable from a plain checkout (no install needed)."""
    sys.path.insert(0, str(root))
    import vio

    for name, folder in (("frontend", "frontend"), ("datasets", "datasets"), ("eval", "eval")):
        full = f"vio.{name}"
        if full in sys.modules:
            continue
        spec = importlib.util.spec_from_file_location(full, root / folder / "__init__.py",
                                                      submodule_search_locations=[str(root / folder)])
        mod = importlib.util.module_from_spec(spec)
        sys.modules[full] = mod
        spec.loader.exec_module(mod)
        setattr(vio, name, mod)


def _fuse(xp, inp: dict, depth: np.ndarray, events: bool) -> tuple[object, object, object, list, list]:
    from vio.dense.kernels import free_space_hits, tsdf_update

    shape = tuple(int(n) for n in inp["shape"])
    origin = inp["origin"]
    tsdf = xp.ones(shape, xp.float32)
    weight = xp.zeros(shape, xp.float32)
    hits = xp.zeros(shape, xp.int32)
    ms_tsdf, ms_all = [], []
    vox, trunc = float(inp["voxel_m"]), float(inp["trunc_m"])
    for z, T in zip(depth, inp["T_W_C"]):
        if events:
            e0, e1, e2 = (xp.cuda.Event() for _ in range(3))
            e0.record()
        else:
            c0 = time.process_time()
        d = xp.asarray(z)
        tsdf_update(xp, tsdf, weight, origin, vox, d, inp["K"], np.linalg.inv(T), trunc, float(inp["depth_max_m"]),
                    float(inp.get("near_depth_m", 0.0)), float(inp.get("near_weight", 1.0)))
        if events:
            e1.record()
        else:
            c1 = time.process_time()
        free_space_hits(xp, hits, origin, vox, d, inp["K"], T, trunc, float(inp["free_max_m"]), int(inp["ray_stride"]))
        if events:
            e2.record()
            e2.synchronize()
            ms_tsdf.append(xp.cuda.get_elapsed_time(e0, e1))
            ms_all.append(xp.cuda.get_elapsed_time(e0, e2))
        else:
            c2 = time.process_time()
            ms_tsdf.append(1e3 * (c1 - c0))
            ms_all.append(1e3 * (c2 - c0))
    return tsdf, weight, hits, ms_tsdf, ms_all


def _mesh_agreement(gpu_v: np.ndarray, cpu_v: np.ndarray, voxel_m: float) -> dict:
    """Nearest-vertex distances [m] between the GPU (scikit-image) and CPU (Open3D) meshes, both ways.

    Both meshes have about one vertex per voxel edge crossed by the surface, so a surface within one
    voxel of the other mesh puts its vertices within about one voxel of the other's vertices."""
    from scipy.spatial import cKDTree

    if len(gpu_v) == 0 or len(cpu_v) == 0:
        return {}
    d_gc = cKDTree(cpu_v).query(gpu_v)[0]
    d_cg = cKDTree(gpu_v).query(cpu_v)[0]
    return {
        "mesh_gpu_to_cpu_median_m": float(np.median(d_gc)),
        "mesh_gpu_to_cpu_p95_m": float(np.percentile(d_gc, 95)),
        "mesh_gpu_within_1_voxel_of_cpu": float(np.mean(d_gc <= voxel_m)),
        "mesh_cpu_to_gpu_median_m": float(np.median(d_cg)),
        "mesh_cpu_to_gpu_p95_m": float(np.percentile(d_cg, 95)),
        "mesh_cpu_within_1_voxel_of_gpu": float(np.mean(d_cg <= voxel_m)),
    }


def main() -> int:
    src, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    _import_vio(Path(__file__).resolve().parents[1])
    import cupy as cp

    inp = dict(np.load(src / "inputs.npz"))
    ref = np.load(src / "cpu_reference.npz")
    depth = inp["depth"].astype(np.float32)
    dev = cp.cuda.runtime.getDeviceProperties(0)["name"].decode()
    _fuse(cp, inp, depth[:8], events=True)  # warm-up: kernel compilation, memory pool
    runs = [_fuse(cp, inp, depth, events=True) for _ in range(2)]
    tsdf, weight, hits, ms_tsdf, ms_all = runs[-1]
    np_t = _fuse(np, inp, depth[:6], events=False)
    band = ref["band"]
    t_band = tsdf.ravel()[cp.asarray(band)].get()
    w_band = weight.ravel()[cp.asarray(band)].get()
    same_w = w_band == ref["weight"]
    err = np.abs(t_band - ref["tsdf"])[same_w]
    t_host, w_host = tsdf.get(), weight.get()
    try:
        from skimage.measure import marching_cubes
    except ImportError:  # a dry run without scikit-image: no mesh
        marching_cubes = None
    c0 = time.perf_counter()
    verts = np.zeros((0, 3))
    if marching_cubes is not None:
        verts, _, _, _ = marching_cubes(t_host, 0.0, mask=w_host >= float(inp.get("mesh_min_weight", 2.0)))
        verts = (verts + inp["origin"]) * float(inp["voxel_m"])
    ms_mc = 1e3 * (time.perf_counter() - c0)
    agree = _mesh_agreement(verts, ref["vertices"], float(inp["voxel_m"]))
    # the array TSDF through the wiring layer's CuPy backend, on a few keyframes, equals the kernel loop
    from vio.dense.config import DenseConfig
    from vio.dense.mapping import _ArrayBackend

    cfg = DenseConfig(voxel_m=float(inp["voxel_m"]), integrate_max_depth_m=float(inp["depth_max_m"]),
                      near_depth_m=float(inp.get("near_depth_m", 3.0)), near_weight=int(inp.get("near_weight", 1)))
    be = _ArrayBackend(cp, inp["origin"], tuple(int(n) for n in inp["shape"]), cfg)
    for z, T in zip(depth[:5], inp["T_W_C"][:5]):
        be.integrate(z, inp["K"], T)
    bt, bw, bh = be.dense()
    kt, kw, kh, _, _ = _fuse(cp, inp, depth[:5], events=False)
    wiring_ok = bool(np.array_equal(bt, kt.get()) and np.array_equal(bw, kw.get()) and np.array_equal(bh, kh.get()))
    res = {
        "device": dev,
        "keyframes": int(len(depth)),
        "volume_shape": [int(n) for n in inp["shape"]],
        "gpu_ms_tsdf_median": float(np.median(ms_tsdf)),
        "gpu_ms_tsdf_plus_rays_median": float(np.median(ms_all)),
        "gpu_ms_tsdf_plus_rays_median_first_pass": float(np.median(runs[0][4])),
        "gpu_ms_tsdf_plus_rays_p90": float(np.percentile(ms_all, 90)),
        "numpy_ms_tsdf_median_device_cpu": float(np.median(np_t[3])),
        "numpy_ms_tsdf_plus_rays_median_device_cpu": float(np.median(np_t[4])),
        "cpu_reference_open3d_ms_tsdf_median": float(np.median(ref["ms_tsdf"])),
        "cpu_reference_ms_rays_median": float(np.median(ref["ms_rays"])),
        "band_voxels": int(len(band)),
        "band_same_weight_fraction": float(same_w.mean()),
        "band_tsdf_max_abs_diff_same_weight": float(err.max()) if err.size else None,
        "band_tsdf_p99_abs_diff_same_weight": float(np.percentile(err, 99)) if err.size else None,
        "band_fraction_within_1e-4_same_weight": float(np.mean(err < 1e-4)) if err.size else None,
        "hits_sum_gpu": int(hits.sum()),
        "hits_sum_cpu": int(ref["hits_sum"]),
        "gpu_mesh_vertices_skimage": int(len(verts)),
        "ms_marching_cubes_skimage": ms_mc,
        "wiring_backend_equals_kernel_loop": wiring_ok,
        "cupy_version": cp.__version__,
        **agree,
    }
    np.savez_compressed(out / "gpu_result.npz", vertices=verts.astype(np.float32), tsdf_band=t_band, weight_band=w_band)
    (out / "gpu_timing.json").write_text(json.dumps(res, indent=2) + "\n")
    for k, v in res.items():
        print(f"{k:45s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
