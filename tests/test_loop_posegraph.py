"""The global pose graph: loops correct drift, a wrong loop injected by hand is rejected by GNC."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.backend.posegraph import PoseGraphConfig, RobustMode, correct_trajectory, optimize_pose_graph
from vio.types import LoopConstraint, Trajectory

N = 80  # keyframes on two laps of a circle


def _pose(yaw: float, p: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = p
    return T


def _truth() -> np.ndarray:
    a = np.linspace(0, 4 * np.pi, N, endpoint=False)
    return np.stack([_pose(x + np.pi / 2, np.array([2 * np.cos(x), 2 * np.sin(x), 1.0])) for x in a])


def _drifted(truth: np.ndarray, seed: int = 0) -> np.ndarray:
    """Odometry: true relative motions with a small yaw bias and noise, chained."""
    rng = np.random.default_rng(seed)
    out = [truth[0]]
    for k in range(1, N):
        rel = np.linalg.inv(truth[k - 1]) @ truth[k]
        err = _pose(0.004 + rng.normal(0, 0.001), rng.normal(0, 0.003, 3))
        out.append(out[-1] @ rel @ err)
    return np.stack(out)


def _loop(truth: np.ndarray, match: int, query: int, T: np.ndarray | None = None) -> LoopConstraint:
    T_mq = np.linalg.inv(truth[match]) @ truth[query] if T is None else T
    return LoopConstraint(query, match, T_mq, 80, 0.5, np.diag([1e-4] * 3 + [4e-4] * 3))


def _ate(T: np.ndarray, truth: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum((T[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


def test_true_loops_reduce_the_drift_of_the_odometry() -> None:
    truth = _truth()
    odom = _drifted(truth)
    ate_odom = _ate(odom, truth)
    assert ate_odom > 0.1  # the odometry did drift
    loops = [_loop(truth, k, k + N // 2) for k in range(0, N // 2, 5)]
    res = optimize_pose_graph(odom, loops)
    assert res.loop_inlier.all()
    assert _ate(res.T_map_B, truth) < 0.3 * ate_odom
    assert np.allclose(res.T_map_B[0], odom[0], atol=1e-6)  # the prior holds the first keyframe


def test_a_wrong_loop_injected_by_hand_is_rejected_and_the_trajectory_kept() -> None:
    truth = _truth()
    odom = _drifted(truth)
    good = [_loop(truth, k, k + N // 2) for k in range(0, N // 2, 5)]
    # a confident but wrong loop: keyframe 10 "seen" at keyframe 70's place, 2 m and 90 deg off
    wrong = _loop(truth, 10, 70, T=_pose(np.pi / 2, np.array([2.0, 0.0, 0.0])))
    assert not np.allclose(wrong.T_match_query, np.linalg.inv(truth[10]) @ truth[70], atol=0.5)
    clean = optimize_pose_graph(odom, good)
    robust = optimize_pose_graph(odom, good + [wrong])
    assert robust.loop_inlier[:-1].all() and not robust.loop_inlier[-1]
    assert np.abs(robust.T_map_B[:, :3, 3] - clean.T_map_B[:, :3, 3]).max() < 0.02
    # without outlier handling the same wrong loop bends the trajectory
    plain = optimize_pose_graph(odom, good + [wrong], PoseGraphConfig(robust=RobustMode.NONE))
    assert _ate(plain.T_map_B, truth) > 3 * _ate(robust.T_map_B, truth)


def test_a_single_wrong_loop_alone_leaves_the_odometry_unchanged() -> None:
    truth = _truth()
    odom = _drifted(truth)
    wrong = _loop(truth, 5, 60, T=_pose(1.0, np.array([1.5, -1.0, 0.2])))
    res = optimize_pose_graph(odom, [wrong])
    assert not res.loop_inlier[0]
    assert np.abs(res.T_map_B[:, :3, 3] - odom[:, :3, 3]).max() < 1e-3


def test_corrections_are_interpolated_between_keyframes() -> None:
    t_kf = np.array([0, 10, 20], np.int64) * 10**8
    T_odom = np.stack([_pose(0, np.array([x, 0.0, 0.0])) for x in (0.0, 1.0, 2.0)])
    T_map = T_odom.copy()
    T_map[2, :3, 3] += [0.0, 0.2, 0.0]  # the last keyframe moves 0.2 m in y
    t = np.arange(0, 21, 1, dtype=np.int64) * 10**8
    traj = Trajectory(t, np.stack([t * 1e-9, np.zeros(len(t)), np.zeros(len(t))], axis=1), np.repeat(np.eye(3)[None], len(t), 0))
    out = correct_trajectory(traj, t_kf, T_odom, T_map)
    assert np.allclose(out.p_W_X[:11], traj.p_W_X[:11])
    assert out.p_W_X[15, 1] == pytest.approx(0.1)
    assert out.p_W_X[20, 1] == pytest.approx(0.2)


def test_the_online_output_follows_the_latest_correction_of_the_pose_graph(v101_head) -> None:
    """Loops fed through ``on_keyframe`` move the online output onto the pose graph's corrected poses."""
    from vio.datasets.euroc import open_euroc
    from vio.frontend.loop import LoopConfig, LoopResult
    from vio.frontend.rectify import Rectifier
    from vio.loopclosure import LoopClosure
    from vio.types import KeyframeState

    truth = _truth()
    odom = _drifted(truth)
    loops = {k + N // 2: _loop(truth, k, k + N // 2) for k in range(0, N // 2, 5)}
    lc = LoopClosure(Rectifier(open_euroc(v101_head).rig).camera, LoopConfig(worker_thread=False))
    # the detector's answer at each keyframe is scripted: the true loops above, nothing elsewhere
    lc.detector.process = lambda kf, t_ns, left, obs: LoopResult(loop=loops.get(kf))
    kfs = [KeyframeState(k, k * 10**8, odom[k], np.zeros(3), np.zeros(3), np.zeros(3)) for k in range(N)]
    online = []
    for k in range(N):
        lc.on_keyframe(k, k * 10**8, np.zeros((1, 1), np.uint8), None, lambda k=k: kfs[:k + 1])
        online.append(lc.to_map(odom[k]))
    online = np.stack(online)
    first_loop = min(loops)
    # before the first loop the online output is the odometry
    assert np.allclose(online[:first_loop], odom[:first_loop])
    assert len(lc.loops) == len(loops)
    # the correction T_map_odom changes exactly at the keyframes where the graph was optimised
    T_map_odom = online @ np.linalg.inv(odom)
    optimised = [k for k in range(1, N) if not np.allclose(T_map_odom[k], T_map_odom[k - 1], atol=1e-9)]
    # (a loop keyframe: optimised when a new loop arrives; the first loop alone can be rejected by GNC)
    assert len(optimised) >= 2 and set(optimised) <= set(loops) and len(lc.jumps_m) >= len(optimised)
    # at the last optimisation the output is that keyframe's pose-graph pose (all loops so far) ...
    K = optimised[-1]
    pg = optimize_pose_graph(odom[:K + 1], [lp for q, lp in sorted(loops.items()) if q <= K])
    assert np.allclose(online[K], pg.T_map_B[-1], atol=1e-4)
    # ... and later frames follow it by their odometry increments
    for k in range(K + 1, N):
        assert np.allclose(online[k], pg.T_map_B[-1] @ np.linalg.inv(odom[K]) @ odom[k], atol=1e-4)
    # the recorded jumps are the moves of the output at the optimised keyframes
    moves = [np.linalg.norm(online[k][:3, 3] - T_map_odom[k - 1][:3, :3] @ odom[k][:3, 3] - T_map_odom[k - 1][:3, 3])
             for k in optimised]
    assert np.allclose(moves, [j for j in lc.jumps_m if j > 1e-9], atol=1e-9)
    err_online = np.linalg.norm(online[-1][:3, 3] - truth[-1][:3, 3])
    err_odom = np.linalg.norm(odom[-1][:3, 3] - truth[-1][:3, 3])
    assert err_online < 0.5 * err_odom  # the corrected output is closer to the truth than the odometry


def test_huber_reports_the_kernel_weights_in_the_windowed_graph_as_in_the_whole_one() -> None:
    from vio.backend.posegraph import optimize_window

    truth = _truth()
    odom = _drifted(truth)
    cfg = PoseGraphConfig(robust=RobustMode.HUBER)
    good = [_loop(truth, k, k + N // 2) for k in range(N // 2 - 20, N // 2, 5)]  # all end in the last 20
    wrong = _loop(truth, N - 30, N - 3, T=_pose(np.pi / 2, np.array([2.0, 0.0, 0.0])))
    full = optimize_pose_graph(odom, good + [wrong], cfg)
    assert full.loop_weight[-1] < 0.5 and not full.loop_inlier[-1]  # the kernel down-weighted the wrong loop
    win = optimize_window(odom, good + [wrong], cfg, full.T_map_B, window=40)
    assert win.loop_weight[-1] < 0.5 and not win.loop_inlier[-1]
    assert win.loop_inlier[:-1].all() and (win.loop_weight[:-1] <= 1.0).all()
