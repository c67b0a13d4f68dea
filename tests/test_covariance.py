"""Pose covariances: the GTSAM -> ROS/world conversion (checked by sampling GTSAM's own retraction), the
propagation to frames between keyframes, the NEES on exact errors, and ``trajectory_cov.txt`` of a run
(one SPD matrix per odometry pose, read back by the ROS-export reader, plausible NEES)."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.backend.covariance import interpolate_keyframes, propagate, propagation_terms, ros_world_from_gtsam
from vio.eval.nees import pose_nees
from vio.types import Trajectory


def _random_spd(rng: np.random.Generator, scale: np.ndarray) -> np.ndarray:
    A = rng.normal(size=(6, 6)) * 0.3 + np.eye(6)
    return np.diag(scale) @ (A @ A.T) @ np.diag(scale)


def test_gtsam_to_ros_world_matches_sampled_retraction() -> None:
    rng = np.random.default_rng(4)
    R = Rotation.from_euler("zyx", [40, -25, 70], degrees=True).as_matrix()
    T_hat = gtsam.Pose3(gtsam.Rot3(R), np.array([1.0, -2.0, 0.5]))
    C_g = _random_spd(rng, np.array([2e-3, 1e-3, 3e-3, 4e-3, 1e-3, 2e-3]))  # [rot, trans], body
    xi = rng.multivariate_normal(np.zeros(6), C_g, size=20000)
    dp = np.empty((len(xi), 3))
    dth = np.empty((len(xi), 3))
    for i, x in enumerate(xi):
        T = T_hat.retract(x)
        dp[i] = T.translation() - T_hat.translation()
        dth[i] = Rotation.from_matrix(T.rotation().matrix() @ R.T).as_rotvec()  # R = Exp(dth_W) R_hat
    sampled = np.cov(np.hstack([dp, dth]).T)
    C_ros = ros_world_from_gtsam(C_g, R)
    assert np.abs(C_ros - sampled).max() < 0.05 * np.abs(C_ros).max()
    # the ordering: position block first, rotation second
    np.testing.assert_allclose(np.trace(C_ros[:3, :3]), np.trace(C_g[3:, 3:]), rtol=1e-12)
    np.testing.assert_allclose(np.trace(C_ros[3:, 3:]), np.trace(C_g[:3, :3]), rtol=1e-12)


def test_propagation_adds_lever_arm_and_preintegration() -> None:
    C_i = np.diag([1e-6] * 3 + [1e-4] * 3)  # 1 mm, 10 mrad
    R = np.eye(3)
    G, Q = propagation_terms(R, R, np.array([1.0, 0.0, 0.0]), np.zeros((9, 9)))
    C_j = propagate(C_i, (G, Q))
    # a 1 m lever along x turns rotation uncertainty about y/z into position uncertainty along z/y
    np.testing.assert_allclose(np.diag(C_j)[:3], [1e-6, 1e-6 + 1e-4, 1e-6 + 1e-4])
    P = np.zeros((9, 9))
    P[:3, :3] = np.eye(3) * 4e-6  # dR
    P[3:6, 3:6] = np.eye(3) * 9e-6  # dp
    _, Q = propagation_terms(R, R, np.zeros(3), P)
    np.testing.assert_allclose(np.diag(Q), [9e-6] * 3 + [4e-6] * 3)
    known = {0: np.eye(6), 4: 3 * np.eye(6)}
    out = interpolate_keyframes(known, [0, 10, 20, 30, 40, 50])
    np.testing.assert_allclose(out[2], 2 * np.eye(6))
    np.testing.assert_allclose(out[5], 3 * np.eye(6))


def test_nees_of_exact_gaussian_errors_is_three() -> None:
    rng = np.random.default_rng(7)
    n = 3000
    t = np.arange(n, dtype=np.int64) * 50_000_000
    p_gt = np.stack([np.cos(t * 1e-9), np.sin(t * 1e-9), 0.1 * t * 1e-9], axis=1)
    R_gt = Rotation.from_euler("z", (t * 1e-9)[:, None]).as_matrix()
    C = np.stack([_random_spd(rng, np.array([3e-3, 2e-3, 1e-3, 1e-3, 2e-3, 1e-3]) * (1 + k / n)) for k in range(n)])
    e = np.stack([rng.multivariate_normal(np.zeros(6), c) for c in C])
    p_est = p_gt - e[:, :3]  # dp = p_gt - p_est
    R_est = (Rotation.from_rotvec(e[:, 3:]).inv() * Rotation.from_matrix(R_gt)).as_matrix()  # R_gt = Exp(dth) R_est
    gt = Trajectory(t, p_gt, R_gt)
    est = Trajectory(t, p_est, R_est)
    r = pose_nees(gt, est, t, C, alignment="none").summary()
    assert abs(r["nees_pos_mean"] - 3) < 0.25 and abs(r["nees_rot_mean"] - 3) < 0.25
    assert pose_nees(gt, est, t, C * 4, alignment="none").summary()["nees_pos_mean"] < 1.0  # conservative
    # a yaw + shift of the estimate's world is removed by the alignment, covariances rotated along
    Ry = Rotation.from_euler("z", 30, degrees=True).as_matrix()
    moved = Trajectory(t, p_est @ Ry.T + 5.0, Ry @ R_est)
    A = np.kron(np.eye(2), Ry)
    C_moved = A @ C @ A.T  # the same uncertainty, expressed in the moved world
    r2 = pose_nees(gt, moved, t, C_moved, alignment="posyaw").summary()
    assert abs(r2["nees_rot_mean"] - 3) < 0.3 and abs(r2["nees_pos_mean"] - 3) < 0.3
    assert pose_nees(gt, moved, t, C_moved, alignment="none").summary()["nees_pos_mean"] > 1e3  # the shift is seen


def test_run_writes_spd_covariances_read_by_ros_export(synth_short_run: Path, synth_short: Path) -> None:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.rosexport import read_pose_covariances
    from vio.datasets.trajectory_io import read_tum

    path = synth_short_run / "trajectory_cov.txt"
    assert path.is_file()
    covs = read_pose_covariances(path)
    odom = read_tum(synth_short_run / "trajectory_odom.txt")
    assert sorted(covs) == odom.t_ns.tolist()  # one per odometry pose, matched by exact stamp
    C = np.stack([covs[t].reshape(6, 6) for t in odom.t_ns.tolist()])
    np.testing.assert_allclose(C, np.transpose(C, (0, 2, 1)), atol=0, rtol=0)
    assert np.all(np.linalg.eigvalsh(C)[:, 0] > 0)
    sd_pos = np.sqrt(np.diagonal(C[:, :3, :3], axis1=1, axis2=2))
    sd_rot = np.sqrt(np.diagonal(C[:, 3:, 3:], axis1=1, axis2=2))
    assert 1e-4 < sd_pos.min() and sd_pos.max() < 0.2  # 0.1 mm .. 20 cm
    assert 1e-5 < sd_rot.min() and sd_rot.max() < 0.05  # rad
    gt = open_euroc(synth_short).ground_truth
    t = np.array(sorted(covs), np.int64)
    r = pose_nees(gt, odom, t, np.stack([covs[int(k)].reshape(6, 6) for k in t]), alignment="first").summary()
    assert r["poses"] > 50
    assert 0.05 < r["nees_pos_mean"] < 60 and 0.05 < r["nees_rot_mean"] < 200, r  # broad: a short run


@pytest.mark.parametrize("every", [0])
def test_covariances_off(synth_short: Path, tmp_path: Path, every: int) -> None:
    from vio.cli import main

    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"backend:\n  pose_covariance_every: {every}\n", encoding="utf-8")
    out = tmp_path / "run"
    assert main(["-q", "run", str(synth_short), "--out", str(out), "--no-loop-closure", "--config", str(cfg),
                 "--seconds", "2.5"]) == 0
    assert not (out / "trajectory_cov.txt").exists()
