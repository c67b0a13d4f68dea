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


def jsonable(obj: object) -> object:
    """Nested dicts/lists/numpy values -> plain JSON types; NaN/inf become None, paths strings."""
    from pathlib import PurePath

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, PurePath):
        return str(obj)
    return obj
