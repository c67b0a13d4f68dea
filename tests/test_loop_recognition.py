"""Place recognition + geometric verification on rendered revisits of a synthetic room."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.euroc import open_euroc
from vio.datasets.scene import Scene
from vio.frontend.loop import LoopConfig, LoopDetector
from vio.frontend.rectify import Rectifier

# camera looking along +x_W of a level body: z_C = x_W, x_C = -y_W, y_C = -z_W
R_W_C_FORWARD = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@pytest.fixture(scope="module")
def world(v101_head: Path):
    seq = open_euroc(v101_head)
    scene = Scene.default_room(77)
    return seq.rig, Rectifier(seq.rig), scene


def _T_W_B(rig, x: float, y: float, yaw_deg: float) -> np.ndarray:
    T_W_C = np.eye(4)
    T_W_C[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix() @ R_W_C_FORWARD
    T_W_C[:3, 3] = [x, y, 1.3]
    return T_W_C @ np.linalg.inv(rig.left.T_B_C)


def _stereo(world, T_W_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    rig, rect, scene = world
    left = rect.remap(scene.render(T_W_B @ rig.left.T_B_C, rig.left), 0)
    right = rect.remap(scene.render(T_W_B @ rig.right.T_B_C, rig.right), 1)
    return left, right


def _angle_deg(R: np.ndarray) -> float:
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def test_a_revisit_is_recognised_verified_and_gives_the_true_relative_pose(world) -> None:
    rig, rect, _ = world
    det = LoopDetector(rect.camera, LoopConfig())
    # (t [s], x, y, yaw [deg]): A, two other places, then two keyframes back near A
    plan = [(0.0, 0.0, 0.0, 0.0), (5.0, 0.5, 0.3, 120.0), (10.0, -0.5, -0.3, 240.0),
            (20.0, 0.12, 0.05, 6.0), (20.5, 0.15, 0.08, 8.0)]
    poses = [_T_W_B(rig, x, y, yaw) for _, x, y, yaw in plan]
    results = [det.process(k, int(t * 1e9), *_stereo(world, T)) for k, ((t, *_), T) in enumerate(zip(plan, poses))]
    assert all(r.loop is None for r in results[:3])
    # first revisit: verified against A but held back by temporal consistency
    assert results[3].verified is not None and results[3].verified[0] == 0 and results[3].loop is None
    loop = results[4].loop
    assert loop is not None and loop.match_kf == 0 and loop.query_kf == 4
    assert loop.num_inliers >= LoopConfig().min_inliers
    T_true = np.linalg.inv(poses[0]) @ poses[4]
    assert not np.allclose(T_true, np.eye(4), atol=0.05)  # the revisit is not the same pose
    assert np.linalg.norm(loop.T_match_query[:3, 3] - T_true[:3, 3]) < 0.03
    assert _angle_deg(loop.T_match_query[:3, :3].T @ T_true[:3, :3]) < 1.0
    assert loop.covariance.shape == (6, 6)
    s = det.stats()
    assert s["keyframes"] == 5 and s["verified"] >= 2


def test_recent_keyframes_are_never_loop_candidates(world) -> None:
    rig, rect, _ = world
    det = LoopDetector(rect.camera, LoopConfig(min_gap_s=15.0, consistency=1))
    T = _T_W_B(rig, 0.0, 0.0, 0.0)
    images = _stereo(world, T)
    r0 = det.process(0, 0, *images)
    r1 = det.process(1, int(3e9), *images)  # the very same view 3 s later
    assert r0.loop is None and r1.loop is None and not r1.candidates


def test_a_place_never_seen_from_this_side_is_not_a_loop(world) -> None:
    rig, rect, _ = world
    det = LoopDetector(rect.camera, LoopConfig(consistency=1))
    det.process(0, 0, *_stereo(world, _T_W_B(rig, 0.0, 0.0, 0.0)))
    r = det.process(1, int(20e9), *_stereo(world, _T_W_B(rig, 0.0, 0.0, 180.0)))  # facing the opposite wall
    assert r.loop is None


def test_stereo_disparity_is_refined_to_sub_pixel_accuracy() -> None:
    from vio.frontend.loop import refine_disparity

    rng = np.random.default_rng(0)
    import cv2

    left = cv2.GaussianBlur(rng.uniform(0, 255, (120, 200)).astype(np.float32), (0, 0), 1.5)
    true_d = 12.3
    # right image: the left shifted by true_d to the left (x_r = x_l - d), sub-pixel via remap
    xs, ys = np.meshgrid(np.arange(200, dtype=np.float32), np.arange(120, dtype=np.float32))
    right = cv2.remap(left, xs + true_d, ys, cv2.INTER_CUBIC)
    left8, right8 = np.clip(left, 0, 255).astype(np.uint8), np.clip(right, 0, 255).astype(np.uint8)
    uv = np.array([[60.0, 40.0], [90.0, 70.0], [120.0, 50.0]])
    d0 = np.array([11.0, 13.0, 12.0])  # integer-ish initial guesses, off by up to 1.3 px
    xy, d = refine_disparity(left8, right8, uv, d0)
    assert np.all(np.abs(d0 - true_d) > 0.2)
    assert np.allclose(d, true_d, atol=0.15)
    # a patch leaving the image gives NaN
    _, d_edge = refine_disparity(left8, right8, np.array([[2.0, 2.0]]), np.array([12.0]))
    assert np.isnan(d_edge[0])
