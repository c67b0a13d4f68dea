"""Which frames go into a reference reconstruction: every N-th frame, or given stamps (a run's keyframes)."""

from __future__ import annotations

import numpy as np

from vio.errors import VioError


def select_every(
    t_ns: np.ndarray, every: int = 1, start_ns: int | None = None, end_ns: int | None = None
) -> np.ndarray:
    """Indices of every ``every``-th frame inside ``[start_ns, end_ns]``.

    Args:
        t_ns: (N,) int64 frame timestamps [ns], increasing.
        every: keep one frame in ``every`` (>= 1), starting with the first in range.
        start_ns, end_ns: optional inclusive time range [ns].
    """
    if every < 1:
        raise VioError(f"colmap: --every must be >= 1, got {every}")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    keep = np.ones(len(t_ns), dtype=bool)
    if start_ns is not None:
        keep &= t_ns >= start_ns
    if end_ns is not None:
        keep &= t_ns <= end_ns
    return np.flatnonzero(keep)[::every]


def select_timestamps(t_ns: np.ndarray, wanted_ns: np.ndarray, max_diff_ns: int = 1_000_000) -> tuple[np.ndarray, int]:
    """Indices of the frames nearest to ``wanted_ns`` (e.g. a run's keyframes).

    Args:
        t_ns: (N,) int64 frame timestamps [ns], increasing.
        wanted_ns: (M,) int64 timestamps [ns] to find.
        max_diff_ns: a wanted stamp with no frame closer than this is dropped.
    Returns:
        (unique sorted frame indices, number of wanted stamps without a frame).
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    wanted = np.asarray(wanted_ns, dtype=np.int64).reshape(-1)
    if len(t_ns) == 0 or len(wanted) == 0:
        return np.zeros(0, dtype=np.int64), len(wanted)
    j = np.clip(np.searchsorted(t_ns, wanted), 1, len(t_ns) - 1) if len(t_ns) > 1 else np.zeros(len(wanted), int)
    if len(t_ns) > 1:
        left = j - 1
        j = np.where(np.abs(t_ns[left] - wanted) <= np.abs(t_ns[j] - wanted), left, j)
    ok = np.abs(t_ns[j] - wanted) <= max_diff_ns
    return np.unique(j[ok]), int(np.count_nonzero(~ok))


