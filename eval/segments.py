"""Relative errors over sub-trajectories of fixed length (rpg_trajectory_evaluation style).

For every matched pose i (the start), the end pose j is the one whose
ground-truth travelled distance from i is closest to the length L, accepted
within ``tol * L`` (rpg: ``max_dist_diff = 0.2 L``; the first index on ties).
The start pose of the estimate is aligned onto the start pose of the ground
truth in 6-DoF, which is rpg's relative-error formula ``inv(E_i⁻¹E_j)·G_i⁻¹G_j``;
the global alignment therefore only enters through the Sim(3) scale of the
aligned estimate. (A 4-DoF start alignment would add the start attitude error
to every segment; we follow rpg and OpenVINS' ov_eval, which do not.)

Per segment: translation error [m], the same in % of L, rotation error per
length [deg/m].
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vio.eval.metrics import PoseDifferences, relative_errors
from vio.types import Trajectory


@dataclass(frozen=True)
class SegmentErrors:
    """Relative errors of all sub-trajectories of one length.

    Attributes:
        length_m: nominal sub-trajectory length L [m].
        i, j: (M,) start and end indices into the matched trajectories.
        trans_m: (M,) translation error at the end [m].
        trans_pct: (M,) ``100 trans_m / L`` [%].
        rot_deg_per_m: (M,) rotation error / L [deg/m].
    """

    length_m: float
    i: np.ndarray
    j: np.ndarray
    trans_m: np.ndarray
    trans_pct: np.ndarray
    rot_deg_per_m: np.ndarray


def accumulated_distance(p: np.ndarray) -> np.ndarray:
    """(N,) travelled distance from the first position [m] of (N, 3) positions."""
    p = np.asarray(p, dtype=np.float64)
    if len(p) == 0:
        return np.zeros(0)
    return np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))))


def segment_pairs(d: np.ndarray, length_m: float, tol_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Start/end pairs whose distance ``d[j] - d[i]`` is closest to ``length_m``, strictly within ``tol_m``."""
    n = len(d)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i = np.arange(n)
    target = d + length_m
    k = np.searchsorted(d, target, side="left")
    cand = np.clip(k[:, None] + np.arange(-1, 1)[None, :], i[:, None], n - 1)
    err = np.abs(d[cand] - target[:, None])
    best = cand[i, np.argmin(err, axis=1)]
    best = np.maximum(np.searchsorted(d, d[best], side="left"), i)
    keep = (np.abs(d[best] - target) < tol_m) & (best > i)
    return i[keep], best[keep]


def segment_errors(gt: Trajectory, est: Trajectory, lengths_m: tuple[float, ...], tol: float = 0.2,
                   diffs: PoseDifferences | None = None) -> list[SegmentErrors]:
    """Relative errors for each sub-trajectory length of matched, aligned trajectories (``diffs``: see
    :func:`vio.eval.metrics.pose_differences`, computed when needed and not given)."""
    d = accumulated_distance(gt.p_W_X)
    out = []
    for L in lengths_m:
        i, j = segment_pairs(d, float(L), tol * float(L))
        trans, rot = relative_errors(gt, est, i, j, diffs) if len(i) else (np.zeros(0), np.zeros(0))
        out.append(SegmentErrors(float(L), i, j, trans, 100.0 * trans / L, rot / L))
    return out


def lengths_from_percent(path_length_m: float, pct: tuple[float, ...]) -> tuple[float, ...]:
    """Sub-trajectory lengths [m] as % of the path length, rounded to 0.1 m (none below 0.1 m)."""
    return tuple(max(round(path_length_m * p / 100.0, 1), 0.1) for p in pct)
