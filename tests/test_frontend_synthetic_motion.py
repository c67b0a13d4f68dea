"""The frontend on known synthetic motion built from a real EuRoC image pair.

The real frame 0 is rectified once; that ideal pinhole stereo pair becomes the raw input
of a distortion-free rig (so its rectification is the identity). A camera rotation
R_cur_prev is then rendered exactly by warping with the infinite homography K R K^-1, and
the outlier models are checked on stereo-triangulated real points moved by known poses.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.sensor_yaml import read_camera_yaml
from vio.frontend import FrontendConfig, StereoTracker
from vio.frontend.outliers import (apply_homography, reject_fundamental, reject_pnp, reject_rotation_2pt,
                                   rotation_homography)
from vio.frontend.rectify import Rectifier
from vio.types import CameraModel, StereoFrame, StereoRig

W, H = 752, 480


@pytest.fixture(scope="module")
def scene(v101_head: Path):
    """(pinhole rig, K, rectified left, rectified right, T_B_Rl) from the real frame 0."""
    mav = v101_head / "mav0"
    rig = StereoRig(read_camera_yaml(mav / "cam0" / "sensor.yaml"), read_camera_yaml(mav / "cam1" / "sensor.yaml"))
    name = sorted(p.name for p in (mav / "cam0" / "data").iterdir())[0]
    rect = Rectifier(rig)
    left, right = rect.rectify_pair(cv2.imread(str(mav / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE),
                                    cv2.imread(str(mav / "cam1" / "data" / name), cv2.IMREAD_GRAYSCALE))
    cam = rect.camera
    T_B_L = np.asarray(cam.T_B_Rl)
    T_L_R = np.eye(4)
    T_L_R[0, 3] = cam.baseline_m

    def pinhole(T_B_C: np.ndarray) -> CameraModel:
        return CameraModel(W, H, cam.fx, cam.fy, cam.cx, cam.cy, T_B_C=T_B_C)

    K = np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])
    return StereoRig(pinhole(T_B_L), pinhole(T_B_L @ T_L_R)), K, left, right, T_B_L


def warp(img: np.ndarray, Hm: np.ndarray) -> np.ndarray:
    # reflected borders keep the grey-level statistics (gain compensation) of a real image
    return cv2.warpPerspective(img, Hm, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def rotate_and_track(scene, R_cur_prev: np.ndarray, give_gyro: bool):
    """Track frame 0 and its rotated copy; return (tracker, obs0, obs1, expected uv1 of obs0 tracks)."""
    rig, K, left, right, T_B_L = scene
    Hm = K @ R_cur_prev @ np.linalg.inv(K)
    R_Bprev_Bcur = T_B_L[:3, :3] @ R_cur_prev.T @ T_B_L[:3, :3].T
    tracker = StereoTracker(rig, FrontendConfig(stereo_on_keyframes_only=False))
    o0 = tracker.track(StereoFrame(0, 0, left, right))
    o1 = tracker.track(StereoFrame(1, 50_000_000, warp(left, Hm), warp(right, Hm)),
                       R_Bprev_Bcur if give_gyro else None)
    # the tracker's own rectification of the pinhole rig is (numerically) a homography G
    rect = tracker.rectification
    G = rect.K @ rect.R_left @ np.linalg.inv(K)
    expected = apply_homography(G @ Hm @ np.linalg.inv(G), o0.uv_left)
    return tracker, o0, o1, expected


def inside(uv: np.ndarray, margin: float = 15.0) -> np.ndarray:
    return (uv[:, 0] > margin) & (uv[:, 0] < W - margin) & (uv[:, 1] > margin) & (uv[:, 1] < H - margin)


def errors(o0, o1, expected) -> tuple[np.ndarray, int]:
    """Per surviving track |tracked - expected| [px], and how many tracks should have stayed in view."""
    keep = inside(expected)
    _, i0, i1 = np.intersect1d(o0.track_ids, o1.track_ids, return_indices=True)
    ok = keep[i0]
    return np.linalg.norm(o1.uv_left[i1[ok]] - expected[i0[ok]], axis=1), int(keep.sum())


def test_the_pinhole_rig_rectifies_to_the_identity(scene) -> None:
    rig, K, *_ = scene
    rect = rig.rectify()
    assert np.allclose(rect.R_left, np.eye(3), atol=1e-9)
    assert np.allclose(rect.K, K, atol=1e-3)


@pytest.fixture(scope="module")
def moderate(scene):
    R = Rotation.from_euler("yx", [3.0, 1.0], degrees=True).as_matrix()
    return R, rotate_and_track(scene, R, give_gyro=True)


def test_tracks_follow_a_known_camera_rotation_to_subpixel(moderate) -> None:
    _, (_, o0, o1, expected) = moderate
    shift = np.median(np.linalg.norm(expected - o0.uv_left, axis=1))
    assert shift > 20.0, "the synthetic motion must be large compared with the tolerance"
    err, n_in_view = errors(o0, o1, expected)
    assert len(err) >= 0.9 * n_in_view
    assert np.median(err) < 0.2
    assert np.percentile(err, 90) < 0.5


def test_pnp_ransac_recovers_the_camera_rotation(moderate, scene) -> None:
    R_cur_prev, (tracker, _, o1, _) = moderate
    assert o1.R_Cprev_Ccur is not None
    R_expected_Cprev_Ccur = tracker.rotation_to_camera(
        scene[4][:3, :3] @ R_cur_prev.T @ scene[4][:3, :3].T).T
    angle = Rotation.from_matrix(o1.R_Cprev_Ccur.T @ R_expected_Cprev_Ccur).magnitude()
    assert np.degrees(angle) < 0.1
    assert np.degrees(Rotation.from_matrix(R_cur_prev).magnitude()) > 3.0  # the check is not trivial


def test_the_gyro_prediction_keeps_tracks_that_plain_klt_loses_under_fast_rotation(scene) -> None:
    R = Rotation.from_euler("yx", [8.0, 2.0], degrees=True).as_matrix()  # ~75 px image motion
    _, o0, o1, expected = rotate_and_track(scene, R, give_gyro=True)
    _, q0, q1, q_expected = rotate_and_track(scene, R, give_gyro=False)
    err, n_in_view = errors(o0, o1, expected)
    err_plain, _ = errors(q0, q1, q_expected)
    assert len(err) >= 0.7 * n_in_view
    assert len(err) > 1.3 * len(err_plain)
    assert np.median(err) < 0.5  # the patches are visibly sheared by 8 degrees of yaw


def test_tracks_carry_stereo_matches_on_the_same_row_after_the_motion(moderate) -> None:
    _, (tracker, _, o1, _) = moderate
    m = np.isfinite(o1.uv_right[:, 0])
    assert m.mean() > 0.4
    assert np.percentile(np.abs(o1.uv_left[m, 1] - o1.uv_right[m, 1]), 95) < 1.0


# ----------------------------------------------------------------------------- injected outliers

MOTIONS = {
    "static": (np.zeros(3), np.zeros(3)),
    "pure rotation": (np.array([1.0, 3.0, 0.0]), np.zeros(3)),
    "rotation and translation": (np.array([1.0, 2.0, 0.5]), np.array([0.10, 0.02, 0.05])),
}


@pytest.fixture(scope="module")
def stereo_points(scene):
    """(N, 3) real stereo-triangulated points in the left camera [m] and their (N, 2) pixels."""
    rig, K, left, right, _ = scene
    tracker = StereoTracker(rig, FrontendConfig())
    o = tracker.track(StereoFrame(0, 0, left, right))
    m = np.isfinite(o.uv_right[:, 0])
    uv = o.uv_left[m]
    cam = tracker.camera
    z = cam.fx * cam.baseline_m / (uv[:, 0] - o.uv_right[m, 0])
    P = np.stack([(uv[:, 0] - cam.cx) * z / cam.fx, (uv[:, 1] - cam.cy) * z / cam.fy, z], axis=1)
    return P, uv, K


def corrupted_motion(stereo_points, motion: str, seed: int):
    P, uv0, K = stereo_points
    euler_deg, t = MOTIONS[motion]
    R = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    rng = np.random.default_rng(seed)
    pc = P @ R.T + t
    clean = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    uv1 = clean + rng.normal(0.0, 0.2, clean.shape)
    prev = uv0 + rng.normal(0.0, 0.2, uv0.shape)
    outlier = rng.random(len(uv1)) < 0.2
    angle = rng.uniform(0.0, 2 * np.pi, outlier.sum())
    size = rng.uniform(5.0, 30.0, outlier.sum())
    uv1[outlier] += np.stack([np.cos(angle), np.sin(angle)], axis=1) * size[:, None]
    assert np.all(np.linalg.norm(uv1[outlier] - clean[outlier], axis=1) > 4.0), "the outliers must really be off"
    return P, prev, uv1, R, outlier


@pytest.mark.parametrize("motion", list(MOTIONS))
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pnp_ransac_rejects_every_injected_outlier(stereo_points, motion: str, seed: int) -> None:
    P, _, uv1, _, outlier = corrupted_motion(stereo_points, motion, seed)
    assert len(P) >= 60 and outlier.sum() >= 8
    keep, R, _ = reject_pnp(P, uv1, stereo_points[2], 1.5)
    assert R is not None
    assert not keep[outlier].any()
    assert keep[~outlier].mean() > 0.97


@pytest.mark.parametrize("motion", ["static", "pure rotation"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_point_ransac_with_the_gyro_rotation_rejects_outliers_without_translation(
        stereo_points, motion: str, seed: int) -> None:
    _, uv0, uv1, R, outlier = corrupted_motion(stereo_points, motion, seed)
    keep = reject_rotation_2pt(uv0, uv1, stereo_points[2], R, 1.5)
    assert not keep[outlier].any()
    assert keep[~outlier].mean() > 0.97


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_point_ransac_rejects_most_outliers_under_translation(stereo_points, seed: int) -> None:
    # measured 85-100 %: an epipolar model accepts outliers that happen to slide along their epipolar line
    _, uv0, uv1, R, outlier = corrupted_motion(stereo_points, "rotation and translation", seed)
    keep = reject_rotation_2pt(uv0, uv1, stereo_points[2], R, 1.5)
    assert (~keep[outlier]).mean() >= 0.8
    assert keep[~outlier].mean() > 0.97


@pytest.mark.parametrize("motion", list(MOTIONS))
def test_the_fundamental_matrix_rejects_most_outliers_but_not_all(stereo_points, motion: str) -> None:
    # measured 75-96 %: the reason PnP is the default model
    _, uv0, uv1, _, outlier = corrupted_motion(stereo_points, motion, 0)
    keep = reject_fundamental(uv0, uv1, 1.5)
    assert (~keep[outlier]).mean() >= 0.7
    assert keep[~outlier].mean() > 0.95


def test_the_rotation_homography_maps_a_rotated_point_exactly(stereo_points) -> None:
    P, uv0, K = stereo_points
    R = Rotation.from_euler("xyz", [2.0, -3.0, 1.0], degrees=True).as_matrix()
    pc = P @ R.T
    uv1 = pc[:, :2] / pc[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    assert np.abs(uv1 - uv0).max() > 10.0
    assert np.allclose(apply_homography(rotation_homography(K, R), uv0), uv1, atol=1e-6)
