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
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vio.datasets.groundtruth import find_mav0, read_ground_truth_files
from vio.datasets.imu_stream import IMU_MAX_REORDER_NS, imu_between, imu_gap_threshold_ns, sort_small_reorders
from vio.datasets.sensor_yaml import read_camera_yaml, read_imu_yaml
from vio.datasets.images import check_header_size, load_gray_image
from vio.datasets.streamcheck import (
    FRAME_DROP_FACTOR,
    IMU_MIN_RATE_HZ,
    IMU_NEAR_DUPLICATE_NS,
    Gap,
    StreamStats,
    check_imu_span,
    check_imu_units,
    clean_order,
    find_gaps,
    fmt_t,
    gap_text,
    median_dt,
    parse_stamps,
    stamp_list,
)
from vio.datasets.table import float_columns, read_table
from vio.errors import DatasetError, VioError
from vio.trajectory import span_indices
from vio.types import ImuBatch, ImuNoise, StereoFrame, StereoRig, Trajectory
from vio.warnings import warn

__all__ = ["EurocSequence", "Gap", "IMU_MAX_REORDER_NS", "StreamStats", "open_euroc", "find_mav0", "load_gray_image"]


@dataclass(frozen=True)
class EurocSequence:
    """An opened EuRoC folder. Images are decoded lazily.

    Attributes:
        root: the folder that contains ``mav0``.
        rig: cam0 (left) / cam1 (right) calibration; ``T_B_C`` from each ``T_BS``.
        imu: the whole IMU stream in the body (= IMU) frame (empty without ``imu0``).
        imu_noise: continuous-time noise densities from imu0/sensor.yaml (None without ``imu0``).
        frame_t_ns: (N,) int64 sorted timestamps of the frames [ns]: the paired stereo frames and the
            left images without a right partner between them.
        ground_truth: body-frame poses (``frame == "B"``) or None.
        ground_truth_source: the file the ground truth came from, or None.
        warnings: every tolerated problem, one line each.
        cam_stats, imu_stats: per-stream findings (rates, duplicates, gaps); ``imu_stats`` None without ``imu0``.
        unpaired_t_ns: (stamps only in cam0, stamps only in cam1), each (K,) int64.
        frame_gaps: dropped-frame gaps of the paired stream (index = paired frame after the gap,
            row = its cam0 data.csv line).
        cam_files: (left, right) file names (relative to ``camK/data``) per frame; right None for a
            left-only frame.
        cam_rows: (left, right) (N,) 1-based data.csv lines per frame (right 0 for a left-only frame).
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
    cam_files: tuple[tuple[str, ...], tuple[str | None, ...]] = field(repr=False)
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
        name = self.cam_files[cam][index]
        if name is None:
            raise VioError(f"frame {index} ({int(self.frame_t_ns[index])} ns) has no right image")
        return self.mav0 / f"cam{cam}" / "data" / name

    # -- images
    def _load_image(self, cam: int, index: int) -> np.ndarray:
        path = self.image_path(cam, index)
        ref = self.rig.left if cam == 0 else self.rig.right
        return load_gray_image(path, (ref.width, ref.height), self.mav0 / f"cam{cam}" / "sensor.yaml")

    def frame(self, index: int, defer_right: bool = False) -> StereoFrame:
        """Decode paired frame ``index`` (0-based) -> StereoFrame of (H, W) uint8 images.

        Raises DatasetError naming the file for a missing, empty, corrupt or
        unreadable image, or one whose size differs from the calibration. With
        ``defer_right`` the right image is decoded (and checked) at its first read.
        """
        n = len(self)
        if not -n <= index < n:
            raise VioError(f"frame index {index} out of range (sequence has {n} frames)")
        index %= n
        right = None
        if self.cam_files[1][index] is not None:
            right = (lambda: self._load_image(1, index)) if defer_right else self._load_image(1, index)
        return StereoFrame(index, int(self.frame_t_ns[index]), self._load_image(0, index), right)

    def index_range(self, start_s: float = 0.0, seconds: float | None = None) -> range:
        """Indices of the frames in [first + start_s, first + start_s + seconds] (all after start if None)."""
        return span_indices(self.frame_t_ns, start_s, seconds)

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
        (None if there are none), so the estimator sees the hole. The right images are
        decoded at their first read (the frontend matches stereo on keyframes only), unless a
        decoding thread calls ``StereoFrame.decode_right`` ahead (the pipeline with two threads
        does: it spends the second core's time to keep the decode off the tracking thread).
        """
        gap_ns = imu_gap_threshold_ns(self.imu.t_ns) if self.has_imu else 0.0
        prev: int | None = None
        for frame in (self.frame(i, defer_right=True) for i in self.index_range(start_s, seconds)):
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


# ----------------------------------------------------------------------------- helpers


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _require(path: Path, what: str) -> Path:
    if what == "folder":
        if not path.is_dir():
            raise DatasetError(path, "folder not found (EuRoC layout: mav0/cam0, mav0/cam1, mav0/imu0)")
    elif not path.is_file():
        raise DatasetError(path, "is a folder, expected a file" if path.is_dir() else "file not found")
    return path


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
    t_all = parse_stamps(table, nominal_hz, folder.name)
    keep = clean_order(table, t_all, folder.name, warnings)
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
    med = median_dt(t)
    gaps = find_gaps(t, rows, FRAME_DROP_FACTOR * med) if len(t) > 2 else ()
    stats = StreamStats(
        path=csv, rows=len(table), kept=len(t), duplicates=len(table) - len(t), t0_ns=int(t[0]), t1_ns=int(t[-1]),
        median_dt_ns=med, rate_hz=1e9 / med if med > 0 else float("nan"), nominal_rate_hz=nominal_hz, gaps=gaps,
    )
    return _Cam(stats, t, files, rows)


def _read_imu(folder: Path, noise: ImuNoise, warnings: list[str]) -> tuple[ImuBatch, StreamStats]:
    csv = _require(folder / "data.csv", "file")
    table = read_table(csv, 7)
    t_all = parse_stamps(table, noise.rate_hz, "imu0")
    values = float_columns(table, slice(1, 7))  # NaN/inf -> error with count and first row
    order = sort_small_reorders(table, t_all, "imu0", warnings)
    t_sorted = t_all[order]
    med_raw = float(np.median(np.diff(t_sorted))) if len(t_sorted) > 1 else 0.0
    near = int(min(IMU_NEAR_DUPLICATE_NS, med_raw / 5)) if med_raw > 0 else 0
    keep = order[clean_order(table, t_sorted, "imu0", warnings, near_ns=max(near, 1))]
    t = t_all[keep]
    rows = table.line_numbers[keep]
    gyro, acc = values[keep, 0:3], values[keep, 3:6]
    med = median_dt(t)
    gap_ns = imu_gap_threshold_ns(t)
    gaps = find_gaps(t, rows, gap_ns) if len(t) > 2 else ()
    rate = 1e9 / med if med > 0 else float("nan")
    stats = StreamStats(
        path=csv, rows=len(table), kept=len(t), duplicates=len(table) - len(t), t0_ns=int(t[0]), t1_ns=int(t[-1]),
        median_dt_ns=med, rate_hz=rate, nominal_rate_hz=noise.rate_hz, gaps=gaps,
    )
    if gaps:
        msg = f"{csv}: {len(gaps)} IMU gap(s) longer than {gap_ns / 1e6:.1f} ms: {gap_text(gaps)}"
        warnings.append(msg)
        warn(msg)
    if rate < IMU_MIN_RATE_HZ:
        msg = f"{csv}: IMU rate {rate:.1f} Hz is below {IMU_MIN_RATE_HZ:g} Hz; VIO degrades badly at low IMU rates"
        warnings.append(msg)
        warn(msg)
    check_imu_units(csv, t, gyro, acc, rows, warnings)
    return ImuBatch(t, gyro, acc), stats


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
    from vio.datasets.tumvi import read_dso_calibration

    # A TUM-VI download keeps its calibration in ROOT/dso (Kalibr files) instead of mav0/*/sensor.yaml.
    dso = None if (mav0 / "cam0" / "sensor.yaml").is_file() else read_dso_calibration(mav0.parent)
    if dso is not None:
        msg = f"{mav0}: no cam0/sensor.yaml; calibration from {dso[2]} (TUM-VI layout: camchain.yaml, imu_config.yaml)"
        warnings.append(msg)
        warn(msg)
    left = read_camera_yaml(mav0 / "cam0" / "sensor.yaml") if dso is None else dso[0].left
    right = read_camera_yaml(mav0 / "cam1" / "sensor.yaml") if dso is None else dso[0].right
    if (left.width, left.height) != (right.width, right.height):
        raise DatasetError(
            mav0 / "cam1" / "sensor.yaml",
            f"resolution {right.width}x{right.height} differs from cam0's {left.width}x{left.height}",
        )
    if dso is not None and has_imu and dso[1] is None:
        raise DatasetError(dso[2] / "imu_config.yaml", "IMU noise file not found (needed with dso/camchain.yaml)")
    noise = (read_imu_yaml(mav0 / "imu0" / "sensor.yaml") if dso is None else dso[1]) if has_imu else None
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
            f"no timestamp in common with cam0/data.csv (cam0 {fmt_t(a[0])} .. {fmt_t(a[-1])}, "
            f"cam1 {fmt_t(b[0])} .. {fmt_t(b[-1])}; nearest stamps differ by a median of {int(np.median(near))} ns); "
            "stereo frames are paired by exact timestamp",
        )
    # A left image without its right partner inside the stereo stream is still a frame: the tracker follows
    # it on the left image and the backend poses it (it is never a keyframe). Right-only images are dropped.
    left_only = only0[(only0 > paired[0]) & (only0 < paired[-1])]
    frame_t = np.union1d(paired, left_only)
    if len(only0) or len(only1):
        msg = (
            f"{mav0}: cam0 has {len(cams[0].t_ns)} frames, cam1 {len(cams[1].t_ns)}; {len(paired)} paired by timestamp, "
            f"{len(only0)} only in cam0 (first: {stamp_list(only0) or '-'}), "
            f"{len(only1)} only in cam1 (first: {stamp_list(only1) or '-'}); using the {len(paired)} paired frames"
            + (f" and {len(left_only)} left-only frames (tracked on the left image, no stereo)" if len(left_only) else "")
        )
        warnings.append(msg)
        warn(msg)
    j0 = np.searchsorted(cams[0].t_ns, frame_t)  # every frame has its left image
    at_pair = np.searchsorted(frame_t, paired)
    rows0 = cams[0].rows[j0]
    rows1 = np.zeros(len(frame_t), dtype=cams[1].rows.dtype)
    rows1[at_pair] = cams[1].rows[i1]
    files0 = tuple(cams[0].files[i] for i in j0)
    right_files: list[str | None] = [None] * len(frame_t)
    for k, i in zip(at_pair, i1):
        right_files[int(k)] = cams[1].files[i]
    files1 = tuple(right_files)
    drops: tuple[Gap, ...] = ()
    if len(frame_t) > 2:
        med = median_dt(frame_t)
        drops = find_gaps(frame_t, rows0, FRAME_DROP_FACTOR * med)
        if drops:
            msg = (
                f"{mav0 / 'cam0' / 'data.csv'}: {len(drops)} dropped-frame gap(s) (step > {FRAME_DROP_FACTOR} x median "
                f"{med / 1e6:.1f} ms): {gap_text(drops)}"
            )
            warnings.append(msg)
            warn(msg)
    # Image size from the PNG header of the first and last frame of each camera (no decode).
    for k, files in enumerate((files0, tuple(cams[1].files[i] for i in i1))):
        calib = mav0 / f"cam{k}" / "sensor.yaml"
        for f in dict.fromkeys((files[0], files[-1])):
            check_header_size(mav0 / f"cam{k}" / "data" / f, (left.width, left.height), calib)

    if noise is not None:
        imu, imu_stats = _read_imu(mav0 / "imu0", noise, warnings)
        check_imu_span(imu, imu_stats.path, frame_t, warnings)
    else:
        imu, imu_stats = ImuBatch(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3))), None

    gt, gt_src = read_ground_truth_files(mav0, Path(gt_tum) if gt_tum is not None else None, warnings)
    if gt is not None and gt_tum is None and not np.allclose(T_B_I, np.eye(4), atol=1e-12):
        gt = gt.with_frame(T_B_I, "B")  # T_W_I = T_W_B @ T_B_I
    if gt is not None and len(gt) > 0 and (gt.t_ns[-1] < paired[0] or gt.t_ns[0] > paired[-1]):
        msg = (
            f"{gt_src}: ground truth {fmt_t(gt.t_ns[0])} .. {fmt_t(gt.t_ns[-1])} does not overlap the frames "
            f"{fmt_t(paired[0])} .. {fmt_t(paired[-1])}"
        )
        warnings.append(msg)
        warn(msg)

    return EurocSequence(
        root=mav0.parent,
        rig=rig,
        imu=imu,
        imu_noise=noise,
        frame_t_ns=_ro(frame_t.astype(np.int64)),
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
