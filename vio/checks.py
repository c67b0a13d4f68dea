"""Validation of arrays at the boundary of the kernel types: return them normalised and read-only."""

from __future__ import annotations

from typing import Any

import numpy as np

from vio.errors import VioError


def as_transform(T: Any, name: str) -> np.ndarray:
    """Validate a 4x4 SE(3) matrix and return it as float64 (read-only)."""
    T = np.array(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise VioError(f"{name}: expected a 4x4 transform, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise VioError(f"{name}: transform contains NaN or inf")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise VioError(f"{name}: last row must be 0 0 0 1, got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) < 0:
        raise VioError(f"{name}: rotation part is not orthonormal with det +1")
    T.setflags(write=False)
    return T


def frozen_array(a: Any, dtype: Any, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    arr = np.ascontiguousarray(a, dtype=dtype)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise VioError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {arr.shape}")
    arr.setflags(write=False)
    return arr


# ----------------------------------------------------------------------------- cameras
