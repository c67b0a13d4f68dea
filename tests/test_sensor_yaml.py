"""sensor.yaml: reading EuRoC's real files, writing them back byte for byte, rejecting bad ones."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vio.datasets.sensor_yaml import (
    read_body_T_BS,
    read_camera_yaml,
    read_imu_yaml,
    read_sensor_yaml,
    write_body_yaml,
    write_camera_yaml,
    write_generic_yaml,
    write_imu_yaml,
)
from vio.errors import DatasetError
from vio.types import CameraModel, DistortionModel, ImuNoise

CAM0_T_BS = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])


@pytest.fixture
def cam0_yaml(v101_head: Path) -> Path:
    return v101_head / "mav0" / "cam0" / "sensor.yaml"


@pytest.fixture
def imu_yaml(v101_head: Path) -> Path:
    return v101_head / "mav0" / "imu0" / "sensor.yaml"


def test_plain_pyyaml_rejects_euroc_files_but_read_sensor_yaml_accepts_them(cam0_yaml: Path) -> None:
    with pytest.raises(yaml.YAMLError):
        yaml.safe_load(cam0_yaml.read_text())
    data = read_sensor_yaml(cam0_yaml)
    assert data["sensor_type"] == "camera"
    assert data["T_BS"].shape == (4, 4)
    np.testing.assert_array_equal(data["T_BS"], CAM0_T_BS)


def test_the_real_cam0_calibration_reads_exactly(cam0_yaml: Path) -> None:
    cam = read_camera_yaml(cam0_yaml)
    assert (cam.width, cam.height) == (752, 480)
    assert (cam.fx, cam.fy, cam.cx, cam.cy) == (458.654, 457.296, 367.215, 248.375)
    assert cam.distortion_model is DistortionModel.RADTAN
    assert cam.distortion == (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
    assert cam.rate_hz == 20.0
    np.testing.assert_array_equal(cam.T_B_C, CAM0_T_BS)


def test_the_real_imu_noise_reads_exactly(imu_yaml: Path) -> None:
    noise = read_imu_yaml(imu_yaml)
    assert noise.gyro_noise_density == 1.6968e-04
    assert noise.gyro_random_walk == 1.9393e-05
    assert noise.acc_noise_density == 2.0e-3
    assert noise.acc_random_walk == 3.0e-3
    assert noise.rate_hz == 200.0
    np.testing.assert_array_equal(noise.T_B_S, np.eye(4))


def test_ground_truth_and_body_files_read(v101_head: Path) -> None:
    np.testing.assert_array_equal(read_body_T_BS(v101_head / "mav0" / "state_groundtruth_estimate0" / "sensor.yaml"), np.eye(4))
    assert read_sensor_yaml(v101_head / "mav0" / "body.yaml") == {"comment": "Asctec Firefly MAV"}


def test_written_camera_yaml_is_byte_identical_to_euroc_cam0(cam0_yaml: Path, tmp_path: Path) -> None:
    out = tmp_path / "sensor.yaml"
    write_camera_yaml(out, read_camera_yaml(cam0_yaml), comment="VI-Sensor cam0 (MT9M034)")
    assert out.read_bytes() == cam0_yaml.read_bytes()


def test_written_imu_yaml_has_euroc_layout_and_round_trips(imu_yaml: Path, tmp_path: Path) -> None:
    noise = read_imu_yaml(imu_yaml)
    out = tmp_path / "sensor.yaml"
    write_imu_yaml(out, noise, comment="VI-Sensor IMU (ADIS16448)")
    ours, theirs = out.read_text().splitlines(), imu_yaml.read_text().splitlines()
    assert len(ours) == len(theirs)
    for a, b in zip(ours, theirs):  # same keys in the same order; numbers may be spelt differently
        assert a.split(":")[0] == b.split(":")[0]
    back = read_imu_yaml(out)
    for name in ("gyro_noise_density", "gyro_random_walk", "acc_noise_density", "acc_random_walk", "rate_hz"):
        assert getattr(back, name) == getattr(noise, name)


def _cv_read(path: Path) -> cv2.FileStorage:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened()
    return fs


@pytest.mark.parametrize("model", list(DistortionModel))
def test_written_camera_yaml_parses_with_opencv_filestorage_like_kimera_and_openvins(model: DistortionModel, tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3) * 0.1
    dist = (0.0, 0.0, 0.0, 0.0) if model is DistortionModel.NONE else tuple(rng.normal(size=4) * 1e-5)
    cam = CameraModel(640, 400, 300.5, 301.25, 320.0, 200.0, model, dist, T, rate_hz=30.0)
    out = tmp_path / "sensor.yaml"
    write_camera_yaml(out, cam, comment="synthetic: cam0 # test")
    fs = _cv_read(out)
    data = fs.getNode("T_BS").getNode("data")
    np.testing.assert_array_equal([data.at(i).real() for i in range(16)], T.ravel())
    assert [fs.getNode("intrinsics").at(i).real() for i in range(4)] == [300.5, 301.25, 320.0, 200.0]
    assert [fs.getNode("distortion_coefficients").at(i).real() for i in range(4)] == list(dist)
    assert fs.getNode("distortion_model").string() == model.value
    assert fs.getNode("comment").string() == "synthetic: cam0 # test"
    assert [int(fs.getNode("resolution").at(i).real()) for i in range(2)] == [640, 400]
    back = read_camera_yaml(out)
    assert back.distortion_model is model and back.distortion == cam.distortion and back.rate_hz == 30.0
    np.testing.assert_array_equal(back.T_B_C, T)


def test_written_imu_and_generic_yaml_parse_with_opencv(tmp_path: Path) -> None:
    noise = ImuNoise(1e-5, 2.5e-6, 3e-3, 4e-4, rate_hz=400.0)
    write_imu_yaml(tmp_path / "imu.yaml", noise)
    fs = _cv_read(tmp_path / "imu.yaml")
    assert fs.getNode("gyroscope_noise_density").real() == 1e-5
    assert fs.getNode("accelerometer_random_walk").real() == 4e-4
    assert fs.getNode("rate_hz").real() == 400.0
    assert read_imu_yaml(tmp_path / "imu.yaml").gyro_noise_density == 1e-5
    T = np.eye(4)
    T[:3, 3] = [0.1, -0.2, 0.3]
    write_generic_yaml(tmp_path / "gt.yaml", "visual-inertial", T, "ground truth")
    fs = _cv_read(tmp_path / "gt.yaml")
    assert fs.getNode("sensor_type").string() == "visual-inertial"
    np.testing.assert_array_equal(read_body_T_BS(tmp_path / "gt.yaml"), T)
    write_body_yaml(tmp_path / "body.yaml", "Asctec Firefly MAV")
    assert (tmp_path / "body.yaml").read_text() == "%YAML:1.0\ncomment: Asctec Firefly MAV\n"


def test_opencv_matrix_tags_written_by_filestorage_are_read(cam0_yaml: Path, tmp_path: Path) -> None:
    out = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_WRITE)
    fs.write("sensor_type", "camera")
    fs.write("T_BS", CAM0_T_BS)
    fs.release()
    text = out.read_text()
    assert "!!opencv-matrix" in text and text.startswith("%YAML")
    np.testing.assert_array_equal(read_body_T_BS(out), CAM0_T_BS)


def test_floats_without_a_decimal_point_are_numbers(tmp_path: Path, imu_yaml: Path) -> None:
    text = imu_yaml.read_text().replace("1.6968e-04", "1e-4")
    assert "gyroscope_noise_density: 1e-4" in text
    assert isinstance(yaml.safe_load(text.replace("%YAML:1.0", ""))["gyroscope_noise_density"], str)
    (tmp_path / "sensor.yaml").write_text(text)
    assert read_imu_yaml(tmp_path / "sensor.yaml").gyro_noise_density == 1e-4


def test_crlf_sensor_yaml_reads_identically(cam0_yaml: Path, tmp_path: Path) -> None:
    crlf = tmp_path / "sensor.yaml"
    crlf.write_bytes(cam0_yaml.read_bytes().replace(b"\n", b"\r\n"))
    assert b"\r\n" in crlf.read_bytes()
    a, b = read_camera_yaml(cam0_yaml), read_camera_yaml(crlf)
    assert a.distortion == b.distortion and a.K.tolist() == b.K.tolist()
    np.testing.assert_array_equal(a.T_B_C, b.T_B_C)


# ----------------------------------------------------------------------------- bad files

ROT_BAD = "data: [2.0, 0.0, 0.0, 0.0,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]"

CAMERA_CORRUPTIONS = {
    # name: (old text, new text, expected message fragment, expected row or None)
    "unclosed_bracket": ("resolution: [752, 480]", "resolution: [752, 480", "malformed sensor.yaml", 18),
    "missing_intrinsics": ("intrinsics: [458.654, 457.296, 367.215, 248.375] #fu, fv, cu, cv\n", "", "missing key 'intrinsics'", None),
    "three_intrinsics": ("[458.654, 457.296, 367.215, 248.375]", "[458.654, 457.296, 367.215]", "intrinsics: expected a list of 4", 19),
    "text_intrinsic": ("[458.654, 457.296,", "[458.654, abc,", "intrinsics: expected numbers", 19),
    "negative_focal": ("[458.654, 457.296,", "[-458.654, 457.296,", "focal lengths must be positive", 19),
    "principal_point_outside": ("367.215, 248.375]", "967.215, 248.375]", "principal point", 19),
    "bad_resolution": ("resolution: [752, 480]", "resolution: [752]", "resolution: expected [width, height]", 17),
    "float_resolution": ("resolution: [752, 480]", "resolution: [752.5, 480]", "resolution: expected [width, height]", 17),
    "unknown_distortion": ("radial-tangential", "kannala-brandt-9", "distortion_model 'kannala-brandt-9' is not supported", 20),
    "three_coefficients": ("[-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]", "[-0.28340811, 0.07395907, 0.00019359]",
                           "distortion_coefficients: expected a list of 4 or 5", 21),
    "omni_camera": ("camera_model: pinhole", "camera_model: omni", "camera_model 'omni' is not supported", 18),
    "T_BS_last_row": ("0.0, 0.0, 0.0, 1.0]", "-0.28, -0.36, 0.0, 1.0]", "last row must be [0, 0, 0, 1]", 7),
    "T_BS_short": ("\n         0.0, 0.0, 0.0, 1.0]", "]", "data has 12 values, expected rows*cols = 16", 7),
    "T_BS_missing": ("T_BS:", "T_XX:", "missing key 'T_BS'", None),
    "T_BS_nan": ("-0.0216401454975", ".nan", "T_BS: NaN or inf", 7),
    "zero_rate": ("rate_hz: 20", "rate_hz: 0", "rate_hz: expected a positive number", 16),
    "wrong_sensor_type": ("sensor_type: camera", "sensor_type: imu", "expected 'camera'", 3),
}


@pytest.mark.parametrize("case", sorted(CAMERA_CORRUPTIONS))
def test_a_corrupted_camera_yaml_raises_one_line_naming_file_and_row(case: str, cam0_yaml: Path, tmp_path: Path) -> None:
    old, new, fragment, row = CAMERA_CORRUPTIONS[case]
    text = cam0_yaml.read_text()
    assert old in text
    bad = text.replace(old, new, 1)
    assert bad != text
    path = tmp_path / "cam0" / "sensor.yaml"
    path.parent.mkdir()
    path.write_text(bad)
    with pytest.raises(DatasetError) as exc:
        read_camera_yaml(path)
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(str(path) + (f":{row}:" if row else ":")), msg
    assert fragment in msg, msg


@pytest.mark.parametrize(
    "data, fragment",
    [
        (ROT_BAD, "not orthonormal"),
        ("data: [-1.0, 0.0, 0.0, 0.0,\n         0.0, 1.0, 0.0, 0.0,\n         0.0, 0.0, 1.0, 0.0,\n         0.0, 0.0, 0.0, 1.0]", "det -1"),
    ],
)
def test_an_extrinsic_that_is_not_a_rotation_is_rejected(data: str, fragment: str, imu_yaml: Path, tmp_path: Path) -> None:
    text = imu_yaml.read_text()
    bad = re.sub(r"data: \[[^\]]*\]", data, text, count=1)
    assert bad != text
    (tmp_path / "sensor.yaml").write_text(bad)
    with pytest.raises(DatasetError, match=fragment) as exc:
        read_imu_yaml(tmp_path / "sensor.yaml")
    assert "sensor.yaml:7: T_BS: " in str(exc.value)


@pytest.mark.parametrize(
    "content, fragment",
    [(None, "calibration file not found"), ("", "empty sensor.yaml"), ("%YAML:1.0\n", "empty sensor.yaml"),
     ("%YAML:1.0\n- a\n- b\n", "expected 'key: value'"), ("%YAML:1.0\nkey: [1, 2\nother: 3\n", "malformed sensor.yaml"),
     ("%YAML:1.0\n\tkey: 1\n", "malformed sensor.yaml")],
)
def test_a_missing_empty_or_unparsable_yaml_raises_dataset_error(content: str | None, fragment: str, tmp_path: Path) -> None:
    path = tmp_path / "sensor.yaml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(DatasetError, match=fragment) as exc:
        read_sensor_yaml(path)
    assert str(exc.value).startswith(str(path))
    assert "\n" not in str(exc.value)


def test_an_imu_yaml_missing_a_noise_density_names_the_key(imu_yaml: Path, tmp_path: Path) -> None:
    text = imu_yaml.read_text()
    bad = "\n".join(ln for ln in text.splitlines() if not ln.startswith("gyroscope_random_walk"))
    assert bad != text
    (tmp_path / "sensor.yaml").write_text(bad)
    with pytest.raises(DatasetError, match="missing key 'gyroscope_random_walk'"):
        read_imu_yaml(tmp_path / "sensor.yaml")


def test_an_imu_yaml_with_negative_noise_names_the_row(imu_yaml: Path, tmp_path: Path) -> None:
    bad = imu_yaml.read_text().replace("2.0000e-3", "-2.0000e-3")
    (tmp_path / "sensor.yaml").write_text(bad)
    with pytest.raises(DatasetError, match=r"sensor.yaml:19: accelerometer_noise_density: expected a positive number"):
        read_imu_yaml(tmp_path / "sensor.yaml")
