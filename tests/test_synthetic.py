"""The synthetic generator's ground truth is exact: trajectory, IMU, images, files.

Images: checker markers painted at known 3-D positions are found (cornerSubPix)
where the distorted camera model projects them, in both cameras. IMU: GTSAM
preintegration between ground-truth states reproduces the motion (noise-free:
~1e-6; noisy: chi-square at the noise level). Files: EuRoC layout readable by
``open_euroc``, deterministic for a seed, atomic on failure; semi-real mode.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.datasets.motion import make_motion, min_loop_seconds
from vio.datasets.scene import Scene
from vio.datasets.synthetic import (
    EUROC_ACC_NOISE_DENSITY,
    EUROC_GYRO_NOISE_DENSITY,
    SynthConfig,
    euroc_imu_noise,
    euroc_rig,
    generate,
    simulate_imu,
)
from vio.errors import ConfigError

T0 = 1_600_000_000_000_000_000
SHORT_S = 1.5  # generated test sequence length [s] (static start shortened to 0.5 s)
SHORT_SEED = 1  # a seed whose short flight sees several wall markers up close


@pytest.fixture(scope="module")
def rig():
    return euroc_rig()


@pytest.fixture(scope="module")
def motion():
    return make_motion(np.random.default_rng(3), t0_ns=T0, seconds=30.0, static_s=2.0, loop=False)


@pytest.fixture(scope="module")
def scene():
    return Scene.default_room(seed=5)


@pytest.fixture(scope="module")
def short_seq(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("synth") / "seq"
    generate(out, SynthConfig(seconds=SHORT_S, seed=SHORT_SEED, static_start_s=0.5, ramp_s=0.5))
    return out


def _T(R, p):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


# ----------------------------------------------------------------------------- trajectory


def test_trajectory_derivatives_match_finite_differences(motion) -> None:
    t = T0 + np.arange(0, 30_000_000_000, 97_000_000, dtype=np.int64)
    h = 1000  # 1 us
    v_fd = (motion.position(t + h) - motion.position(t - h)) / 2e-6
    a_fd = (motion.velocity(t + h) - motion.velocity(t - h)) / 2e-6
    R1, R2 = motion.rotation(t - h), motion.rotation(t + h)
    from scipy.spatial.transform import Rotation

    w_fd = Rotation.from_matrix(np.einsum("nji,njk->nik", R1, R2)).as_rotvec() / 2e-6
    assert np.abs(motion.velocity(t)).max() > 0.3  # it moves
    np.testing.assert_allclose(motion.velocity(t), v_fd, atol=1e-6)
    np.testing.assert_allclose(motion.acceleration(t), a_fd, atol=1e-6)
    np.testing.assert_allclose(motion.angular_velocity(t), w_fd, atol=1e-6)


def test_the_start_is_a_standstill_followed_by_a_smooth_c2_ramp(motion) -> None:
    t_static = T0 + np.arange(0, 2_000_000_000, 5_000_000, dtype=np.int64)
    assert np.abs(motion.velocity(t_static)).max() == 0.0
    assert np.abs(motion.acceleration(t_static)).max() == 0.0
    assert np.abs(motion.angular_velocity(t_static)).max() == 0.0
    R, p = motion.pose(t_static)
    assert np.ptp(p, axis=0).max() == 0.0 and np.abs(R - R[0]).max() == 0.0
    # acceleration is continuous across both ends of the ramp (no jump)
    for edge in (2_000_000_000, 3_000_000_000):
        a = motion.acceleration(np.array([T0 + edge - 1000, T0 + edge + 1000]))
        assert np.abs(a[1] - a[0]).max() < 1e-3
    assert np.linalg.norm(motion.velocity(np.array([T0 + 3_500_000_000]))) > 0.1


def test_the_flight_is_euroc_like_and_the_body_looks_horizontally(motion, scene, rig) -> None:
    t = T0 + np.arange(3_000_000_000, 30_000_000_000, 10_000_000, dtype=np.int64)
    speed = np.linalg.norm(motion.velocity(t), axis=1)
    rate = np.degrees(np.linalg.norm(motion.angular_velocity(t), axis=1))
    assert 0.3 < speed.mean() < 1.0 and speed.max() < 1.3
    assert rate.max() < 70.0
    R = motion.rotation(t)
    assert np.all(R[:, 2, 0] > 0.95)  # body x points up (IMU reads +g on x at rest)
    optical = np.einsum("nij,j->ni", R, rig.left.T_B_C[:3, 2])
    assert np.all(np.abs(optical[:, 2]) < 0.35)  # cam0 looks roughly horizontally
    # every frame sees textured surfaces 1-6 m away (median depth of the image centre)
    for i in range(0, len(t), 300):
        T_W_C = _T(R[i], motion.position(t[i : i + 1])[0]) @ rig.left.T_B_C
        d = scene.depth(T_W_C, rig.left)
        med = float(np.median(d[160:320, 250:500]))
        assert 1.0 < med < 6.5, (i, med)


def test_loop_mode_returns_exactly_to_the_start_pose_at_least_twice() -> None:
    secs = 30.0
    m = make_motion(np.random.default_rng(1), t0_ns=T0, seconds=secs, static_s=2.0, loop=True)
    t = T0 + np.arange(0, int(secs * 1e9), 10_000_000, dtype=np.int64)
    R, p = m.pose(t)
    moving = t > T0 + 3_000_000_000
    d = np.linalg.norm(p - p[0], axis=1)
    ang = np.degrees(np.arccos(np.clip((np.einsum("nij,ij->n", R, R[0]) - 1) / 2, -1, 1)))
    near = moving & (d < 0.05) & (ang < 3.0)
    visits = np.count_nonzero(np.diff(near.astype(int)) == 1)
    assert visits >= 2
    assert d[moving].max() > 1.5  # it does go away in between
    with pytest.raises(ValueError):
        make_motion(np.random.default_rng(1), t0_ns=T0, seconds=10.0, static_s=2.0, loop=True)
    with pytest.raises(ConfigError, match="loop"):
        SynthConfig(seconds=min_loop_seconds(2.0, 1.0) - 1, loop=True)


# ----------------------------------------------------------------------------- IMU


def _params(noise):
    import gtsam

    p = gtsam.PreintegrationCombinedParams.MakeSharedU(9.81)
    p.setAccelerometerCovariance(np.eye(3) * noise.acc_noise_density**2)
    p.setGyroscopeCovariance(np.eye(3) * noise.gyro_noise_density**2)
    p.setIntegrationCovariance(np.eye(3) * 1e-12)
    p.setBiasAccCovariance(np.eye(3) * noise.acc_random_walk**2)
    p.setBiasOmegaCovariance(np.eye(3) * noise.gyro_random_walk**2)
    return p


def _preintegration_error(t_ns, gyro, acc, bg, ba, motion_or_states, noise, gyro_midpoint=False):
    """GTSAM prediction from the GT state at t_ns[0] vs the GT state at t_ns[-1]: (err (9,), cov (9, 9))."""
    import gtsam

    bias = gtsam.imuBias.ConstantBias(ba, bg)
    pim = gtsam.PreintegratedCombinedMeasurements(_params(noise), bias)
    for k in range(len(t_ns) - 1):
        w = 0.5 * (gyro[k] + gyro[k + 1]) if gyro_midpoint else gyro[k]
        pim.integrateMeasurement(acc[k], w, (t_ns[k + 1] - t_ns[k]) * 1e-9)
    (R0, p0, v0), (R1, p1, v1) = motion_or_states
    pred = pim.predict(gtsam.NavState(gtsam.Rot3(R0), p0, v0), bias)
    err = gtsam.NavState(gtsam.Rot3(R1), p1, v1).localCoordinates(pred)
    return err, pim.preintMeasCov()[:9, :9]


def _states(m, t0, t1):
    R, p = m.pose(np.array([t0, t1]))
    v = m.velocity(np.array([t0, t1]))
    return (R[0], p[0], v[0]), (R[1], p[1], v[1])


def test_noise_free_imu_preintegrates_to_the_true_motion(motion) -> None:
    noise = euroc_imu_noise()
    t0 = T0 + 10_000_000_000
    t = t0 + np.arange(0, 50_000_001, 50_000, dtype=np.int64)  # 20 kHz over one frame interval
    bg0, ba0 = np.array([0.01, -0.02, 0.005]), np.array([0.05, 0.02, -0.03])
    imu, bg, ba = simulate_imu(motion, t, None, np.random.default_rng(0), bias_gyro0=bg0, bias_acc0=ba0)
    assert np.all(bg == bg0) and np.all(ba == ba0)
    err, _ = _preintegration_error(t, imu.gyro_rad_s, imu.acc_m_s2, bg0, ba0, _states(motion, t[0], t[-1]), noise)
    assert np.abs(err).max() < 2e-6, err
    # the check can fail: a wrong gravity sign or a frame swap is far off
    err_bad, _ = _preintegration_error(t, imu.gyro_rad_s, -imu.acc_m_s2, bg0, ba0, _states(motion, t[0], t[-1]), noise)
    assert np.abs(err_bad).max() > 1e-3


@pytest.mark.slow  # renders the shared short sequence
def test_noisy_imu_files_match_the_ground_truth_to_the_noise_level(short_seq) -> None:
    from vio.datasets.trajectory_io import read_euroc_states

    noise = euroc_imu_noise()
    imu = np.loadtxt(short_seq / "mav0/imu0/data.csv", delimiter=",", comments="#", dtype=np.float64)
    t_imu = np.loadtxt(short_seq / "mav0/imu0/data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    gt, v_W, bg, ba = read_euroc_states(short_seq / "mav0/state_groundtruth_estimate0/data.csv")
    assert np.array_equal(gt.t_ns, t_imu)  # ground truth at every IMU sample
    frames = np.loadtxt(short_seq / "mav0/cam0/data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    chi2 = []
    for f0, f1 in zip(frames[:-1], frames[1:]):
        i0, i1 = np.searchsorted(t_imu, [f0, f1])
        sl = slice(i0, i1 + 1)
        states = ((gt.R_W_X[i0], gt.p_W_X[i0], v_W[i0]), (gt.R_W_X[i1], gt.p_W_X[i1], v_W[i1]))
        err, cov = _preintegration_error(t_imu[sl], imu[sl, 1:4], imu[sl, 4:7], bg[i0], ba[i0], states, noise,
                                         gyro_midpoint=True)
        chi2.append(float(err @ np.linalg.solve(cov, err)))
    chi2 = np.array(chi2)
    assert len(chi2) == int(SHORT_S * 20) - 1
    assert 4.0 < chi2.mean() < 16.0, chi2.mean()  # 9 degrees of freedom
    # with the biases left out the same check fails (they are real and in the csv)
    assert np.abs(ba).max() > 0.01
    states = ((gt.R_W_X[0], gt.p_W_X[0], v_W[0]), (gt.R_W_X[-1], gt.p_W_X[-1], v_W[-1]))
    err, cov = _preintegration_error(t_imu, imu[:, 1:4], imu[:, 4:7], np.zeros(3), np.zeros(3), states, noise, True)
    assert float(err @ np.linalg.solve(cov, err)) > 100.0


@pytest.mark.slow  # renders the shared short sequence
def test_the_static_start_is_static_in_the_imu(short_seq) -> None:
    from vio.datasets.trajectory_io import read_euroc_states

    imu = np.loadtxt(short_seq / "mav0/imu0/data.csv", delimiter=",", comments="#")
    gt, v_W, bg, ba = read_euroc_states(short_seq / "mav0/state_groundtruth_estimate0/data.csv")
    rest = (gt.t_ns - T0) < 450_000_000  # static_start_s = 0.5
    assert rest.sum() > 80
    assert np.abs(v_W[rest]).max() == 0.0 and np.ptp(gt.p_W_X[rest], axis=0).max() == 0.0
    gyro, acc = imu[rest, 1:4] - bg[rest], imu[rest, 4:7] - ba[rest]
    sig_g = EUROC_GYRO_NOISE_DENSITY * np.sqrt(200.0)
    sig_a = EUROC_ACC_NOISE_DENSITY * np.sqrt(200.0)
    assert np.abs(gyro.mean(0)).max() < 5 * sig_g / np.sqrt(rest.sum())
    np.testing.assert_allclose(gyro.std(0), sig_g, rtol=0.3)
    np.testing.assert_allclose(np.linalg.norm(acc.mean(0)), 9.81, atol=5 * sig_a)
    np.testing.assert_allclose(acc.std(0), sig_a, rtol=0.3)
    assert acc.mean(0)[0] > 9.0  # body x up, like EuRoC
    moving = (gt.t_ns - T0) > 1_200_000_000
    assert np.linalg.norm(imu[moving, 1:4] - bg[moving], axis=1).max() > 20 * sig_g


# ----------------------------------------------------------------------------- images


def _visible_markers(scene, T_W_C, cam, min_cos=0.6, border=12, max_dist=3.6):
    """Markers in front, inside the image, unoccluded and seen not too obliquely: (indices, (M, 2) px)."""
    T_C_W = np.linalg.inv(T_W_C)
    p_C = scene.markers_W @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    idx = np.flatnonzero(p_C[:, 2] > 0.5)
    if len(idx) == 0:
        return idx, np.zeros((0, 2))
    uv = cam.project(p_C[idx])
    inside = (uv[:, 0] > border) & (uv[:, 0] < cam.width - border) & (uv[:, 1] > border) & (uv[:, 1] < cam.height - border)
    idx, uv = idx[inside], uv[inside]
    depth = scene.depth(T_W_C, cam)
    keep = []
    for k, (i, (u, v)) in enumerate(zip(idx, uv)):
        dist = np.linalg.norm(scene.markers_W[i] - T_W_C[:3, 3])
        view = (scene.markers_W[i] - T_W_C[:3, 3]) / dist
        cos = -view @ scene.marker_normals_W[i]
        d = depth[int(round(v)) - 3 : int(round(v)) + 4, int(round(u)) - 3 : int(round(u)) + 4]
        if cos > min_cos and np.all(np.abs(d - d.mean()) < 0.05) and abs(np.linalg.norm(
                cam.unproject(np.array([[u, v]]))[0] * dist) - d[3, 3]) < 0.02 and dist < max_dist:
            keep.append(k)
    return idx[keep], uv[keep]


def _refine(img, uv, offset=(1.2, -0.9)):
    pts = (uv + np.asarray(offset)).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 50, 1e-4)
    return cv2.cornerSubPix(img, pts, (5, 5), (-1, -1), crit).reshape(-1, 2)


def _marker_views(scene, rig, n=40):
    """Camera poses looking at the walls' markers from 1.5-3.5 m (deterministic)."""
    rng = np.random.default_rng(4)
    poses = []
    from vio.datasets.motion import R_LEVEL_B, _rx, _ry, _rz

    for i in range(n):
        m = scene.markers_W[i % len(scene.markers_W)]
        nrm = scene.marker_normals_W[i % len(scene.markers_W)]
        dist = rng.uniform(1.5, 3.5)
        side = np.r_[(nrm[:2] == 0) * rng.uniform(-0.5, 0.5, 2), rng.uniform(-0.3, 0.3)]  # along the wall, up/down
        pos = m + nrm * dist + side
        pos[2] = np.clip(pos[2], 0.6, 2.4)
        look = m - pos
        yaw = np.arctan2(look[1], look[0]) + rng.uniform(-0.3, 0.3)
        pitch = -np.arctan2(look[2], np.hypot(look[0], look[1]))
        R = (_rz(np.array([yaw])) @ _ry(np.array([pitch])) @ _rx(np.array([rng.uniform(-0.2, 0.2)])) @ R_LEVEL_B)[0]
        poses.append(_T(R, pos))
    return poses


@pytest.mark.slow  # renders dozens of full frames
def test_painted_markers_appear_where_the_distorted_camera_projects_them(scene, rig) -> None:
    errors = []
    for T_W_B in _marker_views(scene, rig):
        T_W_C = T_W_B @ rig.left.T_B_C
        idx, uv = _visible_markers(scene, T_W_C, rig.left)
        if len(idx) == 0:
            continue
        img = scene.render(T_W_C, rig.left)
        found = _refine(img, uv)
        errors.append(np.linalg.norm(found - uv, axis=1))
    errors = np.concatenate(errors)
    assert len(errors) >= 30
    assert np.max(errors) < 0.5, np.sort(errors)[-5:]
    assert np.median(errors) < 0.15
    # the start offset was real: without refinement the error is > 1 px
    assert np.hypot(1.2, 0.9) > 1.0


@pytest.mark.slow  # renders dozens of full frames
def test_left_and_right_images_show_the_same_marker_at_the_predicted_places(scene, rig) -> None:
    both = 0
    for T_W_B in _marker_views(scene, rig, n=24):
        T_W_L, T_W_R = T_W_B @ rig.left.T_B_C, T_W_B @ rig.right.T_B_C
        il, uvl = _visible_markers(scene, T_W_L, rig.left)
        ir, uvr = _visible_markers(scene, T_W_R, rig.right)
        common, kl, kr = np.intersect1d(il, ir, return_indices=True)
        if len(common) == 0:
            continue
        fl = _refine(scene.render(T_W_L, rig.left), uvl[kl])
        fr = _refine(scene.render(T_W_R, rig.right), uvr[kr])
        assert np.linalg.norm(fl - uvl[kl], axis=1).max() < 0.5
        assert np.linalg.norm(fr - uvr[kr], axis=1).max() < 0.5
        # the two detections triangulate to the marker's 3-D position (stereo consistency)
        T_Cr_Cl = np.linalg.inv(rig.T_Cl_Cr)
        xl = rig.left.undistort_points(fl).T
        xr = rig.right.undistort_points(fr).T
        X = cv2.triangulatePoints(np.eye(4)[:3], T_Cr_Cl[:3], xl, xr)
        p_Cl = (X[:3] / X[3]).T
        p_W = p_Cl @ T_W_L[:3, :3].T + T_W_L[:3, 3]
        dist = np.linalg.norm(scene.markers_W[common] - T_W_L[:3, 3], axis=1)
        depth_err_1px = dist**2 / (rig.left.fx * rig.baseline_m)  # depth change of 1 px disparity [m]
        assert np.all(np.linalg.norm(p_W - scene.markers_W[common], axis=1) < depth_err_1px)
        assert np.all(np.linalg.norm(fl - fr, axis=1) > 1.0)  # the two images really differ
        both += len(common)
    assert both >= 15


@pytest.mark.slow  # renders the shared short sequence
def test_written_pngs_show_markers_at_their_ground_truth_projection(short_seq, rig) -> None:
    from vio.datasets.trajectory_io import read_euroc_csv

    info = json.loads((short_seq / "synth.json").read_text())
    scene = Scene.default_room(info["scene_seed"], texel_m=info["texel_m"])
    np.testing.assert_array_equal(scene.markers_W, np.array(info["markers_W"]))
    gt = read_euroc_csv(short_seq / "mav0/state_groundtruth_estimate0/data.csv")
    frames = np.loadtxt(short_seq / "mav0/cam0/data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    errors = []
    for t in frames:
        i = int(np.searchsorted(gt.t_ns, t))
        assert gt.t_ns[i] == t
        for c, cam in enumerate((rig.left, rig.right)):
            T_W_C = _T(gt.R_W_X[i], gt.p_W_X[i]) @ cam.T_B_C
            idx, uv = _visible_markers(scene, T_W_C, cam)
            if len(idx) == 0:
                continue
            img = cv2.imread(str(short_seq / f"mav0/cam{c}/data/{t}.png"), cv2.IMREAD_GRAYSCALE)
            errors += list(np.linalg.norm(_refine(img, uv) - uv, axis=1))
    # recorded images: noise, optical blur, vignetting and motion, still sub-pixel at the GT projection
    assert len(errors) >= 4
    assert max(errors) < 0.5, sorted(errors)[-3:]


@pytest.mark.slow  # renders the shared short sequence
def test_klt_tracks_on_the_written_frames_follow_the_ground_truth_motion(short_seq, rig) -> None:
    from vio.datasets.trajectory_io import read_euroc_csv

    info = json.loads((short_seq / "synth.json").read_text())
    scene = Scene.default_room(info["scene_seed"], texel_m=info["texel_m"])
    gt = read_euroc_csv(short_seq / "mav0/state_groundtruth_estimate0/data.csv")
    frames = np.loadtxt(short_seq / "mav0/cam0/data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    cam = rig.left

    def T_W_C(t: int) -> np.ndarray:
        j = int(np.searchsorted(gt.t_ns, t))
        return _T(gt.R_W_X[j], gt.p_W_X[j]) @ cam.T_B_C

    errors, flows = [], []
    for t0, t1 in zip(frames[-6:-1], frames[-5:]):  # moving part of the flight
        a = cv2.imread(str(short_seq / f"mav0/cam0/data/{t0}.png"), cv2.IMREAD_GRAYSCALE)
        b = cv2.imread(str(short_seq / f"mav0/cam0/data/{t1}.png"), cv2.IMREAD_GRAYSCALE)
        p0 = cv2.goodFeaturesToTrack(a, 300, 0.01, 12)
        p1, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p0, None, winSize=(21, 21), maxLevel=3)
        p0, p1, ok = p0.reshape(-1, 2), p1.reshape(-1, 2), st.ravel() == 1
        Ta, Tb = T_W_C(t0), T_W_C(t1)
        depth = scene.depth(Ta, cam)
        px = np.round(p0).astype(int)
        X_W = cam.unproject(p0) * depth[px[:, 1], px[:, 0]][:, None] @ Ta[:3, :3].T + Ta[:3, 3]
        Tb_inv = np.linalg.inv(Tb)
        pred = cam.project(X_W @ Tb_inv[:3, :3].T + Tb_inv[:3, 3])
        errors.append(np.linalg.norm(pred - p1, axis=1)[ok])
        flows.append(np.linalg.norm(p1 - p0, axis=1)[ok])
    errors, flows = np.concatenate(errors), np.concatenate(flows)
    assert len(errors) > 800
    assert np.median(flows) > 3.0  # the camera really moves between the frames
    assert np.median(errors) < 0.15 and np.mean(errors < 0.5) > 0.9


@pytest.mark.slow  # renders the shared short sequence
def test_rendered_frames_are_rich_in_trackable_corners(short_seq) -> None:
    files = sorted((short_seq / "mav0/cam0/data").glob("*.png"))
    for f in files[::10]:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (480, 752)
        corners = cv2.goodFeaturesToTrack(img, 400, 0.01, 10)
        assert corners is not None and len(corners) > 200
        assert 40 < img.mean() < 200 and img.std() > 20


def test_sampled_scene_points_lie_on_the_visible_surfaces(scene, rig) -> None:
    pts = scene.sample_points(2000, np.random.default_rng(0))
    assert pts.shape == (2000, 3)
    on_face = np.zeros(len(pts), bool)
    for f in scene.faces:
        k = f.axis
        u, v = pts[:, (k + 1) % 3], pts[:, (k + 2) % 3]
        on_face |= (np.abs(pts[:, k] - f.value) < 1e-9) & (u >= f.u_range[0]) & (u <= f.u_range[1]) & (
            v >= f.v_range[0]) & (v <= f.v_range[1])
    assert on_face.all()
    # from a pose in the room, the depth map agrees with the distance of most points in view
    T_W_C = _T(make_motion(np.random.default_rng(0), t0_ns=0, seconds=30, static_s=2, loop=False).rotation(
        np.array([0]))[0], np.array([0.0, 0.0, 1.4])) @ rig.left.T_B_C
    T_C_W = np.linalg.inv(T_W_C)
    p_C = pts @ T_C_W[:3, :3].T + T_C_W[:3, 3]
    front = p_C[:, 2] > 0.3
    uv = rig.left.project(p_C[front])
    inside = np.all((uv > 1) & (uv < [750, 478]), axis=1)
    depth = scene.depth(T_W_C, rig.left)
    dist = np.linalg.norm(p_C[front][inside], axis=1)
    d_img = depth[np.round(uv[inside, 1]).astype(int), np.round(uv[inside, 0]).astype(int)]
    agree = np.abs(d_img - dist) < 0.02 * dist
    assert inside.sum() > 50 and agree.mean() > 0.8


# ----------------------------------------------------------------------------- files


@pytest.mark.slow  # renders the shared short sequence
def test_the_folder_is_a_euroc_dataset_readable_by_open_euroc(short_seq, rig) -> None:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_euroc_states

    mav = short_seq / "mav0"
    for rel in ("cam0/sensor.yaml", "cam1/sensor.yaml", "imu0/sensor.yaml", "imu0/data.csv", "body.yaml",
                "state_groundtruth_estimate0/sensor.yaml", "state_groundtruth_estimate0/data.csv"):
        assert (mav / rel).is_file(), rel
    header = (mav / "imu0/data.csv").read_text().splitlines()[0]
    assert header.startswith("#timestamp [ns],w_RS_S_x [rad s^-1]") and header.endswith("a_RS_S_z [m s^-2]")
    assert (mav / "cam0/data.csv").read_text().splitlines()[0] == "#timestamp [ns],filename"
    assert (mav / "cam0/sensor.yaml").read_text().startswith("%YAML:1.0")
    seq = open_euroc(short_seq)
    assert len(seq.frame_t_ns) == int(SHORT_S * 20)
    assert not seq.warnings, seq.warnings
    assert seq.rig.left.fx == rig.left.fx and seq.rig.right.distortion == rig.right.distortion
    np.testing.assert_allclose(seq.rig.left.T_B_C, rig.left.T_B_C, atol=1e-12)
    assert abs(seq.rig.baseline_m - 0.110) < 0.001
    assert seq.ground_truth is not None and len(seq.ground_truth) == len(seq.imu)
    frame = seq.frame(5)
    assert frame.left.shape == (480, 752) and frame.left.dtype == np.uint8
    gt, v, bg, ba = read_euroc_states(mav / "state_groundtruth_estimate0/data.csv")
    assert np.abs(bg).max() > 1e-4 and np.abs(ba).max() > 1e-3  # true biases, not zeros
    assert np.ptp(bg, axis=0).max() > 0  # random walk


@pytest.mark.slow  # renders the shared short sequence
def test_generation_is_deterministic_for_a_seed_and_differs_between_seeds(tmp_path, short_seq) -> None:
    cfg = SynthConfig(seconds=0.1, seed=SHORT_SEED, static_start_s=0.5, ramp_s=0.5)
    a = generate(tmp_path / "a", cfg)
    b = generate(tmp_path / "b", cfg)
    c = generate(tmp_path / "c", SynthConfig(seconds=0.1, seed=SHORT_SEED + 1, static_start_s=0.5, ramp_s=0.5))
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert len(files) >= 15
    for rel in files:
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    # the same seed gives the same start of a longer sequence too
    for rel in ("mav0/cam0/data.csv", "mav0/imu0/data.csv"):
        assert (a / rel).read_text().splitlines()[1] == (short_seq / rel).read_text().splitlines()[1]
    png = sorted((a / "mav0/cam0/data").glob("*.png"))[0].name
    assert (a / "mav0/cam0/data" / png).read_bytes() == (short_seq / "mav0/cam0/data" / png).read_bytes()
    assert (a / "mav0/imu0/data.csv").read_bytes() != (c / "mav0/imu0/data.csv").read_bytes()
    assert (a / "mav0/cam0/data" / png).read_bytes() != (c / "mav0/cam0/data" / png).read_bytes()


def test_a_failed_generation_leaves_nothing_behind(tmp_path) -> None:
    def boom(done: int, total: int) -> None:
        if done == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(tmp_path / "out", SynthConfig(seconds=0.5, static_start_s=0.5, ramp_s=0.5), progress=boom)
    assert list(tmp_path.iterdir()) == []


def test_an_existing_folder_is_replaced_only_if_it_is_an_earlier_synth_output(tmp_path) -> None:
    from vio.errors import VioError

    cfg = SynthConfig(seconds=0.05, static_start_s=0.5, ramp_s=0.5)
    precious = tmp_path / "mine"
    precious.mkdir()
    (precious / "thesis.tex").write_text("keep me")
    with pytest.raises(VioError, match="not an earlier 'vio synth' output"):
        generate(precious, cfg)
    assert (precious / "thesis.tex").read_text() == "keep me"
    out = generate(tmp_path / "seq", cfg)
    (out / "stale.txt").write_text("old run")
    generate(out, cfg)  # an earlier synth folder is replaced as a whole
    assert not (out / "stale.txt").exists() and (out / "synth.json").is_file()


def test_progress_reports_every_stereo_frame(tmp_path) -> None:
    calls = []
    generate(tmp_path / "p", SynthConfig(seconds=0.2, static_start_s=0.5, ramp_s=0.5), progress=lambda d, n: calls.append((d, n)))
    assert calls == [(i, 4) for i in range(1, 5)]


@pytest.mark.slow  # renders dozens of full frames
def test_semi_real_mode_renders_the_real_trajectory_and_copies_the_real_imu(tmp_path, shared_data) -> None:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_euroc_states, read_tum

    tum = shared_data / "reference_trajectories/V1_01_groundtruth_tum.txt"
    imu_src = shared_data / "euroc_v101_head/mav0/imu0/data.csv"
    out = generate(tmp_path / "semi", SynthConfig(seconds=0.5, trajectory_tum=str(tum), imu_csv=str(imu_src)))
    ref = read_tum(tum)
    gt, v, bg, ba = read_euroc_states(out / "mav0/state_groundtruth_estimate0/data.csv")
    frames = np.loadtxt(out / "mav0/cam0/data.csv", delimiter=",", comments="#", usecols=0, dtype=np.int64)
    assert np.array_equal(gt.t_ns, frames) and 9 <= len(frames) <= 11
    assert np.isin(frames, ref.t_ns).all()  # frame stamps are the TUM stamps
    j = np.searchsorted(ref.t_ns, frames)
    np.testing.assert_allclose(gt.p_W_X, ref.p_W_X[j], atol=1e-12)
    np.testing.assert_allclose(gt.R_W_X, ref.R_W_X[j], atol=1e-9)
    assert np.all(bg == 0) and np.all(ba == 0)
    assert "UNKNOWN" in (out / "README.md").read_text()
    src_lines = {ln.strip() for ln in imu_src.read_text().splitlines()[1:]}
    copied = (out / "mav0/imu0/data.csv").read_text().splitlines()
    assert copied[0] == imu_src.read_text().splitlines()[0].strip()
    assert len(copied) > 100 and all(ln in src_lines for ln in copied[1:])  # verbatim rows
    t_imu = np.array([int(ln.split(",")[0]) for ln in copied[1:]])
    assert t_imu[0] <= frames[0] and t_imu[-1] >= frames[-1]
    seq = open_euroc(out)
    assert len(seq.frame_t_ns) == len(frames)
    img = cv2.imread(str(out / f"mav0/cam0/data/{frames[0]}.png"), cv2.IMREAD_GRAYSCALE)
    assert img.std() > 15
    # the room encloses the whole trajectory
    info = json.loads((out / "synth.json").read_text())
    assert np.all(gt.p_W_X > np.array(info["room_lo"])) and np.all(gt.p_W_X < np.array(info["room_hi"]))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--seconds", "0"], "seconds must be positive"),
        (["--loop", "--seconds", "5"], "--loop needs"),
        (["--trajectory", "x.txt"], "--trajectory and --imu"),
        (["--trajectory", "missing.txt", "--imu", "missing.csv"], "missing.txt: file not found"),
    ],
)
def test_bad_synth_arguments_fail_with_one_line_and_write_nothing(tmp_path, capsys, argv, message) -> None:
    from vio.cli import main

    out = tmp_path / "out"
    rc = main(["synth", str(out), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert message in err and "\n" not in err and "Traceback" not in err
    assert not out.exists()


def test_the_cli_writes_a_sequence(tmp_path, capsys) -> None:
    from vio.cli import main

    assert main(["-q", "synth", str(tmp_path / "cli"), "--seconds", "0.1", "--static-start", "0.5"]) == 0
    assert len(list((tmp_path / "cli/mav0/cam1/data").glob("*.png"))) == 2
    assert "wrote" in capsys.readouterr().out


@pytest.mark.slow  # renders dozens of full frames
def test_motion_blur_smears_moving_frames_only(tmp_path) -> None:
    base = dict(seconds=0.15, seed=1, static_start_s=0.0, ramp_s=0.1, psf_sigma_px=0.0, read_noise_dn=0.0, shot_noise_dn=0.0)
    sharp = generate(tmp_path / "s", SynthConfig(**base))
    blur = generate(tmp_path / "b", SynthConfig(**base, motion_blur=True, exposure_s=0.02))
    names = sorted(p.name for p in (sharp / "mav0/cam0/data").glob("*.png"))

    def sharpness(root: Path, name: str) -> float:
        img = cv2.imread(str(root / "mav0/cam0/data" / name), cv2.IMREAD_GRAYSCALE).astype(np.float64)
        return float(np.abs(cv2.Laplacian(img, cv2.CV_64F)).mean())

    # at rest (first frame) nothing changes; at full speed (last frame) edges are smeared
    assert sharpness(blur, names[0]) == pytest.approx(sharpness(sharp, names[0]), rel=0.02)
    assert sharpness(blur, names[-1]) < 0.85 * sharpness(sharp, names[-1])
    shutil.rmtree(sharp)
    shutil.rmtree(blur)
