"""The real EuRoC V1_01 head (40 stereo frames, standing drone, whole-flight IMU): reader and `vio info`."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main
from vio.datasets.euroc import EurocSequence, open_euroc
from vio.types import DistortionModel

T_B_C0 = [
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
]
T_B_C1 = [
    [0.0125552670891, -0.999755099723, 0.0182237714554, -0.0198435579556],
    [0.999598781151, 0.0130119051815, 0.0251588363115, 0.0453689425024],
    [-0.0253898008918, 0.0179005838253, 0.999517347078, 0.00786212447038],
    [0.0, 0.0, 0.0, 1.0],
]
FIRST_T_NS = 1403715273262142976


@pytest.fixture(scope="module")
def head(v101_head: Path) -> EurocSequence:
    return open_euroc(v101_head)


@pytest.fixture(scope="module")
def gt_tum(shared_data: Path) -> Path:
    return shared_data / "reference_trajectories" / "V1_01_groundtruth_tum.txt"


def test_the_head_has_40_paired_frames_at_20_hz_and_no_warnings(head: EurocSequence) -> None:
    assert len(head) == 40
    assert head.frame_t_ns[0] == FIRST_T_NS
    assert head.frame_t_ns.dtype == np.int64
    assert head.duration_s == pytest.approx(1.95, abs=1e-6)
    assert np.all(np.abs(np.diff(head.frame_t_ns) - 50_000_000) < 1_000)
    assert head.warnings == []
    assert head.frame_gaps == ()
    assert len(head.unpaired_t_ns[0]) == len(head.unpaired_t_ns[1]) == 0


def test_the_calibration_is_exactly_the_yaml(head: EurocSequence) -> None:
    left, right = head.rig.left, head.rig.right
    assert (left.width, left.height) == (right.width, right.height) == (752, 480)
    assert (left.fx, left.fy, left.cx, left.cy) == (458.654, 457.296, 367.215, 248.375)
    assert (right.fx, right.fy, right.cx, right.cy) == (457.587, 456.134, 379.999, 255.238)
    assert left.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    assert right.distortion == (-0.28368365, 0.07451284, -0.00010473, -3.55590700e-05)
    assert left.distortion_model is right.distortion_model is DistortionModel.RADTAN
    assert left.rate_hz == right.rate_hz == 20.0
    np.testing.assert_array_equal(left.T_B_C, T_B_C0)
    np.testing.assert_array_equal(right.T_B_C, T_B_C1)
    assert head.rig.baseline_m == pytest.approx(0.110, abs=0.001)
    n = head.imu_noise
    assert (n.gyro_noise_density, n.gyro_random_walk, n.acc_noise_density, n.acc_random_walk, n.rate_hz) == (
        1.6968e-04, 1.9393e-05, 2.0e-3, 3.0e-3, 200.0)


def test_the_imu_is_the_whole_flight_at_200_hz_in_si_units(head: EurocSequence) -> None:
    imu = head.imu
    assert len(imu) == 29120
    assert (imu.t_ns[-1] - imu.t_ns[0]) * 1e-9 == pytest.approx(145.6, abs=0.1)
    assert head.imu_stats.rate_hz == pytest.approx(200.0, abs=0.01)
    assert head.imu_stats.gaps == () and head.imu_stats.duplicates == 0
    assert imu.t_ns[0] <= head.frame_t_ns[0] and imu.t_ns[-1] >= head.frame_t_ns[-1]
    at_rest = (imu.t_ns >= head.frame_t_ns[0]) & (imu.t_ns <= head.frame_t_ns[-1])
    acc = imu.acc_m_s2[at_rest].mean(axis=0)
    assert np.linalg.norm(acc) == pytest.approx(9.81, abs=0.2)
    assert np.argmax(np.abs(acc)) == 0  # EuRoC body x points up
    gyro = np.linalg.norm(imu.gyro_rad_s[at_rest], axis=1)
    assert gyro.mean() < 0.15 and gyro.max() < 0.5  # standing still (bias ~0.08) [rad/s]


def test_real_frames_decode_and_imu_batches_span_50_ms(head: EurocSequence) -> None:
    pairs = list(head.frames_with_imu(seconds=0.5))
    assert len(pairs) == 11
    for frame, batch in pairs[1:]:
        assert frame.left.shape == (480, 752) and frame.right.dtype == np.uint8
        assert batch is not None and batch.t_ns[-1] - batch.t_ns[0] == pytest.approx(50_000_000, abs=1_000)
    assert 20 < pairs[0][0].left.mean() < 235  # a real image, not blank


def test_vio_info_prints_the_summary(v101_head: Path, gt_tum: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(v101_head), "--gt", str(gt_tum)]) == 0
    out = capsys.readouterr().out
    for expected in (
        "40 stereo pairs",
        "752x480 px",
        "29120 samples",
        "145.595 s at 200.0026 Hz (nominal 200 Hz)",
        "fx 458.654  fy 457.296  cx 367.215  cy 248.375 px, radial-tangential",
        "baseline 0.1101 m",
        "position in body [-0.0216, -0.0647, +0.0098] m",
        "100.0% of the frame span, 40/40 frames",
        "dropped    none",
        "gaps       none",
        "warnings     none",
    ):
        assert expected in out, expected


def test_vio_info_json_has_counts_rates_calibration_and_coverage(v101_head: Path, gt_tum: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(v101_head / "mav0"), "--json", "--gt", str(gt_tum)]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"]["paired"] == 40 and s["frames"]["cam0"]["unpaired"] == 0
    assert s["image_size"] == [752, 480]
    assert s["imu"]["kept"] == 29120 and s["imu"]["nominal_rate_hz"] == 200.0
    assert s["calibration"]["baseline_m"] == pytest.approx(0.1101, abs=1e-4)
    assert s["calibration"]["cam1"]["intrinsics"]["cx"] == 379.999
    assert s["calibration"]["cam0"]["T_B_C"] == T_B_C0
    assert s["calibration"]["imu_noise"]["gyro_random_walk"] == 1.9393e-05
    assert s["ground_truth"]["coverage"]["frames_pct"] == 100.0
    assert s["ground_truth"]["poses"] == 2895
    assert s["warnings"] == []


def test_vio_info_without_ground_truth_says_so(v101_head: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["info", str(v101_head)]) == 0
    assert "ground truth none" in capsys.readouterr().out
