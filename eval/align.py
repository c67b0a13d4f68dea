"""Alignment of an estimated trajectory onto the ground truth.

Conventions: the result maps estimate-world coordinates into ground-truth-world
coordinates, ``p_gt ≈ s R p_est + t`` and ``R_gt ≈ R R_est`` (the same order as
evo: scale first, then the rigid transform).

* SE3 / SIM3: Umeyama (1991) closed form, computed exactly as evo's
  ``geometry.umeyama_alignment`` (means, variance eq. 36, cross-covariance
  eq. 38, SVD, reflection fix eq. 43, scale eq. 42).
* POSYAW: the 4-DoF closed form of Zhang & Scaramuzza (IROS 2018), as in
  rpg_trajectory_evaluation and OpenVINS ``AlignUtils::align_posyaw``: with the
  centred positions and ``H = Σ e_i g_iᵀ``, the yaw about the world z axis is
  ``θ = atan2(H01 - H10, H00 + H11)`` (maximises ``Σ g_iᵀ Rz(θ) e_i``), and
  ``t = μ_g - Rz(θ) μ_e``. With one pose only, yaw and translation come from
  that pose (OpenVINS ``align_posyaw_single``).
* NONE: identity.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import EvalError
from vio.eval.config import Alignment
from vio.types import Trajectory


@dataclass(frozen=True)
class AlignmentResult:
    """``p_gt ≈ scale * rotation @ p_est + translation``.

    Attributes:
        rotation: (3, 3) rotation R_Wgt_West.
        translation: (3,) translation [m], in the ground-truth world frame.
        scale: scale factor (1 unless SIM3).
        method: the alignment used.
        n_used: number of matched pose pairs the alignment was computed from.
        from_orientations: True when the positions were too concentrated to fix the rotation
            (e.g. a static camera) and the rotation came from the orientations instead.
    """

    rotation: np.ndarray
    translation: np.ndarray
    scale: float
    method: Alignment
    n_used: int
    from_orientations: bool = False

    def matrix(self) -> np.ndarray:
        """(4, 4) Sim(3) matrix ``[[s R, t], [0, 1]]``."""
        T = np.eye(4)
        T[:3, :3] = self.scale * self.rotation
        T[:3, 3] = self.translation
        return T

    def apply(self, est: Trajectory) -> Trajectory:
        """The estimate expressed in the ground-truth world (positions scaled, then transformed)."""
        T = np.eye(4)
        T[:3, :3] = self.rotation
        T[:3, 3] = self.translation
        return est.transformed(T, self.scale)

    def yaw_deg(self) -> float:
        """Heading of the rotation about world z [deg]."""
        return float(np.degrees(np.arctan2(self.rotation[1, 0], self.rotation[0, 0])))


def umeyama(x: np.ndarray, y: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares Sim(3)/SE(3) mapping points ``x`` onto ``y`` (Umeyama 1991, as evo).

    Args:
        x: (N, 3) source points (estimate) [m].
        y: (N, 3) target points (ground truth) [m].
        with_scale: also estimate the scale.
    Returns:
        ``(R (3,3), t (3,), c)`` with ``y ≈ c R x + t``.
    Raises:
        EvalError: degenerate point sets (fewer than 2 independent directions).
    """
    x = np.asarray(x, dtype=np.float64).T
    y = np.asarray(y, dtype=np.float64).T
    if x.shape != y.shape or x.shape[0] != 3:
        raise EvalError(f"alignment: point sets must both be (N, 3), got {x.T.shape} and {y.T.shape}")
    m, n = x.shape
    if n < 2:
        raise EvalError(f"alignment: Umeyama needs at least 3 pose pairs, got {n}")
    mean_x = x.mean(axis=1)
    mean_y = y.mean(axis=1)
    xc = x - mean_x[:, None]
    yc = y - mean_y[:, None]
    sigma_x = 1.0 / n * (np.linalg.norm(xc) ** 2)
    cov_xy = np.multiply(1.0 / n, yc @ xc.T)
    u, d, v = np.linalg.svd(cov_xy)
    if np.count_nonzero(d > np.finfo(d.dtype).eps) < m - 1:
        raise EvalError(
            f"alignment: degenerate geometry ({n} pose pairs, nearly collinear or static); "
            "Umeyama alignment is not possible, try --align none or more poses"
        )
    s = np.eye(m)
    if np.linalg.det(u) * np.linalg.det(v) < 0.0:
        s[m - 1, m - 1] = -1
    r = u @ s @ v
    c = 1 / sigma_x * np.trace(np.diag(d) @ s) if with_scale else 1.0
    t = mean_y - np.multiply(c, r @ mean_x)
    return r, t, float(c)


def _rot_z(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def posyaw(p_est: np.ndarray, p_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-DoF (yaw about z + translation) least-squares alignment of positions.

    Args:
        p_est: (N, 3) estimated positions [m], N >= 2.
        p_gt: (N, 3) ground-truth positions [m].
    Returns:
        ``(R (3,3), t (3,))`` with ``p_gt ≈ R p_est + t`` and R a rotation about z.
    """
    p_est = np.asarray(p_est, dtype=np.float64)
    p_gt = np.asarray(p_gt, dtype=np.float64)
    mu_e, mu_g = p_est.mean(axis=0), p_gt.mean(axis=0)
    H = (p_est - mu_e).T @ (p_gt - mu_g)  # Σ e_i g_iᵀ
    theta = np.arctan2(H[0, 1] - H[1, 0], H[0, 0] + H[1, 1])
    R = _rot_z(float(theta))
    return R, mu_g - R @ mu_e


def posyaw_single(R_est: np.ndarray, p_est: np.ndarray, R_gt: np.ndarray, p_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """4-DoF alignment from one pose pair: the yaw of ``R_gt R_estᵀ`` and the position offset."""
    D = R_gt @ R_est.T
    R = _rot_z(float(np.arctan2(D[1, 0], D[0, 0])))
    return R, p_gt - R @ p_est


MIN_POSITION_SPREAD_M = 0.01
"""Below this RMS distance of the positions from their centroid, positions cannot fix a rotation."""


def orientation_alignment(R_gt: np.ndarray, R_est: np.ndarray, p_gt: np.ndarray, p_est: np.ndarray,
                          yaw_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """Rotation from orientations, for degenerate (near-static) position sets.

    The rotation is the chordal mean of ``R_gt_i R_est_iᵀ`` (scipy ``Rotation.mean``),
    reduced to its yaw for 4-DoF; the translation matches the centroids.

    Args:
        R_gt, R_est: (N, 3, 3) matched orientations.
        p_gt, p_est: (N, 3) matched positions [m].
        yaw_only: keep only the rotation about world z (posyaw).
    """
    D = (Rotation.from_matrix(R_gt) * Rotation.from_matrix(R_est).inv()).mean().as_matrix()
    R = _rot_z(float(np.arctan2(D[1, 0], D[0, 0]))) if yaw_only else D
    return R, p_gt.mean(axis=0) - R @ p_est.mean(axis=0)


def align(gt: Trajectory, est: Trajectory, method: Alignment, n: int | None = None) -> AlignmentResult:
    """Alignment of matched trajectories (``gt[i]`` and ``est[i]`` at the same time).

    Args:
        gt: matched ground truth (world frame W_gt).
        est: matched estimate, same length as ``gt``.
        method: the alignment.
        n: use only the first ``n`` pairs (None: all), as evo ``--n_to_align``.
    """
    if len(gt) != len(est):
        raise EvalError(f"alignment: {len(gt)} ground-truth poses but {len(est)} estimated ones")
    n_used = len(gt) if n is None else min(int(n), len(gt))
    if method is Alignment.NONE:
        return AlignmentResult(np.eye(3), np.zeros(3), 1.0, method, 0)
    if n_used < 1:
        raise EvalError("alignment: no pose pairs to align on (is --align-first-s too short?)")
    pe, pg = est.p_W_X[:n_used], gt.p_W_X[:n_used]
    spread = float(np.sqrt(np.mean(np.sum((pg - pg.mean(axis=0)) ** 2, axis=1))))
    if n_used > 1 and spread < MIN_POSITION_SPREAD_M:
        R, t = orientation_alignment(gt.R_W_X[:n_used], est.R_W_X[:n_used], pg, pe,
                                     yaw_only=method is Alignment.POSYAW)
        return AlignmentResult(R, t, 1.0, method, n_used, from_orientations=True)
    if method is Alignment.POSYAW:
        if n_used == 1:
            R, t = posyaw_single(est.R_W_X[0], pe[0], gt.R_W_X[0], pg[0])
        else:
            R, t = posyaw(pe, pg)
        return AlignmentResult(R, t, 1.0, method, n_used)
    if n_used < 3:
        raise EvalError(
            f"alignment: {method.value} needs at least 3 pose pairs, got {n_used} (is --align-first-s too short?)"
        )
    R, t, s = umeyama(pe, pg, with_scale=method is Alignment.SIM3)
    return AlignmentResult(R, t, s, method, n_used)
