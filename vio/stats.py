"""Summary statistics for the ``stats.json`` of a run (kernel: numpy only)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def summarize(values: Sequence[float]) -> dict[str, float | int | None]:
    """count, mean, median, p95, max and total of ``values``; None (never NaN) when empty."""
    if len(values) == 0:
        return {"count": 0, "mean": None, "median": None, "p95": None, "max": None, "total": None}
    a = np.asarray(values, dtype=np.float64)
    return {"count": int(len(a)), "mean": float(a.mean()), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max()), "total": float(a.sum())}
