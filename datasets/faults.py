"""Perturbed copies of an ASL/EuRoC folder: the faults recorded data from real robots has.

``inject(src, dst, faults, seed)`` hard-links every file of ``src`` into ``dst``
(so a copy of a 60 s sequence costs no disk) and rewrites only what a fault
touches: csv rows removed or re-stamped, images darkened, blacked out or
blurred (written as new files, never through a link into the source). Every
fault names its time window in seconds from the first stereo frame.

Kinds (:class:`FaultKind`):

* ``drop_frames``: remove single stereo frames at random, ``value`` = probability per frame;
* ``drop_block``: remove every stereo frame in the window;
* ``drop_right``: remove the right image (cam1 row) of frames, ``value`` = probability per frame
  in the window (EuRoC MH_04 and V2_03 have such unpaired frames);
* ``imu_gap``: remove the IMU rows in the window;
* ``imu_shift``: add ``value`` seconds to every IMU timestamp (a camera-IMU clock offset);
* ``exposure``: multiply the pixel values of both images in the window by ``value``;
* ``blackout``: black images in the window (lens covered);
* ``blur``: Gaussian blur of sigma ``value`` px on both images in the window.
"""

from __future__ import annotations

import enum
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vio.errors import DatasetError


class FaultKind(enum.Enum):
    DROP_FRAMES = "drop_frames"
    DROP_BLOCK = "drop_block"
    DROP_RIGHT = "drop_right"
    IMU_GAP = "imu_gap"
    IMU_SHIFT = "imu_shift"
    EXPOSURE = "exposure"
    BLACKOUT = "blackout"
    BLUR = "blur"


@dataclass(frozen=True)
class Fault:
    """One fault: ``kind`` over [start_s, start_s + duration_s] from the first stereo frame
    (duration None: to the end), with its ``value`` (see the module docstring)."""

    kind: FaultKind
    start_s: float = 0.0
    duration_s: float | None = None
    value: float = 0.0

    def window_ns(self, t0_ns: int) -> tuple[int, int]:
        lo = t0_ns + int(round(self.start_s * 1e9))
        hi = np.iinfo(np.int64).max if self.duration_s is None else lo + int(round(self.duration_s * 1e9))
        return lo, hi


def _mav0(root: Path) -> Path:
    root = Path(root)
    mav = root / "mav0" if (root / "mav0").is_dir() else root
    if not (mav / "cam0" / "data.csv").is_file():
        raise DatasetError(mav / "cam0" / "data.csv", "not found: expected an ASL/EuRoC folder")
    return mav


def link_copy(src: Path, dst: Path) -> Path:
    """Hard-link every file of ``src`` into a new folder ``dst`` (copy where links are impossible)."""
    src, dst = Path(src), Path(dst)
    if dst.exists():
        raise DatasetError(dst, "already exists; a fault copy needs a new folder")

    def link(s: str, d: str) -> None:
        try:
            os.link(s, d)
        except OSError:
            shutil.copy2(s, d)

    shutil.copytree(src, dst, copy_function=link)
    return dst


def _rows(path: Path) -> tuple[list[str], list[str]]:
    lines = path.read_text(encoding="utf-8").splitlines()
    return [ln for ln in lines if ln.startswith("#")], [ln for ln in lines if ln.strip() and not ln.startswith("#")]


def _write_new(path: Path, text: str) -> None:
    """Replace ``path`` by a new file (never write through a hard link into the source)."""
    path.unlink()
    path.write_text(text, encoding="utf-8")


def _stamp(row: str) -> int:
    return int(row.split(",", 1)[0])


def _rewrite_csv(path: Path, keep) -> None:
    header, rows = _rows(path)
    _write_new(path, "\n".join(header + [r for r in rows if keep(r)]) + "\n")


def _map_images(mav: Path, lo: int, hi: int, fn) -> None:
    import cv2

    for cam in ("cam0", "cam1"):
        _, rows = _rows(mav / cam / "data.csv")
        for row in rows:
            t, name = (s.strip() for s in row.split(",", 1))
            if lo <= int(t) <= hi:
                path = mav / cam / "data" / name
                img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
                if img is None:
                    continue
                out = fn(img)
                path.unlink()
                cv2.imwrite(str(path), out, [cv2.IMWRITE_PNG_COMPRESSION, 0])


def inject(src: Path, dst: Path, faults: list[Fault], seed: int = 0) -> Path:
    """Write a copy of ASL folder ``src`` at ``dst`` with ``faults`` applied in order; returns ``dst``."""
    import cv2

    _mav0(src)  # a clear error before anything is copied
    dst_root = link_copy(Path(src), Path(dst))
    mav = _mav0(dst_root)
    rng = np.random.default_rng(seed)
    _, cam_rows = _rows(mav / "cam0" / "data.csv")
    t0 = min(_stamp(r) for r in cam_rows)
    for f in faults:
        lo, hi = f.window_ns(t0)
        inside = lambda r: lo <= _stamp(r) <= hi  # noqa: E731
        if f.kind is FaultKind.DROP_FRAMES:
            drop = {_stamp(r) for r in cam_rows if inside(r) and rng.random() < f.value}
            for cam in ("cam0", "cam1"):
                _rewrite_csv(mav / cam / "data.csv", lambda r: _stamp(r) not in drop)
        elif f.kind is FaultKind.DROP_BLOCK:
            for cam in ("cam0", "cam1"):
                _rewrite_csv(mav / cam / "data.csv", lambda r: not inside(r))
        elif f.kind is FaultKind.DROP_RIGHT:
            drop = {_stamp(r) for r in cam_rows if inside(r) and rng.random() < (f.value or 1.0)}
            _rewrite_csv(mav / "cam1" / "data.csv", lambda r: _stamp(r) not in drop)
        elif f.kind is FaultKind.IMU_GAP:
            _rewrite_csv(mav / "imu0" / "data.csv", lambda r: not inside(r))
        elif f.kind is FaultKind.IMU_SHIFT:
            header, rows = _rows(mav / "imu0" / "data.csv")
            shift = int(round(f.value * 1e9))
            shifted = [f"{_stamp(r) + shift},{r.split(',', 1)[1]}" for r in rows]
            _write_new(mav / "imu0" / "data.csv", "\n".join(header + shifted) + "\n")
        elif f.kind is FaultKind.EXPOSURE:
            gain = float(f.value)
            _map_images(mav, lo, hi, lambda im: np.clip(im.astype(np.float32) * gain, 0, 255).astype(im.dtype))
        elif f.kind is FaultKind.BLACKOUT:
            _map_images(mav, lo, hi, lambda im: np.zeros_like(im))
        elif f.kind is FaultKind.BLUR:
            sigma = float(f.value)
            _map_images(mav, lo, hi, lambda im: cv2.GaussianBlur(im, (0, 0), sigma))
        else:  # pragma: no cover - the enum is closed
            raise ValueError(f.kind)
        _, cam_rows = _rows(mav / "cam0" / "data.csv")
    return dst_root
