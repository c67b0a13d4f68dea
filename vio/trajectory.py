"""Operations on :class:`~vio.types.Trajectory`: timestamp association, interpolation, relative poses.

Kernel module (numpy + scipy only). Timestamps are int64 nanoseconds throughout;
association compares them exactly by default, or reproduces evo's float-seconds
arithmetic bit for bit on request (:class:`TimeArithmetic`).
"""

from __future__ import annotations

import enum

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from vio.errors import VioError
from vio.types import Trajectory

_NO_MATCH = np.iinfo(np.int64).max


class TimeArithmetic(enum.Enum):
    """How :func:`associate` compares timestamps.

    ``EXACT_NS``: int64 ns, exact (a tie goes to the earlier pose, |dt| == max_diff
    is accepted). ``EVO_FLOAT_S``: float64 seconds exactly as evo computes them
    (stamps as a TUM reader parses them), so even the pairs that float rounding
    decides (ties and |dt| == max_diff within ~0.2 us at 1.4e9 s) equal evo's.
    Both agree on every pair that is not such a tie.
    """

    EXACT_NS = "exact_ns"
    EVO_FLOAT_S = "evo_float_s"


def span_indices(t_ns: np.ndarray, start_s: float = 0.0, seconds: float | None = None) -> range:
    """Indices of the sorted (N,) int64 stamps [ns] in [t_ns[0] + start_s, t_ns[0] + start_s + seconds]
    (to the end when ``seconds`` is None): the frames a run over that span processes."""
    if len(t_ns) == 0:
        return range(0)
    t0 = int(t_ns[0]) + int(round(start_s * 1e9))
    i0 = int(np.searchsorted(t_ns, t0, side="left"))
    if seconds is None:
        return range(i0, len(t_ns))
    i1 = int(np.searchsorted(t_ns, t0 + int(round(seconds * 1e9)), side="right"))
    return range(i0, max(i0, i1))


def _seconds(t_ns: np.ndarray) -> np.ndarray:
    """(N,) float64 seconds, correctly rounded from int ns (equal to parsing 's.nnnnnnnnn')."""
    return np.array([t / 1_000_000_000 for t in np.asarray(t_ns, dtype=np.int64).tolist()], dtype=np.float64)


def _nearest_indices(
    short: np.ndarray, long: np.ndarray, max_diff, offset_long
) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised ``evo.core.sync.matching_time_indices`` on sorted stamps (int64 ns or float64 s).

    For each short stamp, the nearest long stamp (after adding ``offset_long``
    to the long stamps) within ``max_diff``; ties go to the earlier long stamp.
    Returns (indices into short, indices into long), both (K,) int64.
    """
    if len(short) == 0 or len(long) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    long = long + offset_long
    in_range = (short >= long[0] - max_diff) & (short <= long[-1] + max_diff)
    idx = np.minimum(np.searchsorted(long, short, side="right"), len(long) - 1)
    diff_ub = long[idx] - short
    far = _NO_MATCH if long.dtype == np.int64 else np.inf
    diff_lb = np.where(idx > 0, short - long[np.maximum(idx - 1, 0)], far)
    take_ub = (diff_ub <= max_diff) & (diff_ub < diff_lb)
    take_lb = ~take_ub & (diff_lb <= max_diff) & (diff_lb <= diff_ub)
    ok = in_range & (take_ub | take_lb)
    best = np.where(take_ub, idx, idx - 1)
    return np.flatnonzero(ok).astype(np.int64), best[ok].astype(np.int64)


def associate(
    ref: Trajectory,
    est: Trajectory,
    max_diff_ns: int = 10_000_000,
    offset_ns: int = 0,
    *,
    arithmetic: TimeArithmetic = TimeArithmetic.EXACT_NS,
) -> tuple[np.ndarray, np.ndarray]:
    """Match poses of two trajectories by timestamp, exactly like evo's ``associate_trajectories``.

    As in evo (``sync_method=nearest_time``): ``offset_ns`` is added to the
    estimate's stamps; the search runs from the trajectory with fewer poses (the
    estimate on a tie), taking for each of its poses the nearest pose of the other
    within ``max_diff_ns`` (ties to the earlier one). Every pose of the shorter
    trajectory is used at most once; a pose of the longer one can be matched by
    two poses of the shorter one if it is the nearest to both (evo does the same).

    Args:
        ref: reference trajectory (stamps strictly increasing).
        est: estimated trajectory (stamps strictly increasing).
        max_diff_ns: largest accepted |t_ref - (t_est + offset_ns)| [ns].
        offset_ns: offset added to the estimate's timestamps [ns].
        arithmetic: exact int ns (default) or evo's float seconds (see :class:`TimeArithmetic`).
    Returns:
        (i_ref, j_est): two (K,) int64 index arrays, ordered by the shorter
        trajectory's index (both non-decreasing).
    """
    if max_diff_ns < 0:
        raise VioError(f"associate: max_diff_ns must be >= 0, got {max_diff_ns}")
    if TimeArithmetic(arithmetic) is TimeArithmetic.EVO_FLOAT_S:
        t_ref, t_est = _seconds(ref.t_ns), _seconds(est.t_ns)
        max_diff, offset = int(max_diff_ns) / 1_000_000_000, int(offset_ns) / 1_000_000_000
    else:
        t_ref, t_est = ref.t_ns, est.t_ns
        max_diff, offset = np.int64(max_diff_ns), np.int64(offset_ns)
    if len(est) > len(ref):
        i_ref, j_est = _nearest_indices(t_ref, t_est, max_diff, offset)
    else:
        j_est, i_ref = _nearest_indices(t_est, t_ref, max_diff, -offset)
    return i_ref, j_est


def interpolate(traj: Trajectory, t_ns: np.ndarray) -> Trajectory:
    """Poses at query times: linear in position, ``scipy`` Slerp in rotation.

    Args:
        traj: trajectory with strictly increasing stamps.
        t_ns: (M,) int64 query times [ns], strictly increasing, inside
            ``[traj.t_ns[0], traj.t_ns[-1]]``.
    Returns:
        Trajectory of the same frame at ``t_ns``.
    Raises:
        VioError: a query outside the trajectory's span, or unsorted queries.
    """
    q = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
    if len(q) == 0:
        return Trajectory(q, np.zeros((0, 3)), np.zeros((0, 3, 3)), traj.frame)
    if len(traj) == 0:
        raise VioError("interpolate: the trajectory is empty")
    if len(q) > 1 and np.any(np.diff(q) <= 0):
        k = int(np.argmax(np.diff(q) <= 0)) + 1
        raise VioError(f"interpolate: query times not strictly increasing at query {k}")
    t0, t1 = int(traj.t_ns[0]), int(traj.t_ns[-1])
    if q[0] < t0 or q[-1] > t1:
        bad = int(q[0] if q[0] < t0 else q[-1])
        raise VioError(
            f"interpolate: query time {bad} ns outside the trajectory's span [{t0}, {t1}] ns "
            "(extrapolation is not supported)"
        )
    if len(traj) == 1:
        return Trajectory(q, np.repeat(traj.p_W_X, len(q), 0), np.repeat(traj.R_W_X, len(q), 0), traj.frame)
    x = (traj.t_ns - t0).astype(np.float64)
    xq = (q - t0).astype(np.float64)
    p = np.stack([np.interp(xq, x, traj.p_W_X[:, k]) for k in range(3)], axis=1)
    R = Slerp(x, Rotation.from_matrix(traj.R_W_X))(xq).as_matrix()
    # Exact knots keep their stored rotation (Slerp would re-orthonormalise it).
    pos = np.searchsorted(traj.t_ns, q)
    hit = (pos < len(traj)) & (traj.t_ns[np.minimum(pos, len(traj) - 1)] == q)
    R[hit] = traj.R_W_X[pos[hit]]
    p[hit] = traj.p_W_X[pos[hit]]
    return Trajectory(q, p, R, traj.frame)


def relative_poses(traj: Trajectory, i: np.ndarray | int, j: np.ndarray | int) -> np.ndarray:
    """Relative poses ``T_Xi_Xj = inv(T_W_Xi) @ T_W_Xj`` between pose indices.

    Args:
        traj: the trajectory.
        i, j: pose indices (ints or broadcastable int arrays).
    Returns:
        (..., 4, 4) transforms mapping X at pose j into X at pose i [m]; (4, 4) for scalar i, j.
    """
    i = np.asarray(i, dtype=np.int64)
    j = np.asarray(j, dtype=np.int64)
    i, j = np.broadcast_arrays(i, j)
    Ri_T = np.swapaxes(traj.R_W_X[i], -1, -2)
    T = np.zeros(i.shape + (4, 4))
    T[..., :3, :3] = Ri_T @ traj.R_W_X[j]
    T[..., :3, 3] = (Ri_T @ (traj.p_W_X[j] - traj.p_W_X[i])[..., None])[..., 0]
    T[..., 3, 3] = 1.0
    return T


def positions_distance_along(traj: Trajectory) -> np.ndarray:
    """(N,) cumulative travelled distance along the positions [m], starting at 0."""
    if len(traj) == 0:
        return np.zeros(0)
    steps = np.linalg.norm(np.diff(traj.p_W_X, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])
