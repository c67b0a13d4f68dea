"""Projective TSDF update and free-space ray counting written in array operations.

Every function takes the array module ``xp`` (``numpy`` or ``cupy``) and updates dense
volumes in place, so the same code runs on the CPU and on a CUDA GPU.

Volume convention: arrays indexed ``[ix, iy, iz]``; voxel ``(ix, iy, iz)`` has its centre at
``(origin_index + (ix, iy, iz)) * voxel_m`` in the world frame W [m] (the lattice of
Open3D's VoxelBlockGrid, whose voxel centres are integer multiples of the voxel size).

The TSDF rule is Open3D's (``VoxelBlockGrid.integrate``): a voxel whose centre projects
to pixel ``(floor(u), floor(v))`` inside the image with a valid depth ``d`` (0 < d <= depth_max)
and camera depth ``z > 0`` gets ``sdf = d - z``; voxels with ``sdf < -trunc`` are skipped,
otherwise ``tsdf <- (w tsdf + a min(sdf, trunc) / trunc) / (w + a)``, ``w <- w + a`` with the
observation weight ``a = near_weight`` where ``d <= near_depth_m``, else 1 (Open3D's rule, a = 1,
applied ``a`` times to the same depth gives exactly this update).
Only the blocks Open3D allocates near surfaces are touched there; here every voxel of the
volume is, which changes weights far in front of surfaces, not where the surface lies.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def _axes(xp: Any, origin_index: np.ndarray, shape: tuple[int, int, int], voxel_m: float) -> list[Any]:
    """Voxel-centre coordinates [m] along x, y, z as broadcastable (nx,1,1), (1,ny,1), (1,1,nz) float32."""
    out = []
    for k in range(3):
        c = (xp.arange(shape[k], dtype=xp.float32) + np.float32(origin_index[k])) * np.float32(voxel_m)
        s = [1, 1, 1]
        s[k] = shape[k]
        out.append(c.reshape(s))
    return out


def frustum_box(origin_index: np.ndarray, shape: tuple[int, ...], voxel_m: float, K: np.ndarray,
                size: tuple[int, int], T_W_C: np.ndarray, far_m: float) -> tuple[slice, slice, slice] | None:
    """Index slices of the volume's part inside the bounding box of a camera frustum up to depth
    ``far_m`` (``size`` = (W, H)); None when it misses the volume."""
    w, h = size
    rays = np.array([[(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0] for u in (0, w - 1) for v in (0, h - 1)])
    pts = np.vstack([T_W_C[:3, 3], (rays * far_m) @ T_W_C[:3, :3].T + T_W_C[:3, 3]])
    lo = np.floor(pts.min(0) / voxel_m).astype(np.int64) - 1 - np.asarray(origin_index, np.int64)
    hi = np.ceil(pts.max(0) / voxel_m).astype(np.int64) + 2 - np.asarray(origin_index, np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, np.asarray(shape[:3], np.int64))
    if np.any(hi <= lo):
        return None
    return tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))  # type: ignore[return-value]


def tsdf_update(xp: Any, tsdf: Any, weight: Any, origin_index: np.ndarray, voxel_m: float, depth: Any,
                K: np.ndarray, T_C_W: np.ndarray, trunc_m: float, depth_max_m: float,
                near_depth_m: float = 0.0, near_weight: float = 1.0) -> None:
    """Fuse one depth image into ``tsdf``/``weight`` (both (nx, ny, nz) float32, in place).

    Only the part of the volume inside the camera frustum's bounding box (up to ``depth_max_m +
    trunc_m``) is visited; no voxel outside it can pass the rule above.

    Args:
        depth: (H, W) float32 depth z [m] of camera C, 0 where invalid.
        K: (3, 3) pinhole intrinsics [px]; T_C_W: (4, 4) world -> camera [m].
        trunc_m: truncation distance [m]; depth_max_m: larger depths are ignored [m].
        near_depth_m, near_weight: depths up to ``near_depth_m`` [m] weigh ``near_weight``, others 1.
    """
    H, W = depth.shape
    box = frustum_box(origin_index, tsdf.shape, voxel_m, K, (W, H), np.linalg.inv(T_C_W), depth_max_m + trunc_m)
    if box is None:
        return
    sub_t, sub_w = tsdf[box], weight[box]
    x, y, z = _axes(xp, np.asarray(origin_index) + [b.start for b in box], sub_t.shape, voxel_m)
    R = np.asarray(T_C_W[:3, :3], np.float32)
    t = np.asarray(T_C_W[:3, 3], np.float32)
    xc = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z + t[0]
    yc = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z + t[1]
    zc = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z + t[2]
    front = zc > 0
    inv_z = xp.where(front, 1.0 / xp.where(front, zc, 1.0), 0.0).astype(xp.float32)
    u = np.float32(K[0, 0]) * xc * inv_z + np.float32(K[0, 2])
    v = np.float32(K[1, 1]) * yc * inv_z + np.float32(K[1, 2])
    inside = front & (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
    ui = xp.where(inside, u, 0).astype(xp.int32)
    vi = xp.where(inside, v, 0).astype(xp.int32)
    d = depth[vi, ui]
    sdf = d - zc
    ok = inside & (d > 0) & (d <= depth_max_m) & (sdf >= -trunc_m)
    s = xp.minimum(sdf, np.float32(trunc_m)) * np.float32(1.0 / trunc_m)
    a = xp.where(d <= near_depth_m, np.float32(near_weight), np.float32(1.0))
    w_new = sub_w + a
    tsdf[box] = xp.where(ok, (sub_w * sub_t + a * s) / w_new, sub_t)
    weight[box] = xp.where(ok, w_new, sub_w)


def free_space_hits(xp: Any, hits: Any, origin_index: np.ndarray, voxel_m: float, depth: Any,
                    K: np.ndarray, T_W_C: np.ndarray, stop_before_m: float, depth_max_m: float,
                    stride_px: int) -> None:
    """Count free-space ray crossings into ``hits`` ((nx, ny, nz) int32, in place).

    A ray through every ``stride_px``-th pixel with a valid depth (d > 0) is sampled every
    ``voxel_m`` from the optical centre up to ``stop_before_m`` before the surface point, or up to
    depth ``depth_max_m`` where the surface lies farther (a far surface, too noisy to map, still
    shows that the space in front of it is empty); each sample adds one to the voxel whose centre
    is nearest.

    Args:
        depth: (H, W) float32 depth z [m] of camera C, 0 where invalid.
        K: (3, 3) intrinsics [px]; T_W_C: (4, 4) camera -> world [m].
    """
    d = depth[::stride_px, ::stride_px]
    rows, cols = d.shape
    vv = (xp.arange(rows, dtype=xp.float32) * stride_px).reshape(-1, 1)
    uu = (xp.arange(cols, dtype=xp.float32) * stride_px).reshape(1, -1)
    dx = ((uu - np.float32(K[0, 2])) / np.float32(K[0, 0])) * xp.ones_like(vv)
    dy = ((vv - np.float32(K[1, 2])) / np.float32(K[1, 1])) * xp.ones_like(uu)
    valid = d > 0
    dx, dy, dz = dx[valid], dy[valid], d[valid]
    scale = xp.sqrt(dx * dx + dy * dy + 1.0)  # ray length per unit depth
    # free part of each ray [m]: up to the margin before the surface, at most to the range limit
    length = xp.minimum(dz * scale - np.float32(stop_before_m), np.float32(depth_max_m) * scale)
    n_max = int(np.ceil(float(length.max()) / voxel_m)) if length.size else 0
    if n_max <= 0:
        return
    # Sample k lies k voxels along the ray: camera point (dx, dy, 1) * k * voxel_m / scale, i.e.
    # in voxel units of the volume c + dir_W * k / scale with dir_W = R_W_C (dx, dy, 1).
    R = np.asarray(T_W_C[:3, :3], np.float32)
    dir_w = [R[a, 0] * dx + R[a, 1] * dy + R[a, 2] for a in range(3)]
    c = np.asarray(T_W_C[:3, 3], np.float64) / voxel_m + 0.5 - np.asarray(origin_index, np.float64)
    s = xp.arange(n_max, dtype=xp.float32).reshape(1, -1)
    keep = s < (length * np.float32(1.0 / voxel_m)).reshape(-1, 1)
    ray, k = xp.nonzero(keep)
    f = k.astype(xp.float32) / scale[ray]
    ix, iy, iz = (xp.floor(np.float32(c[a]) + dir_w[a][ray] * f).astype(xp.int32) for a in range(3))
    shape = hits.shape
    inb = (ix >= 0) & (iy >= 0) & (iz >= 0) & (ix < shape[0]) & (iy < shape[1]) & (iz < shape[2])
    ix, iy, iz = ix[inb], iy[inb], iz[inb]
    if ix.shape[0] == 0:
        return
    # count inside the samples' bounding box only (a frustum, not the whole volume)
    a = [int(i.min()) for i in (ix, iy, iz)]
    sub = [int(i.max()) - lo + 1 for i, lo in zip((ix, iy, iz), a)]
    flat = ((ix - a[0]).astype(xp.int64) * sub[1] + (iy - a[1])) * sub[2] + (iz - a[2])
    counts = xp.bincount(flat, minlength=sub[0] * sub[1] * sub[2]).reshape(sub)
    hits[a[0]:a[0] + sub[0], a[1]:a[1] + sub[1], a[2]:a[2] + sub[2]] += counts.astype(hits.dtype)
