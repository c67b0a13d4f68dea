"""EuRoC reader behaviour: layout resolution, lazy images, IMU batches, ground truth sources."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import vio.datasets.euroc as euroc
from vio.datasets.euroc import open_euroc
from vio.datasets.info import gt_coverage, summarize
from vio.datasets.sensor_yaml import write_generic_yaml
from vio.datasets.trajectory_io import read_euroc_csv, read_tum, write_euroc_csv
from vio.errors import DatasetError, VioError


def test_root_and_root_mav0_open_the_same_sequence(tiny_euroc: Path) -> None:
    a, b = open_euroc(tiny_euroc), open_euroc(tiny_euroc / "mav0")
    assert a.root == b.root == tiny_euroc
    np.testing.assert_array_equal(a.frame_t_ns, b.frame_t_ns)
    assert len(a) == 10


def test_opening_decodes_no_image_and_frame_decodes_exactly_two(tiny_euroc: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import cv2

    calls: list[int] = []
    real = cv2.imdecode

    def counting(buf, flags):  # type: ignore[no-untyped-def]
        calls.append(1)
        return real(buf, flags)

    monkeypatch.setattr(cv2, "imdecode", counting)
    seq = open_euroc(tiny_euroc)
    assert calls == []
    f = seq.frame(3)
    assert len(calls) == 2
    assert f.index == 3 and f.t_ns == seq.frame_t_ns[3]
    assert f.left.shape == f.right.shape == (480, 752) and f.left.dtype == np.uint8
    assert not np.array_equal(f.left, f.right)


def test_images_are_associated_by_timestamp_file_names(tiny_euroc: Path) -> None:
    seq = open_euroc(tiny_euroc)
    for cam in (0, 1):
        for i in range(len(seq)):
            p = seq.image_path(cam, i)
            assert p.parent == tiny_euroc / "mav0" / f"cam{cam}" / "data"
            assert p.stem == str(seq.frame_t_ns[i])
    with pytest.raises(VioError):
        seq.image_path(2, 0)
    with pytest.raises(VioError, match="out of range"):
        seq.frame(10)


def test_the_sequence_is_immutable(tiny_euroc: Path) -> None:
    seq = open_euroc(tiny_euroc)
    with pytest.raises(ValueError):
        seq.frame_t_ns[0] = 0
    with pytest.raises(ValueError):
        seq.imu.acc_m_s2[0, 0] = 0.0
    with pytest.raises(AttributeError):
        seq.root = Path("/")  # type: ignore[misc]


def test_frames_select_a_time_span(tiny_euroc: Path) -> None:
    seq = open_euroc(tiny_euroc)
    assert list(seq.index_range()) == list(range(10))
    assert list(seq.index_range(0.1, 0.1)) == [2, 3, 4]  # 20 Hz: +0.10 .. +0.20 s, ends included
    assert list(seq.index_range(0.3)) == [6, 7, 8, 9]
    assert [f.index for f in seq.frames(0.4)] == [8, 9]
    sub = seq.subset_span(0.1, 0.1)
    assert len(sub) == 3 and sub.frame_t_ns[0] == seq.frame_t_ns[2]
    assert sub.image_path(1, 0) == seq.image_path(1, 2)
    np.testing.assert_array_equal(sub.frame(0).left, seq.frame(2).left)
    with pytest.raises(VioError, match="no frames"):
        seq.subset_span(5.0, 1.0)


def test_frames_with_imu_cover_each_interval_exactly(tiny_euroc: Path) -> None:
    seq = open_euroc(tiny_euroc)
    pairs = list(seq.frames_with_imu())
    assert len(pairs) == 10 and pairs[0][1] is None
    for (prev, _), (frame, batch) in zip(pairs, pairs[1:]):
        assert batch is not None
        assert batch.t_ns[0] == prev.t_ns and batch.t_ns[-1] == frame.t_ns
        inner = seq.imu.t_ns[(seq.imu.t_ns > prev.t_ns) & (seq.imu.t_ns < frame.t_ns)]
        np.testing.assert_array_equal(batch.t_ns[1:-1], inner)
        assert 9 <= len(inner) <= 11  # 200 Hz over 50 ms
    # a span starting later: its first frame has no batch
    later = list(seq.frames_with_imu(0.2))
    assert later[0][0].index == 4 and later[0][1] is None and later[1][1] is not None


def _gt_folder(tiny: Path, shared: Path, name: str, T_BS: np.ndarray, cols: int = 17) -> tuple[Path, np.ndarray]:
    """Write the real V1_01 ground truth (seen from a sensor S with T_B_S = T_BS) into mav0/<name>."""
    traj_B = read_tum(shared / "reference_trajectories" / "V1_01_groundtruth_tum.txt")
    traj_S = traj_B.with_frame(T_BS, "S")  # T_W_S = T_W_B @ T_B_S
    folder = tiny / "mav0" / name
    folder.mkdir(exist_ok=True)
    n = len(traj_S)
    extra = [np.zeros((n, 3))] * 3 if cols == 17 else [None] * 3
    write_euroc_csv(folder / "data.csv", traj_S, *extra)
    write_generic_yaml(folder / "sensor.yaml", "visual-inertial", T_BS, "test ground truth")
    return folder, traj_B.p_W_X


def _some_T() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix()
    T[:3, 3] = [0.1, -0.05, 0.2]
    return T


@pytest.mark.parametrize("name, cols", [("state_groundtruth_estimate0", 17), ("vicon0", 8)])
def test_ground_truth_is_returned_in_the_body_frame_using_its_T_BS(
    name: str, cols: int, tiny_euroc: Path, shared_data: Path
) -> None:
    if name == "vicon0":
        shutil.rmtree(tiny_euroc / "mav0" / "state_groundtruth_estimate0", ignore_errors=True)
    T_BS = _some_T()
    folder, p_B = _gt_folder(tiny_euroc, shared_data, name, T_BS, cols)
    seq = open_euroc(tiny_euroc)
    assert seq.ground_truth is not None and seq.ground_truth.frame == "B"
    assert seq.ground_truth_source == folder / "data.csv"
    p_S = read_euroc_csv(folder / "data.csv").p_W_X  # the file holds the sensor's poses, not the body's
    assert np.abs(p_S - p_B).max() > 0.05
    np.testing.assert_allclose(seq.ground_truth.p_W_X, p_B, atol=1e-5)


def test_state_groundtruth_is_preferred_over_vicon(tiny_euroc: Path, shared_data: Path) -> None:
    _gt_folder(tiny_euroc, shared_data, "vicon0", _some_T(), 8)
    folder, p_B = _gt_folder(tiny_euroc, shared_data, "state_groundtruth_estimate0", np.eye(4), 17)
    seq = open_euroc(tiny_euroc)
    assert seq.ground_truth_source == folder / "data.csv"


def test_a_tum_file_overrides_the_folder_ground_truth(tiny_euroc: Path, shared_data: Path) -> None:
    _gt_folder(tiny_euroc, shared_data, "state_groundtruth_estimate0", _some_T(), 17)
    tum = shared_data / "reference_trajectories" / "V1_01_groundtruth_tum.txt"
    seq = open_euroc(tiny_euroc, gt_tum=tum)
    assert seq.ground_truth_source == tum
    np.testing.assert_array_equal(seq.ground_truth.p_W_X, read_tum(tum).p_W_X)
    with pytest.raises(DatasetError, match="ground-truth TUM file not found"):
        open_euroc(tiny_euroc, gt_tum=tiny_euroc / "nope.txt")


def test_no_ground_truth_gives_none_and_leica_alone_is_reported(tiny_euroc: Path) -> None:
    seq = open_euroc(tiny_euroc)
    assert seq.ground_truth is None and seq.ground_truth_source is None
    (tiny_euroc / "mav0" / "leica0").mkdir()
    (tiny_euroc / "mav0" / "leica0" / "data.csv").write_text("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m]\n1,0,0,0\n")
    seq = open_euroc(tiny_euroc)
    assert seq.ground_truth is None
    assert any("leica0" in w and "position-only" in w for w in seq.warnings)


def test_ground_truth_not_overlapping_the_frames_is_a_warning(tiny_euroc: Path, shared_data: Path) -> None:
    tum = shared_data / "reference_trajectories" / "V1_02_estimate_tum.txt"
    seq = open_euroc(tiny_euroc, gt_tum=tum)
    assert any("does not overlap the frames" in w for w in seq.warnings)
    assert summarize(seq)["ground_truth"]["coverage"]["span_pct"] == 0.0


def test_gt_coverage_counts_span_and_matched_frames() -> None:
    frames = np.arange(0, 100, 10, dtype=np.int64) * 10_000_000  # 0 .. 0.9 s every 0.1 s
    gt = np.arange(0, 50, 1, dtype=np.int64) * 10_000_000  # 0 .. 0.49 s every 10 ms
    cov = gt_coverage(frames, gt)
    assert cov["tolerance_s"] == pytest.approx(0.02)
    assert cov["frames_matched"] == 6 and cov["frames_pct"] == 60.0  # 0.5 s is 10 ms from the last pose
    assert cov["span_pct"] == pytest.approx(100 * 0.49 / 0.9, abs=1e-3)
    assert gt_coverage(frames, gt[:0])["span_pct"] == 0.0


def test_summary_is_json_serialisable(tiny_euroc: Path, shared_data: Path) -> None:
    seq = open_euroc(tiny_euroc, gt_tum=shared_data / "reference_trajectories" / "V1_01_groundtruth_tum.txt")
    s = json.loads(json.dumps(summarize(seq)))
    assert s["frames"]["paired"] == 10
    assert s["ground_truth"]["coverage"]["frames_pct"] == 100.0


def test_the_placeholder_check_only_applies_to_missing_paths(tmp_path: Path, tiny_euroc: Path) -> None:
    real = tmp_path / "PATH_TO_DATASET"
    shutil.copytree(tiny_euroc, real)
    assert len(open_euroc(real)) == 10
    for text in ("$DATASET/V1_01", "${EUROC}/V1_01", "<path to euroc>", "%DATA%/x"):
        with pytest.raises(DatasetError, match="unexpanded placeholder"):
            open_euroc(text)


def test_png_structure_check_accepts_real_images_and_refuses_a_truncated_one(v101_head: Path, tmp_path: Path) -> None:
    src = next((v101_head / "mav0" / "cam0" / "data").iterdir())
    assert euroc.load_gray_image(src, (752, 480)).shape == (480, 752)
    cut = tmp_path / src.name
    cut.write_bytes(src.read_bytes()[:-20])  # IEND chunk cut off: libpng alone might still decode it
    with pytest.raises(DatasetError, match=rf"{cut.name}: truncated PNG"):
        euroc.load_gray_image(cut, (752, 480))


def test_a_non_identity_imu_extrinsic_re_expresses_cameras_in_the_imu_frame(tiny_euroc: Path) -> None:
    from vio.datasets.sensor_yaml import read_camera_yaml, read_imu_yaml, write_camera_yaml, write_imu_yaml
    import dataclasses

    clean = open_euroc(tiny_euroc)
    mav = tiny_euroc / "mav0"
    T_B_I = _some_T()  # the EuRoC "body" is now some other frame; the IMU sits at T_B_I in it
    noise = read_imu_yaml(mav / "imu0" / "sensor.yaml")
    write_imu_yaml(mav / "imu0" / "sensor.yaml", dataclasses.replace(noise, T_B_S=T_B_I))
    for k in (0, 1):
        cam = read_camera_yaml(mav / f"cam{k}" / "sensor.yaml")
        write_camera_yaml(mav / f"cam{k}" / "sensor.yaml", dataclasses.replace(cam, T_B_C=T_B_I @ cam.T_B_C))
    assert not np.allclose(read_camera_yaml(mav / "cam0" / "sensor.yaml").T_B_C, clean.rig.left.T_B_C)
    seq = open_euroc(tiny_euroc)
    assert any("re-expressed in the IMU frame" in w for w in seq.warnings)
    np.testing.assert_allclose(seq.rig.left.T_B_C, clean.rig.left.T_B_C, atol=1e-12)
    np.testing.assert_allclose(seq.rig.right.T_B_C, clean.rig.right.T_B_C, atol=1e-12)
    np.testing.assert_array_equal(seq.imu_noise.T_B_S, np.eye(4))
    assert seq.rig.baseline_m == pytest.approx(clean.rig.baseline_m, abs=1e-12)


def test_sensor_yaml_files_rewritten_by_our_writers_open_identically(tiny_euroc: Path) -> None:
    from vio.datasets.sensor_yaml import read_camera_yaml, read_imu_yaml, write_camera_yaml, write_imu_yaml

    clean = open_euroc(tiny_euroc)
    mav = tiny_euroc / "mav0"
    for k in (0, 1):
        p = mav / f"cam{k}" / "sensor.yaml"
        write_camera_yaml(p, read_camera_yaml(p), f"rewritten cam{k}")
    write_imu_yaml(mav / "imu0" / "sensor.yaml", read_imu_yaml(mav / "imu0" / "sensor.yaml"), "rewritten")
    seq = open_euroc(tiny_euroc)
    for a, b in ((seq.rig.left, clean.rig.left), (seq.rig.right, clean.rig.right)):
        assert (a.fx, a.fy, a.cx, a.cy, a.distortion, a.rate_hz) == (b.fx, b.fy, b.cx, b.cy, b.distortion, b.rate_hz)
        np.testing.assert_array_equal(a.T_B_C, b.T_B_C)
    assert seq.imu_noise.gyro_random_walk == clean.imu_noise.gyro_random_walk


@pytest.mark.parametrize("gt_T, imu_T", [(False, False), (True, False), (True, True), (None, False)])
def test_the_ground_truth_alone_equals_the_whole_readers(gt_T: bool | None, imu_T: bool, tiny_euroc: Path,
                                                         shared_data: Path) -> None:
    """``read_ground_truth`` (what ``vio eval RUN_DIR`` uses) gives open_euroc's ground truth bit for bit."""
    from vio.datasets.groundtruth import read_ground_truth
    from vio.datasets.sensor_yaml import read_imu_yaml, write_imu_yaml
    import dataclasses

    mav = tiny_euroc / "mav0"
    if gt_T is not None:
        _gt_folder(tiny_euroc, shared_data, "state_groundtruth_estimate0", _some_T() if gt_T else np.eye(4), 17)
    if imu_T:  # the IMU is not the EuRoC body: the ground truth must be re-expressed in the IMU frame
        noise = read_imu_yaml(mav / "imu0" / "sensor.yaml")
        write_imu_yaml(mav / "imu0" / "sensor.yaml", dataclasses.replace(noise, T_B_S=np.linalg.inv(_some_T())))
    whole = open_euroc(tiny_euroc).ground_truth
    alone = read_ground_truth(mav)
    if gt_T is None:
        assert whole is None and alone is None
        return
    assert alone is not None and alone.frame == whole.frame == "B"
    np.testing.assert_array_equal(alone.t_ns, whole.t_ns)
    np.testing.assert_array_equal(alone.p_W_X, whole.p_W_X)
    np.testing.assert_array_equal(alone.R_W_X, whole.R_W_X)
    if imu_T:  # the re-expression in the IMU frame took effect
        T_gt = _some_T() if gt_T else np.eye(4)
        body = read_euroc_csv(mav / "state_groundtruth_estimate0" / "data.csv").with_frame(np.linalg.inv(T_gt), "B")
        assert np.abs(alone.p_W_X - body.p_W_X).max() > 0.05
