"""Trajectory files (TUM, EuRoC csv, KITTI): exact round trips, evo cross-checks, bad input."""

from __future__ import annotations

import logging
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.datasets.table import ns_to_seconds_str, read_table
from vio.datasets.trajectory_io import (
    EUROC_HEADER_8,
    EUROC_HEADER_17,
    DuplicatePolicy,
    TrajectoryFormat,
    detect_format,
    read_euroc_csv,
    read_euroc_states,
    read_kitti,
    read_trajectory,
    read_tum,
    write_euroc_csv,
    write_kitti,
    write_trajectory,
    write_tum,
)
from vio.errors import DatasetError, VioError
from vio.types import Trajectory

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
REF = SHARED / "reference_trajectories"
CAM0_CSV = SHARED / "euroc_v101_head" / "mav0" / "cam0" / "data.csv"

evo_fi = pytest.importorskip("evo.tools.file_interface")


def _random_traj(n: int, seed: int, frame: str = "B") -> Trajectory:
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.integers(1, 10**8, n)).astype(np.int64) + 1_403_715_273_262_142_976
    return Trajectory(t, rng.normal(0, 5, (n, 3)), Rotation.random(n, random_state=seed).as_matrix(), frame)


def _euroc_cam_stamps() -> np.ndarray:
    table = read_table(CAM0_CSV, 2)
    return np.array([int(r[0]) for r in table.rows], dtype=np.int64)


# ----------------------------------------------------------------------------- round trips


def test_every_real_euroc_camera_stamp_survives_ns_to_tum_to_ns_exactly(tmp_path: Path) -> None:
    t = _euroc_cam_stamps()
    assert len(t) == 40 and t[0] == 1403715273262142976
    traj = Trajectory(t, np.zeros((len(t), 3)), np.repeat(np.eye(3)[None], len(t), 0))
    write_tum(tmp_path / "t.txt", traj)
    back = read_tum(tmp_path / "t.txt")
    np.testing.assert_array_equal(back.t_ns, t)
    first_row = (tmp_path / "t.txt").read_text().splitlines()[1]
    assert first_row.split()[0] == "1403715273.262142976"


def test_random_int64_stamps_survive_a_tum_round_trip_exactly(tmp_path: Path) -> None:
    rng = np.random.default_rng(7)
    t = np.unique(rng.integers(-(2**62), 2**62, 2000, dtype=np.int64))
    assert (t < 0).any() and (t > 10**18).any()
    traj = Trajectory(t, np.zeros((len(t), 3)), np.repeat(np.eye(3)[None], len(t), 0))
    write_tum(tmp_path / "t.txt", traj)
    np.testing.assert_array_equal(read_tum(tmp_path / "t.txt").t_ns, t)


def test_tum_round_trip_writes_exact_digits_and_keeps_rotations_to_1e_15(tmp_path: Path) -> None:
    traj = _random_traj(500, seed=1)
    write_tum(tmp_path / "t.txt", traj)
    written = np.loadtxt(tmp_path / "t.txt")
    np.testing.assert_array_equal(written[:, 1:4], traj.p_W_X)
    np.testing.assert_array_equal(written[:, 4:8], traj.quat_xyzw())
    back = read_tum(tmp_path / "t.txt")
    np.testing.assert_array_equal(back.p_W_X, traj.p_W_X)
    np.testing.assert_allclose(back.R_W_X, traj.R_W_X, rtol=0, atol=1e-15)


def test_evo_loads_our_tum_file_unmodified_with_the_same_poses(tmp_path: Path) -> None:
    traj = _random_traj(300, seed=2)
    write_tum(tmp_path / "est.txt", traj, header="vio estimate\nsecond line")
    evo_traj = evo_fi.read_tum_trajectory_file(str(tmp_path / "est.txt"))
    assert evo_traj.num_poses == len(traj)
    np.testing.assert_allclose(evo_traj.timestamps, traj.t_ns * 1e-9, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(evo_traj.positions_xyz, traj.p_W_X)
    np.testing.assert_allclose(evo_traj.poses_se3[7][:3, :3], traj.R_W_X[7], atol=1e-12)
    assert (evo_traj.orientations_quat_wxyz[:, 0] >= 0).all()


def test_tum_header_states_columns_frame_and_world_frame(tmp_path: Path) -> None:
    write_tum(tmp_path / "b.txt", _random_traj(3, seed=3), header="vio estimate, final")
    lines = (tmp_path / "b.txt").read_text().splitlines()
    assert lines[0] == "# vio estimate, final"
    assert lines[1].startswith("# timestamp[s] tx ty tz qx qy qz qw")
    assert "body = IMU" in lines[1] and "world frame W" in lines[1]
    write_tum(tmp_path / "c.txt", _random_traj(3, seed=3, frame="C0"))
    assert "cam0" in (tmp_path / "c.txt").read_text().splitlines()[0]
    assert read_tum(tmp_path / "c.txt", frame="C0").frame == "C0"


def test_an_empty_trajectory_writes_a_header_only_tum_file(tmp_path: Path) -> None:
    empty = Trajectory(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    write_tum(tmp_path / "e.txt", empty)
    assert (tmp_path / "e.txt").read_text().startswith("# timestamp[s]")
    with pytest.raises(DatasetError, match="empty"):
        read_tum(tmp_path / "e.txt")


def test_euroc_wxyz_and_tum_xyzw_describe_the_same_rotation(tmp_path: Path) -> None:
    gt = read_euroc_csv(REF / "V1_02_groundtruth_euroc.csv")
    raw = np.loadtxt(REF / "V1_02_groundtruth_euroc.csv", delimiter=",", skiprows=1, max_rows=5)
    q_wxyz = raw[0, 4:8] / np.linalg.norm(raw[0, 4:8])
    np.testing.assert_allclose(gt.R_W_X[0], Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix(), atol=1e-12)
    write_tum(tmp_path / "gt.txt", gt)
    tum_row = np.array((tmp_path / "gt.txt").read_text().splitlines()[1].split(), dtype=float)
    np.testing.assert_allclose(tum_row[4:8], q_wxyz[[1, 2, 3, 0]] * np.sign(q_wxyz[0]), atol=1e-15)
    back = read_tum(tmp_path / "gt.txt")
    np.testing.assert_array_equal(back.t_ns, gt.t_ns)
    np.testing.assert_allclose(back.R_W_X, gt.R_W_X, atol=1e-15)


def test_euroc_states_round_trip_exactly_with_euroc_s_own_header(tmp_path: Path) -> None:
    traj, v, bg, ba = read_euroc_states(REF / "V1_02_groundtruth_euroc.csv")
    assert len(traj) == 16702 and v.shape == bg.shape == ba.shape == (16702, 3)
    np.testing.assert_allclose(bg[0], [-0.002153, 0.020744, 0.075806])
    np.testing.assert_allclose(ba[0], [-0.013337, 0.103464, 0.093086])
    out = tmp_path / "data.csv"
    write_euroc_csv(out, traj, v, bg, ba)
    shared_header = (REF / "V1_02_groundtruth_euroc.csv").read_text().splitlines()[0]
    assert out.read_text().splitlines()[0] == shared_header == EUROC_HEADER_17
    traj2, v2, bg2, ba2 = read_euroc_states(out)
    np.testing.assert_array_equal(traj2.t_ns, traj.t_ns)
    np.testing.assert_array_equal(traj2.p_W_X, traj.p_W_X)
    np.testing.assert_allclose(traj2.R_W_X, traj.R_W_X, atol=1e-15)
    for a, b in ((v, v2), (bg, bg2), (ba, ba2)):
        np.testing.assert_array_equal(a, b)
    evo_traj = evo_fi.read_euroc_csv_trajectory(str(out))
    np.testing.assert_array_equal(evo_traj.positions_xyz, traj.p_W_X)


def test_a_pose_only_euroc_csv_has_8_columns_and_reads_back(tmp_path: Path) -> None:
    traj = _random_traj(50, seed=4)
    write_euroc_csv(tmp_path / "p.csv", traj)
    lines = (tmp_path / "p.csv").read_text().splitlines()
    assert lines[0] == EUROC_HEADER_8 and len(lines[1].split(",")) == 8
    back = read_euroc_csv(tmp_path / "p.csv")
    np.testing.assert_array_equal(back.t_ns, traj.t_ns)
    np.testing.assert_allclose(back.R_W_X, traj.R_W_X, atol=1e-15)
    with pytest.raises(DatasetError, match="expected 17 columns, found 8"):
        read_euroc_states(tmp_path / "p.csv")


def test_partial_euroc_states_are_refused_and_nothing_is_written(tmp_path: Path) -> None:
    traj = _random_traj(5, seed=5)
    with pytest.raises(VioError, match="together"):
        write_euroc_csv(tmp_path / "x.csv", traj, v_W=np.zeros((5, 3)))
    assert not list(tmp_path.iterdir())


def test_kitti_poses_and_times_round_trip_exactly(tmp_path: Path) -> None:
    gt = read_kitti(REF / "kitti00_groundtruth.txt")
    assert len(gt) == 4541 and gt.frame == "C0"
    np.testing.assert_array_equal(gt.t_ns[:3], [0, 1_000_000_000, 2_000_000_000])
    write_kitti(tmp_path / "k.txt", gt)
    back = read_kitti(tmp_path / "k.txt")
    np.testing.assert_array_equal(back.matrices(), gt.matrices())
    traj = _random_traj(40, seed=6, frame="C0")
    write_kitti(tmp_path / "r.txt", traj, times_path=tmp_path / "times.txt")
    back = read_kitti(tmp_path / "r.txt", times=tmp_path / "times.txt")
    np.testing.assert_array_equal(back.t_ns, traj.t_ns)
    np.testing.assert_array_equal(back.matrices(), traj.matrices())
    evo_path = evo_fi.read_kitti_poses_file(str(tmp_path / "r.txt"))
    np.testing.assert_array_equal(np.array(evo_path.poses_se3), traj.matrices())


def test_write_trajectory_dispatches_on_format(tmp_path: Path) -> None:
    traj = _random_traj(10, seed=8)
    for fmt, name in ((TrajectoryFormat.TUM, "a.txt"), (TrajectoryFormat.EUROC, "a.csv"), (TrajectoryFormat.KITTI, "k.txt")):
        write_trajectory(tmp_path / name, traj, fmt)
        assert detect_format(tmp_path / name) is fmt
        back = read_trajectory(tmp_path / name)
        np.testing.assert_array_equal(back.p_W_X, traj.p_W_X)


# ----------------------------------------------------------------------------- the shared real files vs evo


def _dedup(evo_traj, t_ns: np.ndarray):
    """Drop from an evo trajectory the rows our reader dropped (later duplicate stamps)."""
    keep = np.concatenate([[True], np.diff(evo_traj.timestamps) != 0])
    evo_traj.reduce_to_ids(np.flatnonzero(keep))
    assert evo_traj.num_poses == len(t_ns)
    return evo_traj


@pytest.mark.parametrize(
    "name, fmt",
    [
        ("V1_01_groundtruth_tum.txt", TrajectoryFormat.TUM),
        ("V1_01_openvins_tum.txt", TrajectoryFormat.TUM),
        ("V1_02_estimate_tum.txt", TrajectoryFormat.TUM),
        ("fr1_xyz_groundtruth_tum.txt", TrajectoryFormat.TUM),
        ("fr1_xyz_rgbdslam_tum.txt", TrajectoryFormat.TUM),
        ("V1_02_groundtruth_euroc.csv", TrajectoryFormat.EUROC),
    ],
)
def test_every_shared_timestamped_file_reads_like_evo_reads_it(name: str, fmt: TrajectoryFormat) -> None:
    path = REF / name
    assert detect_format(path) is fmt
    ours = read_trajectory(path)
    if fmt is TrajectoryFormat.TUM:
        theirs = evo_fi.read_tum_trajectory_file(str(path))
    else:
        theirs = evo_fi.read_euroc_csv_trajectory(str(path))
    theirs = _dedup(theirs, ours.t_ns)
    np.testing.assert_allclose(ours.t_ns * 1e-9, theirs.timestamps, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(ours.p_W_X, theirs.positions_xyz)
    q = theirs.orientations_quat_wxyz
    R_evo = Rotation.from_quat(q / np.linalg.norm(q, axis=1, keepdims=True), scalar_first=True).as_matrix()
    np.testing.assert_allclose(ours.R_W_X, R_evo, atol=1e-12)


@pytest.mark.parametrize("name", ["kitti00_groundtruth.txt", "kitti00_orb.txt"])
def test_shared_kitti_files_read_like_evo_reads_them(name: str) -> None:
    path = REF / name
    assert detect_format(path) is TrajectoryFormat.KITTI
    ours = read_trajectory(path)
    theirs = np.array(evo_fi.read_kitti_poses_file(str(path)).poses_se3)
    assert len(ours) == len(theirs) == 4541
    np.testing.assert_array_equal(ours.p_W_X, theirs[:, :3, 3])
    np.testing.assert_allclose(ours.R_W_X, theirs[:, :3, :3], atol=1e-6)


def test_the_shared_v1_02_estimate_has_duplicate_stamps_dropped_with_one_warning(caplog) -> None:
    path = REF / "V1_02_estimate_tum.txt"
    with caplog.at_level(logging.WARNING, logger="vio"):
        traj = read_tum(path)
    assert len(traj) == 803
    msgs = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(msgs) == 1 and "lines 433, 684, 736, 788" in msgs[0]
    with pytest.raises(DatasetError) as err:
        read_tum(path, duplicates=DuplicatePolicy.ERROR)
    assert f"{path}:433: duplicate timestamp 1403715572.212143183 s" in str(err.value)


def test_the_v1_01_ground_truth_starts_at_the_first_camera_stamp_to_10_us() -> None:
    gt = read_tum(REF / "V1_01_groundtruth_tum.txt")
    assert abs(int(gt.t_ns[0]) - int(_euroc_cam_stamps()[0])) < 10_000
    np.testing.assert_allclose(gt.p_W_X[0], [0.878895, 2.183400, 0.948427])


def test_crlf_and_comma_separated_tum_parse_identically(tmp_path: Path) -> None:
    src = REF / "fr1_xyz_rgbdslam_tum.txt"
    lines = src.read_text().splitlines()
    (tmp_path / "crlf.txt").write_bytes(("\r\n".join(lines) + "\r\n").encode())
    (tmp_path / "comma.txt").write_text("\n".join(",".join(ln.split()) if not ln.startswith("#") else ln for ln in lines))
    a, b, c = read_tum(src), read_tum(tmp_path / "crlf.txt"), read_tum(tmp_path / "comma.txt")
    for other in (b, c):
        np.testing.assert_array_equal(other.t_ns, a.t_ns)
        np.testing.assert_array_equal(other.p_W_X, a.p_W_X)


# ----------------------------------------------------------------------------- bad input

GOOD_TUM = [
    "# t x y z qx qy qz qw",
    "1.0 0 0 0 0 0 0 1",
    "1.1 1 0 0 0 0 0 1",
    "1.2 2 0 0 0 0 0 1",
    "1.3 3 0 0 0 0 0 1",
]


def _corrupt(lines: list[str], row: int, text: str) -> list[str]:
    out = list(lines)
    out[row - 1] = text
    return out


@pytest.mark.parametrize(
    "lines, row, fragment",
    [
        ([], None, "empty"),
        (["# only a header"], None, "empty"),
        (_corrupt(GOOD_TUM, 3, "1.1 1 0 0 0 0 1"), 3, "expected 8 columns, found 7"),
        (_corrupt(GOOD_TUM, 4, "1.2 2 0 0 0 0 0 1 9"), 4, "expected 8 columns, found 9"),
        (_corrupt(GOOD_TUM, 3, "1.1 1 zero 0 0 0 0 1"), 3, "not a number: 'zero'"),
        (_corrupt(GOOD_TUM, 3, "1.1 nan 0 0 0 0 0 1"), 3, "NaN or inf"),
        (_corrupt(GOOD_TUM, 4, "1.2 2 0 0 0 0 0 inf"), 4, "NaN or inf"),
        (_corrupt(GOOD_TUM, 3, "1.1x 1 0 0 0 0 0 1"), 3, "not a number: '1.1x'"),
        (_corrupt(GOOD_TUM, 3, "1.1 1 0 0 0 0 0 0.5"), 3, "quaternion norm 0.5 is not 1"),
        (_corrupt(GOOD_TUM, 4, "1.2 2 0 0 0 0 0 0"), 4, "quaternion norm 0 is not 1"),
        (_corrupt(GOOD_TUM, 4, "1.05 2 0 0 0 0 0 1"), 4, "is before the previous row's 1.100000000 s (line 3)"),
        (GOOD_TUM + ["1.0 0 0 0 0 0 0 1", "1.1 1 0 0 0 0 0 1"], 6, "two runs concatenated"),
        ([ln.replace("1.", "140371527326214297", 1) if not ln.startswith("#") else ln for ln in GOOD_TUM], 2,
         "nanoseconds, microseconds or milliseconds in a TUM file?"),
    ],
    ids=["empty", "header-only", "too-few-columns", "too-many-columns", "non-number", "nan", "inf",
         "bad-stamp", "non-unit-quaternion", "zero-quaternion", "decreasing", "concatenated-runs", "ns-as-seconds"],
)
def test_bad_tum_input_is_one_dataset_error_naming_file_and_row(tmp_path: Path, lines, row, fragment) -> None:
    path = tmp_path / "bad.txt"
    path.write_text("\n".join(lines) + ("\n" if lines else ""))
    with pytest.raises(DatasetError) as err:
        read_tum(path)
    msg = str(err.value)
    assert "\n" not in msg and fragment in msg
    assert msg.startswith(f"{path}:{row}: " if row else f"{path}: ")
    assert err.value.row == row


def test_a_duplicate_tum_stamp_is_dropped_by_default_or_refused_on_request(tmp_path: Path, caplog) -> None:
    path = tmp_path / "dup.txt"
    path.write_text("\n".join(_corrupt(GOOD_TUM, 4, "1.1 9 0 0 0 0 0 1")) + "\n")
    with caplog.at_level(logging.WARNING, logger="vio"):
        traj = read_tum(path)
    assert len(traj) == 3 and traj.p_W_X[1, 0] == 1.0  # the first pose of 1.1 s is kept
    assert any("dropped 1 row(s)" in r.getMessage() and "lines 4" in r.getMessage() for r in caplog.records)
    with pytest.raises(DatasetError, match=rf"^{path}:4: duplicate timestamp 1.100000000 s \(same as line 3\)$"):
        read_tum(path, duplicates=DuplicatePolicy.ERROR)


def test_a_slightly_non_unit_quaternion_is_normalised_with_one_warning(tmp_path: Path, caplog) -> None:
    path = tmp_path / "q.txt"
    path.write_text("\n".join(_corrupt(GOOD_TUM, 3, "1.1 1 0 0 0 0 0 1.001")) + "\n")
    with caplog.at_level(logging.WARNING, logger="vio"):
        traj = read_tum(path)
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "1 quaternion(s) off unit norm by up to 1.0e-03 (first at line 3)" in warnings[0]
    np.testing.assert_allclose(traj.R_W_X[1], np.eye(3), atol=1e-15)
    caplog.clear()
    path.write_text("\n".join(_corrupt(GOOD_TUM, 3, "1.1 1 0 0 0 0 0 1.0000001")) + "\n")
    with caplog.at_level(logging.WARNING, logger="vio"):
        read_tum(path)
    assert not caplog.records


def test_writers_refuse_nan_poses_and_leave_no_file(tmp_path: Path) -> None:
    traj = _random_traj(5, seed=9)
    p = np.array(traj.p_W_X)
    p[3, 1] = np.nan
    bad = Trajectory(traj.t_ns, p, traj.R_W_X)
    for writer, name in ((write_tum, "a.txt"), (write_euroc_csv, "a.csv"), (write_kitti, "k.txt")):
        with pytest.raises(VioError, match="pose 3 .* NaN or inf"):
            writer(tmp_path / name, bad)
    assert not list(tmp_path.iterdir())


def test_a_missing_file_is_one_dataset_error(tmp_path: Path) -> None:
    for reader in (read_tum, read_euroc_csv, read_kitti, read_trajectory):
        with pytest.raises(DatasetError, match="file not found"):
            reader(tmp_path / "nope.txt")


def _euroc_lines() -> list[str]:
    return (REF / "V1_02_groundtruth_euroc.csv").read_text().splitlines()[:6]


@pytest.mark.parametrize(
    "edit, row, fragment",
    [
        (lambda ls: _corrupt(ls, 3, ls[2].replace("1403715524912143104", "1403715524912.143104")), 3,
         "not an integer number of nanoseconds"),
        (lambda ls: _corrupt(ls, 4, ls[3] + ",1.0"), 4, "expected 8 or 17 columns, found 18"),
        (lambda ls: _corrupt(ls, 5, ls[4].replace(ls[4].split(",")[4], "NaN", 1)), 5, "NaN or inf"),
        (lambda ls: _corrupt(ls, 5, ls[3]), 5, "duplicate timestamp 1403715524917143040 ns (same as line 4)"),
        (lambda ls: ls + ls[1:3], 7, "is before the previous row's"),
        (lambda ls: _corrupt(ls, 2, ",".join(ls[1].split(",")[:4] + ["0.5", "0.5", "0.5", "0.1"] + ls[1].split(",")[8:])),
         2, "quaternion norm"),
    ],
    ids=["float-stamp", "column-count", "nan", "duplicate", "concatenated", "non-unit-quaternion"],
)
def test_bad_euroc_csv_is_one_dataset_error_naming_file_and_row(tmp_path: Path, edit, row, fragment) -> None:
    lines = edit(_euroc_lines())
    assert lines != _euroc_lines()
    path = tmp_path / "data.csv"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as err:
        read_euroc_states(path, duplicates=DuplicatePolicy.ERROR) if "duplicate" in fragment else read_euroc_csv(path)
    assert str(err.value).startswith(f"{path}:{row}: ") and fragment in str(err.value)


def test_a_crlf_copy_of_the_euroc_ground_truth_parses_identically(tmp_path: Path) -> None:
    lines = _euroc_lines()
    (tmp_path / "crlf.csv").write_bytes(("\r\n".join(lines) + "\r\n").encode())
    (tmp_path / "lf.csv").write_text("\n".join(lines) + "\n")
    a, b = read_euroc_states(tmp_path / "lf.csv"), read_euroc_states(tmp_path / "crlf.csv")
    np.testing.assert_array_equal(a[0].t_ns, b[0].t_ns)
    np.testing.assert_array_equal(a[3], b[3])


def test_bad_kitti_rotations_and_times_are_dataset_errors(tmp_path: Path) -> None:
    src = (REF / "kitti00_orb.txt").read_text().splitlines()[:5]
    path = tmp_path / "k.txt"
    vals = src[2].split()
    vals[0] = "-" + vals[0]  # a reflection: det < 0
    path.write_text("\n".join(_corrupt(src, 3, " ".join(vals))) + "\n")
    with pytest.raises(DatasetError, match=rf"^{path}:3: rotation is not orthonormal"):
        read_kitti(path)
    path.write_text("\n".join(src) + "\n")
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.2\n")
    with pytest.raises(DatasetError, match="has 3 timestamps but .* has 5 poses"):
        read_kitti(path, times=tmp_path / "times.txt")
    (tmp_path / "times.txt").write_text("0.0\n0.1\n0.3\n0.2\n0.4\n")
    with pytest.raises(DatasetError, match=rf"^{tmp_path / 'times.txt'}:4: timestamp 0.200000000 s is before"):
        read_kitti(path, times=tmp_path / "times.txt")
    with pytest.raises(DatasetError, match="only applies to KITTI"):
        read_trajectory(REF / "V1_01_openvins_tum.txt", times=tmp_path / "times.txt")


def test_slightly_off_kitti_rotations_are_re_orthonormalised_with_a_warning(tmp_path: Path, caplog) -> None:
    path = tmp_path / "k.txt"
    path.write_text("1.0001 0 0 1  0 1 0 2  0 0 1 3\n1 0 0 4  0 1 0 5  0 0 1 6\n")
    with caplog.at_level(logging.WARNING, logger="vio"):
        traj = read_kitti(path)
    assert any("re-orthonormalised" in r.getMessage() for r in caplog.records)
    R = traj.R_W_X[0]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(traj.p_W_X, [[1, 2, 3], [4, 5, 6]])


@pytest.mark.parametrize(
    "name, text, fmt",
    [
        ("a.txt", "1403715273.262142976 0 0 0 0 0 0 1\n", TrajectoryFormat.TUM),
        ("a.csv", "1.5,0,0,0,0,0,0,1\n", TrajectoryFormat.TUM),
        ("a.csv", "#timestamp [ns],x,y,z,qw,qx,qy,qz\n1403715273262142976,0,0,0,1,0,0,0\n", TrajectoryFormat.EUROC),
        ("a.txt", "1403715273262142976 0 0 0 0 0 0 1\n", TrajectoryFormat.TUM),
        ("a.txt", "1403715273262142976,0,0,0,1,0,0,0\n", TrajectoryFormat.EUROC),
        ("a.csv", "12,0,0,0,1,0,0,0\n", TrajectoryFormat.EUROC),
        ("a.txt", "1403715273262142976 0 0 0 1 0 0 0 0 0 0 0 0 0 0 0 0\n", TrajectoryFormat.EUROC),
        ("a.txt", "1 0 0 0 0 1 0 0 0 0 1 0\n", TrajectoryFormat.KITTI),
    ],
)
def test_format_detection_uses_columns_header_and_stamp_type(tmp_path: Path, name, text, fmt) -> None:
    (tmp_path / name).write_text(text)
    assert detect_format(tmp_path / name) is fmt


def test_an_undetectable_format_names_the_row_and_the_expected_layouts(tmp_path: Path) -> None:
    path = tmp_path / "x.txt"
    path.write_text("# header\n\n1 2 3 4 5\n")
    with pytest.raises(DatasetError, match=rf"^{path}:3: cannot tell the trajectory format from 5 columns"):
        read_trajectory(path)
    path.write_text("# only comments\n")
    with pytest.raises(DatasetError, match="empty"):
        detect_format(path)


def test_reading_never_modifies_the_source_file(tmp_path: Path) -> None:
    src = tmp_path / "copy.csv"
    shutil.copy(REF / "V1_02_groundtruth_euroc.csv", src)
    before = src.read_bytes()
    read_trajectory(src)
    assert src.read_bytes() == before


# ----------------------------------------------------------------------------- vectorised reading


def _hard_decimals(rng: np.random.Generator, n: int) -> list[str]:
    """Decimal strings float() must round carefully: near-midpoints, ties, 15-19 digits, exponents, zeros."""
    from decimal import Decimal, getcontext

    getcontext().prec = 60
    out = []
    x = rng.normal(0, 1, n) * 10.0 ** rng.integers(-12, 12, n)
    for v in x.tolist():
        mid = (Decimal(v) + Decimal(np.nextafter(v, np.inf))) / 2  # exactly between two doubles
        digits = int(rng.integers(15, 20))
        out.append(f"{mid:.{digits}e}")  # rounded: just above or below the midpoint
        out.append(format(mid.normalize(), "f")[:22])
        out.append(repr(v))
    for m in (9007199254740993, 18014398509481986, 2**62 + 1):  # ties of the integer and the 2**54 grid
        out += [str(m), f"{m}.0", f"-{m}.00", f"{m}e-1"]
    out += ["0", "-0", "-0.0", "+.5", "5.", "1e5", "1E+05", "-2.5e-3", "0.000000000000000000000013458",
            "1.5e-30", "123456789012345678901234567890", "7e300", "0.1", "0.30000000000000004"]
    return out


def test_the_vectorised_reader_gives_exactly_the_doubles_of_float(tmp_path: Path) -> None:
    from vio.datasets.table import float_columns

    tokens = _hard_decimals(np.random.default_rng(3), 3000)
    tokens += ["1"] * (-len(tokens) % 6)
    path = tmp_path / "hard.csv"
    rows = [tokens[i:i + 6] for i in range(0, len(tokens), 6)]
    path.write_text("# a, b, c, d, e, f\n" + "".join(",".join(r) + "\n" for r in rows))
    table = read_table(path, 6)
    assert table.scan is not None  # the fast path ran
    got = float_columns(table, slice(0, 6))
    want = np.array([[float(t) for t in r] for r in rows])
    assert np.array_equal(got.view(np.int64), want.view(np.int64))  # bit for bit, signed zeros included
    assert table.rows[1] == rows[1] and list(table.line_numbers[:2]) == [2, 3]


def test_the_vectorised_reader_and_the_row_reader_agree_on_stamps_and_lines(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    t = np.sort(rng.integers(-(2**62), 2**62, 500, dtype=np.int64))
    stamps = [ns_to_seconds_str(s) for s in t.tolist()]
    body = "".join(f"{s} 1 2 3 0 0 0 1\n" for s in stamps)
    fast = tmp_path / "fast.txt"
    fast.write_text("# tum\n\n" + body.replace("\n", "\r\n", 10))
    slow = tmp_path / "slow.txt"  # a comment between rows sends the whole file to the row reader
    slow.write_text("# tum\n\n" + body.replace("\n", "\r\n", 10) + "# trailing note\n")
    a, b = read_table(fast, 8), read_table(slow, 8)
    assert a.scan is not None and b.scan is None
    np.testing.assert_array_equal(a.line_numbers, b.line_numbers)
    np.testing.assert_array_equal(read_tum(fast).t_ns, t)
    np.testing.assert_array_equal(read_tum(slow).t_ns, t)
    more = tmp_path / "more.txt"  # stamps with more than 9 decimals or exponents are rounded as before
    more.write_text("1.0000000005 1 2 3 0 0 0 1\n1.0000000015 1 2 3 0 0 0 1\n1.5e1 1 2 3 0 0 0 1\n")
    np.testing.assert_array_equal(read_tum(more).t_ns, [1_000_000_000, 1_000_000_002, 15_000_000_000])


@pytest.mark.parametrize(
    "row, fragment",
    [
        ("1.0 1 2 3 0 0 0 1e", "not a number: '1e'"),
        ("1.0 1 2 3 0 0 . 1", "not a number: '.'"),
        ("1.0 1 2 3 0 0 1.2.3 1", "not a number: '1.2.3'"),
        ("1.0 1 2 3 0 0 5-3 1", "not a number: '5-3'"),
        ("1.0 1 2 3 0 0 5- 1", "not a number: '5-'"),
        ("1.0 1 2 3 0 0 --5 1", "not a number: '--5'"),
        ("1.0 1 2 3 0 0 1e5e3 1", "not a number: '1e5e3'"),
        ("1.0 1 2 3 0 0 1e- 1", "not a number: '1e-'"),
        ("1.0 1 2 3 0 0 - 1", "not a number: '-'"),
        ("1.0 1 2 3 0 0 nan 1", "NaN or inf"),
        ("1.0 1 2 3 0 0 1e999 1", "NaN or inf"),
        ("1.0 1 2 3 0 0 0", "expected 8 columns, found 7"),
    ],
)
def test_malformed_numbers_in_a_plain_file_name_their_line(tmp_path: Path, row: str, fragment: str) -> None:
    path = tmp_path / "t.txt"
    path.write_text("# t x y z qx qy qz qw\n0.5 1 2 3 0 0 0 1\n" + row + "\n2.0 1 2 3 0 0 0 1\n")
    with pytest.raises(DatasetError, match=rf"^{path}:3: .*{re.escape(fragment)}"):
        read_tum(path)


def test_every_layout_of_the_same_numbers_reads_to_the_same_bits_and_lines(tmp_path: Path) -> None:
    """Single blanks, tabs or commas (the common layout, scanned in one pass), runs of blanks, ", ",
    leading and trailing blanks, CRLF and blank lines (the general scan) and a comment between rows
    (the row reader) give the same doubles, stamps and line numbers."""
    from vio.datasets.table import float_columns, seconds_column_ns

    rng = np.random.default_rng(21)
    tokens = _hard_decimals(rng, 400)
    tokens += ["1"] * (-len(tokens) % 7)
    rows = [tokens[i:i + 7] for i in range(0, len(tokens), 7)]
    stamps = [ns_to_seconds_str(1_400_000_000_000_000_000 + 10_000_000 * i) for i in range(len(rows))]
    lines = [[s, *r] for s, r in zip(stamps, rows)]
    layouts = {
        "blank": "\n".join(" ".join(r) for r in lines) + "\n",
        "tab": "\n".join("\t".join(r) for r in lines),  # no final newline
        "comma": "\n".join(",".join(r) for r in lines) + "\n",
        "crlf": "\r\n".join(" ".join(r) for r in lines) + "\r\n",
        "runs": "\n".join("  ".join(r) for r in lines) + "\n",
        "comma_blank": "\n".join(", ".join(r) for r in lines) + "\n",
        "padded": "\n".join(" " + " ".join(r) + " " for r in lines) + "\n",
        "blank_lines": "\n\n".join(" ".join(r) for r in lines) + "\n",
        "comment": "\n".join(" ".join(r) for r in lines[:3]) + "\n# note\n" + "\n".join(" ".join(r) for r in lines[3:]),
    }
    want = np.array([[float(t) for t in r] for r in lines])
    results = {}
    for name, body in layouts.items():
        path = tmp_path / f"{name}.txt"
        path.write_bytes(("# t x y z a b c\n" + body).encode())
        table = read_table(path, 8)
        assert (table.scan is None) == (name == "comment"), name
        got = float_columns(table, slice(0, 8))
        assert np.array_equal(got.view(np.int64), want.view(np.int64)), name
        assert table.rows[2] == lines[2], name
        results[name] = (table.line_numbers, seconds_column_ns(table, 0))
    for name in ("tab", "comma", "crlf", "runs", "comma_blank", "padded"):
        np.testing.assert_array_equal(results[name][0], results["blank"][0])
    np.testing.assert_array_equal(results["blank_lines"][0], 2 + 2 * np.arange(len(lines)))
    for name, (_, t) in results.items():
        np.testing.assert_array_equal(t, 1_400_000_000_000_000_000 + 10_000_000 * np.arange(len(lines)), err_msg=name)
