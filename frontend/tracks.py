"""The tracker's live tracks as one struct of arrays, filtered and grown in lock-step."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Tracks:
    """Live feature tracks, one row per track (all arrays share the first dimension N).

    Attributes:
        ids: (N,) int64 stable track ids.
        uv: (N, 2) float64 positions in the current rectified left image [px].
        uv_raw: (N, 2) float32 the same positions in the raw (distorted) left image [px], where KLT tracks them.
        age: (N,) int64 frames since the track was detected.
        disp: (N,) float64 last measured disparity ``u_left - u_right`` [px], NaN where never matched.
        p_ref: (N, 3) float64 stereo point in the reference (last stereo) rectified left camera [m],
            NaN where none.
        stereo_fail: (N,) int64 consecutive frames without a stereo match.
        flow: (N, 2) float64 last frame's image motion not explained by the gyro rotation [px]
            (translation parallax; zero for new tracks), which seeds the next KLT.
    """

    ids: np.ndarray
    uv: np.ndarray
    uv_raw: np.ndarray
    age: np.ndarray
    disp: np.ndarray
    p_ref: np.ndarray
    stereo_fail: np.ndarray
    flow: np.ndarray

    @classmethod
    def empty(cls) -> "Tracks":
        """No tracks."""
        return cls(ids=np.zeros(0, np.int64), uv=np.zeros((0, 2)), uv_raw=np.zeros((0, 2), np.float32),
                   age=np.zeros(0, np.int64), disp=np.zeros(0), p_ref=np.zeros((0, 3)),
                   stereo_fail=np.zeros(0, np.int64), flow=np.zeros((0, 2)))

    def __len__(self) -> int:
        return len(self.ids)

    def keep(self, mask: np.ndarray) -> "Tracks":
        """The tracks where the (N,) bool ``mask`` is true, or at the (M,) int indices ``mask`` (every array
        filtered alike)."""
        # spelled out: a generator over the columns cost more than the indexing (three calls a frame)
        return Tracks(self.ids[mask], self.uv[mask], self.uv_raw[mask], self.age[mask], self.disp[mask],
                      self.p_ref[mask], self.stereo_fail[mask], self.flow[mask])

    def extend(self, ids: np.ndarray, uv: np.ndarray, uv_raw: np.ndarray) -> "Tracks":
        """These tracks plus new ones: (M,) int64 ids at (M, 2) rectified and raw pixels [px], age 0,
        no stereo yet."""
        m = len(ids)
        return Tracks(
            ids=np.concatenate([self.ids, np.asarray(ids, np.int64)]),
            uv=np.concatenate([self.uv, np.asarray(uv, np.float64).reshape(-1, 2)]),
            uv_raw=np.concatenate([self.uv_raw, np.asarray(uv_raw, np.float32).reshape(-1, 2)]),
            age=np.concatenate([self.age, np.zeros(m, np.int64)]),
            disp=np.concatenate([self.disp, np.full(m, np.nan)]),
            p_ref=np.concatenate([self.p_ref, np.full((m, 3), np.nan)]),
            stereo_fail=np.concatenate([self.stereo_fail, np.zeros(m, np.int64)]),
            flow=np.concatenate([self.flow, np.zeros((m, 2))]),
        )

