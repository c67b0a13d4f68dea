"""Association (evo-exact), interpolation and small trajectory helpers of ``vio.trajectory``."""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.trajectory_io import read_trajectory
from vio.errors import VioError
from vio.trajectory import TimeArithmetic, associate, interpolate, positions_distance_along, relative_poses
from vio.types import Trajectory

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REF = SHARED / "reference_trajectories"

evo_fi = pytest.importorskip("evo.tools.file_interface")
evo_sync = pytest.importorskip("evo.core.sync")
evo_traj = pytest.importorskip("evo.core.trajectory")

PAIRS = [
    ("V1_01_groundtruth_tum.txt", "V1_01_openvins_tum.txt"),
    ("V1_02_groundtruth_euroc.csv", "V1_02_estimate_tum.txt"),
    ("fr1_xyz_groundtruth_tum.txt", "fr1_xyz_rgbdslam_tum.txt"),
]


def _to_evo(traj: Trajectory):
    """evo trajectory of the same poses; stamps t_ns / 1e9 (exact for the 1/512 s grid below)."""
    return evo_traj.PoseTrajectory3D(
        positions_xyz=traj.p_W_X, orientations_quat_wxyz=traj.quat_wxyz(), timestamps=traj.t_ns / 1e9
    )


@functools.cache
def _ours(path: Path) -> Trajectory:
    return read_trajectory(path)  # immutable: safe to share between tests


@functools.cache
def _evo_read(path: Path):
    """evo's own reading of a shared file, minus the duplicate-stamp rows our reader drops (never mutated later)."""
    t = evo_fi.read_euroc_csv_trajectory(str(path)) if path.suffix == ".csv" else evo_fi.read_tum_trajectory_file(str(path))
    t.reduce_to_ids(np.flatnonzero(np.concatenate([[True], np.diff(t.timestamps) != 0])))
    return t


def _evo_pairs(a, b, max_diff_s: float, offset_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs evo's associate_trajectories picks for two evo trajectories (tagging each pose's x by its index)."""

    def tagged(t):
        n = t.num_poses
        return evo_traj.PoseTrajectory3D(positions_xyz=np.c_[np.arange(n), np.zeros((n, 2))],
                                         orientations_quat_wxyz=t.orientations_quat_wxyz, timestamps=t.timestamps)

    try:
        a2, b2 = evo_sync.associate_trajectories(tagged(a), tagged(b), max_diff=max_diff_s, offset_2=offset_s)
    except evo_sync.SyncException:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return a2.positions_xyz[:, 0].astype(np.int64), b2.positions_xyz[:, 0].astype(np.int64)


def _random_traj(t_ns: np.ndarray, seed: int) -> Trajectory:
    rng = np.random.default_rng(seed)
    n = len(t_ns)
    return Trajectory(t_ns, np.cumsum(rng.normal(0, 0.1, (n, 3)), axis=0), Rotation.random(n, random_state=seed).as_matrix())


# ----------------------------------------------------------------------------- association


SETTINGS = [(0.01, 0.0), (0.02, 0.0), (0.01, 0.013), (0.005, -0.2), (0.1, 1.5)]


@pytest.mark.parametrize("ref_name, est_name", PAIRS)
@pytest.mark.parametrize("max_diff_s, offset_s", SETTINGS)
def test_association_in_evo_arithmetic_equals_evo_on_the_shared_files(ref_name, est_name, max_diff_s, offset_s) -> None:
    ref, est = _ours(REF / ref_name), _ours(REF / est_name)
    evo_ref, evo_est = _evo_read(REF / ref_name), _evo_read(REF / est_name)
    md, off = round(max_diff_s * 1e9), round(offset_s * 1e9)
    i, j = associate(ref, est, md, off, arithmetic=TimeArithmetic.EVO_FLOAT_S)
    ei, ej = _evo_pairs(evo_ref, evo_est, max_diff_s, offset_s)
    np.testing.assert_array_equal(i, ei)
    np.testing.assert_array_equal(j, ej)
    # and with the roles swapped (the longer trajectory as the estimate)
    j2, i2 = associate(est, ref, md, -off, arithmetic=TimeArithmetic.EVO_FLOAT_S)
    ej2, ei2 = _evo_pairs(evo_est, evo_ref, max_diff_s, -offset_s)
    np.testing.assert_array_equal(j2, ej2)
    np.testing.assert_array_equal(i2, ei2)


def test_exact_ns_association_differs_from_evo_only_where_float_rounding_breaks_an_exact_tie() -> None:
    n_differences = 0
    for ref_name, est_name in PAIRS:
        ref, est = _ours(REF / ref_name), _ours(REF / est_name)
        short_is_est = len(est) <= len(ref)
        for max_diff_s, offset_s in SETTINGS:
            md, off = round(max_diff_s * 1e9), round(offset_s * 1e9)

            def picks(arithmetic: TimeArithmetic) -> dict[int, int]:
                i, j = associate(ref, est, md, off, arithmetic=arithmetic)
                return dict(zip(j.tolist(), i.tolist())) if short_is_est else dict(zip(i.tolist(), j.tolist()))

            def dt(short: int, long: int) -> int:
                i, j = (long, short) if short_is_est else (short, long)
                return abs(int(ref.t_ns[i]) - int(est.t_ns[j]) - off)

            exact, evo_like = picks(TimeArithmetic.EXACT_NS), picks(TimeArithmetic.EVO_FLOAT_S)
            if offset_s == 0.0:
                assert exact == evo_like
            for k in set(exact) | set(evo_like):
                if exact.get(k) == evo_like.get(k):
                    continue
                n_differences += 1
                if k in exact and k in evo_like:  # an exact tie in ns: we take the earlier pose
                    assert dt(k, exact[k]) == dt(k, evo_like[k]) and exact[k] < evo_like[k]
                else:  # exactly at max_diff: accepted by us
                    assert k in exact and dt(k, exact[k]) == md
    assert n_differences > 0  # fr1/xyz at +13 ms has exact 5 ms ties that evo's float seconds break


def test_association_of_v1_01_matches_nearly_every_openvins_pose() -> None:
    ref, est = read_trajectory(REF / "V1_01_groundtruth_tum.txt"), read_trajectory(REF / "V1_01_openvins_tum.txt")
    i, j = associate(ref, est)
    assert len(i) == 2760 and len(est) == 2776
    assert np.all(np.abs(ref.t_ns[i] - est.t_ns[j]) <= 10_000_000)
    assert len(np.unique(j)) == len(j)


def test_association_on_an_exact_float_grid_matches_evo_including_ties_and_boundaries() -> None:
    # stamps are multiples of 1/512 s (1953125 ns): float seconds are exact, so evo's
    # float comparisons and our int comparisons must agree even at |dt| == max_diff and on ties
    step = 1_953_125
    rng = np.random.default_rng(11)
    for trial in range(20):
        ka = np.unique(rng.integers(0, 4000, 300))
        kb = np.unique(rng.integers(0, 4000, 500 if trial % 2 else 200))
        a, b = _random_traj(ka * step, trial), _random_traj(kb * step, trial + 100)
        for max_k, off_k in ((0, 0), (1, 0), (2, 3), (5, -7)):
            ei, ej = _evo_pairs(_to_evo(a), _to_evo(b), max_k * step / 1e9, off_k * step / 1e9)
            for arithmetic in TimeArithmetic:
                i, j = associate(a, b, max_diff_ns=max_k * step, offset_ns=off_k * step, arithmetic=arithmetic)
                np.testing.assert_array_equal(i, ei)
                np.testing.assert_array_equal(j, ej)


def test_a_tie_goes_to_the_earlier_pose_and_the_boundary_is_inclusive() -> None:
    ref = _random_traj(np.array([0, 100, 200], dtype=np.int64), 1)
    est = _random_traj(np.array([50, 151, 260, 261], dtype=np.int64), 2)  # est longer: search from ref
    i, j = associate(ref, est, max_diff_ns=60)
    # ref 0 -> est 50 (50 ns); ref 100 -> est 50 (50 < 51 ns); ref 200 -> est 151 (49 ns); est 50 is used twice
    np.testing.assert_array_equal(i, [0, 1, 2])
    np.testing.assert_array_equal(j, [0, 0, 1])
    i, j = associate(ref, est, max_diff_ns=49)
    np.testing.assert_array_equal(i, [2])
    np.testing.assert_array_equal(j, [1])
    tie = _random_traj(np.array([0, 100, 200, 300], dtype=np.int64), 3)
    i, j = associate(tie, _random_traj(np.array([50, 250], dtype=np.int64), 4), max_diff_ns=50)
    np.testing.assert_array_equal(i, [0, 2])  # 50 is equally far from 0 and 100: the earlier wins
    np.testing.assert_array_equal(j, [0, 1])


def test_an_offset_is_the_same_as_shifting_the_estimate() -> None:
    ref, est = read_trajectory(REF / "V1_01_groundtruth_tum.txt"), read_trajectory(REF / "V1_01_openvins_tum.txt")
    shifted = est.time_shifted(-1000 * 10**9)
    assert len(associate(ref, shifted)[0]) == 0
    i, j = associate(ref, shifted, offset_ns=1000 * 10**9)
    i0, j0 = associate(ref, est)
    np.testing.assert_array_equal(i, i0)
    np.testing.assert_array_equal(j, j0)


def test_associating_100k_poses_is_vectorised_and_exact() -> None:
    rng = np.random.default_rng(5)
    t_ref = np.cumsum(rng.integers(4_000_000, 6_000_000, 100_000)).astype(np.int64)
    t_est = np.sort(rng.choice(t_ref, 60_000, replace=False) + rng.integers(-1_000_000, 1_000_000, 60_000))
    t_est = np.unique(t_est)
    eye = np.repeat(np.eye(3)[None], 1, 0)
    ref = Trajectory(t_ref, np.zeros((len(t_ref), 3)), np.broadcast_to(eye, (len(t_ref), 3, 3)))
    est = Trajectory(t_est, np.zeros((len(t_est), 3)), np.broadcast_to(eye, (len(t_est), 3, 3)))
    i, j = associate(ref, est, max_diff_ns=1_000_000)
    assert len(j) == len(t_est)  # every estimate is within 1 ms of its source stamp
    brute = np.abs(t_ref[i] - t_est[j])
    assert brute.max() <= 1_000_000


def test_empty_or_non_overlapping_trajectories_associate_to_nothing() -> None:
    a = _random_traj(np.arange(10, dtype=np.int64) * 10**8, 1)
    empty = Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    for other in (empty, a.time_shifted(10**11)):
        i, j = associate(a, other)
        assert len(i) == len(j) == 0
    with pytest.raises(VioError, match="max_diff_ns"):
        associate(a, a, max_diff_ns=-1)


# ----------------------------------------------------------------------------- interpolation


def test_interpolation_at_the_knots_returns_the_stored_poses() -> None:
    traj = _random_traj(np.cumsum(np.full(50, 50_000_000)).astype(np.int64), 7)
    out = interpolate(traj, traj.t_ns[5:20])
    np.testing.assert_array_equal(out.p_W_X, traj.p_W_X[5:20])
    np.testing.assert_array_equal(out.R_W_X, traj.R_W_X[5:20])


def test_interpolation_halfway_is_the_mean_position_and_half_the_rotation() -> None:
    R0 = np.eye(3)
    R1 = Rotation.from_rotvec([0, 0, 1.0]).as_matrix()
    traj = Trajectory(np.array([0, 1000], np.int64), [[0, 0, 0], [2, 4, -6]], [R0, R1])
    mid = interpolate(traj, np.array([250, 500]))
    np.testing.assert_allclose(mid.p_W_X, [[0.5, 1, -1.5], [1, 2, -3]], atol=1e-15)
    np.testing.assert_allclose(Rotation.from_matrix(mid.R_W_X).as_rotvec(), [[0, 0, 0.25], [0, 0, 0.5]], atol=1e-12)


def test_interpolation_equals_evo_on_the_real_v1_01_ground_truth() -> None:
    gt = read_trajectory(REF / "V1_01_groundtruth_tum.txt")
    est = read_trajectory(REF / "V1_01_openvins_tum.txt")
    q = est.t_ns[(est.t_ns >= gt.t_ns[0]) & (est.t_ns <= gt.t_ns[-1])]
    assert len(q) > 2000 and not np.isin(q, gt.t_ns).all()
    ours = interpolate(gt, q)
    evo_gt = evo_traj.PoseTrajectory3D(positions_xyz=gt.p_W_X, orientations_quat_wxyz=gt.quat_wxyz(),
                                       timestamps=(gt.t_ns - gt.t_ns[0]) * 1e-9)
    theirs = evo_gt.interpolate((q - gt.t_ns[0]) * 1e-9)
    np.testing.assert_allclose(ours.p_W_X, theirs.positions_xyz, atol=1e-9)
    np.testing.assert_allclose(ours.R_W_X, np.array(theirs.poses_se3)[:, :3, :3], atol=1e-9)


def test_interpolation_refuses_queries_outside_the_span_or_unsorted() -> None:
    traj = _random_traj(np.array([100, 200, 300], np.int64), 1)
    for bad in ([99], [150, 301]):
        with pytest.raises(VioError, match="outside the trajectory's span"):
            interpolate(traj, np.array(bad))
    with pytest.raises(VioError, match="not strictly increasing"):
        interpolate(traj, np.array([250, 150]))
    assert len(interpolate(traj, np.zeros(0, np.int64))) == 0


# ----------------------------------------------------------------------------- helpers


def test_relative_poses_compose_back_to_the_absolute_poses() -> None:
    traj = _random_traj(np.arange(30, dtype=np.int64) * 10**8, 9)
    T = traj.matrices()
    i, j = np.arange(0, 20), np.arange(10, 30)
    rel = relative_poses(traj, i, j)
    assert rel.shape == (20, 4, 4)
    np.testing.assert_allclose(T[i] @ rel, T[j], atol=1e-12)
    np.testing.assert_allclose(relative_poses(traj, 3, 3), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(relative_poses(traj, 4, 7), np.linalg.inv(T[4]) @ T[7], atol=1e-12)


def test_distance_along_a_square_is_cumulative_side_lengths() -> None:
    corners = np.array([[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 0], [0, 0, 0]], float)
    traj = Trajectory(np.arange(5, dtype=np.int64), corners, np.repeat(np.eye(3)[None], 5, 0))
    np.testing.assert_allclose(positions_distance_along(traj), [0, 1, 3, 4, 6])
    assert positions_distance_along(traj)[-1] == pytest.approx(traj.path_length_m())


def test_a_trajectory_with_non_increasing_stamps_is_refused() -> None:
    for t in ([0, 2, 1], [0, 1, 1]):
        with pytest.raises(VioError, match="not strictly increasing at pose 2"):
            Trajectory(np.array(t), np.zeros((3, 3)), np.repeat(np.eye(3)[None], 3, 0))

