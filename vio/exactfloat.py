"""Exact floating-point arithmetic on numpy arrays: the rounding error of a product.

Used where a decimal must round exactly as Python's ``float()`` and ``'%.9f'`` do (the
trajectory readers, the per-pose CSV writer).
"""

from __future__ import annotations

import numpy as np

SPLIT = 134217729.0  # 2**27 + 1, Veltkamp's splitter: halves of a double multiply exactly


def two_product_err(a: np.ndarray, b: np.ndarray | float, p: np.ndarray) -> np.ndarray:
    """Exact ``a * b - p`` for ``p = fl(a * b)`` (Dekker, no fused multiply-add needed); float64, broadcast."""
    t = SPLIT * a
    ah = t - (t - a)
    al = a - ah
    t = SPLIT * b
    bh = t - (t - b)
    bl = b - bh
    return ((ah * bh - p) + ah * bl + al * bh) + al * bl
