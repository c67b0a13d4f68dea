"""OpenCV stereo frontend: rectification, grid corners, KLT tracking, stereo matching, RANSAC, keyframes.

Imports only numpy, scipy, cv2 and the vio kernel. Output is plain typed data
(:class:`vio.types.FrameObservations`) in rectified pixels.

The names below are loaded on first use, so ``import vio.frontend.config`` (e.g. from
``vio.config``) does not import OpenCV.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Detector": "vio.frontend.config",
    "FrontendConfig": "vio.frontend.config",
    "OutlierRejection": "vio.frontend.config",
    "KeyframeDecision": "vio.frontend.keyframes",
    "KeyframeReason": "vio.frontend.keyframes",
    "KeyframeSelector": "vio.frontend.keyframes",
    "StereoTracker": "vio.frontend.tracker",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'vio.frontend' has no attribute {name!r}")
