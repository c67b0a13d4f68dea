"""Decode one ``sensor_msgs/msg/Image`` or ``CompressedImage`` into an (H, W) uint8 grayscale array.

Encodings: ``mono8``/``8UC1``, ``mono16``/``16UC1`` (either byte order), ``bgr8``/``rgb8``/
``bgra8``/``rgba8`` and their 16-bit forms. Colour is converted with OpenCV's BGR/RGB -> gray
weights, 16 bits are scaled by 255/65535, exactly as the ASL reader treats 16-bit or colour PNGs,
so a converted folder gives the same pixels. Anything else is a one-line DatasetError naming
the bag and the topic.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import DatasetError

__all__ = ["ENCODINGS", "decode_image"]

# encoding -> (channels, bytes per channel, cv2 colour conversion name or None)
ENCODINGS: dict[str, tuple[int, int, str | None]] = {
    "mono8": (1, 1, None), "8uc1": (1, 1, None), "mono16": (1, 2, None), "16uc1": (1, 2, None),
    "bgr8": (3, 1, "COLOR_BGR2GRAY"), "rgb8": (3, 1, "COLOR_RGB2GRAY"),
    "bgra8": (4, 1, "COLOR_BGRA2GRAY"), "rgba8": (4, 1, "COLOR_RGBA2GRAY"),
    "bgr16": (3, 2, "COLOR_BGR2GRAY"), "rgb16": (3, 2, "COLOR_RGB2GRAY"),
    "bgra16": (4, 2, "COLOR_BGRA2GRAY"), "rgba16": (4, 2, "COLOR_RGBA2GRAY"),
}


def _raw(msg: Any, bag: Path, topic: str) -> np.ndarray:
    import cv2

    enc = str(msg.encoding).lower()
    if enc not in ENCODINGS:
        raise DatasetError(bag, f"topic {topic}: unknown image encoding {msg.encoding!r} "
                           f"(supported: {', '.join(sorted(ENCODINGS))})")
    ch, depth, conv = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.asarray(msg.data, dtype=np.uint8)
    if step < w * ch * depth or len(data) < step * h:
        raise DatasetError(bag, f"topic {topic}: image data has {len(data)} bytes, {w}x{h} {msg.encoding} with step "
                           f"{step} needs {max(step, w * ch * depth) * h}")
    rows = data[: step * h].reshape(h, step)[:, : w * ch * depth]
    if depth == 2:
        img = rows.view(">u2" if msg.is_bigendian else "<u2").astype(np.uint16)
    else:
        img = rows
    img = img.reshape(h, w, ch) if ch > 1 else img.reshape(h, w)
    if conv is not None:
        img = cv2.cvtColor(img, getattr(cv2, conv))
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / 65535.0)
    return np.ascontiguousarray(img)


def _compressed(msg: Any, bag: Path, topic: str) -> np.ndarray:
    import cv2

    data = np.asarray(msg.data, dtype=np.uint8)
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if len(data) else None
    if img is None or img.size == 0:
        raise DatasetError(bag, f"topic {topic}: compressed image ({msg.format!r}, {len(data)} bytes) is not decodable")
    if img.dtype != np.uint8:
        img = cv2.convertScaleAbs(img, alpha=255.0 / float(np.iinfo(img.dtype).max))
    return img


def decode_image(msg: Any, bag: Path, topic: str, size_wh: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8 gray image of ``msg``; DatasetError if undecodable or not ``size_wh`` (width, height) [px]."""
    img = _compressed(msg, bag, topic) if hasattr(msg, "format") else _raw(msg, bag, topic)
    h, w = img.shape[:2]
    if (w, h) != tuple(size_wh):
        raise DatasetError(bag, f"topic {topic}: image at {int(msg.header.stamp.sec)}.{int(msg.header.stamp.nanosec):09d} s "
                           f"is {w}x{h} px, the calibration says {size_wh[0]}x{size_wh[1]}")
    return img
