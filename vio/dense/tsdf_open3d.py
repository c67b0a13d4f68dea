"""TSDF fusion with Open3D's VoxelBlockGrid on the CPU, and meshing of any dense TSDF volume.

The grid hashes 16^3-voxel blocks allocated around each depth image's surface points, so
its memory follows the observed surfaces. Voxel centres lie at integer multiples of the voxel
size in the world frame W (the lattice of :mod:`vio.dense.kernels`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from vio.errors import VioError

BLOCK = 16  # voxels per block edge


def _o3d() -> tuple[Any, Any]:
    try:
        import open3d as o3d
        import open3d.core as o3c
    except ImportError as err:
        if "libusb" in str(err):  # the wheel is there but a system library it links is not
            raise VioError(f"Open3D is installed but cannot load ({err}); install the system library, e.g. "
                           "`apt-get install libusb-1.0-0`") from None
        raise VioError("the dense map needs Open3D: pip install vio[dense]") from None
    return o3d, o3c


def _grid(voxel_m: float, block_count: int = 20000) -> Any:
    o3d, o3c = _o3d()
    return o3d.t.geometry.VoxelBlockGrid(("tsdf", "weight"), (o3c.float32, o3c.float32), ((1), (1)),
                                         voxel_m, BLOCK, block_count, o3c.Device("CPU:0"))


class Open3DTSDF:
    """A VoxelBlockGrid TSDF: ``integrate`` depth images, then export dense arrays or a mesh.

    Args:
        voxel_m: voxel edge [m]; trunc_m: truncation distance [m] (a multiple of voxel_m);
        depth_max_m: larger depths are ignored [m].
        near_depth_m, near_weight: depths up to ``near_depth_m`` [m] weigh ``near_weight`` (an integer)
            in the running average, others 1. Open3D's integrator adds weight 1 per call, so the near
            part of the image is integrated ``near_weight - 1`` more times: the same update as one
            call of weight ``near_weight``.
    """

    def __init__(self, voxel_m: float, trunc_m: float, depth_max_m: float, near_depth_m: float = 0.0,
                 near_weight: int = 1) -> None:
        self.voxel_m = float(voxel_m)
        self.trunc_voxels = float(trunc_m) / float(voxel_m)
        self.depth_max_m = float(depth_max_m)
        self.near_depth_m = float(near_depth_m)
        self.near_weight = int(near_weight)
        self.vbg = _grid(self.voxel_m)

    def integrate(self, depth: np.ndarray, K: np.ndarray, T_C_W: np.ndarray) -> None:
        """Fuse one (H, W) float32 depth image z [m] (0 invalid) of camera C at ``T_C_W`` (world -> camera)."""
        depth = np.ascontiguousarray(depth, np.float32)
        self._integrate_once(depth, K, T_C_W)
        if self.near_weight > 1:
            near = np.where(depth <= self.near_depth_m, depth, np.float32(0.0))
            for _ in range(self.near_weight - 1):
                self._integrate_once(near, K, T_C_W)

    def _integrate_once(self, depth: np.ndarray, K: np.ndarray, T_C_W: np.ndarray) -> None:
        o3d, o3c = _o3d()
        if not np.any((depth > 0) & (depth <= self.depth_max_m)):
            return  # Open3D refuses an integration that touches no block
        img = o3d.t.geometry.Image(o3c.Tensor(depth))
        Kt = o3c.Tensor(np.asarray(K, np.float64))
        Et = o3c.Tensor(np.asarray(T_C_W, np.float64))
        try:
            blocks = self.vbg.compute_unique_block_coordinates(img, Kt, Et, 1.0, self.depth_max_m,
                                                               self.trunc_voxels)
            self.vbg.integrate(blocks, img, Kt, Et, 1.0, self.depth_max_m, self.trunc_voxels)
        except RuntimeError as err:  # valid depths but too few to touch a block: nothing to fuse
            if "No block is touched" not in str(err):
                raise

    def block_count(self) -> int:
        """Allocated blocks (memory: 16^3 voxels x 8 bytes each)."""
        return int(self.vbg.hashmap().size())

    def to_dense(self, origin_index: np.ndarray, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
        """(tsdf, weight) (nx, ny, nz) float32 arrays of the volume at ``origin_index`` (voxels); unobserved
        voxels get tsdf 1, weight 0; blocks outside the volume are cut off."""
        tsdf = np.ones(shape, np.float32)
        weight = np.zeros(shape, np.float32)
        hm = self.vbg.hashmap()
        buf = hm.active_buf_indices().numpy().astype(np.int64)
        if len(buf) == 0:
            return tsdf, weight
        keys = hm.key_tensor().numpy()[buf].astype(np.int64)  # (N, 3) block coordinates
        t_all = self.vbg.attribute("tsdf").numpy()[buf, ..., 0]  # (N, z, y, x)
        w_all = self.vbg.attribute("weight").numpy()[buf, ..., 0]
        o = np.asarray(origin_index, np.int64)
        dims = np.asarray(shape, np.int64)
        for key, tb, wb in zip(keys, t_all, w_all):
            lo = key * BLOCK - o  # block corner voxel in the volume
            a = np.maximum(lo, 0)
            b = np.minimum(lo + BLOCK, dims)
            if np.any(b <= a):
                continue
            sl_v = tuple(slice(int(a[k]), int(b[k])) for k in range(3))
            sl_b = tuple(slice(int(a[k] - lo[k]), int(b[k] - lo[k])) for k in range(3))
            tsdf[sl_v] = tb.transpose(2, 1, 0)[sl_b]
            weight[sl_v] = wb.transpose(2, 1, 0)[sl_b]
        return tsdf, weight

    def mesh(self, min_weight: float) -> tuple[np.ndarray, np.ndarray]:
        """Marching-cubes surface: (V, 3) float64 vertices [m] in W, (T, 3) int64 triangles."""
        return _mesh_of(self.vbg, min_weight)

    def points(self, min_weight: float) -> np.ndarray:
        """(M, 3) float64 surface points [m] in W (zero crossings of the TSDF along the voxel edges)."""
        pcd = self.vbg.extract_point_cloud(weight_threshold=float(min_weight))
        return pcd.point.positions.numpy().astype(np.float64) if "positions" in pcd.point else np.zeros((0, 3))


def _mesh_of(vbg: Any, min_weight: float) -> tuple[np.ndarray, np.ndarray]:
    if vbg.hashmap().size() == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    try:
        mesh = vbg.extract_triangle_mesh(weight_threshold=float(min_weight))
    except RuntimeError:  # Open3D raises when no voxel reaches the weight: the mesh is empty
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    if "positions" not in mesh.vertex or "indices" not in mesh.triangle:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    return mesh.vertex.positions.numpy().astype(np.float64), mesh.triangle.indices.numpy().astype(np.int64)


def grid_from_dense(tsdf: np.ndarray, weight: np.ndarray, origin_index: np.ndarray, voxel_m: float) -> Any:
    """A VoxelBlockGrid holding a dense (nx, ny, nz) TSDF volume (blocks with any observed voxel)."""
    _, o3c = _o3d()
    o = np.asarray(origin_index, np.int64)
    shape = np.asarray(tsdf.shape, np.int64)
    b0 = np.floor_divide(o, BLOCK)
    b1 = np.floor_divide(o + shape - 1, BLOCK)
    nb = b1 - b0 + 1
    # pad the volume to whole blocks (unobserved: tsdf 1, weight 0)
    pad_lo = o - b0 * BLOCK
    full = nb * BLOCK
    T = np.ones(tuple(full), np.float32)
    Wt = np.zeros(tuple(full), np.float32)
    sl = tuple(slice(int(pad_lo[k]), int(pad_lo[k] + shape[k])) for k in range(3))
    T[sl] = tsdf
    Wt[sl] = weight
    # (bx, 16, by, 16, bz, 16) -> (bx, by, bz, z, y, x)
    Tb = T.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).transpose(0, 2, 4, 5, 3, 1)
    Wb = Wt.reshape(nb[0], BLOCK, nb[1], BLOCK, nb[2], BLOCK).transpose(0, 2, 4, 5, 3, 1)
    used = np.argwhere(Wb.reshape(nb[0], nb[1], nb[2], -1).max(axis=3) > 0)
    vbg = _grid(voxel_m, max(16, len(used)))
    if len(used) == 0:
        return vbg
    keys = (used + b0).astype(np.int32)
    buf, _ = vbg.hashmap().activate(o3c.Tensor(keys))
    tb = np.ascontiguousarray(Tb[used[:, 0], used[:, 1], used[:, 2]])[..., None]
    wb = np.ascontiguousarray(Wb[used[:, 0], used[:, 1], used[:, 2]])[..., None]
    vbg.attribute("tsdf")[buf] = o3c.Tensor(tb)
    vbg.attribute("weight")[buf] = o3c.Tensor(wb)
    return vbg


def mesh_from_dense(tsdf: np.ndarray, weight: np.ndarray, origin_index: np.ndarray, voxel_m: float,
                    min_weight: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of a dense TSDF volume with Open3D's extractor (the one :class:`Open3DTSDF` uses)."""
    return _mesh_of(grid_from_dense(tsdf, weight, origin_index, voxel_m), min_weight)


def points_from_dense(tsdf: np.ndarray, weight: np.ndarray, origin_index: np.ndarray, voxel_m: float,
                      min_weight: float) -> np.ndarray:
    """(M, 3) surface points [m] of a dense TSDF volume (Open3D's point extractor)."""
    pcd = grid_from_dense(tsdf, weight, origin_index, voxel_m).extract_point_cloud(weight_threshold=float(min_weight))
    return pcd.point.positions.numpy().astype(np.float64) if "positions" in pcd.point else np.zeros((0, 3))
