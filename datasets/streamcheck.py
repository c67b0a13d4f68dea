"""Timestamped streams of an ASL/EuRoC folder: stamps parsed and unit-checked, duplicates and small
reorders cleaned, gaps found, IMU units and span sanity-checked (the checks behind :func:`open_euroc`).

Times are int64 ns; every finding is a warning line (appended to the caller's list and logged) or a
:class:`vio.errors.DatasetError` naming the file and row.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vio.datasets.table import Table, int_ns_column, seconds_to_ns
from vio.errors import DatasetError
from vio.types import ImuBatch
from vio.warnings import warn

GRAVITY_M_S2 = 9.81
IMU_MIN_RATE_HZ = 100.0
IMU_NEAR_DUPLICATE_NS = 1_000_000  # IMU steps shorter than min(this, median / 5) are near-duplicates
FRAME_DROP_FACTOR = 1.5  # frame steps longer than this x median are dropped frames
MAX_LISTED = 5  # positions named in one warning
_UNITS = (("s", 1e9), ("ms", 1e6), ("us", 1e3))


@dataclass(frozen=True)
class Gap:
    """A long step in a stream.

    Attributes:
        index: index (in the cleaned stream) of the sample after the gap.
        row: 1-based data.csv line of that sample.
        t_ns: timestamp of that sample [ns].
        dt_ns: the step [ns].
        offset_s: time of the sample after the gap since the stream start [s].
    """

    index: int
    row: int
    t_ns: int
    dt_ns: int
    offset_s: float


@dataclass(frozen=True)
class StreamStats:
    """What the reader found in one stream (for ``vio info``).

    Attributes:
        path: the data.csv.
        rows: data rows in the file.
        kept: samples kept after dropping duplicates.
        duplicates: rows dropped as (near-)duplicate stamps.
        t0_ns, t1_ns: first and last kept stamp [ns].
        median_dt_ns: median step [ns].
        rate_hz: rate measured from the median step [Hz].
        nominal_rate_hz: rate from sensor.yaml [Hz].
        gaps: long steps (dropped frames for cameras, gaps for the IMU).
    """

    path: Path
    rows: int
    kept: int
    duplicates: int
    t0_ns: int
    t1_ns: int
    median_dt_ns: float
    rate_hz: float
    nominal_rate_hz: float
    gaps: tuple[Gap, ...] = ()


def fmt_t(t_ns: int) -> str:
    return f"{int(t_ns) // 1_000_000_000}.{int(t_ns) % 1_000_000_000:09d} s"


def stamp_list(stamps: np.ndarray) -> str:
    s = ", ".join(str(int(t)) for t in stamps[:MAX_LISTED])
    return s + (", ..." if len(stamps) > MAX_LISTED else "")


def check_time_unit(table: Table, t_ns: np.ndarray, nominal_hz: float, stream: str) -> None:
    """Error if the stamps only make sense in another unit than ns (s, ms or us stamps read as ns)."""
    if len(t_ns) < 3:
        return
    dt = np.diff(t_ns)
    dt = dt[dt > 0]
    if len(dt) == 0:
        return
    med = float(np.median(dt))
    rate_ns = 1e9 / med
    lo, hi = nominal_hz / 10.0, nominal_hz * 10.0
    if lo <= rate_ns <= hi:
        return
    for unit, ns_per in _UNITS:
        rate_u = 1e9 / (med * ns_per)
        if lo <= rate_u <= hi:
            raise DatasetError(
                table.path,
                f"timestamps look like {unit}, not ns: read as ns the median step is {med:.6g} ns "
                f"({rate_ns:.4g} Hz); read as {unit} it is {med:.6g} {unit} ({rate_u:.4g} Hz, "
                f"{stream} nominal {nominal_hz:g} Hz); EuRoC data.csv stamps are integer nanoseconds",
                row=int(table.line_numbers[0]),
            )


def declared_unit(table: Table) -> str | None:
    """The unit in a ``#timestamp [ns],...`` header, lower case, or None."""
    if not table.header:
        return None
    m = re.match(r"\[([^\]]+)\]", " ".join(table.header[1:2])) if table.header[0].lower().startswith("timestamp") else None
    return m.group(1).strip().lower() if m else None


def parse_stamps(table: Table, nominal_hz: float, stream: str) -> np.ndarray:
    unit = declared_unit(table)
    if unit is not None and unit not in ("ns", "nsec", "nanoseconds"):
        raise DatasetError(
            table.path,
            f"the header declares timestamps in [{unit}]; EuRoC data.csv stamps must be integer nanoseconds [ns] "
            "(convert the column, e.g. us x 1000)",
        )
    first = table.rows[0][0]
    if not re.fullmatch(r"[+-]?\d+", first):
        try:
            as_ns = seconds_to_ns(first)
        except (ValueError, OverflowError):
            as_ns = None
        if as_ns is not None:
            raise DatasetError(
                table.path,
                f"timestamp {first!r} is not an integer number of nanoseconds: read as seconds it is "
                f"{as_ns} ns, read as ns it would be a fraction of a nanosecond; EuRoC data.csv stamps are integer ns",
                row=int(table.line_numbers[0]),
            )
    t = int_ns_column(table, 0)
    check_time_unit(table, t, nominal_hz, stream)
    return t


def clean_order(
    table: Table, t: np.ndarray, stream: str, warnings: list[str], near_ns: int = 0
) -> np.ndarray:
    """Indices of rows kept: error on decreasing stamps, drop (near-)duplicates with a warning."""
    dt = np.diff(t)
    if np.any(dt < 0):
        i = int(np.argmax(dt < 0)) + 1
        count = int((dt < 0).sum())
        raise DatasetError(
            table.path,
            f"timestamp {int(t[i])} is before the previous row's {int(t[i - 1])} (decreasing timestamps, "
            f"{count} place(s), first here); sort or repair the file",
            row=int(table.line_numbers[i]),
        )
    keep = np.ones(len(t), dtype=bool)
    if near_ns <= 1:
        keep[1:] = dt > 0
    elif np.any(dt < near_ns):
        last = t[0]
        for i in range(1, len(t)):  # greedy, relative to the last kept stamp
            if t[i] - last < near_ns:
                keep[i] = False
            else:
                last = t[i]
    if not keep.all():
        bad = np.flatnonzero(~keep)
        rows = ", ".join(str(int(table.line_numbers[i])) for i in bad[:MAX_LISTED])
        what = "duplicate timestamps" if near_ns <= 1 else f"duplicate or near-duplicate timestamps (< {near_ns / 1e6:.3g} ms apart)"
        msg = (
            f"{table.path}: {len(bad)} row(s) with {what} dropped ({stream}); "
            f"rows {rows}{', ...' if len(bad) > MAX_LISTED else ''}"
        )
        warnings.append(msg)
        warn(msg)
    return np.flatnonzero(keep)


def find_gaps(t: np.ndarray, rows: np.ndarray, threshold_ns: float) -> tuple[Gap, ...]:
    dt = np.diff(t)
    idx = np.flatnonzero(dt > threshold_ns) + 1
    return tuple(
        Gap(int(i), int(rows[i]), int(t[i]), int(dt[i - 1]), float(t[i] - t[0]) * 1e-9) for i in idx
    )


def gap_text(gaps: tuple[Gap, ...]) -> str:
    s = "; ".join(f"row {g.row} at +{g.offset_s:.3f} s: {g.dt_ns / 1e6:.1f} ms" for g in gaps[:MAX_LISTED])
    return s + ("; ..." if len(gaps) > MAX_LISTED else "")


def median_dt(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else float("nan")


def check_imu_units(csv: Path, t: np.ndarray, gyro: np.ndarray, acc: np.ndarray, rows: np.ndarray, warnings: list[str]) -> None:
    """Units sanity at rest: acceleration in g (an error: running on it would diverge), gyro in deg/s (a warning)."""
    n = len(t)
    if n < 2:
        return
    med = median_dt(t)
    win = int(max(2, min(n, round(1e9 / med)))) if med > 0 else n  # ~1 s of samples
    # Lowest-motion ~1 s window (half-overlapping): smallest relative std of |acc| plus mean |gyro|.
    acc_n = np.linalg.norm(acc, axis=1)
    gyr_n = np.linalg.norm(gyro, axis=1)
    starts = np.arange(0, n - win + 1, max(1, win // 2))
    c1 = np.concatenate([[0.0], np.cumsum(acc_n)])
    c2 = np.concatenate([[0.0], np.cumsum(acc_n**2)])
    cg = np.concatenate([[0.0], np.cumsum(gyr_n)])
    mean_a = (c1[starts + win] - c1[starts]) / win
    var_a = np.maximum((c2[starts + win] - c2[starts]) / win - mean_a**2, 0.0)
    mean_g = (cg[starts + win] - cg[starts]) / win
    score = np.sqrt(var_a) / np.maximum(mean_a, 1e-9) + mean_g
    s = int(starts[int(np.argmin(score))])
    seg_acc = acc[s : s + win]
    seg_gyr = gyro[s : s + win]
    a = float(np.linalg.norm(seg_acc.mean(axis=0)))
    where = f"rows {int(rows[s])}-{int(rows[min(s + win, n) - 1])}"
    if 0.5 <= a <= 2.0:
        raise DatasetError(
            csv,
            f"accelerations look like g, expected m/s^2: |mean acc| at rest ({where}) is {a:.3f}; "
            f"multiply the acceleration columns by {GRAVITY_M_S2}",
            row=int(rows[s]),
        )
    if not (GRAVITY_M_S2 * 0.7 <= a <= GRAVITY_M_S2 * 1.3):
        msg = f"{csv}: |mean acc| at rest ({where}) is {a:.3f} m/s^2, far from {GRAVITY_M_S2}; check the accelerometer units/scale"
        warnings.append(msg)
        warn(msg)
    g_rest = float(np.linalg.norm(seg_gyr, axis=1).mean())
    g_p99 = float(np.percentile(gyr_n, 99))
    if g_rest > 1.0 or g_p99 > 20.0:
        msg = (
            f"{csv}: gyro values look like deg/s, expected rad/s (mean |gyro| at rest {g_rest:.3g}, "
            f"99th percentile {g_p99:.3g}); multiply by pi/180 if so"
        )
        warnings.append(msg)
        warn(msg)


def check_imu_span(imu: ImuBatch, csv: Path, frames_t_ns: np.ndarray, warnings: list[str]) -> None:
    """No overlap with the frames -> error (a clock problem); partial cover -> a warning naming how much is missing."""
    t0, t1 = int(frames_t_ns[0]), int(frames_t_ns[-1])
    i0, i1 = int(imu.t_ns[0]), int(imu.t_ns[-1])
    span = f"IMU {fmt_t(i0)} .. {fmt_t(i1)}, stereo frames {fmt_t(t0)} .. {fmt_t(t1)}"
    if i0 >= t1 or i1 <= t0:
        raise DatasetError(csv, f"IMU does not cover the image time span at all: {span}; check clocks/time offsets")
    parts = []
    if i0 > t0:
        parts.append(f"starts {(i0 - t0) * 1e-9:.3f} s after the first frame")
    if i1 < t1:
        parts.append(f"ends {(t1 - i1) * 1e-9:.3f} s before the last frame")
    if parts:
        msg = f"{csv}: the IMU {' and '.join(parts)} ({span}); frames without IMU are posed by vision"
        warnings.append(msg)
        warn(msg)
