"""A moving start in a prior map's frame: two early keyframes posed in the map give gravity and the world frame.

Exact synthetic inputs (the scenario's world is gravity-aligned, z up, like a saved map's): the map
poses handed to the backend are the true body poses, or deliberately wrong ones that must be refused,
in which case the start must be exactly the one without the map.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backend_scenario import EUROC_NOISE, Motion, make_scenario  # noqa: E402

from vio.backend.config import BackendConfig  # noqa: E402
from vio.backend.smoother import Smoother  # noqa: E402
from vio.types import ImuBatch  # noqa: E402

MOVING = Motion(static_s=0.0, ramp_s=0.5)


def _feed(sc, sm: Smoother, map_pose=None, n_frames: int | None = None) -> list:
    """The pipeline's order: IMU, frame, then (before initialisation, at a keyframe) the frame's map pose."""
    out = []
    for i in range(len(sc.obs) if n_frames is None else n_frames):
        if i > 0:
            sm.add_imu(sc.imu_between(int(sc.frame_t_ns[i - 1]), int(sc.frame_t_ns[i])))
        else:
            sm.add_imu(ImuBatch(sc.imu.t_ns[:1], sc.imu.gyro_rad_s[:1], sc.imu.acc_m_s2[:1]))
        est = sm.add_frame(sc.obs[i])
        out.append(est)
        if est is None and sc.obs[i].is_keyframe and map_pose is not None:
            T = map_pose(i)
            if T is not None:
                sm.add_map_pose(int(sc.frame_t_ns[i]), T)
    return out


def _first(online) -> int:
    return next(i for i, o in enumerate(online) if o is not None)


def test_two_map_poses_start_the_estimator_in_the_map_frame_from_three_keyframes():
    sc = make_scenario(seconds=3.0, motion=MOVING)
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    online = _feed(sc, sm, lambda i: sc.T_W_B_true[i])
    i0 = _first(online)
    st = sm.initial_state
    # keyframes every 0.2 s: 0, 4, 8, 12 span map_min_span_s (without the map: 6 keyframes spanning 1 s, frame 20)
    assert i0 == 12 and st.moving and st.map_start["used"] and st.map_start["keyframes"] == 4
    assert st.map_start["map_poses"] == 3 and st.map_start["disagreement_m"] < 1e-4
    T = online[i0].T_W_B  # in the map frame: position and yaw too, not only gravity
    assert np.linalg.norm(T[:3, 3] - sc.T_W_B_true[i0][:3, 3]) < 1e-4
    assert np.degrees(Rotation.from_matrix(T[:3, :3].T @ sc.T_W_B_true[i0][:3, :3]).magnitude()) < 0.01
    np.testing.assert_allclose(st.v_W, sc.v_W_true[i0], atol=1e-3)
    tr = sm.trajectory()
    err = [np.linalg.norm(M[:3, 3] - sc.T_W_B_true[list(sc.frame_t_ns).index(t)][:3, 3])
           for t, M in zip(tr.t_ns, tr.matrices())]
    assert max(err) < 1e-3  # every frame, also the ones before the start, in the map frame


def _baseline(sc) -> tuple[int, object]:
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    return _first(_feed(sc, sm)), sm.initial_state


def _same_start(st, ref) -> None:
    for name in ("t_ns", "R_W_B", "p_W", "v_W", "bias_gyro"):
        np.testing.assert_array_equal(getattr(st, name), getattr(ref, name))


def test_map_poses_that_disagree_with_the_stereo_motion_are_refused_and_the_start_is_the_one_without_map():
    sc = make_scenario(seconds=3.0, motion=MOVING)
    i_ref, ref = _baseline(sc)
    assert i_ref == 20 and ref.map_start is None

    def shifted(i: int) -> np.ndarray:
        T = sc.T_W_B_true[i].copy()
        T[0, 3] += 0.2 * (i // 4)  # each keyframe 20 cm further than it is: a wrong place
        return T

    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    i0 = _first(_feed(sc, sm, shifted))
    st = sm.initial_state
    assert i0 == i_ref and not st.map_start["used"]
    assert "disagree with the stereo motion" in st.map_start["rejections"][0]
    _same_start(st, ref)


def test_a_map_whose_gravity_is_not_the_imus_is_refused():
    """Consistent map poses in a frame tilted by 10 deg: the relative motion agrees, gravity does not."""
    sc = make_scenario(seconds=3.0, motion=MOVING)
    _, ref = _baseline(sc)
    tilt = np.eye(4)
    tilt[:3, :3] = Rotation.from_rotvec([np.radians(10.0), 0.0, 0.0]).as_matrix()
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    _feed(sc, sm, lambda i: tilt @ sc.T_W_B_true[i])
    st = sm.initial_state
    assert not st.map_start["used"] and "from the map's" in st.map_start["rejections"][0]
    _same_start(st, ref)


def test_one_map_pose_is_not_enough_and_map_start_false_ignores_them():
    sc = make_scenario(seconds=3.0, motion=MOVING)
    _, ref = _baseline(sc)
    sm = Smoother(sc.camera, EUROC_NOISE, BackendConfig())
    _feed(sc, sm, lambda i: sc.T_W_B_true[i] if i == 0 else None)
    assert sm.initial_state.map_start == {"used": False, "rejections": []}
    _same_start(sm.initial_state, ref)
    cfg = BackendConfig()
    cfg = replace(cfg, moving_init=replace(cfg.moving_init, map_start=replace(cfg.moving_init.map_start, enabled=False)))
    sm = Smoother(sc.camera, EUROC_NOISE, cfg)
    _feed(sc, sm, lambda i: sc.T_W_B_true[i])
    assert not sm.initial_state.map_start["used"]
    _same_start(sm.initial_state, ref)
