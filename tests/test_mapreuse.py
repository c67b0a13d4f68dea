"""Map reuse by projection: the matcher on an exact scene, and the constraints bounding drift on a loop."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vio.backend.posegraph import optimize_pose_graph
from vio.camera import RectifiedStereoCamera
from vio.frontend.placedb import KeyframeFeatures
from vio.frontend.projmatch import MapReuseConfig, hamming, locate, match_by_projection
from vio.mapreuse import MapReuse, corrected_poses

CAM = RectifiedStereoCamera(fx=460.0, fy=460.0, cx=376.0, cy=240.0, baseline_m=0.11, T_B_Rl=np.eye(4),
                            width=752, height=480)


def _room(n: int = 4000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 3) points on a cylinder wall of radius 4 m [m] and their (n, 32) uint8 random descriptors."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0, 2 * np.pi, n)
    p = np.stack([4 * np.cos(a), 4 * np.sin(a), rng.uniform(-1.2, 1.2, n)], axis=1)
    return p, rng.integers(0, 256, (n, 32), dtype=np.uint8)


def _pose(angle: float, heading: float | None = None) -> np.ndarray:
    """(4, 4) body (= camera) pose on the unit circle at ``angle`` [rad], looking outward (or at ``heading``)."""
    h = angle if heading is None else heading
    z = np.array([np.cos(h), np.sin(h), 0.0])
    y = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = [np.cos(angle), np.sin(angle), 0.0]
    return T


def _features(kf: int, t_ns: int, T_W_B: np.ndarray, pts: np.ndarray, desc: np.ndarray
              ) -> tuple[KeyframeFeatures, np.ndarray]:
    """The exact features of a keyframe at ``T_W_B`` (pixels, descriptors, stereo points); and the point ids."""
    T_C_W = np.linalg.inv(T_W_B)
    p_C = pts @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = np.stack([CAM.fx * p_C[:, 0] / p_C[:, 2] + CAM.cx, CAM.fy * p_C[:, 1] / p_C[:, 2] + CAM.cy], axis=1)
    ok = (p_C[:, 2] > 0.3) & (uv[:, 0] >= 0) & (uv[:, 0] < CAM.width) & (uv[:, 1] >= 0) & (uv[:, 1] < CAM.height)
    ids = np.flatnonzero(ok)
    f = KeyframeFeatures(kf, t_ns, uv[ids].astype(np.float32), desc[ids], p_C[ids], np.zeros(0, np.int64),
                         np.zeros(0))
    return f, ids


def test_hamming_counts_bits():
    a = np.zeros((2, 32), np.uint8)
    b = a.copy()
    b[0, 0], b[1, :] = 0b1011, 255
    assert hamming(a, b).tolist() == [3, 256]


def test_projection_matcher_exact_scene():
    pts, desc = _room()
    T_ref, T_q = _pose(0.0), _pose(0.15)
    ref, ref_ids = _features(0, 0, T_ref, pts, desc)
    q, q_ids = _features(1, 10**9, T_q, pts, desc)
    # a few distractor features with random descriptors in the query
    rng = np.random.default_rng(1)
    uv_q = np.concatenate([q.uv.astype(np.float64), rng.uniform([0, 0], [CAM.width, CAM.height], (50, 2))])
    desc_q = np.concatenate([q.desc, rng.integers(0, 256, (50, 32), dtype=np.uint8)])
    # the stereo points of the reference keyframe in W, the predicted pose 3 cm / 0.5 deg off
    p_W = ref.p_Rl @ T_ref[:3, :3].T + T_ref[:3, 3]
    T_pred = T_q.copy()
    T_pred[:3, 3] += [0.02, -0.015, 0.015]
    c, s = np.cos(np.radians(0.5)), np.sin(np.radians(0.5))
    T_pred[:3, :3] = T_pred[:3, :3] @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert np.linalg.norm(T_pred[:3, 3] - T_q[:3, 3]) > 0.025  # the prediction is wrong
    cfg = MapReuseConfig()
    m, n_matches, why = locate(CAM, T_pred, p_W, ref.desc, uv_q, desc_q, cfg)
    assert why == "verified" and m is not None
    # every match is a true correspondence (same scene point), and most shared points are matched
    assert np.array_equal(ref_ids[m.point_idx], q_ids[m.query_idx])
    shared = len(np.intersect1d(ref_ids, q_ids))
    assert len(m.point_idx) > 0.9 * shared > 100
    assert np.linalg.norm(m.T_W_B[:3, 3] - T_q[:3, 3]) < 1e-6
    assert np.allclose(m.T_W_B[:3, :3], T_q[:3, :3], atol=1e-5)  # float32 pixels


def test_projection_matcher_rejects():
    pts, desc = _room()
    T_ref, T_q = _pose(0.0), _pose(0.15)
    ref, _ = _features(0, 0, T_ref, pts, desc)
    q, _ = _features(1, 10**9, T_q, pts, desc)
    p_W = ref.p_Rl @ T_ref[:3, :3].T + T_ref[:3, 3]
    cfg = MapReuseConfig()
    # a prediction 20 cm off: the few points that still land near their feature give no accepted pose
    T_far = T_q.copy()
    T_far[:3, 3] += [0.2, 0.0, 0.0]
    m, _, why = locate(CAM, T_far, p_W, ref.desc, q.uv.astype(np.float64), q.desc, cfg)
    assert m is None and why != "verified"
    # another scene's descriptors: nothing matches
    other = np.random.default_rng(5).integers(0, 256, ref.desc.shape, dtype=np.uint8)
    pi, _ = match_by_projection(q.uv[:len(other)].astype(np.float64), other, q.uv.astype(np.float64), q.desc, cfg)
    m, _, why = locate(CAM, T_q, p_W, other, q.uv.astype(np.float64), q.desc, cfg)
    assert m is None and why == "too few projection matches" and len(pi) < 10


def _drifting_loop(n: int, step_deg: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4, 4) true poses around the unit circle and (n, 4, 4) odometry with a yaw and translation drift."""
    T_true = np.stack([_pose(np.radians(step_deg * k)) for k in range(n)])
    rng = np.random.default_rng(seed)
    T_odom = [T_true[0]]
    for k in range(n - 1):
        rel = np.linalg.inv(T_true[k]) @ T_true[k + 1]
        err = np.eye(4)
        a = np.radians(0.03) + rng.normal(0, np.radians(0.005))
        err[:3, :3] = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])  # about -y: yaw
        err[:3, 3] = [0.002, 0.0, 0.002]
        T_odom.append(T_odom[-1] @ rel @ err)
    return T_true, np.stack(T_odom)


def test_reuse_constraints_bound_drift_on_a_loop():
    pts, desc = _room()
    n, step = 72, 10.0  # two laps, a keyframe every 10 degrees and 0.5 s
    T_true, T_odom = _drifting_loop(n, step)
    drift = np.linalg.norm(T_odom[:, :3, 3] - T_true[:, :3, 3], axis=1)
    assert drift[36:].max() > 0.05  # the perturbation took effect
    feats = {}
    reuse = MapReuse(CAM, replace(MapReuseConfig(), search_radius_px=20.0))
    edges, T_map_odom, last = [], np.eye(4), (None, None)
    t = np.arange(n, dtype=np.int64) * 500_000_000
    for k in range(n):
        feats[k] = _features(k, int(t[k]), T_true[k], pts, desc)[0]
        T_map = corrected_poses(T_odom[:k + 1], T_map_odom, *last)
        old = t[:k + 1] <= t[k] - int(reuse.cfg.min_age_s * 1e9)
        m = reuse.query(feats[k], T_map[k], T_map, old, feats.get)
        if m is not None:
            edges.append(m.constraint())
        if edges and k % reuse.cfg.optimize_every_keyframes == 0:
            T_opt = optimize_pose_graph(T_odom[:k + 1], edges, initial=T_map).T_map_B
            last, T_map_odom = (T_opt, T_odom[:k + 1]), T_opt[-1] @ np.linalg.inv(T_odom[k])
    st = reuse.stats()
    assert st["accepted"] >= 20 and st["queries"] == n, st
    final = optimize_pose_graph(T_odom, edges).T_map_B
    err = np.linalg.norm(final[:, :3, 3] - T_true[:, :3, 3], axis=1)
    # the second lap lands where the first one put the same places (each keyframe k of the second lap
    # stands where keyframe k - 36 stood), instead of drifting on; and the error is lower
    gap_reuse = np.linalg.norm(final[36:, :3, 3] - final[:36, :3, 3], axis=1)
    gap_odom = np.linalg.norm(T_odom[36:, :3, 3] - T_odom[:36, :3, 3], axis=1)
    assert gap_reuse.max() < 0.1 * gap_odom.max()
    assert err[36:].max() < 0.7 * drift[36:].max()


def test_bench_map_pair_entry_parses_and_tabulates():
    from vio.bench import run_bench
    from vio.cli import build_parser
    from vio.errors import VioError
    from vio.mappair import PAIRS, format_pairs

    args = build_parser().parse_args(["bench", "map-synth-pair", "map-semireal-pair", "--out", "x"])
    assert args.sequences == ["map-synth-pair", "map-semireal-pair"] and set(args.sequences) <= set(PAIRS)
    with pytest.raises(VioError, match="map-synth-pair"):
        run_bench(["no-such-pair"], Path("unused"))
    row = {"name": "map-synth-pair", "ate_A_m": 0.0031, "ate_B_alone_m": 0.0056, "ate_B_in_A_with_A_alignment_m": 0.004,
           "ate_B_in_A_own_fit_m": 0.0039, "ate_B_odometry_with_A_alignment_m": 1.95, "B_relocalised": True,
           "B_relocalisation": {"after_start_s": 1.0, "after_first_keyframe_s": 0.0}, "B_map_matches": 25,
           "B_reuse_map_anchors": 80}
    table = format_pairs([row, {"name": "map-semireal-pair", "failed": "boom"}])
    assert "| map-synth-pair | 0.40 | 0.31 | 0.56 | 0.39 | 195.00 | 1.00 / 0.00 | 25 / 80 |" in table
    assert "FAILED: boom" in table
