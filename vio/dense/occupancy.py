"""Occupancy from a fused TSDF volume: a 3-D voxel grid, a 2-D map_server grid and its picture.

Labels everywhere: ``-1`` unknown, ``0`` free, ``1`` occupied (int8).

* 3-D: a voxel is occupied when the fused surface (the TSDF's zero crossing between it and an
  axis neighbour, both observed at least ``occupied_min_weight`` times) lies in its half of the
  pair, i.e. inside the voxel: the voxels the mesh passes through. The crossing is interpolated
  between the two TSDF values, so it does not depend on the TSDF's scale, which is the distance
  along the camera ray and overstates the distance to a surface seen at a grazing angle (box tops,
  far walls). Free when not occupied and either crossed by at least ``free_min_hits`` free-space
  rays or observed in front of the surface (tsdf > 0); voxels the vehicle's body passed through
  (``footprint``) are free whatever the depth says; unknown otherwise (never seen, or behind surfaces).
* 2-D: the cells of the voxel columns between ``floor + band_min_m`` and ``floor + band_max_m``:
  occupied when any voxel of the band is, else free when any is free, else unknown.
* ``map.pgm`` + ``map.yaml`` in the ROS map_server format (trinary: 0 occupied, 254 free,
  205 unknown; image row 0 is the largest y; ``origin`` is the lower-left corner of the
  lower-left pixel in W).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.ndimage import distance_transform_edt
from scipy.spatial import cKDTree

from vio.errors import DatasetError

UNKNOWN, FREE, OCCUPIED = -1, 0, 1
PGM_OCCUPIED, PGM_FREE, PGM_UNKNOWN = 0, 254, 205


@dataclass(frozen=True)
class OccupancyGrid3D:
    """A dense 3-D occupancy grid in the world frame W.

    Attributes:
        labels: (nx, ny, nz) int8 labels (-1 unknown, 0 free, 1 occupied).
        origin_index: (3,) int64 lattice index of voxel [0, 0, 0]; its centre is
            ``origin_index * voxel_m`` [m] in W.
        voxel_m: voxel edge [m].
    """

    labels: np.ndarray
    origin_index: np.ndarray
    voxel_m: float

    @property
    def origin_m(self) -> np.ndarray:
        """(3,) centre of voxel [0, 0, 0] in W [m]."""
        return np.asarray(self.origin_index, np.float64) * self.voxel_m

    def centres_z(self) -> np.ndarray:
        """(nz,) voxel-centre heights [m] in W."""
        return (self.origin_index[2] + np.arange(self.labels.shape[2])) * self.voxel_m


@dataclass(frozen=True)
class OccupancyGrid2D:
    """A 2-D occupancy grid: ``labels[ix, iy]`` (int8), cell (ix, iy) centred at
    ``(origin_xy_m + (ix, iy) * resolution_m)`` [m] in W (x, y)."""

    labels: np.ndarray
    origin_xy_m: np.ndarray
    resolution_m: float
    floor_z_m: float
    band_m: tuple[float, float]  # heights in W [m] of the projected voxel band (inclusive)

    @property
    def lower_left_m(self) -> np.ndarray:
        """(2,) lower-left corner of cell [0, 0] [m] (map_server's origin)."""
        return np.asarray(self.origin_xy_m, np.float64) - 0.5 * self.resolution_m


def classify(tsdf: np.ndarray, weight: np.ndarray, hits: np.ndarray, origin_index: np.ndarray, voxel_m: float,
             occupied_min_weight: float, free_min_hits: int,
             footprint: np.ndarray | None = None) -> OccupancyGrid3D:
    """3-D labels of a dense volume: tsdf (normalised; only its signs and zero crossings count), weight
    (nx, ny, nz) float32, hits (nx, ny, nz) int32 ray counts; ``footprint`` (nx, ny, nz) bool: voxels known
    free (the body's path)."""
    observed = weight >= occupied_min_weight
    occupied = np.zeros(tsdf.shape, bool)
    for axis in range(3):
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(0, -1), slice(1, None)
        lo_t, hi_t = tuple(lo), tuple(hi)
        ta, tb = tsdf[lo_t], tsdf[hi_t]
        cross = observed[lo_t] & observed[hi_t] & ((ta > 0) != (tb > 0))
        # the zero crossing lies at the fraction ta / (ta - tb) of the way from voxel a to voxel b
        with np.errstate(divide="ignore", invalid="ignore"):
            f = ta / (ta - tb)
        occupied[lo_t] |= cross & (f <= 0.5)
        occupied[hi_t] |= cross & (f >= 0.5)
    free = ~occupied & ((hits >= free_min_hits) | (observed & (tsdf > 0)))
    if footprint is not None:
        free |= footprint
        occupied &= ~footprint
    labels = np.full(tsdf.shape, UNKNOWN, np.int8)
    labels[free] = FREE
    labels[occupied] = OCCUPIED
    return OccupancyGrid3D(labels, np.asarray(origin_index, np.int64), float(voxel_m))


def footprint_mask(path_W: np.ndarray, origin_index: np.ndarray, shape: tuple[int, int, int], voxel_m: float,
                   radius_m: float, max_step_m: float = 1.0) -> np.ndarray:
    """(nx, ny, nz) bool: voxels whose centre lies within ``radius_m`` of the polyline ``path_W`` ((N, 3) body
    positions in W [m], in time order), sampled every half voxel; the vehicle flew through them, so they
    are empty (the robot-footprint clearing of a ROS costmap). Steps longer than ``max_step_m`` (a jump
    of the estimate, e.g. after a reset) are not filled in: only their end points count."""
    mask = np.zeros(shape, bool)
    path_W = np.asarray(path_W, np.float64).reshape(-1, 3)
    if radius_m <= 0 or len(path_W) == 0:
        return mask
    pts = [path_W[:1]]
    for a, b in zip(path_W[:-1], path_W[1:]):
        step = float(np.linalg.norm(b - a))
        n = max(int(np.ceil(step / (0.5 * voxel_m))), 1) if step <= max_step_m else 1
        pts.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
    samples = np.concatenate(pts)
    # candidates: voxels near a sample's voxel (a distance transform over the path's bounding box),
    # then the exact distance from each candidate centre to the nearest sample
    lo = np.floor((samples.min(0) - radius_m) / voxel_m).astype(np.int64) - 1
    hi = np.ceil((samples.max(0) + radius_m) / voxel_m).astype(np.int64) + 1
    seeds = np.ones(tuple(hi - lo + 1), bool)
    k = np.round(samples / voxel_m).astype(np.int64) - lo
    seeds[k[:, 0], k[:, 1], k[:, 2]] = False
    near = distance_transform_edt(seeds) * voxel_m <= radius_m + 0.5 * np.sqrt(3.0) * voxel_m
    idx = np.argwhere(near) + lo
    d, _ = cKDTree(samples).query(idx * voxel_m, distance_upper_bound=radius_m + 1e-9)
    idx = idx[np.isfinite(d)] - np.asarray(origin_index, np.int64)
    idx = idx[np.all((idx >= 0) & (idx < np.asarray(shape, np.int64)), axis=1)]
    mask[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return mask


def estimate_floor_z(grid: OccupancyGrid3D) -> float:
    """Floor height [m] in W: the lowest voxel layer holding at least half as many occupied voxels as
    the fullest layer (the floor is the largest horizontal surface seen from above)."""
    counts = (grid.labels == OCCUPIED).sum(axis=(0, 1))
    if counts.max() == 0:
        return 0.0
    k = int(np.flatnonzero(counts >= 0.5 * counts.max())[0])
    return float(grid.centres_z()[k])


def project_band(grid: OccupancyGrid3D, floor_z_m: float, band_min_m: float, band_max_m: float) -> OccupancyGrid2D:
    """2-D grid of the voxels with centres in [floor + band_min_m, floor + band_max_m]."""
    z = grid.centres_z()
    sel = (z >= floor_z_m + band_min_m - 1e-9) & (z <= floor_z_m + band_max_m + 1e-9)
    band = grid.labels[:, :, sel]
    out = np.full(band.shape[:2], UNKNOWN, np.int8)
    if band.shape[2]:
        out[(band == FREE).any(axis=2)] = FREE
        out[(band == OCCUPIED).any(axis=2)] = OCCUPIED
    return OccupancyGrid2D(out, grid.origin_m[:2].copy(), grid.voxel_m, float(floor_z_m),
                           (float(floor_z_m + band_min_m), float(floor_z_m + band_max_m)))


def pgm_image(grid: OccupancyGrid2D) -> np.ndarray:
    """(rows, cols) uint8 map_server image: column = ix, row 0 = the largest iy."""
    img = np.full(grid.labels.shape, PGM_UNKNOWN, np.uint8)
    img[grid.labels == FREE] = PGM_FREE
    img[grid.labels == OCCUPIED] = PGM_OCCUPIED
    return np.ascontiguousarray(img.T[::-1])


def write_map_server(out_dir: Path, grid: OccupancyGrid2D, occupied_thresh: float, free_thresh: float,
                     stem: str = "map") -> None:
    """Write ``stem.pgm`` (binary P5) and ``stem.yaml`` (map_server trinary) into ``out_dir``."""
    img = pgm_image(grid)
    rows, cols = img.shape
    with open(out_dir / f"{stem}.pgm", "wb") as fh:
        fh.write(f"P5\n# vio occupancy grid, {grid.resolution_m:g} m/cell\n{cols} {rows}\n255\n".encode("ascii"))
        fh.write(img.tobytes())
    x0, y0 = grid.lower_left_m
    text = (
        f"# vio occupancy grid: cells between {grid.band_m[0]:.3f} and {grid.band_m[1]:.3f} m (world z; floor at "
        f"{grid.floor_z_m:.3f} m)\n"
        f"image: {stem}.pgm\nresolution: {grid.resolution_m:.6f}\norigin: [{x0:.6f}, {y0:.6f}, 0.0]\n"
        f"negate: 0\noccupied_thresh: {occupied_thresh:g}\nfree_thresh: {free_thresh:g}\nmode: trinary\n"
    )
    (out_dir / f"{stem}.yaml").write_text(text, encoding="utf-8")


def read_map_server(yaml_path: Path) -> OccupancyGrid2D:
    """Read a map_server ``map.yaml`` + P5 image back into labels (trinary interpretation)."""
    import yaml

    yaml_path = Path(yaml_path)
    try:
        meta = yaml.safe_load(yaml_path.read_text(encoding="utf-8"))
        res = float(meta["resolution"])
        ox, oy = float(meta["origin"][0]), float(meta["origin"][1])
        occ_t, free_t, negate = float(meta["occupied_thresh"]), float(meta["free_thresh"]), int(meta["negate"])
        image = yaml_path.parent / str(meta["image"])
    except FileNotFoundError:
        raise DatasetError(yaml_path, "file not found") from None
    except (KeyError, TypeError, ValueError, IndexError, yaml.YAMLError) as err:
        raise DatasetError(yaml_path, f"not a map_server map description ({err})") from None
    img = _read_pgm(image)
    p = img.astype(np.float64) / 255.0 if negate else (255.0 - img.astype(np.float64)) / 255.0
    labels = np.full(img.shape, UNKNOWN, np.int8)
    labels[p > occ_t] = OCCUPIED
    labels[p < free_t] = FREE
    lab = labels[::-1].T
    return OccupancyGrid2D(np.ascontiguousarray(lab), np.array([ox + 0.5 * res, oy + 0.5 * res]), res, float("nan"),
                           (float("nan"), float("nan")))


def _read_pgm(path: Path) -> np.ndarray:
    data = Path(path).read_bytes() if Path(path).is_file() else None
    if data is None:
        raise DatasetError(path, "file not found")
    tokens: list[bytes] = []
    pos = 0
    while len(tokens) < 4:
        while pos < len(data) and data[pos : pos + 1].isspace():
            pos += 1
        if data[pos : pos + 1] == b"#":
            pos = data.index(b"\n", pos) + 1
            continue
        end = pos
        while end < len(data) and not data[end : end + 1].isspace():
            end += 1
        tokens.append(data[pos:end])
        pos = end
    if tokens[0] != b"P5" or int(tokens[3]) != 255:
        raise DatasetError(path, "not an 8-bit binary PGM (P5)")
    cols, rows = int(tokens[1]), int(tokens[2])
    body = data[pos + 1 : pos + 1 + rows * cols]
    if len(body) != rows * cols:
        raise DatasetError(path, f"truncated: {len(body)} of {rows * cols} pixels")
    return np.frombuffer(body, np.uint8).reshape(rows, cols)


def write_occupancy_npz(path: Path, grid: OccupancyGrid3D, floor_z_m: float) -> None:
    """``occupancy.npz``: labels (nx, ny, nz) int8 (-1 unknown, 0 free, 1 occupied), origin_m (3,) centre
    of voxel [0, 0, 0] in W [m], voxel_m, floor_z_m, and a one-line description."""
    np.savez_compressed(path, labels=grid.labels, origin_m=grid.origin_m, voxel_m=np.float64(grid.voxel_m),
                        floor_z_m=np.float64(floor_z_m),
                        description=np.array("labels[ix,iy,iz]: -1 unknown, 0 free, 1 occupied; voxel centre = "
                                             "origin_m + (ix,iy,iz)*voxel_m in the run's world frame W [m]"))


def plot_grid(path: Path, grid: OccupancyGrid2D, trajectory_xy: np.ndarray | None = None,
              keyframes_xy: np.ndarray | None = None, title: str = "occupancy grid") -> None:
    """A top-down PNG: unknown grey, free white, occupied black, the trajectory (and keyframes) on top."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = pgm_image(grid).astype(np.float64) / 255.0
    x0, y0 = grid.lower_left_m
    nx, ny = grid.labels.shape
    extent = (x0, x0 + nx * grid.resolution_m, y0, y0 + ny * grid.resolution_m)
    fig, ax = plt.subplots(figsize=(7, 7 * ny / max(nx, 1) + 0.6), dpi=110)
    ax.imshow(img, cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
    if trajectory_xy is not None and len(trajectory_xy):
        ax.plot(trajectory_xy[:, 0], trajectory_xy[:, 1], "-", color="tab:blue", lw=1.2, label="trajectory")
    if keyframes_xy is not None and len(keyframes_xy):
        ax.plot(keyframes_xy[:, 0], keyframes_xy[:, 1], ".", color="tab:orange", ms=3, label="keyframes")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title(f"{title} ({grid.resolution_m * 100:g} cm cells, z {grid.band_m[0]:.2f}..{grid.band_m[1]:.2f} m)")
    if trajectory_xy is not None or keyframes_xy is not None:
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
