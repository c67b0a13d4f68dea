"""Trajectory files: TUM, EuRoC ground-truth csv and KITTI, read strictly and written losslessly.

Formats:

* **TUM** ``t tx ty tz qx qy qz qw``: seconds, space separated, quaternion
  **x y z w** (w last). Written with exactly 9 decimals so int ns -> TUM -> int ns
  is the identity.
* **EuRoC csv** ``#timestamp, p_RS_R_x [m], ..., q_RS_w [], q_RS_x [], ...``:
  integer ns, comma separated, quaternion **w x y z**; 8 columns (pose) or 17
  (pose, velocity in R, gyro bias, accelerometer bias).
* **KITTI** 12 values per row (3x4 ``[R | t]`` row-major), no timestamps: from a
  KITTI ``times.txt`` (one float seconds value per line) when given, else
  ``t_ns = row index * 1e9`` so that association pairs poses by index (what evo
  does for KITTI).

Every pose is ``T_W_X``: frame X (``frame`` argument; "B" = body = IMU by
default, "C0" for KITTI's left camera) in the file's world frame W.

Validation (all errors are one-line :class:`~vio.errors.DatasetError` naming the
file and 1-based line): empty file, wrong column count, non-number, NaN/inf,
quaternion norm off 1 by more than 1e-2 (between 1e-6 and 1e-2: normalised
with one warning per file), KITTI rotation not orthonormal beyond 1e-2 or
det < 0 (beyond 1e-6: re-orthonormalised with a warning), timestamps that go
backwards (an unsorted file, e.g. two runs concatenated). Duplicate timestamps
follow :class:`DuplicatePolicy`: by default the later rows are dropped with one
warning naming them (real published estimates contain such rows, e.g. the
shared ``V1_02_estimate_tum.txt``); ``DuplicatePolicy.ERROR`` refuses them.
"""

from __future__ import annotations

import enum
import re
from pathlib import Path

import numpy as np

from vio.datasets.table import Table, float_columns, int_ns_column, ns_to_seconds_str, read_table, seconds_column_ns
from vio.errors import DatasetError, VioError
from vio.fsutil import atomic_write_text
from vio.types import Trajectory
from vio.warnings import warn

__all__ = [
    "DuplicatePolicy",
    "TrajectoryFormat",
    "EUROC_HEADER_17",
    "EUROC_HEADER_8",
    "detect_format",
    "read_euroc_csv",
    "read_euroc_states",
    "read_kitti",
    "read_trajectory",
    "read_tum",
    "write_euroc_csv",
    "write_kitti",
    "write_trajectory",
    "write_tum",
]

#: Quaternion norms further than this from 1 are normalised with a warning.
QUAT_WARN_TOL = 1e-6
#: Quaternion norms further than this from 1 are an error (likely not a quaternion / wrong columns).
QUAT_ERROR_TOL = 1e-2
#: TUM stamps beyond this many seconds (year 2262, the int64-ns limit) are ns/us/ms written as seconds.
TUM_MAX_ABS_SECONDS = 9.2e9

EUROC_HEADER_17 = (
    "#timestamp, p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z [], "
    "v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], b_w_RS_S_y [rad s^-1], "
    "b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)
EUROC_HEADER_8 = ", ".join(EUROC_HEADER_17.split(", ")[:8])


class TrajectoryFormat(enum.Enum):
    """Trajectory file formats."""

    TUM = "tum"
    EUROC = "euroc"
    KITTI = "kitti"


class DuplicatePolicy(enum.Enum):
    """What a reader does with rows whose timestamp equals the previous row's."""

    ERROR = "error"  # DatasetError naming the row
    KEEP_FIRST = "keep_first"  # drop the later rows, one warning naming them


# ----------------------------------------------------------------------------- validation helpers


def _check_stamps(
    table: Table, t_ns: np.ndarray, duplicates: DuplicatePolicy, unit: str = "s"
) -> np.ndarray:
    """Validate ordering of (N,) int64 stamps; return the (N,) bool mask of rows to keep."""

    def show(t: int) -> str:
        return f"{ns_to_seconds_str(t)} s" if unit == "s" else f"{int(t)} ns"

    keep = np.ones(len(t_ns), dtype=bool)
    if len(t_ns) < 2:
        return keep
    d = np.diff(t_ns)
    back = np.flatnonzero(d < 0)
    if len(back):
        k = int(back[0]) + 1
        raise DatasetError(
            table.path,
            f"timestamp {show(t_ns[k])} is before the previous row's {show(t_ns[k - 1])} "
            f"(line {int(table.line_numbers[k - 1])}): timestamps must increase "
            f"({len(back)} backward step(s); two runs concatenated in one file?)",
            row=int(table.line_numbers[k]),
        )
    dup = np.flatnonzero(d == 0) + 1
    if len(dup):
        k = int(dup[0])
        if duplicates is DuplicatePolicy.ERROR:
            raise DatasetError(
                table.path,
                f"duplicate timestamp {show(t_ns[k])} (same as line {int(table.line_numbers[k - 1])})",
                row=int(table.line_numbers[k]),
            )
        lines = ", ".join(str(int(n)) for n in table.line_numbers[dup[:5]]) + (", ..." if len(dup) > 5 else "")
        warn(
            f"{table.path}: dropped {len(dup)} row(s) repeating the previous row's timestamp "
            f"(lines {lines}); kept the first pose of each timestamp"
        )
        keep[dup] = False
    return keep


def _unit_quaternions(table: Table, q: np.ndarray) -> np.ndarray:
    """Validate (N, 4) quaternions (any component order) and return them normalised."""
    n = np.linalg.norm(q, axis=1)
    dev = np.abs(n - 1.0)
    bad = np.flatnonzero(dev > QUAT_ERROR_TOL)
    if len(bad):
        k = int(bad[0])
        raise DatasetError(
            table.path,
            f"quaternion norm {n[k]:.6g} is not 1 ({len(bad)} row(s) affected, first here): "
            "wrong columns or not a quaternion?",
            row=int(table.line_numbers[k]),
        )
    off = np.flatnonzero(dev > QUAT_WARN_TOL)
    if len(off):
        warn(
            f"{table.path}: {len(off)} quaternion(s) off unit norm by up to {dev.max():.1e} "
            f"(first at line {int(table.line_numbers[off[0]])}); normalised"
        )
    return q / n[:, None]


def _rotations_3x3(table: Table, R: np.ndarray) -> np.ndarray:
    """Validate (N, 3, 3) rotation matrices; re-orthonormalise the slightly-off ones."""
    from scipy.spatial.transform import Rotation

    cols = R[:, :, 0], R[:, :, 1], R[:, :, 2]
    # max |RᵀR - I| from the six column dot products, det as the triple product (a batched matmul
    # and np.linalg.det cost several times more on 100 000 small matrices)
    err = np.maximum.reduce([np.abs(np.einsum("ij,ij->i", cols[a], cols[b]) - float(a == b))
                             for a in range(3) for b in range(a, 3)])
    det = np.einsum("ij,ij->i", np.cross(cols[0], cols[1]), cols[2])
    bad = np.flatnonzero((err > QUAT_ERROR_TOL) | (det <= 0))
    if len(bad):
        k = int(bad[0])
        raise DatasetError(
            table.path,
            f"rotation is not orthonormal with det +1 (max |R^T R - I| = {err[k]:.3g}, det = {det[k]:.3g}; "
            f"{len(bad)} row(s) affected, first here)",
            row=int(table.line_numbers[k]),
        )
    off = np.flatnonzero(err > QUAT_WARN_TOL)
    if len(off):
        warn(
            f"{table.path}: {len(off)} rotation(s) off orthonormal by up to {err.max():.1e} "
            f"(first at line {int(table.line_numbers[off[0]])}); re-orthonormalised"
        )
        R = R.copy()
        R[off] = Rotation.from_matrix(R[off]).as_matrix()
    return R


def _check_finite(traj: Trajectory, what: str) -> None:
    bad = ~(np.isfinite(traj.p_W_X).all(axis=1) & np.isfinite(traj.R_W_X).all(axis=(1, 2)))
    if bad.any():
        k = int(np.argmax(bad))
        raise VioError(f"{what}: pose {k} (t = {int(traj.t_ns[k])} ns) is NaN or inf; refusing to write it")


def _fmt(values: np.ndarray) -> list[str]:
    """Shortest round-trip decimal strings for a (N, K) float array, one line per row (space separated)."""
    return [" ".join(map(repr, row)) for row in np.asarray(values, dtype=np.float64).tolist()]


def _frame_words(frame: str) -> str:
    names = {"B": "B (body = IMU)", "C0": "C0 (cam0, left camera)", "C1": "C1 (cam1, right camera)"}
    return names.get(frame, frame)


# ----------------------------------------------------------------------------- TUM


def read_tum(path: str | Path, frame: str = "B", *, duplicates: DuplicatePolicy = DuplicatePolicy.KEEP_FIRST) -> Trajectory:
    """Read a TUM trajectory ``t tx ty tz qx qy qz qw`` (seconds; ``#`` comments; space or comma separated).

    Timestamps are parsed exactly into int64 ns. ``frame`` names the moving frame X
    of the poses ``T_W_X`` (positions [m], quaternion x y z w).
    """
    table = read_table(path, 8)
    vals = float_columns(table, slice(0, 8))
    huge = np.flatnonzero(np.abs(vals[:, 0]) > TUM_MAX_ABS_SECONDS)
    if len(huge):
        k = int(huge[0])
        raise DatasetError(
            table.path,
            f"timestamp {table.rows[k][0]} is not plausible as seconds (> 9.2e9 s, after the year 2262): "
            "nanoseconds, microseconds or milliseconds in a TUM file? TUM stamps are seconds "
            "(EuRoC csv takes int ns)",
            row=int(table.line_numbers[k]),
        )
    t = seconds_column_ns(table, 0)
    vals = vals[:, 1:8]
    q = _unit_quaternions(table, vals[:, 3:7])
    keep = _check_stamps(table, t, duplicates, unit="s")
    return Trajectory.from_quat_xyzw(t[keep], vals[keep, 0:3], q[keep], frame)


def _tum_text(traj: Trajectory, header: str | None) -> str:
    lines = [f"# {h}".rstrip() for h in (header.splitlines() if header else [])]
    f = traj.frame
    lines.append(
        f"# timestamp[s] tx ty tz qx qy qz qw: pose T_W_{f} of frame {_frame_words(f)} in world frame W "
        f"(position p_W_{f} [m], unit quaternion q_W_{f} x y z w, w >= 0)"
    )
    stamps = [ns_to_seconds_str(t) for t in traj.t_ns.tolist()]
    rows = _fmt(np.hstack([traj.p_W_X, traj.quat_xyzw()])) if len(traj) else []
    lines += [f"{s} {r}" for s, r in zip(stamps, rows)]
    return "\n".join(lines) + "\n"


def write_tum(path: str | Path, traj: Trajectory, header: str | None = None) -> None:
    """Write ``traj`` as a TUM file (atomically).

    Seconds with exactly 9 decimals, positions [m] and quaternions (x y z w,
    w >= 0) with shortest round-trip digits, space separated; ``#`` header lines:
    ``header`` (each of its lines) and one stating columns, frame and world frame.
    evo's ``read_tum_trajectory_file`` loads it unmodified.
    """
    _check_finite(traj, f"write_tum {path}")
    atomic_write_text(path, _tum_text(traj, header))


# ----------------------------------------------------------------------------- EuRoC csv


def _read_euroc(
    path: str | Path, ncols: tuple[int, ...], last_col: int, duplicates: DuplicatePolicy
) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
    """((t_ns, p, q_xyzw) of the kept rows, (N, last_col - 1) float columns 1.. of the kept rows)."""
    table = read_table(path, ncols)
    t = int_ns_column(table, 0)
    vals = float_columns(table, slice(1, last_col))
    q_wxyz = _unit_quaternions(table, vals[:, 3:7])
    keep = _check_stamps(table, t, duplicates, unit="ns")
    traj_parts = (t[keep], vals[keep, 0:3], q_wxyz[keep][:, [1, 2, 3, 0]])
    return traj_parts, vals[keep]


def read_euroc_csv(
    path: str | Path, frame: str = "B", *, duplicates: DuplicatePolicy = DuplicatePolicy.KEEP_FIRST
) -> Trajectory:
    """Read poses from a EuRoC ground-truth csv (8 or 17 columns; quaternion **w x y z**; int ns)."""
    (t, p, q_xyzw), _ = _read_euroc(path, (8, 17), 8, duplicates)
    return Trajectory.from_quat_xyzw(t, p, q_xyzw, frame)


def read_euroc_states(
    path: str | Path, *, duplicates: DuplicatePolicy = DuplicatePolicy.KEEP_FIRST
) -> tuple[Trajectory, np.ndarray, np.ndarray, np.ndarray]:
    """Read a 17-column EuRoC ``state_groundtruth_estimate0/data.csv``.

    Returns:
        (body trajectory T_W_B, v_W (N, 3) body velocity in W [m/s],
        bias_gyro (N, 3) [rad/s], bias_acc (N, 3) [m/s^2]).
    """
    (t, p, q_xyzw), vals = _read_euroc(path, (17,), 17, duplicates)
    traj = Trajectory.from_quat_xyzw(t, p, q_xyzw, "B")
    return traj, vals[:, 7:10].copy(), vals[:, 10:13].copy(), vals[:, 13:16].copy()


def write_euroc_csv(
    path: str | Path,
    traj: Trajectory,
    v_W: np.ndarray | None = None,
    bias_gyro: np.ndarray | None = None,
    bias_acc: np.ndarray | None = None,
) -> None:
    """Write a EuRoC ground-truth csv (atomically) with EuRoC's own header line.

    Args:
        traj: poses T_W_X; stamps written as int ns, quaternion w x y z (w >= 0).
        v_W: (N, 3) velocity in W [m/s]; bias_gyro (N, 3) [rad/s]; bias_acc (N, 3)
            [m/s^2]. All three given: 17 columns; none: 8 columns.
    """
    _check_finite(traj, f"write_euroc_csv {path}")
    extra = [v_W, bias_gyro, bias_acc]
    given = [e is not None for e in extra]
    if any(given) and not all(given):
        raise VioError("write_euroc_csv: give v_W, bias_gyro and bias_acc together (17 columns) or none (8 columns)")
    cols = [traj.p_W_X, traj.quat_wxyz()] if len(traj) else [np.zeros((0, 3)), np.zeros((0, 4))]
    if all(given):
        for name, e in zip(("v_W", "bias_gyro", "bias_acc"), extra):
            if np.shape(e) != (len(traj), 3):
                raise VioError(f"write_euroc_csv: {name} must have shape ({len(traj)}, 3), got {np.shape(e)}")
        cols += [np.asarray(e, dtype=np.float64) for e in extra]
    vals = np.hstack(cols)
    rows = [",".join(map(repr, r)) for r in vals.tolist()]
    lines = [EUROC_HEADER_17 if all(given) else EUROC_HEADER_8]
    lines += [f"{t},{r}" for t, r in zip(traj.t_ns.tolist(), rows)]
    atomic_write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- KITTI


def read_kitti(
    path: str | Path,
    times: str | Path | None = None,
    frame: str = "C0",
    *,
    duplicates: DuplicatePolicy = DuplicatePolicy.KEEP_FIRST,
) -> Trajectory:
    """Read KITTI poses (12 values per row: 3x4 ``[R | t]`` row-major, T_W_X with X = ``frame``).

    Timestamps come from ``times`` (a KITTI ``times.txt``: one seconds value per
    line, same row count) when given, else ``t_ns = row index * 1e9`` (poses
    then pair by index, as evo does for KITTI).
    """
    table = read_table(path, 12)
    M = float_columns(table, slice(0, 12)).reshape(-1, 3, 4)
    R = _rotations_3x3(table, M[:, :, :3])
    if times is None:
        t = np.arange(len(table), dtype=np.int64) * 1_000_000_000
        return Trajectory(t, M[:, :, 3], R, frame)
    ttable = read_table(times, 1)
    if len(ttable) != len(table):
        raise DatasetError(ttable.path, f"has {len(ttable)} timestamps but {table.path} has {len(table)} poses")
    t = seconds_column_ns(ttable, 0)
    keep = _check_stamps(ttable, t, duplicates, unit="s")
    return Trajectory(t[keep], M[keep, :, 3], R[keep], frame)


def write_kitti(path: str | Path, traj: Trajectory, *, times_path: str | Path | None = None) -> None:
    """Write KITTI poses (atomically): 12 values per row, shortest round-trip digits.

    KITTI has no timestamps; with ``times_path`` they are written there as seconds
    with 9 decimals (one per line).
    """
    _check_finite(traj, f"write_kitti {path}")
    M = traj.matrices()[:, :3, :].reshape(-1, 12)
    atomic_write_text(path, "".join(line + "\n" for line in _fmt(M)))
    if times_path is not None:
        atomic_write_text(times_path, "".join(ns_to_seconds_str(t) + "\n" for t in traj.t_ns.tolist()))


# ----------------------------------------------------------------------------- dispatch

_INT = re.compile(r"^[+]?\d+$")
_SPLIT = re.compile(r"[\s,]+")


def detect_format(path: str | Path) -> TrajectoryFormat:
    """Guess a trajectory file's format from its header and first data row.

    12 columns: KITTI. 17 columns, a EuRoC header (``p_RS_R_x`` or ``[ns]``), or
    8 comma-separated columns with an integer first value: EuRoC csv (quaternion
    w x y z). Otherwise 8 columns: TUM (a space-separated file is never taken for
    EuRoC: a TUM file with ns stamps is refused by :func:`read_tum` instead of
    being read with the wrong quaternion order).
    """
    path = Path(path)
    try:
        with path.open("r", encoding="utf-8-sig", errors="replace") as fh:
            header = ""
            for lineno, line in enumerate(fh, start=1):
                s = line.strip()
                if not s:
                    continue
                if s.startswith(("#", "%")):
                    header = s
                    continue
                tokens = [t for t in _SPLIT.split(s) if t]
                n = len(tokens)
                if n == 12:
                    return TrajectoryFormat.KITTI
                if n in (8, 17):
                    euroc_header = "p_RS_R" in header or "[ns]" in header
                    csv_int = "," in s and bool(_INT.match(tokens[0]))
                    if euroc_header or csv_int or n == 17:
                        return TrajectoryFormat.EUROC
                    return TrajectoryFormat.TUM
                raise DatasetError(
                    path,
                    f"cannot tell the trajectory format from {n} columns: expected TUM (8: t x y z qx qy qz qw), "
                    "EuRoC csv (8 or 17, integer ns, quaternion w x y z) or KITTI (12)",
                    row=lineno,
                )
    except FileNotFoundError:
        raise DatasetError(path, "file not found") from None
    except IsADirectoryError:
        raise DatasetError(path, "is a folder, expected a file") from None
    except OSError as err:
        raise DatasetError(path, f"cannot read: {err.strerror}") from err
    raise DatasetError(path, "no data rows (empty file)")


def read_trajectory(
    path: str | Path,
    fmt: TrajectoryFormat | None = None,
    times: str | Path | None = None,
    frame: str | None = None,
    *,
    duplicates: DuplicatePolicy = DuplicatePolicy.KEEP_FIRST,
) -> Trajectory:
    """Read a trajectory in ``fmt`` (auto-detected with :func:`detect_format` when None).

    ``times`` is used for KITTI only; ``frame`` defaults to "B" (TUM, EuRoC) or "C0" (KITTI).
    """
    fmt = detect_format(path) if fmt is None else TrajectoryFormat(fmt)
    if times is not None and fmt is not TrajectoryFormat.KITTI:
        raise DatasetError(times, f"a times file only applies to KITTI poses, {path} is {fmt.value}")
    if fmt is TrajectoryFormat.TUM:
        return read_tum(path, frame or "B", duplicates=duplicates)
    if fmt is TrajectoryFormat.EUROC:
        return read_euroc_csv(path, frame or "B", duplicates=duplicates)
    return read_kitti(path, times, frame or "C0", duplicates=duplicates)


def write_trajectory(path: str | Path, traj: Trajectory, fmt: TrajectoryFormat, header: str | None = None) -> None:
    """Write ``traj`` in ``fmt`` (``header`` applies to TUM only; EuRoC keeps its own header)."""
    fmt = TrajectoryFormat(fmt)
    if fmt is TrajectoryFormat.TUM:
        write_tum(path, traj, header)
    elif fmt is TrajectoryFormat.EUROC:
        write_euroc_csv(path, traj)
    else:
        write_kitti(path, traj)
