"""The pose graph of a run localised in a map: anchors move the odometry into the map frame, a wrong one is rejected."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from vio.backend.mapgraph import MapAnchor, optimize_in_map


def _pose(rotvec, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def _scene(n: int = 20):
    """True keyframe poses in the map frame, and odometry in another frame with a small yaw drift."""
    truth = np.stack([_pose([0, 0, 0.05 * k], [0.3 * k, 0.1 * np.sin(k), 1.0]) for k in range(n)])
    T_odom_map = _pose([0, 0, 0.7], [2.0, -1.0, 0.0])  # the provisional frame is far from the map's
    drift = np.stack([_pose([0, 0, 0.002 * k], [0.001 * k, 0, 0]) for k in range(n)])
    return truth, T_odom_map @ truth @ drift


def test_anchors_bring_the_odometry_into_the_map_frame_and_a_wrong_anchor_is_rejected() -> None:
    truth, odom = _scene()
    cov = np.diag([1e-4] * 3 + [1e-4] * 3)
    anchors = [MapAnchor(k, truth[k], cov) for k in (2, 10, 18)]
    anchors.insert(2, MapAnchor(14, truth[14] @ _pose([0, 0, 0.3], [1.0, 0.5, 0]), cov))  # a wrong match
    initial = (anchors[0].T_map_B @ np.linalg.inv(odom[2]))[None] @ odom  # as LoopClosure does
    assert np.linalg.norm(odom[:, :3, 3] - truth[:, :3, 3], axis=1).max() > 1.0  # far before
    res = optimize_in_map(odom, [], anchors, initial)
    assert res.anchor_inlier.tolist() == [True, True, False, True]
    err = np.linalg.norm(res.T_map_B[:, :3, 3] - truth[:, :3, 3], axis=1)
    assert err.max() < 0.02, err.max()
    # without the wrong anchor the answer is the same: it did not bend the trajectory
    clean = optimize_in_map(odom, [], [a for i, a in enumerate(anchors) if i != 2], initial)
    np.testing.assert_allclose(res.T_map_B, clean.T_map_B, atol=1e-6)
