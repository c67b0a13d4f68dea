"""Normalised estimation error squared (NEES) of poses against ground truth, as ov_eval reports it.

Per matched pose: position NEES ``dp^T C_pp^-1 dp`` (3 DoF) and orientation NEES ``dth^T C_thth^-1 dth``
(3 DoF), with ``dp = p_gt - p_est`` and ``R_gt = Exp(dth) R_est`` (both in the world frame) and ``C`` the
(6, 6) covariance of ``trajectory_cov.txt`` (ROS order ``[dp_W, dtheta_W]``). A consistent estimator has mean
NEES 3 for each; well above 3 is overconfident, well below is conservative.

Gauge: the absolute position and yaw of a visual-inertial estimate are unobservable; the estimate is brought
into the ground-truth frame by a 4-DoF (yaw + translation) alignment first, its covariances rotated with it.
``posyaw`` aligns on the whole trajectory (ov_eval's choice; the alignment absorbs part of the drift, so the
position/yaw NEES comes out *lower* than the covariances' growth would predict); ``first`` aligns on the
first pose only, the gauge the estimator itself uses (its covariances are relative to a prior on its first
state), so position/yaw errors grow with time as the covariances do. Roll and pitch are observable (gravity),
so orientation NEES about them is not affected by the choice.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import EvalError
from vio.eval.align import posyaw, posyaw_single
from vio.trajectory import associate
from vio.types import Trajectory

ALIGNMENTS = ("posyaw", "first", "none")


@dataclass(frozen=True)
class NeesResult:
    """NEES per matched pose and their means.

    Attributes:
        t_ns: (K,) matched estimate timestamps [ns].
        nees_pos: (K,) position NEES (3 DoF).
        nees_rot: (K,) orientation NEES (3 DoF).
        err_pos_m: (K,) position error norm [m]; sd_pos_m: (K,) sqrt(trace C_pp) [m].
        err_rot_rad: (K,) rotation error angle [rad]; sd_rot_rad: (K,) sqrt(trace C_thth) [rad].
        alignment: the alignment used (:data:`ALIGNMENTS`).
    """

    t_ns: np.ndarray
    nees_pos: np.ndarray
    nees_rot: np.ndarray
    err_pos_m: np.ndarray
    sd_pos_m: np.ndarray
    err_rot_rad: np.ndarray
    sd_rot_rad: np.ndarray
    alignment: str

    def summary(self) -> dict:
        """Means (ov_eval's numbers), medians and the pose count."""
        return {
            "alignment": self.alignment,
            "poses": int(len(self.t_ns)),
            "nees_pos_mean": float(np.mean(self.nees_pos)),
            "nees_rot_mean": float(np.mean(self.nees_rot)),
            "nees_pos_median": float(np.median(self.nees_pos)),
            "nees_rot_median": float(np.median(self.nees_rot)),
            "err_pos_rms_m": float(np.sqrt(np.mean(self.err_pos_m ** 2))),
            "sd_pos_rms_m": float(np.sqrt(np.mean(self.sd_pos_m ** 2))),
            "err_rot_rms_deg": float(np.degrees(np.sqrt(np.mean(self.err_rot_rad ** 2)))),
            "sd_rot_rms_deg": float(np.degrees(np.sqrt(np.mean(self.sd_rot_rad ** 2)))),
        }


def pose_nees(gt: Trajectory, est: Trajectory, cov_t_ns: np.ndarray, cov: np.ndarray, alignment: str = "posyaw",
              max_diff_ns: int = 10_000_000, since_s: float = 0.0) -> NeesResult:
    """NEES of ``est`` (poses with a covariance) against ``gt``.

    Args:
        gt, est: body trajectories (ground truth, estimate).
        cov_t_ns: (N,) timestamps of the covariances [ns] (exactly those of ``est`` poses).
        cov: (N, 6, 6) covariances, ROS order ``[dp_W, dtheta_W]``, world-frame perturbations.
        alignment: ``posyaw`` (whole trajectory), ``first`` (first matched pose) or ``none``.
        max_diff_ns: association tolerance between ``gt`` and ``est`` [ns].
        since_s: report only poses this long after the first matched one [s] (the alignment uses all),
            e.g. to leave out the initialisation transient.
    """
    if alignment not in ALIGNMENTS:
        raise EvalError(f"nees: alignment must be one of {ALIGNMENTS}, got {alignment!r}")
    cov = np.asarray(cov, np.float64).reshape(-1, 6, 6)
    index = {int(t): i for i, t in enumerate(np.asarray(cov_t_ns).tolist())}
    has = np.array([int(t) in index for t in est.t_ns.tolist()], bool)
    if not has.any():
        raise EvalError("nees: no estimated pose has a covariance (timestamps must match exactly)")
    e = Trajectory(est.t_ns[has], est.p_W_X[has], est.R_W_X[has], est.frame)
    i_gt, j_est = associate(gt, e, max_diff_ns)
    if len(i_gt) < 2:
        raise EvalError(f"nees: only {len(i_gt)} estimated poses match the ground truth in time")
    p_g, R_g = gt.p_W_X[i_gt], gt.R_W_X[i_gt]
    p_e, R_e = e.p_W_X[j_est], e.R_W_X[j_est]
    C = cov[[index[int(t)] for t in e.t_ns[j_est].tolist()]]
    if alignment == "posyaw":
        Ra, ta = posyaw(p_e, p_g)
    elif alignment == "first":
        Ra, ta = posyaw_single(R_e[0], p_e[0], R_g[0], p_g[0])
    else:
        Ra, ta = np.eye(3), np.zeros(3)
    p_a = p_e @ Ra.T + ta
    R_a = Ra @ R_e
    A = np.zeros((6, 6))
    A[:3, :3] = A[3:, 3:] = Ra
    C_a = A @ C @ A.T
    dp = p_g - p_a
    dth = (Rotation.from_matrix(R_g) * Rotation.from_matrix(R_a).inv()).as_rotvec()
    keep = (e.t_ns[j_est] - e.t_ns[j_est[0]]) >= int(round(since_s * 1e9))
    if not keep.any():
        raise EvalError(f"nees: no matched pose {since_s} s after the first")
    dp, dth, C_a, j_est = dp[keep], dth[keep], C_a[keep], j_est[keep]
    nees_p = np.einsum("ki,ki->k", dp, np.linalg.solve(C_a[:, :3, :3], dp[:, :, None])[:, :, 0])
    nees_r = np.einsum("ki,ki->k", dth, np.linalg.solve(C_a[:, 3:, 3:], dth[:, :, None])[:, :, 0])
    return NeesResult(
        t_ns=e.t_ns[j_est], nees_pos=nees_p, nees_rot=nees_r,
        err_pos_m=np.linalg.norm(dp, axis=1), sd_pos_m=np.sqrt(np.trace(C_a[:, :3, :3], axis1=1, axis2=2)),
        err_rot_rad=np.linalg.norm(dth, axis=1), sd_rot_rad=np.sqrt(np.trace(C_a[:, 3:, 3:], axis1=1, axis2=2)),
        alignment=alignment if since_s <= 0 else f"{alignment}, after {since_s:g} s",
    )

