"""Alignment and metric laws on synthetic trajectories with exact truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.errors import EvalError
from vio.eval.align import align, posyaw, umeyama
from vio.eval.config import Alignment, DeltaUnit, EvalConfig, RpeSpec
from vio.eval.evaluate import evaluate
from vio.eval.metrics import rpe_pairs, stats
from vio.eval.segments import segment_pairs, accumulated_distance
from vio.types import Trajectory


def _helix(n: int = 400, seed: int = 0) -> Trajectory:
    """A 3-D wiggly helix with varying attitude, 20 Hz stamps."""
    rng = np.random.default_rng(seed)
    s = np.linspace(0, 4 * np.pi, n)
    p = np.column_stack([3 * np.cos(s), 2 * np.sin(s), 0.3 * s + 0.2 * np.sin(3 * s)])
    rv = np.column_stack([0.2 * np.sin(2 * s), 0.1 * np.cos(s), s]) + 0.01 * rng.standard_normal((n, 3))
    t = 1_000_000_000_000 + np.arange(n, dtype=np.int64) * 50_000_000
    return Trajectory(t, p, Rotation.from_rotvec(rv).as_matrix())


def _noisy(traj: Trajectory, seed: int = 1, sigma: float = 0.02) -> Trajectory:
    rng = np.random.default_rng(seed)
    dR = Rotation.from_rotvec(0.01 * rng.standard_normal((len(traj), 3))).as_matrix()
    return Trajectory(traj.t_ns, traj.p_W_X + sigma * rng.standard_normal(traj.p_W_X.shape), traj.R_W_X @ dR)


def _T(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _cfg(a: Alignment, **kw) -> EvalConfig:
    return EvalConfig(align=a, rpe=(RpeSpec(1, DeltaUnit.FRAMES), RpeSpec(1.0, DeltaUnit.METRES)), segments_m=(2.0,), **kw)


def test_posyaw_aligns_a_yaw_rotated_and_translated_copy_to_zero_error():
    gt = _helix()
    est = gt.transformed(_T([0, 0, 1.1], [4.0, -2.0, 0.7]))
    assert np.abs(est.p_W_X - gt.p_W_X).max() > 1.0
    res = evaluate(gt, est, _cfg(Alignment.POSYAW))
    assert res.ate_stats()["max"] < 1e-9
    assert res.ate_rot_stats()["max"] < 1e-6
    assert res.alignment.yaw_deg() == pytest.approx(-np.degrees(1.1), abs=1e-9)


def test_posyaw_does_not_remove_a_roll_rotation():
    gt = _helix()
    est = gt.transformed(_T([0.2, 0, 0], [1.0, 0.0, 0.0]))
    res = evaluate(gt, est, _cfg(Alignment.POSYAW))
    assert res.ate_stats()["rmse"] > 0.1
    assert res.ate_rot_stats()["min"] > 5.0  # the 11.5 deg roll stays
    se3 = evaluate(gt, est, _cfg(Alignment.SE3))
    assert se3.ate_stats()["max"] < 1e-9


def test_posyaw_single_pose_uses_that_poses_yaw():
    gt = _helix()
    est = gt.transformed(_T([0, 0, -0.4], [1.0, 2.0, 3.0]))
    a = align(gt, est, Alignment.POSYAW, n=1)
    assert a.n_used == 1
    np.testing.assert_allclose(a.apply(est).p_W_X, gt.p_W_X, atol=1e-9)


def test_posyaw_closed_form_is_the_least_squares_yaw():
    rng = np.random.default_rng(3)
    pe = rng.standard_normal((50, 3))
    pg = pe @ Rotation.from_rotvec([0, 0, 0.7]).as_matrix().T + rng.standard_normal((50, 3)) * 0.3
    R, t = posyaw(pe, pg)

    def cost(th: np.ndarray) -> np.ndarray:
        """Least-squares cost of each yaw in ``th`` (K,) with its optimal translation."""
        Rz = Rotation.from_rotvec(np.outer(np.atleast_1d(th), [0.0, 0.0, 1.0])).as_matrix()  # (K, 3, 3)
        moved = np.einsum("kij,nj->kni", Rz, pe - pe.mean(0)) + pg.mean(0)
        return np.sum((moved - pg) ** 2, axis=(1, 2))

    th = np.arctan2(R[1, 0], R[0, 0])
    grid = np.linspace(-np.pi, np.pi, 20001)
    costs = cost(grid)
    assert costs.max() > costs.min() + 1.0  # the yaw matters
    assert cost(th)[0] <= costs.min() + 1e-9


@pytest.mark.parametrize(
    "method, transform, scale",
    [
        (Alignment.SE3, _T([0.3, -0.5, 2.0], [5, 1, -2]), 1.0),
        (Alignment.SIM3, _T([-0.7, 0.2, 0.4], [-3, 2, 8]), 2.5),
        (Alignment.POSYAW, _T([0, 0, -2.2], [1, -7, 3]), 1.0),
    ],
)
def test_ate_is_invariant_to_a_transform_of_the_estimate_under_the_matching_alignment(method, transform, scale):
    gt = _helix()
    est = _noisy(gt)
    moved = est.transformed(transform, scale)
    assert np.abs(moved.p_W_X - est.p_W_X).max() > 1.0
    a, b = evaluate(gt, est, _cfg(method)), evaluate(gt, moved, _cfg(method))
    for k in ("rmse", "mean", "max"):
        assert b.ate_stats()[k] == pytest.approx(a.ate_stats()[k], rel=1e-9)
        assert b.ate_rot_stats()[k] == pytest.approx(a.ate_rot_stats()[k], rel=1e-7)


def test_rpe_is_invariant_to_a_global_se3_without_alignment():
    gt = _helix()
    est = _noisy(gt)
    moved = est.transformed(_T([1.0, 2.0, -0.5], [10, -20, 5]))
    assert np.abs(moved.p_W_X - est.p_W_X).max() > 1.0
    a, b = evaluate(gt, est, _cfg(Alignment.NONE)), evaluate(gt, moved, _cfg(Alignment.NONE))
    assert b.ate_stats()["rmse"] > 10 * a.ate_stats()["rmse"]  # ATE does change
    for ra, rb in zip(a.rpe, b.rpe):
        np.testing.assert_allclose(rb.trans_m, ra.trans_m, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(rb.rot_deg, ra.rot_deg, rtol=1e-7, atol=1e-9)


def test_sim3_recovers_the_scale_of_a_scaled_estimate():
    gt = _helix()
    est = gt.transformed(_T([0.1, 0.2, 0.3], [1, 1, 1]), 0.5)
    res = evaluate(gt, est, _cfg(Alignment.SIM3))
    assert res.alignment.scale == pytest.approx(2.0, rel=1e-12)
    assert res.ate_stats()["max"] < 1e-9


def test_align_first_s_uses_only_the_first_seconds():
    gt = _helix()
    est = gt.transformed(_T([0, 0, 0.5], [1, 2, 3]))
    # add drift after 5 s: alignment on the first 5 s keeps the start error-free
    drift = np.clip((est.t_ns - est.t_ns[0]) * 1e-9 - 5.0, 0, None)[:, None] * np.array([0.1, 0, 0])
    est = Trajectory(est.t_ns, est.p_W_X + drift, est.R_W_X)
    res = evaluate(gt, est, _cfg(Alignment.POSYAW, align_first_s=5.0))
    assert res.alignment.n_used == 101
    assert res.ate_trans_m[:100].max() < 1e-9
    assert res.ate_trans_m[-1] > 1.0


def test_umeyama_refuses_collinear_points():
    x = np.column_stack([np.arange(10.0), np.zeros(10), np.zeros(10)])
    with pytest.raises(EvalError, match="degenerate"):
        umeyama(x, x)


def test_stats_of_no_errors_is_none_never_nan():
    assert stats(np.zeros(0)) is None
    s = stats(np.array([3.0, 4.0]))
    assert s["rmse"] == pytest.approx(np.sqrt(12.5)) and s["std"] == pytest.approx(0.5)


def test_rpe_seconds_pairs_are_one_second_apart():
    gt = _helix()
    i, j = rpe_pairs(gt, RpeSpec(1.0, DeltaUnit.SECONDS))
    assert len(i) > 10 and np.all((gt.t_ns[j] - gt.t_ns[i]) == 1_000_000_000)
    i, j = rpe_pairs(gt, RpeSpec(1.0, DeltaUnit.SECONDS, all_pairs=True))
    dt = (gt.t_ns[j] - gt.t_ns[i]) * 1e-9
    assert np.all(j[: len(gt) - 20] - i[: len(gt) - 20] == 20)  # the exact 1 s partner where one exists
    assert np.all(np.abs(dt - 1.0) <= 0.1 + 1e-9)  # else the closest within rel_delta_tol (evo semantics)


def test_segment_pairs_pick_the_closest_travelled_distance_within_tolerance():
    d = np.array([0.0, 1.0, 2.0, 2.0, 3.0, 5.0, 9.0])
    i, j = segment_pairs(d, 2.0, 0.4)
    assert list(zip(i.tolist(), j.tolist())) == [(0, 2), (1, 4), (4, 5)]
    assert accumulated_distance(np.array([[0, 0, 0], [3, 4, 0.0]])).tolist() == [0.0, 5.0]


def test_segments_of_a_perfect_estimate_have_zero_error_and_a_drifting_one_does_not():
    gt = _helix()
    res = evaluate(gt, gt, _cfg(Alignment.SE3))
    assert len(res.segments[0].i) > 100 and res.segments[0].trans_m.max() < 1e-9
    est = gt.transformed(np.eye(4), 1.02)  # 2 % scale error: ~2 % drift per segment
    res = evaluate(gt, est, _cfg(Alignment.NONE))
    assert np.median(res.segments[0].trans_pct) == pytest.approx(2.0, rel=0.1)


def test_a_180_degree_body_rotation_warns_of_a_frame_mix_up(caplog):
    gt = _helix()
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_rotvec([np.pi, 0, 0]).as_matrix()
    est = gt.with_frame(flip, "B")
    res = evaluate(gt, est, _cfg(Alignment.SE3))
    assert any("frame or quaternion-order mix-up" in w for w in res.warnings)
    assert not evaluate(gt, gt, _cfg(Alignment.SE3)).warnings


def test_a_low_match_ratio_warns_with_what_to_try():
    gt = _helix()
    t = gt.t_ns.copy()
    t[160:] += 25_000_000  # 60 % of the estimate falls between ground-truth stamps
    est = Trajectory(t, gt.p_W_X, gt.R_W_X)
    res = evaluate(gt, est, _cfg(Alignment.SE3))
    assert res.association.pairs == 160
    assert any("matched within" in w and "--t-offset" in w for w in res.warnings)
    assert not evaluate(gt, gt, _cfg(Alignment.SE3)).warnings


def test_a_static_trajectory_is_aligned_on_its_orientations_not_on_position_jitter():
    """Positions of a standing drone (mm jitter) cannot fix a rotation; orientations can."""
    from scipy.spatial.transform import Rotation

    from vio.eval.align import align
    from vio.eval.config import Alignment
    from vio.types import Trajectory

    rng = np.random.default_rng(3)
    n = 50
    t = np.arange(n, dtype=np.int64) * 50_000_000
    R_gt = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_matrix()
    gt = Trajectory(t, 1e-3 * rng.standard_normal((n, 3)) + [1.0, 2.0, 0.9], np.repeat(R_gt[None], n, axis=0))
    yaw = Rotation.from_euler("z", 2.0).as_matrix()
    est = Trajectory(t, 1e-3 * rng.standard_normal((n, 3)), np.repeat((yaw @ R_gt)[None], n, axis=0))
    for method in (Alignment.SE3, Alignment.POSYAW):
        res = align(gt, est, method)
        assert res.from_orientations
        rot_err = Rotation.from_matrix(res.apply(est).R_W_X[0] @ R_gt.T).magnitude()
        assert np.degrees(rot_err) < 1e-6
    s = np.linspace(0, np.pi, n)
    moving = Trajectory(t, np.stack([np.cos(s), np.sin(s), 0.1 * s], axis=1), gt.R_W_X)
    assert not align(moving, moving, Alignment.SE3).from_orientations


def test_the_per_pair_shortcut_equals_evo_s_term_by_term_relative_error():
    """D_j D_iᵀ has the angle of evo's R(E) and |D_iᵀ Δe - Δg| its translation; not orthonormal
    rotations (6-digit files) take evo's literal products, which scipy then projects."""
    from vio.eval.metrics import PoseDifferences, pose_differences, relative_errors, rotation_angle_deg

    gt = _helix()
    est = _noisy(gt).transformed(_T([0.1, -0.2, 0.4], [1.0, 2.0, 3.0]))
    i = np.arange(0, 390)
    j = i + np.random.default_rng(4).integers(1, 10, len(i))
    diffs = pose_differences(gt, est)
    assert diffs.D is not None
    fast = relative_errors(gt, est, i, j, diffs)
    literal = relative_errors(gt, est, i, j, PoseDifferences(None))
    assert fast[1].min() > 0.05 and fast[0].min() > 1e-3  # real errors, not zeros
    np.testing.assert_allclose(fast[0], literal[0], rtol=1e-12)
    np.testing.assert_allclose(fast[1], literal[1], rtol=1e-10)
    R = gt.R_W_X[j] @ np.swapaxes(est.R_W_X[i], 1, 2)
    np.testing.assert_array_equal(rotation_angle_deg(R, valid=True), rotation_angle_deg(R))
    rough = Trajectory(gt.t_ns, gt.p_W_X, np.round(gt.R_W_X, 6))  # off orthonormal by ~1e-6
    assert pose_differences(rough, est).D is None
    np.testing.assert_array_equal(relative_errors(rough, est, i, j)[1],
                                  relative_errors(rough, est, i, j, PoseDifferences(None))[1])


def test_report_figures_drawn_on_a_second_core_are_the_serial_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    """The forked drawing process gives the same PNG bytes as drawing every figure in this process."""
    from vio.eval import plots

    gt = _helix(300)
    res = evaluate(gt, _noisy(gt), EvalConfig(rpe=(RpeSpec(1.0, DeltaUnit.METRES),)))
    forked = plots.render_all(res)
    monkeypatch.setattr(plots, "_second_core", lambda: False)
    serial = plots.render_all(res)
    assert list(forked) == list(serial) and len(serial) >= 6
    assert all(forked[name] == serial[name] for name in serial)
    assert all(png.startswith(b"\x89PNG") for png in serial.values())
