"""The frontend on a short sequence rendered by the synthetic generator's scene (exact ground truth).

The default room is rendered through the real EuRoC V1_01 rig (radtan distortion, real
extrinsics) along a known body trajectory (sideways drift, climb and yaw). Each track's
3-D point comes from the renderer's range map at its first frame; its projection into
later frames (through the tracker's own rectification) must match the tracked pixel.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.scene import Scene
from vio.datasets.synthetic import euroc_rig
from vio.frontend import FrontendConfig, StereoTracker
from vio.types import StereoFrame

N_FRAMES = 10
# body x up (EuRoC IMU), body z (the cameras' optical axis) along world +x, towards the far wall
R_W_B0 = np.stack([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]], axis=1)


def T_W_B(k: int) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 0.6 * k, degrees=True).as_matrix() @ R_W_B0
    T[:3, 3] = [0.0, 0.02 * k, 1.2 + 0.005 * k]
    return T


@pytest.fixture(scope="module")
def rendered():
    scene = Scene.default_room(seed=0)
    rig = euroc_rig()
    poses = [T_W_B(k) for k in range(N_FRAMES)]
    frames = [StereoFrame(k, k * 50_000_000, scene.render(T @ rig.left.T_B_C, rig.left),
                          scene.render(T @ rig.right.T_B_C, rig.right)) for k, T in enumerate(poses)]
    tracker = StereoTracker(rig, FrontendConfig(stereo_on_keyframes_only=False))
    obs = [tracker.track(f, None if k == 0 else poses[k - 1][:3, :3].T @ poses[k][:3, :3])
           for k, f in enumerate(frames)]
    # ground-truth 3-D points of frame 0's tracks from the range map (rays through the raw, distorted camera)
    rect = tracker.rectification
    K = rect.K
    o0 = obs[0]
    rays_R = np.c_[(o0.uv_left - K[:2, 2]) / [K[0, 0], K[1, 1]], np.ones(len(o0))]
    rays_C = rays_R @ rect.R_left  # R_left^T applied to each row: rectified -> raw left camera
    raw = rig.left.project(rays_C).astype(np.float32)
    T_W_C0 = poses[0] @ rig.left.T_B_C
    ranges_map = scene.depth(T_W_C0, rig.left)
    ranges = cv2.remap(ranges_map, raw[:, :1], raw[:, 1:], cv2.INTER_LINEAR).ravel()
    # keep points away from depth edges (a 5x5 neighbourhood within 5 % of the range; a floor seen at a
    # grazing angle varies by a few cm per pixel, an occlusion edge by metres)
    lo = cv2.erode(ranges_map, np.ones((5, 5), np.uint8))
    hi = cv2.dilate(ranges_map, np.ones((5, 5), np.uint8))
    spread = cv2.remap(hi - lo, raw[:, :1], raw[:, 1:], cv2.INTER_NEAREST).ravel()
    smooth = spread < 0.05 * ranges
    X_C = rays_C / np.linalg.norm(rays_C, axis=1, keepdims=True) * ranges[:, None]
    X_W = X_C @ T_W_C0[:3, :3].T + T_W_C0[:3, 3]
    return rig, tracker, poses, obs, X_W, smooth


def projected(rendered, j: int) -> np.ndarray:
    rig, tracker, poses, _, X_W, _ = rendered
    rect = tracker.rectification
    T_W_C = poses[j] @ rig.left.T_B_C
    X_R = ((X_W - T_W_C[:3, 3]) @ T_W_C[:3, :3]) @ rect.R_left.T
    return X_R[:, :2] / X_R[:, 2:3] * [rect.K[0, 0], rect.K[1, 1]] + rect.K[:2, 2]


def track_errors(rendered, j: int) -> tuple[np.ndarray, np.ndarray]:
    """(|tracked - projected| [px], |projected - frame-0 pixel| [px]) of frame 0's surviving tracks in frame j."""
    _, _, _, obs, _, smooth = rendered
    o0, oj = obs[0], obs[j]
    _, i0, ij = np.intersect1d(o0.track_ids, oj.track_ids, return_indices=True)
    keep = smooth[i0]
    uv_true = projected(rendered, j)[i0[keep]]
    return (np.linalg.norm(oj.uv_left[ij[keep]] - uv_true, axis=1),
            np.linalg.norm(uv_true - o0.uv_left[i0[keep]], axis=1))


def test_the_rendered_room_gives_a_full_set_of_tracks(rendered) -> None:
    _, _, _, obs, _, smooth = rendered
    assert all(len(o) >= 200 for o in obs)
    assert smooth.sum() >= 150


def test_tracks_follow_the_projected_ground_truth(rendered) -> None:
    err1, motion1 = track_errors(rendered, 1)
    assert np.median(motion1) > 3.0
    assert np.median(err1) < 0.1 and np.percentile(err1, 90) < 0.25
    err, motion = track_errors(rendered, N_FRAMES - 1)
    assert np.median(motion) > 40.0, "the motion must be large compared with the tolerance"
    assert len(err) >= 120
    assert np.median(err) < 0.3 and np.percentile(err, 90) < 0.7  # drift after 9 frame-to-frame steps


def test_stereo_disparities_match_the_rendered_depth(rendered) -> None:
    rig, tracker, poses, obs, X_W, smooth = rendered
    cam, rect = tracker.camera, tracker.rectification
    o0 = obs[0]
    T_W_C0 = poses[0] @ rig.left.T_B_C
    z = (((X_W - T_W_C0[:3, 3]) @ T_W_C0[:3, :3]) @ rect.R_left.T)[:, 2]
    m = np.isfinite(o0.uv_right[:, 0]) & smooth
    assert m.sum() >= 150
    err = np.abs(o0.uv_left[m, 0] - o0.uv_right[m, 0] - cam.fx * cam.baseline_m / z[m])
    assert np.median(err) < 0.1 and np.percentile(err, 90) < 0.3
    assert np.percentile(np.abs(o0.uv_left[m, 1] - o0.uv_right[m, 1]), 90) < 0.3


def test_pnp_rotation_matches_the_true_camera_rotation(rendered) -> None:
    rig, tracker, poses, obs, _, _ = rendered
    R_B_Rl = np.asarray(tracker.camera.T_B_Rl)[:3, :3]
    for j in range(1, N_FRAMES):
        R_true_Cprev_Ccur = R_B_Rl.T @ poses[j - 1][:3, :3].T @ poses[j][:3, :3] @ R_B_Rl
        assert obs[j].R_Cprev_Ccur is not None
        assert np.degrees(Rotation.from_matrix(obs[j].R_Cprev_Ccur.T @ R_true_Cprev_Ccur).magnitude()) < 0.05
