"""The IMU stream policy shared by the readers: small reorders, gaps, and honest per-frame batches.

* Rows only a little out of time order (every step back at most ``IMU_MAX_REORDER_NS``:
  a logger that wrote two samples in the wrong order) are sorted, with a warning; a
  larger step back is left to the reader's decreasing-timestamp error (two files
  concatenated, a clock jump).
* A step longer than :func:`imu_gap_threshold_ns` is a gap (``vio info`` lists them).
* :func:`imu_between` gives the samples of one frame interval: exactly
  :meth:`vio.types.ImuBatch.slice` (ends interpolated) where the stream is whole there,
  and never a sample interpolated across a gap or beyond the stream: the estimator must
  see the hole (``backend.imu_gap_s`` decides what it bridges with vision).

Times are int64 ns; samples are in the body (= IMU) frame.
"""

from __future__ import annotations

import numpy as np

from vio.datasets.table import Table
from vio.types import ImuBatch
from vio.warnings import warn

IMU_GAP_MIN_NS = 10_000_000  # IMU steps longer than max(5 x median, this) are gaps
IMU_MAX_REORDER_NS = 50_000_000  # IMU rows at most this much out of order are sorted (more: an error)
MAX_LISTED = 5  # rows named in one warning


def imu_gap_threshold_ns(t_ns: np.ndarray) -> float:
    """IMU steps longer than this are gaps [ns]: max(5 x the median step, ``IMU_GAP_MIN_NS``)."""
    med = float(np.median(np.diff(t_ns))) if len(t_ns) > 1 else float("nan")
    return max(5 * med, IMU_GAP_MIN_NS) if np.isfinite(med) else float(IMU_GAP_MIN_NS)


def imu_between(imu: ImuBatch, t0_ns: int, t1_ns: int, gap_ns: float) -> ImuBatch | None:
    """The IMU for the frame interval [t0_ns, t1_ns], never interpolated across a gap
    (:meth:`vio.types.ImuBatch.between`)."""
    return imu.between(t0_ns, t1_ns, gap_ns)


def sort_small_reorders(table: Table, t: np.ndarray, stream: str, warnings: list[str]) -> np.ndarray:
    """Row order that sorts stamps only a little out of order (every step back <= ``IMU_MAX_REORDER_NS``),
    with a warning; the identity when already sorted or when a step back is larger (the reader's
    decreasing-timestamp error then names the row)."""
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if len(back) == 0 or np.any(-dt[back] > IMU_MAX_REORDER_NS):
        return np.arange(len(t))
    rows = ", ".join(str(int(table.line_numbers[i + 1])) for i in back[:MAX_LISTED])
    msg = (f"{table.path}: {len(back)} row(s) out of time order by at most {-dt[back].min() / 1e6:.3g} ms "
           f"sorted ({stream}); rows {rows}{', ...' if len(back) > MAX_LISTED else ''}")
    warnings.append(msg)
    warn(msg)
    return np.argsort(t, kind="stable")
