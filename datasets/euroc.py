"""EuRoC / ASL folder reader with fail-fast validation.

Layout (exactly as EuRoC ships it; ``ROOT`` or ``ROOT/mav0`` may be given)::

    ROOT/mav0/cam0/{data.csv, sensor.yaml, data/<t_ns>.png}
    ROOT/mav0/cam1/{...}
    ROOT/mav0/imu0/{data.csv, sensor.yaml}
    ROOT/mav0/state_groundtruth_estimate0/{data.csv, sensor.yaml}   (optional)
    ROOT/mav0/vicon0/{data.csv, sensor.yaml}                        (optional)
    ROOT/mav0/mocap0/{data.csv, sensor.yaml}                        (optional; TUM-VI's IMU pose)

Everything is checked at :func:`open_euroc` time except image decoding, which
is lazy (a 20-minute sequence is never read into memory): files are only
stat'ed up front, and :meth:`EurocSequence.frame` decodes one stereo pair with
checks. Problems that make the data unusable raise a one-line
:class:`~vio.errors.DatasetError` naming the file (and the 1-based data.csv
line); problems that can be tolerated are recorded in
``EurocSequence.warnings`` and logged through :func:`vio.warnings.warn`.

Frames: vio's body frame B is the IMU. Camera extrinsics are EuRoC's ``T_BS``
(camera -> body); if ``imu0/sensor.yaml`` has a ``T_BS`` other than identity,
cameras and ground truth are re-expressed in the IMU frame (with a warning).
Ground truth from ``state_groundtruth_estimate0`` (else ``vicon0``, else TUM-VI's ``mocap0``) is moved to the
body frame with that folder's ``T_BS``: ``T_W_B = T_W_S @ inv(T_BS)``.

Policies for bad or surprising input (each one is a one-line error or a warning naming the file):

* Timestamps: int64 ns. Decreasing -> error, except IMU rows that are only a little
  out of order (each step back shorter than ``imu_stream.IMU_MAX_REORDER_NS``): sorted, with a
  warning. Exact duplicates -> warning, the later row is dropped (IMU rows closer
  than ``IMU_NEAR_DUPLICATE_NS`` too).
* Time unit: a stream whose median step only makes sense in s/ms/us is an
  error that states both interpretations; decimal stamps ('1403715273.26') and
  a header declaring another unit ('#timestamp [us]') too.
* Stereo: cam0/cam1 are paired by timestamp (never by row order); unpaired
  frames -> warning with counts and first stamps; the intersection is used.
* Images: listed but missing -> error at open; empty/corrupt/unreadable or a
  size other than the calibration's -> error when decoded (the first and last
  image of each camera are size-checked from their PNG header at open).
* IMU: no ``imu0`` folder -> warning, the sequence has no IMU (``has_imu`` False,
  ``imu_noise`` None: the estimator runs stereo-only). An IMU that starts after the
  first frame or ends before the last -> warning (those frames are posed by
  vision); one that does not overlap the frames at all -> error showing both
  ranges. NaN/inf -> error; gaps (> max(5 x median step, 10 ms)) and dropped
  frames (> 1.5 x median step) -> warnings with positions; rate below 100 Hz ->
  warning. :meth:`EurocSequence.frames_with_imu` never interpolates across a gap:
  a frame interval touching one gets only the real samples in it (or None).
* Units at rest (lowest-motion 1 s window): |mean acc| near 1 -> error
  ("looks like g"): running on it would diverge, and scaling is the user's
  decision; |mean acc| far from 9.81 m/s^2 otherwise -> warning; gyro values
  that look like deg/s -> warning.
"""

from __future__ import annotations

import os
import re
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vio.datasets.imu_stream import IMU_MAX_REORDER_NS, imu_between, imu_gap_threshold_ns, sort_small_reorders
from vio.datasets.sensor_yaml import read_body_T_BS, read_camera_yaml, read_imu_yaml
from vio.datasets.table import Table, float_columns, int_ns_column, read_table, seconds_to_ns
from vio.errors import DatasetError, VioError
from vio.types import ImuBatch, ImuNoise, StereoFrame, StereoRig, Trajectory
from vio.warnings import warn

__all__ = ["EurocSequence", "Gap", "IMU_MAX_REORDER_NS", "StreamStats", "open_euroc", "find_mav0", "load_gray_image"]

GRAVITY_M_S2 = 9.81
IMU_MIN_RATE_HZ = 100.0
IMU_NEAR_DUPLICATE_NS = 1_000_000  # IMU steps shorter than min(this, median / 5) are near-duplicates
FRAME_DROP_FACTOR = 1.5  # frame steps longer than this x median are dropped frames
MAX_LISTED = 5  # positions named in one warning

_PLACEHOLDER = re.compile(r"PATH_TO_\w+|\$\{?[A-Za-z_]\w*\}?|%[A-Za-z_]\w*%|<[^<>]+>|\bYOUR_\w+|\bTODO\b")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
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


@dataclass(frozen=True)
class EurocSequence:
    """An opened EuRoC folder. Images are decoded lazily.

    Attributes:
        root: the folder that contains ``mav0``.
        rig: cam0 (left) / cam1 (right) calibration; ``T_B_C`` from each ``T_BS``.
        imu: the whole IMU stream in the body (= IMU) frame (empty without ``imu0``).
        imu_noise: continuous-time noise densities from imu0/sensor.yaml (None without ``imu0``).
        frame_t_ns: (N,) int64 sorted timestamps of the paired stereo frames [ns].
        ground_truth: body-frame poses (``frame == "B"``) or None.
        ground_truth_source: the file the ground truth came from, or None.
        warnings: every tolerated problem, one line each.
        cam_stats, imu_stats: per-stream findings (rates, duplicates, gaps); ``imu_stats`` None without ``imu0``.
        unpaired_t_ns: (stamps only in cam0, stamps only in cam1), each (K,) int64.
        frame_gaps: dropped-frame gaps of the paired stream (index = paired frame after the gap,
            row = its cam0 data.csv line).
        cam_files: (left, right) file names (relative to ``camK/data``) per paired frame.
        cam_rows: (left, right) (N,) 1-based data.csv lines per paired frame.
    """

    root: Path
    rig: StereoRig
    imu: ImuBatch
    imu_noise: ImuNoise | None
    frame_t_ns: np.ndarray
    ground_truth: Trajectory | None
    ground_truth_source: Path | None
    warnings: list[str]
    cam_stats: tuple[StreamStats, StreamStats]
    imu_stats: StreamStats | None
    unpaired_t_ns: tuple[np.ndarray, np.ndarray]
    frame_gaps: tuple[Gap, ...]
    cam_files: tuple[tuple[str, ...], tuple[str, ...]] = field(repr=False)
    cam_rows: tuple[np.ndarray, np.ndarray] = field(repr=False)

    # -- basic queries
    @property
    def mav0(self) -> Path:
        return self.root / "mav0"

    @property
    def name(self) -> str:
        """The dataset folder's name (e.g. ``V1_01_easy``)."""
        return self.root.name

    def __len__(self) -> int:
        return len(self.frame_t_ns)

    @property
    def has_imu(self) -> bool:
        """Whether the folder has an IMU stream (without one the estimator runs stereo-only)."""
        return self.imu_noise is not None and len(self.imu) > 0

    @property
    def duration_s(self) -> float:
        """Span of the paired frames [s]."""
        return float(self.frame_t_ns[-1] - self.frame_t_ns[0]) * 1e-9 if len(self) > 1 else 0.0

    def image_path(self, cam: int, index: int) -> Path:
        """Path of paired frame ``index``'s image of camera ``cam`` (0 = left, 1 = right)."""
        if cam not in (0, 1):
            raise VioError(f"camera index must be 0 or 1, got {cam}")
        return self.mav0 / f"cam{cam}" / "data" / self.cam_files[cam][index]

    # -- images
    def _load_image(self, cam: int, index: int) -> np.ndarray:
        path = self.image_path(cam, index)
        ref = self.rig.left if cam == 0 else self.rig.right
        return load_gray_image(path, (ref.width, ref.height), self.mav0 / f"cam{cam}" / "sensor.yaml")

    def frame(self, index: int) -> StereoFrame:
        """Decode paired frame ``index`` (0-based) -> StereoFrame of (H, W) uint8 images.

        Raises DatasetError naming the file for a missing, empty, corrupt or
        unreadable image, or one whose size differs from the calibration.
        """
        n = len(self)
        if not -n <= index < n:
            raise VioError(f"frame index {index} out of range (sequence has {n} frames)")
        index %= n
        return StereoFrame(index, int(self.frame_t_ns[index]), self._load_image(0, index), self._load_image(1, index))

    def index_range(self, start_s: float = 0.0, seconds: float | None = None) -> range:
        """Indices of the frames in [first + start_s, first + start_s + seconds] (all after start if None)."""
        if len(self) == 0:
            return range(0)
        t0 = int(self.frame_t_ns[0]) + int(round(start_s * 1e9))
        i0 = int(np.searchsorted(self.frame_t_ns, t0, side="left"))
        if seconds is None:
            return range(i0, len(self))
        t1 = t0 + int(round(seconds * 1e9))
        i1 = int(np.searchsorted(self.frame_t_ns, t1, side="right"))
        return range(i0, max(i0, i1))

    def frames(self, start_s: float = 0.0, seconds: float | None = None) -> Iterator[StereoFrame]:
        """Decode the frames of :meth:`index_range` one at a time."""
        for i in self.index_range(start_s, seconds):
            yield self.frame(i)

    def frames_with_imu(
        self, start_s: float = 0.0, seconds: float | None = None
    ) -> Iterator[tuple[StereoFrame, ImuBatch | None]]:
        """Frames with the IMU batch covering [t_prev_frame, t_frame] (ends interpolated); None first.

        Where the IMU has a gap (:attr:`StreamStats.gaps`) or does not reach, nothing is
        interpolated across it: the batch holds only the real samples of the interval
        (None if there are none), so the estimator sees the hole.
        """
        gap_ns = imu_gap_threshold_ns(self.imu.t_ns) if self.has_imu else 0.0
        prev: int | None = None
        for frame in self.frames(start_s, seconds):
            batch = None if prev is None or not self.has_imu else imu_between(self.imu, prev, frame.t_ns, gap_ns)
            prev = frame.t_ns
            yield frame, batch

    def subset_span(self, start_s: float = 0.0, seconds: float | None = None) -> "EurocSequence":
        """The same sequence restricted to the frames of :meth:`index_range` (IMU and ground truth kept whole)."""
        idx = np.asarray(self.index_range(start_s, seconds), dtype=np.int64)
        if len(idx) == 0:
            raise VioError(f"no frames in [{start_s}, {start_s} + {seconds}] s of {self.root}")
        return replace(
            self,
            frame_t_ns=_ro(self.frame_t_ns[idx]),
            cam_files=tuple(tuple(f[i] for i in idx) for f in self.cam_files),  # type: ignore[arg-type]
            cam_rows=(_ro(self.cam_rows[0][idx]), _ro(self.cam_rows[1][idx])),
            frame_gaps=tuple(
                replace(g, index=g.index - int(idx[0]), offset_s=float(g.t_ns - self.frame_t_ns[idx[0]]) * 1e-9)
                for g in self.frame_gaps
                if idx[0] < g.index <= idx[-1]
            ),
        )


# ----------------------------------------------------------------------------- images


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) >= 24 and data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    return None


def _png_problem(data: bytes) -> str | None:
    """Structural PNG check (chunk lengths, CRCs, IEND) so libpng never sees a broken file."""
    pos = 8
    n = len(data)
    while pos + 8 <= n:
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        ctype = data[pos + 4 : pos + 8]
        end = pos + 12 + length
        if end > n:
            return f"truncated PNG ({ctype.decode('latin-1')} chunk at byte {pos} needs {end} bytes, file has {n})"
        (crc,) = struct.unpack(">I", data[end - 4 : end])
        if zlib.crc32(data[pos + 4 : end - 4]) & 0xFFFFFFFF != crc:
            return f"corrupt PNG (CRC error in {ctype.decode('latin-1')} chunk at byte {pos})"
        if ctype == b"IEND":
            return None
        pos = end
    return f"truncated PNG (no IEND chunk in {n} bytes)"


def load_gray_image(path: Path, size_wh: tuple[int, int], calib: Path | None = None) -> np.ndarray:
    """Decode one image as (H, W) uint8 grayscale, checking it fully.

    Raises DatasetError naming ``path`` if it is missing, empty, unreadable,
    not a decodable image (PNGs are CRC-checked first) or not ``size_wh``
    (width, height) [px] as the calibration ``calib`` says.
    """
    import cv2

    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise DatasetError(path, "image file not found") from None
    except OSError as err:
        raise DatasetError(path, f"cannot read image: {err.strerror}") from None
    if not data:
        raise DatasetError(path, "image file is empty (0 bytes)")
    if data[:8] == _PNG_SIGNATURE:
        problem = _png_problem(data)
        if problem:
            raise DatasetError(path, problem)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None or img.size == 0:
        raise DatasetError(path, f"not a decodable image ({len(data)} bytes)")
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / max(1.0, float(np.iinfo(img.dtype).max)))
    h, w = img.shape[:2]
    if (w, h) != tuple(size_wh):
        where = f" ({calib})" if calib else ""
        raise DatasetError(path, f"image is {w}x{h} px, the calibration{where} says {size_wh[0]}x{size_wh[1]}")
    return img


def _check_header_size(path: Path, size_wh: tuple[int, int], calib: Path) -> None:
    """Size check from the PNG header only (no decode); other formats are left to decoding."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(24)
    except OSError as err:
        raise DatasetError(path, f"cannot read image: {err.strerror}") from None
    if not head:
        raise DatasetError(path, "image file is empty (0 bytes)")
    wh = _png_size(head)
    if wh is not None and wh != tuple(size_wh):
        raise DatasetError(path, f"image is {wh[0]}x{wh[1]} px, the calibration ({calib}) says {size_wh[0]}x{size_wh[1]}")


# ----------------------------------------------------------------------------- helpers


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _fmt_t(t_ns: int) -> str:
    return f"{int(t_ns) // 1_000_000_000}.{int(t_ns) % 1_000_000_000:09d} s"


def _stamp_list(stamps: np.ndarray) -> str:
    s = ", ".join(str(int(t)) for t in stamps[:MAX_LISTED])
    return s + (", ..." if len(stamps) > MAX_LISTED else "")


def find_mav0(root: str | Path) -> Path:
    """Resolve a user path (ROOT or ROOT/mav0) to the ``mav0`` folder, with clear errors."""
    text = str(root)
    path = Path(os.path.expanduser(text))
    if not path.exists():
        m = _PLACEHOLDER.search(text)
        if m:
            raise DatasetError(
                text, f"path contains the unexpanded placeholder '{m.group(0)}'; replace it with the dataset folder"
            )
        raise DatasetError(path, "dataset folder not found")
    if not path.is_dir():
        raise DatasetError(path, "is a file, expected a EuRoC dataset folder (ROOT containing mav0/)")
    if (path / "mav0").is_dir():
        return path / "mav0"
    if path.name == "mav0" or (path / "cam0").is_dir() or (path / "imu0").is_dir():
        return path
    raise DatasetError(path / "mav0", "folder not found: expected the EuRoC layout ROOT/mav0/{cam0,cam1,imu0}")


def _require(path: Path, what: str) -> Path:
    if what == "folder":
        if not path.is_dir():
            raise DatasetError(path, "folder not found (EuRoC layout: mav0/cam0, mav0/cam1, mav0/imu0)")
    elif not path.is_file():
        raise DatasetError(path, "is a folder, expected a file" if path.is_dir() else "file not found")
    return path


def _check_time_unit(table: Table, t_ns: np.ndarray, nominal_hz: float, stream: str) -> None:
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


def _declared_unit(table: Table) -> str | None:
    """The unit in a ``#timestamp [ns],...`` header, lower case, or None."""
    if not table.header:
        return None
    m = re.match(r"\[([^\]]+)\]", " ".join(table.header[1:2])) if table.header[0].lower().startswith("timestamp") else None
    return m.group(1).strip().lower() if m else None


def _parse_stamps(table: Table, nominal_hz: float, stream: str) -> np.ndarray:
    unit = _declared_unit(table)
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
    _check_time_unit(table, t, nominal_hz, stream)
    return t


def _clean_order(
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


def _gaps(t: np.ndarray, rows: np.ndarray, threshold_ns: float) -> tuple[Gap, ...]:
    dt = np.diff(t)
    idx = np.flatnonzero(dt > threshold_ns) + 1
    return tuple(
        Gap(int(i), int(rows[i]), int(t[i]), int(dt[i - 1]), float(t[i] - t[0]) * 1e-9) for i in idx
    )


def _gap_text(gaps: tuple[Gap, ...]) -> str:
    s = "; ".join(f"row {g.row} at +{g.offset_s:.3f} s: {g.dt_ns / 1e6:.1f} ms" for g in gaps[:MAX_LISTED])
    return s + ("; ..." if len(gaps) > MAX_LISTED else "")


def _median_dt(t: np.ndarray) -> float:
    return float(np.median(np.diff(t))) if len(t) > 1 else float("nan")


@dataclass(frozen=True)
class _Cam:
    stats: StreamStats
    t_ns: np.ndarray
    files: list[str]
    rows: np.ndarray


def _read_cam(folder: Path, nominal_hz: float, warnings: list[str]) -> _Cam:
    csv = _require(folder / "data.csv", "file")
    data_dir = _require(folder / "data", "folder")
    table = read_table(csv, 2)
    t_all = _parse_stamps(table, nominal_hz, folder.name)
    keep = _clean_order(table, t_all, folder.name, warnings)
    t = t_all[keep]
    rows = table.line_numbers[keep]
    files = [table.rows[i][1] for i in keep]
    # File names should be the stamp (EuRoC); association is by the csv stamp regardless.
    mismatched = [
        k for k, (ti, f) in enumerate(zip(t.tolist(), files)) if os.path.splitext(os.path.basename(f))[0] != str(ti)
    ]
    if mismatched:
        k = mismatched[0]
        msg = (
            f"{csv}:{int(rows[k])}: file name {files[k]!r} does not match its timestamp {int(t[k])} "
            f"({len(mismatched)} row(s)); images are associated by the data.csv timestamp"
        )
        warnings.append(msg)
        warn(msg)
    # Every listed image must exist (stat only; one directory listing).
    try:
        present = set(os.listdir(data_dir))
    except OSError as err:
        raise DatasetError(data_dir, f"cannot list image folder: {err.strerror}") from None
    missing = [k for k, f in enumerate(files) if f not in present and not (data_dir / f).is_file()]
    if missing:
        k = missing[0]
        raise DatasetError(
            csv,
            f"image {data_dir / files[k]} listed here is missing on disk ({len(missing)} of {len(files)} missing)",
            row=int(rows[k]),
        )
    med = _median_dt(t)
    gaps = _gaps(t, rows, FRAME_DROP_FACTOR * med) if len(t) > 2 else ()
    stats = StreamStats(
        path=csv, rows=len(table), kept=len(t), duplicates=len(table) - len(t), t0_ns=int(t[0]), t1_ns=int(t[-1]),
        median_dt_ns=med, rate_hz=1e9 / med if med > 0 else float("nan"), nominal_rate_hz=nominal_hz, gaps=gaps,
    )
    return _Cam(stats, t, files, rows)


def _read_imu(folder: Path, noise: ImuNoise, warnings: list[str]) -> tuple[ImuBatch, StreamStats]:
    csv = _require(folder / "data.csv", "file")
    table = read_table(csv, 7)
    t_all = _parse_stamps(table, noise.rate_hz, "imu0")
    values = float_columns(table, slice(1, 7))  # NaN/inf -> error with count and first row
    order = sort_small_reorders(table, t_all, "imu0", warnings)
    t_sorted = t_all[order]
    med_raw = float(np.median(np.diff(t_sorted))) if len(t_sorted) > 1 else 0.0
    near = int(min(IMU_NEAR_DUPLICATE_NS, med_raw / 5)) if med_raw > 0 else 0
    keep = order[_clean_order(table, t_sorted, "imu0", warnings, near_ns=max(near, 1))]
    t = t_all[keep]
    rows = table.line_numbers[keep]
    gyro, acc = values[keep, 0:3], values[keep, 3:6]
    med = _median_dt(t)
    gap_ns = imu_gap_threshold_ns(t)
    gaps = _gaps(t, rows, gap_ns) if len(t) > 2 else ()
    rate = 1e9 / med if med > 0 else float("nan")
    stats = StreamStats(
        path=csv, rows=len(table), kept=len(t), duplicates=len(table) - len(t), t0_ns=int(t[0]), t1_ns=int(t[-1]),
        median_dt_ns=med, rate_hz=rate, nominal_rate_hz=noise.rate_hz, gaps=gaps,
    )
    if gaps:
        msg = f"{csv}: {len(gaps)} IMU gap(s) longer than {gap_ns / 1e6:.1f} ms: {_gap_text(gaps)}"
        warnings.append(msg)
        warn(msg)
    if rate < IMU_MIN_RATE_HZ:
        msg = f"{csv}: IMU rate {rate:.1f} Hz is below {IMU_MIN_RATE_HZ:g} Hz; VIO degrades badly at low IMU rates"
        warnings.append(msg)
        warn(msg)
    _check_units(csv, t, gyro, acc, rows, warnings)
    return ImuBatch(t, gyro, acc), stats


def _check_units(csv: Path, t: np.ndarray, gyro: np.ndarray, acc: np.ndarray, rows: np.ndarray, warnings: list[str]) -> None:
    """Units sanity at rest: acceleration in g (an error: running on it would diverge), gyro in deg/s (a warning)."""
    n = len(t)
    if n < 2:
        return
    med = _median_dt(t)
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


def _check_imu_span(imu: ImuBatch, csv: Path, frames_t_ns: np.ndarray, warnings: list[str]) -> None:
    """No overlap with the frames -> error (a clock problem); partial cover -> a warning naming how much is missing."""
    t0, t1 = int(frames_t_ns[0]), int(frames_t_ns[-1])
    i0, i1 = int(imu.t_ns[0]), int(imu.t_ns[-1])
    span = f"IMU {_fmt_t(i0)} .. {_fmt_t(i1)}, stereo frames {_fmt_t(t0)} .. {_fmt_t(t1)}"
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


def _read_ground_truth(mav0: Path, gt_tum: Path | None, warnings: list[str]) -> tuple[Trajectory | None, Path | None]:
    from vio.datasets import trajectory_io

    if gt_tum is not None:
        path = Path(gt_tum)
        if not path.is_file():
            raise DatasetError(path, "ground-truth TUM file not found")
        return trajectory_io.read_tum(path, "B"), path
    for name in ("state_groundtruth_estimate0", "vicon0", "mocap0"):
        folder = mav0 / name
        csv = folder / "data.csv"
        if not csv.is_file():
            continue
        traj = trajectory_io.read_euroc_csv(csv)
        yaml_path = folder / "sensor.yaml"
        if yaml_path.is_file():
            T_B_S = read_body_T_BS(yaml_path)
        else:
            T_B_S = np.eye(4)
            msg = f"{yaml_path}: not found; assuming the ground truth is the body frame (T_BS = identity)"
            warnings.append(msg)
            warn(msg)
        # The file holds T_W_S; the body pose is T_W_B = T_W_S @ T_S_B.
        return traj.with_frame(np.linalg.inv(T_B_S), "B"), csv
    if (mav0 / "leica0" / "data.csv").is_file():
        msg = f"{mav0 / 'leica0'}: position-only ground truth is not used (no orientation); pass --gt TUM"
        warnings.append(msg)
        warn(msg)
    return None, None


# ----------------------------------------------------------------------------- entry point


def open_euroc(root: str | Path, *, gt_tum: str | Path | None = None) -> EurocSequence:
    """Open and validate a EuRoC/ASL folder (``ROOT`` or ``ROOT/mav0``).

    ``gt_tum`` overrides the folder's ground truth with a TUM file (body frame).
    Raises DatasetError (one line: file[:row]: reason) for anything unusable.
    """
    mav0 = find_mav0(root)
    warnings: list[str] = []
    for name in ("cam0", "cam1"):
        _require(mav0 / name, "folder")
    has_imu = (mav0 / "imu0").is_dir()
    if not has_imu:
        msg = f"{mav0 / 'imu0'}: folder not found; no IMU, the estimator runs stereo-only (world = first body pose)"
        warnings.append(msg)
        warn(msg)
    left = read_camera_yaml(mav0 / "cam0" / "sensor.yaml")
    right = read_camera_yaml(mav0 / "cam1" / "sensor.yaml")
    if (left.width, left.height) != (right.width, right.height):
        raise DatasetError(
            mav0 / "cam1" / "sensor.yaml",
            f"resolution {right.width}x{right.height} differs from cam0's {left.width}x{left.height}",
        )
    noise = read_imu_yaml(mav0 / "imu0" / "sensor.yaml") if has_imu else None
    T_B_I = np.asarray(noise.T_B_S) if noise is not None else np.eye(4)
    if not np.allclose(T_B_I, np.eye(4), atol=1e-12):
        # vio's body frame is the IMU: re-express the cameras (and below the ground truth) in it.
        T_I_B = np.linalg.inv(T_B_I)
        left = replace(left, T_B_C=T_I_B @ left.T_B_C)
        right = replace(right, T_B_C=T_I_B @ right.T_B_C)
        noise = replace(noise, T_B_S=np.eye(4)) if noise is not None else None
        msg = (
            f"{mav0 / 'imu0' / 'sensor.yaml'}: T_BS is not identity; camera extrinsics and ground truth are "
            "re-expressed in the IMU frame (vio's body frame is the IMU)"
        )
        warnings.append(msg)
        warn(msg)
    rig = StereoRig(left, right)

    cams = [
        _read_cam(mav0 / f"cam{k}", cam.rate_hz, warnings) for k, cam in enumerate((left, right))
    ]
    # Stereo pairing by timestamp, never by row order.
    paired, i0, i1 = np.intersect1d(cams[0].t_ns, cams[1].t_ns, assume_unique=True, return_indices=True)
    only0 = np.setdiff1d(cams[0].t_ns, paired, assume_unique=True)
    only1 = np.setdiff1d(cams[1].t_ns, paired, assume_unique=True)
    if len(paired) == 0:
        a, b = cams[0].t_ns, cams[1].t_ns
        j = np.clip(np.searchsorted(b, a), 1, max(1, len(b) - 1))
        near = np.minimum(np.abs(b[j] - a), np.abs(b[j - 1] - a)) if len(b) > 1 else np.abs(b[0] - a)
        raise DatasetError(
            mav0 / "cam1" / "data.csv",
            f"no timestamp in common with cam0/data.csv (cam0 {_fmt_t(a[0])} .. {_fmt_t(a[-1])}, "
            f"cam1 {_fmt_t(b[0])} .. {_fmt_t(b[-1])}; nearest stamps differ by a median of {int(np.median(near))} ns); "
            "stereo frames are paired by exact timestamp",
        )
    if len(only0) or len(only1):
        msg = (
            f"{mav0}: cam0 has {len(cams[0].t_ns)} frames, cam1 {len(cams[1].t_ns)}; {len(paired)} paired by timestamp, "
            f"{len(only0)} only in cam0 (first: {_stamp_list(only0) or '-'}), "
            f"{len(only1)} only in cam1 (first: {_stamp_list(only1) or '-'}); using the {len(paired)} paired frames"
        )
        warnings.append(msg)
        warn(msg)
    rows0, rows1 = cams[0].rows[i0], cams[1].rows[i1]
    files0 = tuple(cams[0].files[i] for i in i0)
    files1 = tuple(cams[1].files[i] for i in i1)
    drops: tuple[Gap, ...] = ()
    if len(paired) > 2:
        med = _median_dt(paired)
        drops = _gaps(paired, rows0, FRAME_DROP_FACTOR * med)
        if drops:
            msg = (
                f"{mav0 / 'cam0' / 'data.csv'}: {len(drops)} dropped-frame gap(s) (step > {FRAME_DROP_FACTOR} x median "
                f"{med / 1e6:.1f} ms): {_gap_text(drops)}"
            )
            warnings.append(msg)
            warn(msg)
    # Image size from the PNG header of the first and last frame of each camera (no decode).
    for k, files in enumerate((files0, files1)):
        calib = mav0 / f"cam{k}" / "sensor.yaml"
        for f in dict.fromkeys((files[0], files[-1])):
            _check_header_size(mav0 / f"cam{k}" / "data" / f, (left.width, left.height), calib)

    if noise is not None:
        imu, imu_stats = _read_imu(mav0 / "imu0", noise, warnings)
        _check_imu_span(imu, imu_stats.path, paired, warnings)
    else:
        imu, imu_stats = ImuBatch(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))), None

    gt, gt_src = _read_ground_truth(mav0, Path(gt_tum) if gt_tum is not None else None, warnings)
    if gt is not None and gt_tum is None and not np.allclose(T_B_I, np.eye(4), atol=1e-12):
        gt = gt.with_frame(T_B_I, "B")  # T_W_I = T_W_B @ T_B_I
    if gt is not None and len(gt) > 0 and (gt.t_ns[-1] < paired[0] or gt.t_ns[0] > paired[-1]):
        msg = (
            f"{gt_src}: ground truth {_fmt_t(gt.t_ns[0])} .. {_fmt_t(gt.t_ns[-1])} does not overlap the frames "
            f"{_fmt_t(paired[0])} .. {_fmt_t(paired[-1])}"
        )
        warnings.append(msg)
        warn(msg)

    return EurocSequence(
        root=mav0.parent,
        rig=rig,
        imu=imu,
        imu_noise=noise,
        frame_t_ns=_ro(paired.astype(np.int64)),
        ground_truth=gt,
        ground_truth_source=gt_src,
        warnings=warnings,
        cam_stats=(cams[0].stats, cams[1].stats),
        imu_stats=imu_stats,
        unpaired_t_ns=(_ro(only0), _ro(only1)),
        frame_gaps=drops,
        cam_files=(files0, files1),
        cam_rows=(_ro(rows0), _ro(rows1)),
    )
