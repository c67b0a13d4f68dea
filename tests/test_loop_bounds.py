"""Loop closure stays bounded on long runs: keyframes dropped from the place database leave no trace in
queries, the windowed online pose graph matches the full one where it matters, redundant keyframes are
culled and distinct ones kept."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.backend.posegraph import optimize_pose_graph, optimize_window
from vio.configtools import from_mapping
from vio.errors import ConfigError
from vio.frontend.loop import LoopResult
from vio.frontend.placedb import InvertedIndex, l1_score
from vio.loopbounds import KeyframeCuller, LoopBoundsConfig
from vio.types import KeyframeState, LoopConstraint

N = 120  # keyframes on three laps of a circle


def _pose(yaw: float, p) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = p
    return T


def _truth(n: int = N, laps: float = 3.0) -> np.ndarray:
    a = np.linspace(0, 2 * np.pi * laps, n, endpoint=False)
    return np.stack([_pose(x + np.pi / 2, [2 * np.cos(x), 2 * np.sin(x), 1.0]) for x in a])


def _drifted(truth: np.ndarray, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = [truth[0]]
    for k in range(1, len(truth)):
        rel = np.linalg.inv(truth[k - 1]) @ truth[k]
        out.append(out[-1] @ rel @ _pose(0.004 + rng.normal(0, 0.001), rng.normal(0, 0.003, 3)))
    return np.stack(out)


def _loop(truth: np.ndarray, match: int, query: int) -> LoopConstraint:
    return LoopConstraint(query, match, np.linalg.inv(truth[match]) @ truth[query], 80, 0.5,
                          np.diag([1e-4] * 3 + [4e-4] * 3))


# ------------------------------------------------------------------ place database
def test_a_discarded_keyframe_is_never_scored_whether_indexed_or_not() -> None:
    rng = np.random.default_rng(1)
    index = InvertedIndex(num_words=40, merge_entries=30)  # merges every few keyframes
    bags = {}
    for kf in range(20):
        words = np.unique(rng.integers(0, 40, 12))
        w = rng.uniform(0.1, 1.0, len(words))
        bags[kf] = (words, w / w.sum())
    q = bags[5]
    for kf in range(10):
        index.add(kf, *bags[kf])
    assert 5 in index.query(*q)  # indexed: its own bag scores
    index.discard(5)  # indexed already: hidden, its entries go at the next merge
    index.discard(15)  # not indexed yet: skipped when it is added
    assert 5 not in index.query(*q) and len(index) == 9
    for kf in range(10, 20):
        index.add(kf, *bags[kf])
    live = [k for k in bags if k not in (5, 15)]
    scores = index.query(*q)
    expected = {k: l1_score(*q, *bags[k]) for k in live}
    assert set(scores) == {k for k, v in expected.items() if v > 0}
    assert all(abs(scores[k] - expected[k]) < 1e-12 for k in scores)
    assert len(index) == 18


# ------------------------------------------------------------------ windowed pose graph
def test_the_window_equals_the_full_graph_when_it_covers_every_keyframe() -> None:
    truth = _truth()
    odom = _drifted(truth)
    loops = [_loop(truth, k, k + 40) for k in range(0, 80, 5)]
    full = optimize_pose_graph(odom, loops)
    win = optimize_window(odom, loops, None, full.T_map_B, window=N)
    assert np.allclose(win.T_map_B, full.T_map_B, atol=1e-9)


def test_the_window_moves_only_its_keyframes_and_corrects_the_newest_like_the_full_graph() -> None:
    truth = _truth()
    odom = _drifted(truth)
    loops = [_loop(truth, k, k + 40) for k in range(0, 80, 5)]
    # the state before the last loops arrived: the full graph over the first 100 keyframes
    old = optimize_pose_graph(odom[:100], [lc for lc in loops if lc.query_kf < 100]).T_map_B
    C = old[-1] @ np.linalg.inv(odom[99])
    initial = np.concatenate([old, C @ odom[100:]])
    full = optimize_pose_graph(odom, loops, initial=initial).T_map_B
    win = optimize_window(odom, loops, None, initial, window=30)
    assert win.first_free == 90 and np.array_equal(win.T_map_B[:90], initial[:90])  # older keyframes are constants
    assert not np.allclose(win.T_map_B[90:], initial[90:], atol=1e-4)  # the window did move
    err_init = np.linalg.norm(initial[-1, :3, 3] - truth[-1, :3, 3])
    err_win = np.linalg.norm(win.T_map_B[-1, :3, 3] - truth[-1, :3, 3])
    err_full = np.linalg.norm(full[-1, :3, 3] - truth[-1, :3, 3])
    assert err_win < 0.5 * err_init
    assert abs(err_win - err_full) < 0.02
    assert win.loop_inlier.all()


def test_a_wrong_loop_from_a_frozen_keyframe_is_rejected_by_the_whole_graph_the_window_falls_back_to() -> None:
    truth = _truth()
    odom = _drifted(truth)
    loops = [_loop(truth, k, k + 40) for k in range(0, 80, 5)]
    bad = LoopConstraint(110, 30, _pose(0.5, [0.8, -0.6, 0.2]) @ (np.linalg.inv(truth[30]) @ truth[110]), 80, 0.5,
                         np.diag([1e-4] * 3 + [4e-4] * 3))
    full_ok = optimize_pose_graph(odom, loops).T_map_B
    win = optimize_window(odom, loops + [bad], None, full_ok, window=30)
    assert win.first_free == 0  # GNC rejected a loop of the window: the whole graph was solved
    assert not win.loop_inlier[-1] and win.loop_inlier[:-1].all()
    assert np.linalg.norm(win.T_map_B[-1, :3, 3] - truth[-1, :3, 3]) < 0.1


# ------------------------------------------------------------------ culling
def _states(T: np.ndarray) -> list[KeyframeState]:
    return [KeyframeState(k, k * 10**8, T[k], np.zeros(3), np.zeros(3), np.zeros(3), None) for k in range(len(T))]


def test_verified_and_revisiting_keyframes_are_culled_and_new_places_kept() -> None:
    # two laps of 40 keyframes over the same path: the second lap revisits the first exactly
    truth = _truth(80, 2.0)
    states = _states(truth)
    culler = KeyframeCuller(LoopBoundsConfig(cull_after_loop_kf=4))
    culled = []
    for kf in range(80):
        res = LoopResult(None)
        if kf == 45:
            res = LoopResult(_loop(truth, 5, 45), verified=(5, 80))
        elif kf in (44, 60):
            res = LoopResult(None, verified=(kf - 40, 60))  # verified, waiting for consistency
        if culler.decide(kf, res, lambda: states):
            culled.append(kf)
    # 44, 45 (verified), 46..49 (the quiet keyframes after the loop, on the path of 6..9), 60 (verified)
    assert culled == [44, 45, 46, 47, 48, 49, 60]
    assert culler.kept == 80 - len(culled) and culler.culled_pose == 4 and culler.culled_verified == 3


def test_a_keyframe_after_a_loop_that_looks_elsewhere_is_kept() -> None:
    truth = _truth(80, 2.0)
    moved = truth.copy()
    moved[46:] = moved[46:] @ _pose(np.radians(30.0), [0.0, 0.0, 0.0])  # looks 30 deg away after the loop
    states = _states(moved)
    culler = KeyframeCuller()
    res = LoopResult(_loop(moved, 5, 45), verified=(5, 80))
    for kf in range(45):
        assert not culler.decide(kf, LoopResult(None), lambda: states)
    assert culler.decide(45, res, lambda: states)
    assert not culler.decide(46, LoopResult(None), lambda: states)
    off = KeyframeCuller(LoopBoundsConfig(cull_keyframes=False))
    assert not off.decide(0, LoopResult(None), None) and not off.decide(1, res, lambda: states)


def test_loop_bounds_config_ranges_name_the_key() -> None:
    with pytest.raises(ConfigError, match="cull_max_distance_m"):
        from_mapping(LoopBoundsConfig, {"cull_max_distance_m": 0.0})
    with pytest.raises(ConfigError, match="posegraph_window_kf"):
        LoopBoundsConfig(posegraph_window_kf=-1)


# ------------------------------------------------------------------ in the loop closer
def test_the_loop_closer_with_a_window_follows_the_full_graph_and_culls_the_revisits(v101_head) -> None:
    """Scripted loops over three laps (300 keyframes, twice the window): the online output with the
    windowed graph stays as close to the truth as with the full graph at every solve, and the keyframes
    after each loop, which fly the first lap's path again, leave the place database."""
    from vio.datasets.euroc import open_euroc
    from vio.frontend.loop import LoopConfig
    from vio.frontend.rectify import Rectifier
    from vio.loopclosure import LoopClosure

    n = 300
    truth = _truth(n, 3.0)
    odom = _drifted(truth)
    # laps 2 and 3 match the first lap (its keyframes are the ones a place database keeps)
    loops = {k + lap: _loop(truth, k, k + lap) for k in range(0, 100, 5) for lap in (100, 200)}
    camera = Rectifier(open_euroc(v101_head).rig).camera
    kfs = _states(odom)
    errors, windowed = {}, {}
    for window in (0, 150):
        lc = LoopClosure(camera, LoopConfig(worker_thread=False), bounds=LoopBoundsConfig(posegraph_window_kf=window))
        lc.detector.process = lambda kf, t_ns, left, obs: LoopResult(loop=loops.get(kf))
        online = []
        for k in range(n):
            lc.on_keyframe(k, k * 10**8, np.zeros((1, 1), np.uint8), None, lambda k=k: kfs[:k + 1])
            online.append(lc.to_map(odom[k]))
        errors[window] = np.linalg.norm(np.stack(online)[:, :3, 3] - truth[:, :3, 3], axis=1)
        st = lc.stats()["loop"]
        db = st["place_db"]
        windowed[window] = st["posegraph_online_windowed"]
        # each loop's query keyframe is kept (the script verified nothing), the 4 after it are culled
        assert db["culled_pose"] == 4 * len(loops) and db["kept"] == n - 4 * len(loops)
    odom_err = np.linalg.norm(odom[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert odom_err[-1] > 0.5  # the odometry did drift
    assert windowed[0] == 0 and windowed[150] >= 3  # the window was used (the early re-entries were not)
    assert errors[150][-1] < 0.1 * odom_err[-1] and abs(errors[150][-1] - errors[0][-1]) < 0.01
    assert np.max(errors[150] - errors[0]) < 0.05
