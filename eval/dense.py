"""Scores of a dense map against exact scene geometry (NumPy/SciPy only).

* accuracy: distance from each mesh vertex to the nearest true surface triangle [m];
* completeness: the fraction of the true surface that some keyframe saw (inside the image,
  depth within the fusion range, not occluded by the true geometry) lying within
  ``tolerance_m`` of a mesh vertex;
* floor plan: free-space IoU of the 2-D grid against the true free floor area of the height band
  (inside the room, outside every box reaching into the band, clear of walls), over the whole plan
  and over the part some keyframe saw (unknown is not free: cells nobody saw cannot be mapped),
  and the precision / recall of occupied cells within one cell of the true walls and box sides.

All inputs are in the ground-truth world frame W (metres); the 2-D labels are -1 unknown,
0 free, 1 occupied with cell (ix, iy) centred at ``origin_xy + (ix, iy) * resolution``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from scipy.ndimage import binary_dilation
from scipy.spatial import cKDTree

from vio.errors import EvalError


@dataclass(frozen=True)
class DenseScore:
    """Scores of one dense map (metres; fractions in [0, 1])."""

    vertices: int
    mean_distance_m: float
    median_distance_m: float
    p95_distance_m: float
    completeness: float
    completeness_tolerance_m: float
    visible_samples: int
    free_iou: float
    free_iou_observed: float  # over the cells some keyframe saw (nan: not computed)
    observed_cell_fraction: float  # of the known true plan cells
    occupied_precision: float
    occupied_recall: float

    def as_dict(self) -> dict:
        return asdict(self)


def point_triangle_distance(points: np.ndarray, tri: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """(N,) distance [m] from each of (N, 3) points to the nearest of (T, 3, 3) triangles."""
    points = np.asarray(points, np.float64).reshape(-1, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    ab, ac = b - a, c - a
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s : s + chunk, None, :]  # (n, 1, 3)
        out[s : s + chunk] = np.sqrt(_closest_sq(p, a, b, c, ab, ac).min(axis=1))
    return out


def _closest_sq(p, a, b, c, ab, ac):
    """Squared distance (n, T) to each triangle by projecting onto the plane and clamping to the edges."""
    n = np.cross(ab, ac)
    nn = np.einsum("ij,ij->i", n, n)
    ap = p - a
    # barycentric coordinates of the projection
    d00 = np.einsum("ij,ij->i", ab, ab)
    d01 = np.einsum("ij,ij->i", ab, ac)
    d11 = np.einsum("ij,ij->i", ac, ac)
    d20 = np.einsum("nij,ij->ni", ap, ab)
    d21 = np.einsum("nij,ij->ni", ap, ac)
    den = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    inside = (v >= 0) & (w >= 0) & (v + w <= 1)
    plane = np.einsum("nij,ij->ni", ap, n) ** 2 / nn
    best = np.where(inside, plane, np.inf)
    for e0, e1 in ((a, b), (b, c), (c, a)):
        e = e1 - e0
        t = np.clip(np.einsum("nij,ij->ni", p - e0, e) / np.einsum("ij,ij->i", e, e), 0.0, 1.0)
        q = e0 + t[..., None] * e
        best = np.minimum(best, np.einsum("nij,nij->ni", p - q, p - q))
    return best


def sample_surface(tri: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) points uniformly distributed by area on (T, 3, 3) triangles."""
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    k = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    t = tri[k]
    return t[:, 0] + r1[:, None] * (t[:, 1] - t[:, 0]) + r2[:, None] * (t[:, 2] - t[:, 0])


def _segment_blocked(c: np.ndarray, p: np.ndarray, tri: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """(n,) True where the segment c -> p[i] crosses a triangle strictly before p (Moller-Trumbore)."""
    d = p - c  # (n, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    h = np.cross(d[:, None, :], e2[None])  # (n, T, 3)
    det = np.einsum("ntj,tj->nt", h, e1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = c - tri[:, 0]  # (T, 3)
    u = np.einsum("tj,ntj->nt", s, h) * inv
    q = np.cross(s, e1)  # (T, 3)
    v = np.einsum("nj,tj->nt", d, q) * inv
    t = np.einsum("tj,tj->t", e2, q)[None, :] * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > eps) & (t < 1 - 1e-4)
    return hit.any(axis=1)


def _in_view(points: np.ndarray, T: np.ndarray, K: np.ndarray, size: tuple[int, int], min_depth_m: float,
             max_depth_m: float) -> np.ndarray:
    """(N,) True where camera ``T`` (4, 4 camera -> world) images the points inside its image in depth range."""
    pc = (points - T[:3, 3]) @ T[:3, :3]
    z = pc[:, 2]
    w, h = size
    with np.errstate(divide="ignore", invalid="ignore"):
        u = K[0, 0] * pc[:, 0] / z + K[0, 2]
        v = K[1, 1] * pc[:, 1] / z + K[1, 2]
    return (z >= min_depth_m) & (z <= max_depth_m) & (u >= 0) & (u <= w - 1) & (v >= 0) & (v <= h - 1)


def visible(points: np.ndarray, tri: np.ndarray, T_W_C: np.ndarray, K: np.ndarray, size: tuple[int, int],
            min_depth_m: float, max_depth_m: float, T_C_C1: np.ndarray | None = None,
            chunk: int = 2048) -> np.ndarray:
    """(N,) True where some camera (K, 4, 4) poses ``T_W_C`` (pinhole ``K``, ``size`` = (W, H)) sees the point
    inside its image with depth in [min_depth_m, max_depth_m] and no true triangle in between.

    With ``T_C_C1`` (4, 4: the second camera of a stereo pair in camera C, same ``K`` and size) the
    point must also be inside the second image and unoccluded from its centre: a stereo pair measures
    depth only where both cameras see the surface."""
    seen = np.zeros(len(points), bool)
    for T in T_W_C:
        todo = np.flatnonzero(~seen)
        p = points[todo]
        ok = _in_view(p, T, K, size, min_depth_m, max_depth_m)
        T1 = None if T_C_C1 is None else T @ T_C_C1
        if T1 is not None:
            ok &= _in_view(p, T1, K, size, 0.0, np.inf)
        cand = todo[ok]
        for s in range(0, len(cand), chunk):
            part = cand[s : s + chunk]
            clear = ~_segment_blocked(T[:3, 3], points[part], tri)
            if T1 is not None:  # the second centre only for points the first one sees
                c = np.flatnonzero(clear)
                clear[c] = ~_segment_blocked(T1[:3, 3], points[part[c]], tri)
            seen[part] = clear
    return seen


def floor_plan(room_lo: np.ndarray, room_hi: np.ndarray, boxes: list[tuple[np.ndarray, np.ndarray]],
               origin_xy: np.ndarray, resolution_m: float, shape: tuple[int, int],
               band_m: tuple[float, float]) -> np.ndarray:
    """True (nx, ny) labels of an axis-aligned room with boxes: 1 where a wall or a box side within the
    height band passes through the cell, 0 inside the room and outside the boxes, -1 elsewhere."""
    nx, ny = shape
    xc = origin_xy[0] + np.arange(nx) * resolution_m
    yc = origin_xy[1] + np.arange(ny) * resolution_m
    X, Y = np.meshgrid(xc, yc, indexing="ij")
    half = 0.5 * resolution_m - 1e-9
    labels = np.full(shape, -1, np.int8)
    inside = (X > room_lo[0]) & (X < room_hi[0]) & (Y > room_lo[1]) & (Y < room_hi[1])
    labels[inside] = 0
    occ = np.zeros(shape, bool)

    def rect_outline(lo, hi) -> np.ndarray:
        in_x = (X + half >= lo[0]) & (X - half <= hi[0])
        in_y = (Y + half >= lo[1]) & (Y - half <= hi[1])
        on_x = (np.abs(X - lo[0]) <= half) | (np.abs(X - hi[0]) <= half)
        on_y = (np.abs(Y - lo[1]) <= half) | (np.abs(Y - hi[1]) <= half)
        return (on_x & in_y) | (on_y & in_x)

    occ |= rect_outline(room_lo, room_hi)
    for lo, hi in boxes:
        if hi[2] < band_m[0] or lo[2] > band_m[1]:
            continue  # the box does not reach into the band
        solid = (X > lo[0]) & (X < hi[0]) & (Y > lo[1]) & (Y < hi[1])
        labels[solid] = -1
        occ |= rect_outline(lo, hi)
        if band_m[0] <= hi[2] <= band_m[1]:  # its top lies in the band: the whole footprint is surface
            occ |= solid
    labels[occ] = 1
    return labels


def observed_cells(true_labels: np.ndarray, origin_xy: np.ndarray, resolution_m: float, band_m: tuple[float, float],
                   tri: np.ndarray, T_W_C: np.ndarray, K: np.ndarray, size: tuple[int, int],
                   depth_range_m: tuple[float, float], T_C_C1: np.ndarray | None = None) -> np.ndarray:
    """(nx, ny) True for the known cells (labels >= 0) of ``true_labels`` whose band column some keyframe saw:
    the cell centre at the band's bottom, middle or top height lies in a camera's view (as in
    :func:`visible`) within ``depth_range_m``. Cells no keyframe saw cannot be mapped by any system."""
    ix, iy = np.nonzero(true_labels >= 0)
    xy = origin_xy + np.stack([ix, iy], axis=1) * resolution_m
    heights = (band_m[0], 0.5 * (band_m[0] + band_m[1]), band_m[1])
    pts = np.concatenate([np.column_stack([xy, np.full(len(xy), h)]) for h in heights])
    seen = visible(pts, tri, T_W_C, K, size, depth_range_m[0], depth_range_m[1], T_C_C1=T_C_C1)
    out = np.zeros(true_labels.shape, bool)
    out[ix, iy] = seen.reshape(len(heights), -1).any(axis=0)
    return out


def score_dense_map(vertices: np.ndarray, tri_true: np.ndarray, *, T_W_C: np.ndarray, K: np.ndarray,
                    size: tuple[int, int], depth_range_m: tuple[float, float], grid_labels: np.ndarray,
                    true_labels: np.ndarray, tolerance_m: float, samples: int = 20000,
                    seed: int = 0, T_C_C1: np.ndarray | None = None,
                    observed: np.ndarray | None = None) -> DenseScore:
    """Score a mesh (V, 3) and a 2-D grid against true triangles (T, 3, 3) and the true floor plan
    (``true_labels``, same cells as ``grid_labels``); cameras as in :func:`visible` (``T_C_C1``: the
    stereo partner, see there). ``observed`` ((nx, ny) bool, :func:`observed_cells`): the free-space
    IoU over the observed plan is reported as well (true free cells no keyframe saw leave the union;
    every cell the grid calls free stays in it)."""
    if len(vertices) == 0:
        raise EvalError("dense score: the mesh has no vertices")
    if grid_labels.shape != true_labels.shape:
        raise EvalError(f"dense score: grid shapes differ ({grid_labels.shape} vs {true_labels.shape})")
    dist = point_triangle_distance(vertices, tri_true)
    rng = np.random.default_rng(seed)
    pts = sample_surface(tri_true, samples, rng)
    seen = visible(pts, tri_true, T_W_C, K, size, depth_range_m[0], depth_range_m[1], T_C_C1=T_C_C1)
    near, _ = cKDTree(vertices).query(pts[seen], k=1, distance_upper_bound=tolerance_m)
    completeness = float(np.mean(np.isfinite(near))) if seen.any() else 0.0
    est_free, true_free = grid_labels == 0, true_labels == 0
    union = (est_free | true_free).sum()
    free_iou = float((est_free & true_free).sum() / union) if union else 0.0
    free_iou_observed = float("nan")
    if observed is not None:
        union_obs = (est_free | (true_free & observed)).sum()
        free_iou_observed = float((est_free & true_free).sum() / union_obs) if union_obs else 0.0
    est_occ, true_occ = grid_labels == 1, true_labels == 1
    ring = np.ones((3, 3), bool)
    precision = float((est_occ & binary_dilation(true_occ, ring)).sum() / max(est_occ.sum(), 1))
    recall = float((true_occ & binary_dilation(est_occ, ring)).sum() / max(true_occ.sum(), 1))
    return DenseScore(int(len(vertices)), float(dist.mean()), float(np.median(dist)), float(np.percentile(dist, 95)),
                      completeness, float(tolerance_m), int(seen.sum()), free_iou, free_iou_observed,
                      float(observed.sum() / max((true_labels >= 0).sum(), 1)) if observed is not None
                      else float("nan"), precision, recall)
