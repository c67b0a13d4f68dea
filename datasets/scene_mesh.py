"""The exact geometry of a synthetic room (its inside faces and every box) as a triangle mesh.

Vertices are in the ground-truth world frame W [m]; each axis-aligned face is two triangles
wound counter-clockwise as seen from its visible side (room faces inward, box faces outward).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from vio.datasets.scene import Box


def box_room_mesh(room_lo: np.ndarray, room_hi: np.ndarray, boxes: "tuple[Box, ...]") -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the room's inside faces and every box face: (V, 3) float64 vertices [m] in W and
    (T, 3) int64 indices, two triangles per face, counter-clockwise seen from the visible side."""
    verts: list[np.ndarray] = []
    tris: list[list[int]] = []

    def solid(lo: np.ndarray, hi: np.ndarray, inward: bool) -> None:
        for k in range(3):
            a, b = (k + 1) % 3, (k + 2) % 3
            for side, value in ((-1, lo[k]), (1, hi[k])):
                quad = np.zeros((4, 3))
                quad[:, k] = value
                quad[:, a] = [lo[a], hi[a], hi[a], lo[a]]
                quad[:, b] = [lo[b], lo[b], hi[b], hi[b]]
                n = len(verts) * 4
                # (a, b, k) is right-handed, so this winding faces +e_k; flip where the visible side is -e_k
                facing = side if not inward else -side
                tris.extend([[n, n + 1, n + 2], [n, n + 2, n + 3]] if facing > 0 else [[n, n + 2, n + 1], [n, n + 3, n + 2]])
                verts.append(quad)

    solid(np.asarray(room_lo, float), np.asarray(room_hi, float), inward=True)
    for bx in boxes:
        solid(np.asarray(bx.lo, float), np.asarray(bx.hi, float), inward=False)
    return np.concatenate(verts), np.asarray(tris, np.int64)


def write_mesh_ply(path: str | Path, vertices: np.ndarray, triangles: np.ndarray, comment: str) -> None:
    """An ASCII PLY triangle mesh: (V, 3) vertices [m], (T, 3) vertex indices."""
    lines = ["ply", "format ascii 1.0", f"comment {comment}", f"element vertex {len(vertices)}",
             "property float x", "property float y", "property float z", f"element face {len(triangles)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [f"{x:.6f} {y:.6f} {z:.6f}" for x, y, z in np.asarray(vertices, float)]
    lines += [f"3 {a} {b} {c}" for a, b, c in np.asarray(triangles, np.int64)]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
