"""Keyframe selection: rotation-compensated parallax, tracked fraction and time gap."""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np

from vio.frontend.config import FrontendConfig
from vio.frontend.outliers import apply_homography, row_norm


class KeyframeReason(enum.Enum):
    """Why a frame became a keyframe (``NONE``: it did not)."""

    NONE = "none"
    FIRST = "first"
    PARALLAX = "parallax"
    TRACKED_FRACTION = "tracked_fraction"
    TIME_GAP = "time_gap"
    FEW_TRACKS = "few_tracks"


@dataclass(frozen=True)
class KeyframeDecision:
    """Outcome of :meth:`KeyframeSelector.decide`.

    Attributes:
        reason: the rule that fired, ``NONE`` for a non-keyframe.
        parallax_px: median rotation-compensated displacement since the last keyframe [px].
        tracked_fraction: share of the last keyframe's tracks still alive.
    """

    reason: KeyframeReason
    parallax_px: float
    tracked_fraction: float

    @property
    def is_keyframe(self) -> bool:
        return self.reason is not KeyframeReason.NONE


class KeyframeSelector:
    """Decides per frame whether the backend should create a state.

    It keeps the last keyframe's track ids and rectified left pixels and the
    rotation accumulated since then (rectified left camera), so the parallax is
    measured after removing the rotation: ``|uv - K R_cur_kf K^-1 uv_kf|``.
    """

    def __init__(self, cfg: FrontendConfig, K: np.ndarray) -> None:
        self.cfg = cfg
        self.K = np.asarray(K, dtype=np.float64)
        self._K_inv = np.linalg.inv(self.K)
        self._kf_ids: np.ndarray | None = None
        self._kf_uv = np.zeros((0, 2))
        self._kf_t_ns = 0
        self._R_cur_kf = np.eye(3)
        self._frames_since = 0

    def decide(self, t_ns: int, track_ids: np.ndarray, uv: np.ndarray, R_cur_prev: np.ndarray | None,
               few_tracks: bool, can_be_keyframe: bool = True) -> KeyframeDecision:
        """Decide for the current frame and, if it is a keyframe, make it the reference.

        Args:
            t_ns: frame timestamp [ns].
            track_ids: (N,) int64 current track ids.
            uv: (N, 2) current rectified left pixels [px].
            R_cur_prev: (3, 3) rotation previous -> current rectified left camera, or None (identity assumed).
            few_tracks: tracking is weak (forces a keyframe).
        """
        if R_cur_prev is not None:
            self._R_cur_kf = np.asarray(R_cur_prev, np.float64) @ self._R_cur_kf
        self._frames_since += 1
        parallax, fraction = 0.0, 1.0
        if self._kf_ids is None:
            reason = KeyframeReason.FIRST
        else:
            i_kf, i_cur = _common(self._kf_ids, np.asarray(track_ids, np.int64))
            fraction = len(i_kf) / max(len(self._kf_ids), 1)
            if len(i_kf):
                pred = apply_homography(self.K @ self._R_cur_kf @ self._K_inv, self._kf_uv[i_kf])
                parallax = _median(row_norm(np.asarray(uv, np.float64)[i_cur] - pred))
            gap_s = (t_ns - self._kf_t_ns) * 1e-9
            if few_tracks:
                reason = KeyframeReason.FEW_TRACKS
            elif gap_s >= self.cfg.kf_max_gap_s - 1e-6:
                reason = KeyframeReason.TIME_GAP
            elif self._frames_since < self.cfg.kf_min_gap_frames:
                reason = KeyframeReason.NONE
            elif parallax > self.cfg.kf_min_parallax_px:
                reason = KeyframeReason.PARALLAX
            elif fraction < self.cfg.kf_min_tracked_fraction:
                reason = KeyframeReason.TRACKED_FRACTION
            else:
                reason = KeyframeReason.NONE
        if not can_be_keyframe:
            reason = KeyframeReason.NONE
        if reason is not KeyframeReason.NONE:
            self._kf_ids = np.asarray(track_ids, np.int64).copy()
            self._kf_uv = np.asarray(uv, np.float64).copy()
            self._kf_t_ns = int(t_ns)
            self._R_cur_kf = np.eye(3)
            self._frames_since = 0
        return KeyframeDecision(reason, parallax, fraction)


def _common(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Indices (into ``a``, into ``b``) of the ids two (N,) / (M,) int64 arrays of unique ids share, in
    increasing id order (``np.intersect1d(..., return_indices=True)``). The tracker's ids are increasing
    (new tracks are appended with higher ids, filtering keeps the order), which allows a binary search
    instead of sorting both."""
    if len(a) and len(b) and (a[1:] > a[:-1]).all() and (b[1:] > b[:-1]).all():
        pos = np.minimum(np.searchsorted(b, a), len(b) - 1)
        hit = np.flatnonzero(b[pos] == a)
        return hit, pos[hit]
    _, i_a, i_b = np.intersect1d(a, b, assume_unique=True, return_indices=True)
    return i_a, i_b


def _median(x: np.ndarray) -> float:
    """``np.median`` of a non-empty (N,) finite array, the same value, without its generic overhead."""
    n = len(x)
    k = n // 2
    if n % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / 2.0)
