"""Pose covariances in the convention written to ``trajectory_cov.txt``: ROS order, world-frame perturbations.

GTSAM's ``Pose3`` marginal is over the body-frame tangent ``xi = [dtheta_B, dv_B]`` (rotation first) of
``T = T_hat * Exp(xi)``. The run folder uses ROS' ``geometry_msgs/PoseWithCovariance`` order
``[dp_W, dtheta_W]`` (position first), both perturbations in the world frame:
``p = p_hat + dp_W`` and ``R = Exp(dtheta_W) R_hat``. To first order ``dp_W = R_hat dv_B`` and
``dtheta_W = R_hat dtheta_B``, so ``C_ros = A C_gtsam A^T`` with ``A = [[0, R], [R, 0]]``.

A frame between keyframes (``T_j = T_i * dT_ij`` from the IMU) takes its keyframe's covariance carried to it,
``dp_j = dp_i - [R_i dp_ij]x dtheta_i`` (the lever arm of a rotation error), plus the preintegration
covariance of ``(dR_ij, dp_ij)`` rotated into W; the keyframe's velocity uncertainty (``dv_i * dt``) and the
bias uncertainty are left out (a pose marginal carries no velocity block), so it is a slight underestimate.
"""

from __future__ import annotations

import bisect
import time

import numpy as np
from gtsam.symbol_shorthand import X

from vio.stats import summarize


def _skew(v: np.ndarray) -> np.ndarray:
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def ros_world_from_gtsam(cov_body: np.ndarray, R_W_B: np.ndarray) -> np.ndarray:
    """(6, 6) GTSAM Pose3 covariance ``[dtheta_B, dv_B]`` -> (6, 6) ROS-order world ``[dp_W, dtheta_W]``."""
    A = np.zeros((6, 6))
    A[:3, 3:] = R_W_B
    A[3:, :3] = R_W_B
    out = A @ np.asarray(cov_body, np.float64) @ A.T
    return 0.5 * (out + out.T)


def propagation_terms(R_W_Bi: np.ndarray, R_W_Bj: np.ndarray, dp_ij_Bi: np.ndarray, preint_cov: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """``(G, Q)``, each (6, 6): frame j's ROS-order world covariance is ``G C_i G^T + Q`` (:func:`propagate`).

    Args:
        R_W_Bi, R_W_Bj: (3, 3) orientations of keyframe i and frame j.
        dp_ij_Bi: (3,) preintegrated position increment in B_i [m] (``deltaPij``).
        preint_cov: (>= 6, >= 6) ``preintMeasCov`` (GTSAM order ``[dR_ij (in B_j), dp_ij (in B_i), ...]``).
    """
    G = np.eye(6)
    G[:3, 3:] = -_skew(R_W_Bi @ np.asarray(dp_ij_Bi, np.float64))
    A = np.zeros((6, 6))
    A[:3, 3:] = R_W_Bi  # dp_W = R_i dp_ij
    A[3:, :3] = R_W_Bj  # dtheta_W = R_j dphi
    return G, A @ np.asarray(preint_cov, np.float64)[:6, :6] @ A.T


def propagate(cov_i: np.ndarray, terms: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(6, 6) ROS-order world covariance ``G C_i G^T + Q`` of a frame from its keyframe's ``cov_i``."""
    G, Q = terms
    out = G @ cov_i @ G.T + Q
    return 0.5 * (out + out.T)


def interpolate_keyframes(known: dict[int, np.ndarray], t_ns: list[int]) -> list[np.ndarray | None]:
    """Covariance of every keyframe (times ``t_ns``) from those ``known`` ({index: (6, 6)}, ROS-order world):
    its own, else linear in time between the nearest known before and after, else the nearest one."""
    if not known:
        return [None] * len(t_ns)
    idx = sorted(known)
    out: list[np.ndarray | None] = []
    for k in range(len(t_ns)):
        if k in known:
            out.append(known[k])
            continue
        pos = bisect.bisect_left(idx, k)
        lo = idx[pos - 1] if pos > 0 else None
        hi = idx[pos] if pos < len(idx) else None
        if lo is None or hi is None:
            out.append(known[hi if lo is None else lo])
            continue
        w = (t_ns[k] - t_ns[lo]) / max(t_ns[hi] - t_ns[lo], 1)
        out.append((1.0 - w) * known[lo] + w * known[hi])
    return out


class KeyframeCovariances:
    """Marginal ``Pose3`` covariances of keyframes from the smoothing window, amortised.

    One marginal costs about half a keyframe update (one elimination of the linearised window,
    :meth:`vio.backend.window.FixedLagWindow.marginal_covariance`), so after every ``every``-th update only the *oldest*
    keyframe still in the window gets one: a keyframe leaves the window after the update in which it is the
    oldest, so this is its smoothed marginal at (about) its last update, the information its final pose was
    estimated with. Keyframes in between are interpolated (:func:`interpolate_keyframes`); at the end of a run
    the oldest and newest keyframes in the window get theirs. Stored in the :class:`vio.backend.framelog.FrameLog`.

    Args:
        every: keyframes between two marginals (0: none).
    """

    def __init__(self, every: int) -> None:
        self.every = int(every)
        self.cpu_ms: list[float] = []
        self.failures = 0
        self._last: int | None = None

    @property
    def enabled(self) -> bool:
        return self.every > 0

    def after_update(self, window: object, est: object, k: int, frames: object) -> None:
        """The marginal of the oldest keyframe in ``est`` (newest ``k``) when it is due, into ``frames``."""
        if not self.enabled:
            return
        j = self._oldest(est, k)
        if self._last is None or j - self._last >= self.every:
            self._store(window, [j], frames)
            self._last = j

    def finish(self, window: object, est: object, k: int, frames: object) -> None:
        """Marginals of the oldest and the newest keyframe still in the window (newest ``k``)."""
        if self.enabled and est.exists(X(k)):
            self._store(window, sorted({self._oldest(est, k), k}), frames)

    @staticmethod
    def _oldest(est: object, k: int) -> int:
        j = k
        while j > 0 and est.exists(X(j - 1)):
            j -= 1
        return j

    def _store(self, window: object, keys: list[int], frames: object) -> None:
        tic = time.process_time()
        for i in keys:
            try:
                cov = window.marginal_covariance(X(i))
            except (RuntimeError, IndexError, ValueError):  # GTSAM's exceptions as pybind maps them
                self.failures += 1
                continue
            frames.set_keyframe_covariance(i, cov)
        self.cpu_ms.append((time.process_time() - tic) * 1e3)

    def stats(self) -> dict:
        """Process CPU time per marginal computation [ms], how many, and failed ones."""
        return {"every": self.every, "cpu_ms": summarize(self.cpu_ms), "failures": self.failures}
