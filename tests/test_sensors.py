"""Laws of the sensor models and the Trajectory type (seeded property tests, real EuRoC calibration)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.errors import VioError
from vio.types import CameraModel, DistortionModel, ImuBatch, StereoRig, Trajectory

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"

# EuRoC V1_01 cam0 / cam1, copied from mav0/cam{0,1}/sensor.yaml
T_B_C0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])
T_B_C1 = np.array([
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0],
])
CAM0 = CameraModel(752, 480, 458.654, 457.296, 367.215, 248.375, DistortionModel.RADTAN,
                   (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05), T_B_C0)
CAM1 = CameraModel(752, 480, 457.587, 456.134, 379.999, 255.238, DistortionModel.RADTAN,
                   (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05), T_B_C1)
# an equidistant (Kannala-Brandt) lens on the same sensor: ~73 deg off-axis in the image corners
FISHEYE = CameraModel(752, 480, 350.0, 350.5, 376.0, 240.0, DistortionModel.EQUIDISTANT,
                      (-0.012, 0.004, -0.0015, 0.0002), np.eye(4))
PINHOLE = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)

CAMERAS = {"euroc_cam0": CAM0, "euroc_cam1": CAM1, "equidistant": FISHEYE, "pinhole": PINHOLE}


def _pixels(cam: CameraModel, n: int, seed: int) -> np.ndarray:
    """(n, 2) uniform random pixels over the whole image, corners included [px]."""
    rng = np.random.default_rng(seed)
    uv = rng.uniform([0, 0], [cam.width - 1, cam.height - 1], (n, 2))
    corners = np.array([[0, 0], [cam.width - 1, 0], [0, cam.height - 1], [cam.width - 1, cam.height - 1]], float)
    return np.vstack([uv, corners])


# ----------------------------------------------------------------------------- cameras


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_project_of_unproject_times_any_depth_returns_the_pixel(name: str) -> None:
    cam = CAMERAS[name]
    uv = _pixels(cam, 2000, seed=1)
    rays = cam.unproject(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    assert (rays[:, 2] > 0).all()
    depth = np.random.default_rng(2).uniform(0.2, 50.0, (len(uv), 1))
    err = np.linalg.norm(cam.project(rays * depth) - uv, axis=1)
    assert err.max() < 1e-6, f"{name}: max reprojection error {err.max():.2e} px"


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_undistort_inverts_distort_over_the_field_of_view(name: str) -> None:
    cam = CAMERAS[name]
    xy = cam.undistort_points(_pixels(cam, 1000, seed=3))  # normalised points that land inside the image
    uv = cam.distort_normalized(xy)
    assert ((uv >= -1e-6) & (uv <= [cam.width, cam.height])).all()
    np.testing.assert_allclose(cam.undistort_points(uv), xy, atol=1e-9)


def test_the_euroc_lens_really_distorts_and_the_pinhole_does_not() -> None:
    xy = np.array([[0.6, 0.4], [-0.5, -0.3]])
    ideal = xy * [CAM0.fx, CAM0.fy] + [CAM0.cx, CAM0.cy]
    assert np.linalg.norm(CAM0.distort_normalized(xy) - ideal, axis=1).min() > 20.0  # barrel distortion
    np.testing.assert_allclose(PINHOLE.distort_normalized(xy), xy * 500 + [320, 240], atol=1e-9)


def test_a_camera_with_an_invalid_extrinsic_or_intrinsics_is_refused() -> None:
    bad = T_B_C0.copy()
    bad[0, 0] += 0.1
    with pytest.raises(VioError, match="orthonormal"):
        CameraModel(752, 480, 458.0, 457.0, 367.0, 248.0, T_B_C=bad)
    with pytest.raises(VioError, match="focal"):
        CameraModel(752, 480, -1.0, 457.0, 367.0, 248.0)
    with pytest.raises(VioError, match="4 distortion"):
        CameraModel(752, 480, 458.0, 457.0, 367.0, 248.0, DistortionModel.RADTAN, (0.1, 0.2))


# ----------------------------------------------------------------------------- stereo


def test_the_euroc_stereo_baseline_is_11_cm_along_the_left_camera_x_axis() -> None:
    rig = StereoRig(CAM0, CAM1)
    assert rig.baseline_m == pytest.approx(0.110, abs=0.5e-3)
    t = rig.T_Cl_Cr[:3, 3]
    assert t[0] > 0.109 and abs(t[1]) < 0.002 and abs(t[2]) < 0.002  # cam1 sits to the right of cam0
    np.testing.assert_allclose(CAM0.T_B_C @ rig.T_Cl_Cr, CAM1.T_B_C, atol=1e-12)


FISHEYE_RIG = StereoRig(
    CameraModel(752, 480, 350.0, 350.5, 376.0, 240.0, DistortionModel.EQUIDISTANT, (-0.012, 0.004, -0.0015, 0.0002), T_B_C0),
    CameraModel(752, 480, 352.0, 349.5, 379.0, 238.0, DistortionModel.EQUIDISTANT, (-0.010, 0.003, -0.0010, 0.0001), T_B_C1),
)


@pytest.fixture(scope="module", params=["radtan", "equidistant"])
def any_rectification(request):
    rig = StereoRig(CAM0, CAM1) if request.param == "radtan" else FISHEYE_RIG
    return rig, rig.rectify(alpha=0.0)


def _rectified_pixels(cam: CameraModel, uv: np.ndarray, R_rect: np.ndarray, K: np.ndarray) -> np.ndarray:
    import cv2

    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)  # the default 5 iterations are not enough
    fn = cv2.fisheye.undistortPoints if cam.distortion_model is DistortionModel.EQUIDISTANT else cv2.undistortPoints
    return fn(uv.reshape(-1, 1, 2), cam.K, cam.dist_coeffs, None, R_rect, K, criteria).reshape(-1, 2)


def test_a_point_seen_by_both_cameras_lands_on_one_rectified_row_with_disparity_f_b_over_z(any_rectification) -> None:
    rig, rect = any_rectification
    rc = rig.rectified_camera(rect)
    assert rc.baseline_m == pytest.approx(rig.baseline_m, rel=1e-9)
    rng = np.random.default_rng(4)
    # random points in front of the rectified left camera, expressed in the body frame
    T_B_Rl = rc.T_B_Rl
    z = rng.uniform(0.5, 20.0, 500)
    p_Rl = np.c_[rng.uniform(-0.4, 0.4, 500) * z, rng.uniform(-0.3, 0.3, 500) * z, z]
    p_B = p_Rl @ T_B_Rl[:3, :3].T + T_B_Rl[:3, 3]
    uv = {}
    for side, cam, R_rect in (("l", rig.left, rect.R_left), ("r", rig.right, rect.R_right)):
        T_C_B = np.linalg.inv(cam.T_B_C)
        p_C = p_B @ T_C_B[:3, :3].T + T_C_B[:3, 3]
        raw = cam.project(p_C)  # distorted pixels as the real camera records them
        uv[side] = _rectified_pixels(cam, raw, R_rect, rect.K)
    row_err = np.abs(uv["l"][:, 1] - uv["r"][:, 1])
    assert row_err.max() < 1e-3, f"max row difference {row_err.max():.2e} px"
    disparity = uv["l"][:, 0] - uv["r"][:, 0]
    assert (disparity > 0).all()
    np.testing.assert_allclose(disparity, rc.fx * rc.baseline_m / z, rtol=0, atol=1e-3)
    # the left rectified pixel is the ideal pinhole projection of p_Rl
    np.testing.assert_allclose(uv["l"], p_Rl[:, :2] / z[:, None] * [rc.fx, rc.fy] + [rc.cx, rc.cy], atol=1e-3)


def test_the_rectification_maps_point_back_to_the_recorded_pixels(any_rectification) -> None:
    rig, rect = any_rectification
    rng = np.random.default_rng(5)
    u = rng.integers(20, 732, 300)
    v = rng.integers(20, 460, 300)
    for cam, (mx, my), R_rect in ((rig.left, rect.map_left, rect.R_left), (rig.right, rect.map_right, rect.R_right)):
        assert mx.shape == (480, 752) and mx.dtype == np.float32
        raw = np.c_[mx[v, u], my[v, u]].astype(np.float64)  # distorted source pixel of rectified (u, v)
        back = _rectified_pixels(cam, raw, R_rect, rect.K)
        np.testing.assert_allclose(back, np.c_[u, v], atol=2e-3)


def test_a_stereo_rig_with_different_image_sizes_is_refused() -> None:
    with pytest.raises(VioError, match="sizes differ"):
        StereoRig(CAM0, PINHOLE)


# ----------------------------------------------------------------------------- IMU


@pytest.fixture(scope="module")
def real_imu() -> ImuBatch:
    from vio.datasets.table import float_columns, int_ns_column, read_table

    table = read_table(SHARED / "euroc_v101_head" / "mav0" / "imu0" / "data.csv", 7)
    t = int_ns_column(table, 0)[:2000]
    vals = float_columns(table, slice(1, 7))[:2000]
    return ImuBatch(t, vals[:, 0:3], vals[:, 3:6])


def test_imu_slices_cover_each_frame_interval_exactly_with_interpolated_ends(real_imu: ImuBatch) -> None:
    # real cam0 stamps shifted by 1.234567 ms (a camera-IMU time offset): the ends fall between IMU samples
    cams = [t + 1_234_567 for t in (1403715273262142976, 1403715273312143104, 1403715273362142976, 1403715273412143104)]
    assert not np.isin(cams, real_imu.t_ns).any()
    pieces = [real_imu.slice(a, b) for a, b in zip(cams[:-1], cams[1:])]
    for (a, b), s in zip(zip(cams[:-1], cams[1:]), pieces):
        assert s.t_ns[0] == a and s.t_ns[-1] == b
        inner = real_imu.t_ns[(real_imu.t_ns > a) & (real_imu.t_ns < b)]
        np.testing.assert_array_equal(s.t_ns[1:-1], inner)
        k = np.searchsorted(real_imu.t_ns, b)  # samples k-1 < b <= k
        w = (b - real_imu.t_ns[k - 1]) / (real_imu.t_ns[k] - real_imu.t_ns[k - 1])
        np.testing.assert_allclose(s.acc_m_s2[-1], (1 - w) * real_imu.acc_m_s2[k - 1] + w * real_imu.acc_m_s2[k], atol=1e-12)
    # consecutive slices share the boundary sample: no gap, no overlap
    for s0, s1 in zip(pieces[:-1], pieces[1:]):
        assert s0.t_ns[-1] == s1.t_ns[0]
        np.testing.assert_allclose(s0.gyro_rad_s[-1], s1.gyro_rad_s[0], atol=0)
    total = sum(float(np.diff(s.t_ns).sum()) for s in pieces)
    assert total == cams[-1] - cams[0]


def test_an_imu_slice_on_exact_sample_stamps_repeats_no_sample(real_imu: ImuBatch) -> None:
    a, b = int(real_imu.t_ns[10]), int(real_imu.t_ns[20])
    s = real_imu.slice(a, b)
    np.testing.assert_array_equal(s.t_ns, real_imu.t_ns[10:21])
    np.testing.assert_array_equal(s.acc_m_s2, real_imu.acc_m_s2[10:21])


def test_an_imu_slice_outside_the_samples_or_empty_is_refused(real_imu: ImuBatch) -> None:
    with pytest.raises(VioError, match="not covered"):
        real_imu.slice(int(real_imu.t_ns[0]) - 1, int(real_imu.t_ns[5]))
    with pytest.raises(VioError, match="empty interval"):
        real_imu.slice(int(real_imu.t_ns[5]), int(real_imu.t_ns[5]))
    with pytest.raises(VioError, match="strictly increasing at sample 2"):
        ImuBatch([0, 1, 1], np.zeros((3, 3)), np.zeros((3, 3)))


# ----------------------------------------------------------------------------- Trajectory laws


def _random_T(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    m = 1 if n is None else n
    T = np.repeat(np.eye(4)[None], m, 0)
    T[:, :3, :3] = Rotation.random(m, random_state=int(rng.integers(1 << 30))).as_matrix()
    T[:, :3, 3] = rng.normal(0, 3, (m, 3))
    return T[0] if n is None else T


@pytest.fixture
def traj() -> Trajectory:
    rng = np.random.default_rng(6)
    return Trajectory.from_matrices(np.arange(200, dtype=np.int64) * 50_000_000, _random_T(rng, 200))


def test_transforms_times_their_inverse_are_the_identity() -> None:
    rng = np.random.default_rng(7)
    T = _random_T(rng, 100)
    np.testing.assert_allclose(T @ np.linalg.inv(T), np.repeat(np.eye(4)[None], 100, 0), atol=1e-12)


def test_transformed_equals_left_multiplication_and_composes(traj: Trajectory) -> None:
    rng = np.random.default_rng(8)
    A, B = _random_T(rng), _random_T(rng)
    moved = traj.transformed(A)
    assert not np.allclose(moved.p_W_X, traj.p_W_X)
    np.testing.assert_allclose(moved.matrices(), A @ traj.matrices(), atol=1e-12)
    np.testing.assert_allclose(moved.transformed(B).matrices(), traj.transformed(B @ A).matrices(), atol=1e-12)
    back = moved.transformed(np.linalg.inv(A))
    np.testing.assert_allclose(back.matrices(), traj.matrices(), atol=1e-12)
    scaled = traj.transformed(A, scale=2.5)
    np.testing.assert_allclose(scaled.p_W_X, 2.5 * traj.p_W_X @ A[:3, :3].T + A[:3, 3], atol=1e-12)
    np.testing.assert_allclose(scaled.R_W_X, moved.R_W_X, atol=0)


def test_with_frame_equals_right_multiplication_and_inverts(traj: Trajectory) -> None:
    cam = traj.with_frame(T_B_C0, "C0")
    assert cam.frame == "C0"
    np.testing.assert_allclose(cam.matrices(), traj.matrices() @ T_B_C0, atol=1e-12)
    np.testing.assert_allclose(cam.with_frame(np.linalg.inv(T_B_C0), "B").matrices(), traj.matrices(), atol=1e-12)
    # frame change (right) and world change (left) commute
    rng = np.random.default_rng(9)
    A = _random_T(rng)
    np.testing.assert_allclose(traj.transformed(A).with_frame(T_B_C0, "C0").matrices(),
                               cam.transformed(A).matrices(), atol=1e-12)


def test_quaternion_xyzw_and_wxyz_round_trip_with_w_non_negative(traj: Trajectory) -> None:
    q = traj.quat_xyzw()
    assert (q[:, 3] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    np.testing.assert_array_equal(traj.quat_wxyz(), q[:, [3, 0, 1, 2]])
    np.testing.assert_allclose(Trajectory.from_quat_xyzw(traj.t_ns, traj.p_W_X, q).R_W_X, traj.R_W_X, atol=1e-15)
    # -q is the same rotation
    np.testing.assert_allclose(Trajectory.from_quat_xyzw(traj.t_ns, traj.p_W_X, -q).R_W_X, traj.R_W_X, atol=1e-15)
    # the scalar-first order means exactly what scipy's scalar_first means
    np.testing.assert_allclose(Rotation.from_quat(traj.quat_wxyz(), scalar_first=True).as_matrix(), traj.R_W_X, atol=1e-15)


def test_subset_and_time_shift_keep_poses_and_frame(traj: Trajectory) -> None:
    sub = traj.subset(slice(10, 20))
    np.testing.assert_array_equal(sub.matrices(), traj.matrices()[10:20])
    shifted = traj.time_shifted(-7)
    np.testing.assert_array_equal(shifted.t_ns, traj.t_ns - 7)
    np.testing.assert_array_equal(shifted.R_W_X, traj.R_W_X)
    assert not traj.t_ns.flags.writeable and not traj.p_W_X.flags.writeable
