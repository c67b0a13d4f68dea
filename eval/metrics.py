"""ATE and RPE, vectorised, computed as evo's ``APE``/``RPE`` metrics are.

* ATE translation: ``|p_est - p_gt|`` per matched pose (evo ``trans_part``);
  ATE rotation: angle of ``R_estᵀ R_gt`` [deg] (evo ``angle_deg``).
* RPE for a pair (i, j): ``Q = inv(G_i) G_j`` (ground truth), ``P = inv(E_i) E_j``
  (estimate), ``E = inv(Q) P``; translation error ``|t(E)|`` [m], rotation
  error the angle of ``R(E)`` [deg] (evo ``rpe_base``).
* Pair selection mirrors ``evo.core.filters``: frames (``filter_pairs_by_index``),
  metres (``filter_pairs_by_path``: consecutive pairs accumulate the path and
  restart at each accepted end; all pairs take, for each start, the end whose
  path distance is closest to delta and keep it within ``delta * rel_tol``).
  Seconds (not in evo) follow the metres rules with elapsed time instead of path.
* Statistics: rmse, mean, median, std (population), min, max, as evo's ``PE``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import EvalError
from vio.eval.config import DeltaUnit, RpeSpec
from vio.types import Trajectory

STAT_KEYS = ("rmse", "mean", "median", "std", "min", "max")


def stats(errors: np.ndarray) -> dict[str, float] | None:
    """rmse/mean/median/std/min/max of a 1-D error array (None when empty: never NaN)."""
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        return None
    return {
        "rmse": math.sqrt(float(np.mean(np.power(e, 2)))),
        "mean": float(np.mean(e)),
        "median": float(np.median(e)),
        "std": float(np.std(e)),
        "min": float(np.min(e)),
        "max": float(np.max(e)),
    }


#: Rotations whose ``R Rᵀ`` is this close to I (every entry; quaternion-built ones are within ~2e-16 per
#: product) pass scipy's orthogonality test, and so does any product of up to four of them or their
#: transposes: each product or transpose at most triples the deviation, and scipy orthogonalises (by SVD)
#: only beyond 1e-12, which the ~100x of four factors keeps clear of.
ORTHONORMAL_TOL = 5e-15


def orthonormal(R: np.ndarray) -> bool:
    """True when every (3, 3) matrix of the (N, 3, 3) stack ``R`` is a rotation to within :data:`ORTHONORMAL_TOL`."""
    a, b, c, d, e, f, g, h, i = np.asarray(R, dtype=np.float64).reshape(-1, 9).T
    rows = (a, b, c), (d, e, f), (g, h, i)
    for k, (x1, y1, z1) in enumerate(rows):  # the six entries of R Rᵀ (a batched matmul is slower)
        for m, (x2, y2, z2) in enumerate(rows[k:], start=k):
            dev = x1 * x2 + y1 * y2 + z1 * z2 - float(k == m)
            if len(dev) and not np.abs(dev).max() <= ORTHONORMAL_TOL:
                return False
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return bool((det > 0).all())  # +1, not a reflection


def rotation_angle_deg(R: np.ndarray, valid: bool = False) -> np.ndarray:
    """Angles [deg] of a (N, 3, 3) stack of rotation matrices (the norm of the log map).

    Through scipy's ``Rotation.from_matrix`` as evo does, so slightly
    non-orthonormal inputs (6-digit KITTI files) are projected the same way.
    ``valid``: the caller knows every matrix passes scipy's orthogonality test
    (products of at most four :func:`orthonormal` stacks), so scipy's checks,
    which cost several times the conversion, are skipped; the angles are the same.
    """
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    if len(R) == 0:
        return np.zeros(0)
    if valid:
        try:
            return np.rad2deg(Rotation.from_matrix(R, assume_valid=True).magnitude())
        except TypeError:  # an older scipy without assume_valid: its checks then run
            pass
    return np.rad2deg(Rotation.from_matrix(R).magnitude())


@dataclass(frozen=True)
class PoseDifferences:
    """What every relative error of one matched, aligned pair of trajectories shares.

    Attributes:
        D: (N, 3, 3) ``R_est_k R_gt_kᵀ`` per matched pose, or None when the rotations are not
            :func:`orthonormal` (then each pair is computed literally, as evo does).
    """

    D: np.ndarray | None


def pose_differences(gt: Trajectory, est: Trajectory) -> PoseDifferences:
    """The shared part of :func:`relative_errors` for matched, aligned ``gt`` and ``est`` (one batched product)."""
    if not (orthonormal(gt.R_W_X) and orthonormal(est.R_W_X)):
        return PoseDifferences(None)
    return PoseDifferences(est.R_W_X @ np.swapaxes(gt.R_W_X, 1, 2))


def ate_errors(
    gt: Trajectory, est: Trajectory, diffs: PoseDifferences | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-pose absolute errors of matched, aligned trajectories (``diffs``: from :func:`pose_differences`).

    Returns:
        ``(trans_m (N,), rot_deg (N,), dp_m (N, 3))`` with ``dp = p_est - p_gt`` in the ground-truth world.
    """
    dp = est.p_W_X - gt.p_W_X
    trans = np.linalg.norm(dp, axis=1)
    diffs = diffs if diffs is not None else pose_differences(gt, est)
    if diffs.D is None:
        rot = rotation_angle_deg(np.swapaxes(est.R_W_X, 1, 2) @ gt.R_W_X)
    else:  # evo's R_estᵀ R_gt = R_estᵀ Dᵀ R_est has the angle of D
        rot = rotation_angle_deg(diffs.D, valid=True)
    return trans, rot, dp


def _pairs_by_index(n: int, delta: int, all_pairs: bool) -> tuple[np.ndarray, np.ndarray]:
    if all_pairs:
        i = np.arange(max(n - delta, 0))
        return i, i + delta
    ids = np.arange(0, n, delta)
    return ids[:-1], ids[1:]


def _pairs_consecutive_accumulated(steps: np.ndarray, delta: float) -> tuple[np.ndarray, np.ndarray]:
    """Sequential accumulation with restart (evo's consecutive path rule); ``steps[k]`` is from pose k to k+1."""
    ids = [0]
    current = 0.0
    for k, step in enumerate(steps.tolist(), start=1):
        current += step
        if current >= delta:
            ids.append(k)
            current = 0.0
    a = np.asarray(ids, dtype=np.int64)
    return a[:-1], a[1:]


def _pairs_all_closest(d: np.ndarray, delta: float, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """For each start i < N-1: the j > i minimising ``|(d[j] - d[i]) - delta|`` (first on ties), kept within tol.

    ``d`` is non-decreasing (accumulated path or elapsed time), so the error is
    unimodal in j: the exact evo expression is evaluated on a few candidates
    around the crossing point found by ``searchsorted``.
    """
    n = len(d)
    if n < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    i = np.arange(n - 1)
    k = np.searchsorted(d, d[i] + delta, side="left")
    cand = k[:, None] + np.arange(-2, 2)[None, :]
    cand = np.clip(cand, (i + 1)[:, None], n - 1)
    err = np.abs((d[cand] - d[i][:, None]) - delta)
    best = cand[np.arange(len(i)), np.argmin(err, axis=1)]
    # first index of a plateau of equal values (evo's argmin returns the first minimum)
    first = np.maximum(np.searchsorted(d, d[best], side="left"), i + 1)
    err_best = np.abs((d[best] - d[i]) - delta)
    keep = err_best <= tol
    return i[keep], first[keep]


def rpe_pairs(traj: Trajectory, spec: RpeSpec, rel_tol: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of ``traj`` that are ``spec.delta`` apart, as ``evo.core.metrics.id_pairs_from_delta``."""
    n = len(traj)
    if spec.unit is DeltaUnit.FRAMES:
        return _pairs_by_index(n, int(spec.delta), spec.all_pairs)
    if spec.unit is DeltaUnit.METRES:
        steps = np.linalg.norm(np.diff(traj.p_W_X, axis=0), axis=1)
    else:
        steps = np.diff(traj.t_ns).astype(np.float64) * 1e-9
    if spec.all_pairs:
        d = np.concatenate(([0.0], np.cumsum(steps)))
        if spec.unit is DeltaUnit.SECONDS:
            d = (traj.t_ns - traj.t_ns[0]).astype(np.float64) * 1e-9
        return _pairs_all_closest(d, float(spec.delta), float(spec.delta) * rel_tol)
    return _pairs_consecutive_accumulated(steps, float(spec.delta))


def relative_errors(
    gt: Trajectory, est: Trajectory, i: np.ndarray, j: np.ndarray, diffs: PoseDifferences | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """RPE per pair: ``E = inv(inv(G_i) G_j) inv(E_i) E_j``.

    With rotations (``R_k`` of G, ``S_k`` of E) and ``D_k = S_k R_kᵀ``: ``t(E) =
    (R_iᵀ R_j)ᵀ (S_iᵀ Δe - R_iᵀ Δg)`` has the norm of ``D_iᵀ Δe - Δg`` (Δ: position
    from i to j), and ``R(E) = R_jᵀ D_iᵀ S_j`` is conjugate to ``D_j D_iᵀ``, so it
    has the same angle; one product per pair instead of four. ``diffs`` (from
    :func:`pose_differences`) is computed when not given.

    Returns:
        ``(trans_m (M,), rot_deg (M,))``.
    """
    diffs = diffs if diffs is not None else pose_differences(gt, est)
    if diffs.D is None:
        return _relative_errors_literal(gt, est, i, j)
    Di = diffs.D[i]
    de = est.p_W_X[j] - est.p_W_X[i]
    v = de[:, 0, None] * Di[:, 0] + de[:, 1, None] * Di[:, 1] + de[:, 2, None] * Di[:, 2]  # D_iᵀ Δe
    v -= gt.p_W_X[j] - gt.p_W_X[i]
    trans = np.sqrt(np.einsum("ij,ij->i", v, v))
    rot = rotation_angle_deg(diffs.D[j] @ np.swapaxes(Di, 1, 2), valid=True)
    return trans, rot


def _relative_errors_literal(
    gt: Trajectory, est: Trajectory, i: np.ndarray, j: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`relative_errors` term by term, for rotations that are not orthonormal (the identities need them)."""
    Rg_i_T = np.swapaxes(gt.R_W_X[i], 1, 2)
    Re_i_T = np.swapaxes(est.R_W_X[i], 1, 2)
    Rq = Rg_i_T @ gt.R_W_X[j]
    tq = (Rg_i_T @ gt.p_W_X[j][:, :, None] - Rg_i_T @ gt.p_W_X[i][:, :, None])[:, :, 0]
    Rp = Re_i_T @ est.R_W_X[j]
    tp = (Re_i_T @ est.p_W_X[j][:, :, None] - Re_i_T @ est.p_W_X[i][:, :, None])[:, :, 0]
    Rq_T = np.swapaxes(Rq, 1, 2)
    tE = (Rq_T @ (tp - tq)[:, :, None])[:, :, 0]
    trans = np.linalg.norm(tE, axis=1)
    rot = rotation_angle_deg(Rq_T @ Rp)
    return trans, rot


def rpe(
    gt: Trajectory, est: Trajectory, spec: RpeSpec, rel_tol: float = 0.1, pairs_from_reference: bool = True
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """RPE of matched, aligned trajectories.

    Returns:
        ``(i, j, trans_m, rot_deg)``: the pairs and their errors.
    Raises:
        EvalError: no pair at that delta.
    """
    i, j = rpe_pairs(gt if pairs_from_reference else est, spec, rel_tol)
    if len(i) == 0:
        raise EvalError(
            f"RPE: delta {spec.label} produced no pose pair (trajectory too short?); try a smaller --delta"
        )
    trans, rot = relative_errors(gt, est, i, j)
    return i, j, trans, rot
