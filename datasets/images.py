"""Image files of an ASL/EuRoC folder: PNG headers checked without decoding, and decoding to grayscale
with one-line errors naming the file (missing, empty, truncated, corrupt, wrong size or depth)."""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from vio.errors import DatasetError

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_size(data: bytes) -> tuple[int, int] | None:
    if len(data) >= 24 and data[:8] == _PNG_SIGNATURE and data[12:16] == b"IHDR":
        return struct.unpack(">II", data[16:24])
    return None


def _png_problem(data: bytes) -> str | None:
    """Structural PNG check (chunk lengths, CRCs, IEND) so libpng never sees a broken file.

    The chunks are read in place (``memoryview``, no copies): it runs on every decoded image.
    """
    pos = 8
    n = len(data)
    view = memoryview(data)
    while pos + 8 <= n:
        length, ctype = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        if end > n:
            return f"truncated PNG ({ctype.decode('latin-1')} chunk at byte {pos} needs {end} bytes, file has {n})"
        if zlib.crc32(view[pos + 4 : end - 4]) != struct.unpack_from(">I", data, end - 4)[0]:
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


def check_header_size(path: Path, size_wh: tuple[int, int], calib: Path) -> None:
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
