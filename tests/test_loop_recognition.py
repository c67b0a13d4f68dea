"""Place recognition + geometric verification on rendered revisits of a synthetic room."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.euroc import open_euroc
from vio.datasets.scene import Scene
from vio.frontend.config import FrontendConfig
from vio.frontend.loop import LoopConfig, LoopDetector, describe, make_descriptor
from vio.frontend.rectify import Rectifier
from vio.frontend.tracker import StereoTracker
from vio.types import FrameObservations, StereoFrame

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


def _stereo(world, T_W_B: np.ndarray) -> tuple[np.ndarray, FrameObservations]:
    """Rectified left image and the frontend's observations of a rendered stereo pair at ``T_W_B``."""
    rig, _, scene = world
    frame = StereoFrame(0, 0, scene.render(T_W_B @ rig.left.T_B_C, rig.left),
                        scene.render(T_W_B @ rig.right.T_B_C, rig.right))
    tracker = StereoTracker(rig, FrontendConfig())
    obs = tracker.track(frame)
    return obs.image_left, obs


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


def test_descriptors_are_computed_at_the_given_pixels_and_skip_the_border() -> None:
    import cv2

    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.uniform(0, 255, (120, 200)).astype(np.float32), (0, 0), 1.5).astype(np.uint8)
    orb = make_descriptor(19)
    uv = np.array([[60.0, 40.0], [3.0, 50.0], [120.0, 70.0], [150.0, 115.0]])  # the 2nd and 4th are too near the border
    idx, desc = describe(orb, img, uv)
    assert idx.tolist() == [0, 2] and desc.shape == (2, 32) and desc.dtype == np.uint8
    # the same patches moved by (7, 5) px give the same descriptors at the moved pixels
    shifted = np.zeros_like(img)
    shifted[5:, 7:] = img[:-5, :-7]
    idx2, desc2 = describe(orb, shifted, uv[idx] + [7.0, 5.0])
    assert idx2.tolist() == [0, 1] and np.array_equal(desc, desc2)
    # and different patches give different descriptors
    assert np.unpackbits(desc[0] ^ desc[1]).sum() > 40
    assert describe(orb, img, np.zeros((0, 2)))[0].shape == (0,)


def test_tracks_without_a_right_match_have_no_3d_point(world) -> None:
    rig, rect, _ = world
    det = LoopDetector(rect.camera, LoopConfig())
    left, obs = _stereo(world, _T_W_B(rig, 0.0, 0.0, 0.0))
    f = det.features(0, 0, left, obs)
    assert len(f.uv) > 100 and np.isfinite(f.p_Rl[:, 2]).sum() > 100
    mono = FrameObservations(obs.t_ns, obs.track_ids, obs.uv_left, np.full_like(obs.uv_right, np.nan))
    g = det.features(0, 0, left, mono)
    assert np.array_equal(g.desc, f.desc) and np.isnan(g.p_Rl).all()
    # stereo points reproject onto their pixels
    ok = np.isfinite(f.p_Rl[:, 2])
    cam = rect.camera
    u = cam.fx * f.p_Rl[ok, 0] / f.p_Rl[ok, 2] + cam.cx
    assert np.allclose(u, f.uv[ok, 0], atol=1e-3)


def test_the_inverted_index_scores_equal_the_direct_l1_score_across_merges() -> None:
    from vio.frontend.loop import InvertedIndex, l1_score

    rng = np.random.default_rng(3)
    index = InvertedIndex(num_words=50, merge_entries=40)  # merges every few keyframes
    bags = {}
    for kf in range(30):
        words = np.unique(rng.integers(0, 50, rng.integers(1, 15)))
        w = rng.uniform(0.1, 1.0, len(words))
        bags[kf] = (words, w / w.sum())
        index.add(kf, *bags[kf])
        qw = np.unique(rng.integers(0, 50, 10))
        q = rng.uniform(0.1, 1.0, len(qw))
        q /= q.sum()
        scores = index.query(qw, q)
        expected = {k: l1_score(qw, q, *b) for k, b in bags.items()}
        assert set(scores) == {k for k, v in expected.items() if v > 0}
        assert all(abs(scores[k] - expected[k]) < 1e-12 for k in scores)
    assert len(index) == 30 and index.query(np.array([], np.int64), np.array([])) == {}


def test_extra_corners_are_the_strongest_corners_away_from_the_tracks() -> None:
    import cv2

    from vio.frontend.loop import extra_corners

    img = np.full((120, 160), 40, np.uint8)
    for i, (x, y) in enumerate([(30, 30), (80, 30), (130, 30), (30, 90), (80, 90), (130, 90)]):
        img[y:y + 12, x:x + 12] = 80 + 30 * i  # brighter squares give stronger corners
    img = cv2.GaussianBlur(img, (0, 0), 1.0)
    fast = cv2.FastFeatureDetector_create(12, nonmaxSuppression=True)
    all_uv = extra_corners(fast, img, np.zeros((0, 2)), 1000)
    assert len(all_uv) >= 6
    top = extra_corners(fast, img, np.zeros((0, 2)), 3)
    assert np.array_equal(top, all_uv[:3])
    kps = fast.detect(img, None)
    resp = {(round(k.pt[0]), round(k.pt[1])): k.response for k in kps}
    r = [resp[(round(x), round(y))] for x, y in all_uv]
    assert r == sorted(r, reverse=True)
    # a track on a corner removes it (same 4 px cell)
    tracks = all_uv[:1].astype(np.float64)
    rest = extra_corners(fast, img, tracks, 1000)
    assert len(rest) == len(all_uv) - 1 and not np.any(np.all(rest == all_uv[0], axis=1))
    assert extra_corners(fast, img, tracks, 0).shape == (0, 2)
