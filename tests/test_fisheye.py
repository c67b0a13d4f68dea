"""TUM-VI-style fisheye rigs: the equidistant camera model, its sensor.yaml, rectification, mocap0 ground truth,
and a synthetic fisheye sequence run end to end."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.datasets.sensor_yaml import read_camera_yaml, write_camera_yaml
from vio.datasets.tumvi import tumvi_rig
from vio.errors import DatasetError
from vio.frontend.rectify import Rectifier
from vio.types import FISHEYE_RECTIFIED_HFOV_DEG, DistortionModel

RIG = tumvi_rig()
CAM0 = RIG.left


def _theta_d(cam, theta: np.ndarray) -> np.ndarray:
    k1, k2, k3, k4 = cam.distortion
    return theta * (1 + k1 * theta**2 + k2 * theta**4 + k3 * theta**6 + k4 * theta**8)


def _grid(cam, step: int = 7) -> np.ndarray:
    uu, vv = np.meshgrid(np.arange(0, cam.width, step, dtype=float), np.arange(0, cam.height, step, dtype=float))
    return np.c_[uu.ravel(), vv.ravel()]


# ----------------------------------------------------------------------------- camera model


def test_equidistant_unproject_and_project_round_trip_through_cv2_fisheye() -> None:
    uv = _grid(CAM0)
    rays = CAM0.unproject(uv)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=1), 1.0, atol=1e-12)
    theta = np.arccos(np.clip(rays[:, 2], -1, 1))
    front = theta < np.radians(85)
    assert 0.5 < front.mean() < 0.95  # a TUM-VI lens: most of the image, not the corners
    depth = np.random.default_rng(0).uniform(0.3, 30.0, (front.sum(), 1))
    back = CAM0.project(rays[front] * depth)  # cv2.fisheye.projectPoints
    assert np.abs(back - uv[front]).max() < 1e-6
    # the normalised points agree with cv2.fisheye.undistortPoints where OpenCV's inverse is valid
    xy = cv2.fisheye.undistortPoints(uv[front].reshape(-1, 1, 2), CAM0.K, CAM0.dist_coeffs,
                                     criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14))
    np.testing.assert_allclose(rays[front, :2] / rays[front, 2:3], xy.reshape(-1, 2), atol=1e-6)


def test_equidistant_rays_past_90_degrees_follow_the_lens_polynomial() -> None:
    corners = np.array([[0.0, 0.0], [511.0, 0.0], [0.0, 511.0], [511.0, 511.0]])
    rays = CAM0.unproject(corners)
    assert (rays[:, 2] < 0).all()  # the corners look backwards: ~115 degrees off-axis
    theta = np.arccos(rays[:, 2])
    r_norm = np.hypot((corners[:, 0] - CAM0.cx) / CAM0.fx, (corners[:, 1] - CAM0.cy) / CAM0.fy)
    np.testing.assert_allclose(_theta_d(CAM0, theta), r_norm, atol=1e-12)
    # the azimuth is the pixel's direction from the principal point
    az_pix = np.arctan2((corners[:, 1] - CAM0.cy) / CAM0.fy, (corners[:, 0] - CAM0.cx) / CAM0.fx)
    np.testing.assert_allclose(np.arctan2(rays[:, 1], rays[:, 0]), az_pix, atol=1e-12)


# ----------------------------------------------------------------------------- sensor.yaml

TUMVI_CAM0_YAML = """%YAML:1.0
sensor_type: camera
comment: TUM-VI cam0 512
T_BS:
  cols: 4
  rows: 4
  data: [-0.9995250378696743, 0.0075019185074052044, -0.02989013031643309, 0.045574835649698026,
         0.029615343885863205, -0.03439736061393144, -0.998969345370175, -0.071161801837997044,
         -0.008522328211654736, -0.9993800792498829, 0.03415885127385616, -0.044681254117144367,
         0.0, 0.0, 0.0, 1.0]
rate_hz: 20
resolution: [512, 512]
camera_model: pinhole
intrinsics: [190.97847715128717, 190.9733070521226, 254.93170605935475, 256.8974428996504]
distortion_model: equidistant
distortion_coefficients: [0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182]
"""


def test_a_tumvi_sensor_yaml_reads_as_the_equidistant_rig_camera(tmp_path: Path) -> None:
    path = tmp_path / "sensor.yaml"
    path.write_text(TUMVI_CAM0_YAML)
    cam = read_camera_yaml(path)
    assert cam.distortion_model is DistortionModel.EQUIDISTANT
    assert (cam.width, cam.height) == (512, 512)
    np.testing.assert_allclose(cam.distortion, CAM0.distortion, rtol=0, atol=0)
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [CAM0.fx, CAM0.fy, CAM0.cx, CAM0.cy], atol=0)
    np.testing.assert_allclose(cam.T_B_C, CAM0.T_B_C, atol=1e-15)  # the rig's T_BS = inverse of Kalibr's T_cam_imu
    out = tmp_path / "written.yaml"
    write_camera_yaml(out, cam)
    assert "distortion_model: equidistant" in out.read_text()
    again = read_camera_yaml(out)
    assert again.distortion == cam.distortion and np.array_equal(again.T_B_C, cam.T_B_C)


# ----------------------------------------------------------------------------- rectification


@pytest.fixture(scope="module")
def rectifier() -> Rectifier:
    return Rectifier(RIG)


def test_the_fisheye_pair_rectifies_to_a_centred_110_degree_pinhole_inside_the_lens(rectifier: Rectifier) -> None:
    rc = rectifier.camera
    assert (rc.width, rc.height) == (512, 512)
    assert rc.fx == rc.fy == pytest.approx(256.0 / np.tan(np.radians(FISHEYE_RECTIFIED_HFOV_DEG / 2)))
    assert (rc.cx, rc.cy) == (255.5, 255.5)
    assert 0.9 * CAM0.fx < rc.fx < CAM0.fx  # the centre keeps ~94 % of the lens's resolution
    assert rc.baseline_m == pytest.approx(RIG.baseline_m, rel=1e-9)
    for mx, my in (rectifier.rectification.map_left, rectifier.rectification.map_right):
        # every rectified pixel reads a raw pixel well inside the image
        assert mx.min() > 20 and my.min() > 20 and mx.max() < 491 and my.max() < 491


def test_a_3d_point_maps_through_both_fisheyes_to_one_rectified_row(rectifier: Rectifier) -> None:
    rc = rectifier.camera
    rng = np.random.default_rng(1)
    z = rng.uniform(0.4, 15.0, 400)
    half = np.tan(np.radians(50))
    p_Rl = np.c_[rng.uniform(-half, half, 400) * z, rng.uniform(-half, half, 400) * z, z]
    p_B = p_Rl @ rc.T_B_Rl[:3, :3].T + rc.T_B_Rl[:3, 3]
    rect, raws = [], []
    for side, cam in enumerate((RIG.left, RIG.right)):
        T_C_B = np.linalg.inv(cam.T_B_C)
        raw = cam.project(p_B @ T_C_B[:3, :3].T + T_C_B[:3, 3])  # fisheye pixels as recorded
        assert np.hypot(raw[:, 0] - cam.cx, raw[:, 1] - cam.cy).max() > 150  # far off-axis: the fisheye matters
        raws.append(raw)
        rect.append(rectifier.to_rect(raw, side))
        np.testing.assert_allclose(rectifier.to_raw(rect[-1], side), raw, atol=2e-3)
    left, right = rect
    assert np.abs(left[:, 1] - right[:, 1]).max() < 1e-4
    np.testing.assert_allclose(left[:, 0] - right[:, 0], rc.disparity(1.0) / z, atol=1e-4)
    np.testing.assert_allclose(left, p_Rl[:, :2] / z[:, None] * rc.fx + [rc.cx, rc.cy], atol=1e-4)
    # the same pixels rectified as if the coefficients were radtan break the row law: the check can fail
    rr = rectifier.rectification
    wrong = [cv2.undistortPoints(r.reshape(-1, 1, 2), c.K, c.dist_coeffs, None, R, rr.K).reshape(-1, 2)
             for r, c, R in zip(raws, (RIG.left, RIG.right), (rr.R_left, rr.R_right))]
    assert np.abs(wrong[0][:, 1] - wrong[1][:, 1]).max() > 1.0


# ----------------------------------------------------------------------------- synthetic fisheye sequence

SECONDS = 4.0
MAX_ATE_M = 0.03


@pytest.fixture(scope="module")
def fisheye_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vio.cli import main

    out = tmp_path_factory.mktemp("fisheye") / "seq"
    assert main(["-q", "synth", str(out), "--rig", "tumvi", "--seconds", str(SECONDS), "--static-start", "1.0",
                 "--seed", "2"]) == 0
    return out


@pytest.mark.slow  # renders a 4 s fisheye sequence and runs the pipeline on it
def test_the_synthetic_tumvi_folder_reads_with_mocap0_ground_truth(fisheye_sequence: Path) -> None:
    from vio.datasets.euroc import open_euroc

    mav = fisheye_sequence / "mav0"
    assert (mav / "mocap0" / "data.csv").is_file() and not (mav / "state_groundtruth_estimate0").exists()
    seq = open_euroc(fisheye_sequence)
    assert seq.rig.left.distortion_model is DistortionModel.EQUIDISTANT
    assert seq.ground_truth is not None and seq.ground_truth_source == mav / "mocap0" / "data.csv"
    # TUM-VI's IMU has z up: at rest (a slightly tilted start) the accelerometer reads ~+g on z, not on x
    acc0 = seq.imu.acc_m_s2[:50].mean(axis=0)
    assert np.linalg.norm(acc0) == pytest.approx(9.81, abs=0.1)
    assert acc0[2] > 0.98 * np.linalg.norm(acc0)


@pytest.mark.slow  # renders a 4 s fisheye sequence and runs the pipeline on it
def test_vio_run_on_the_synthetic_fisheye_sequence_is_accurate(fisheye_sequence: Path, tmp_path: Path) -> None:
    from vio.cli import main
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import evaluate

    run = tmp_path / "run"
    assert main(["-q", "run", str(fisheye_sequence), "--out", str(run), "--no-loop-closure"]) == 0
    gt = open_euroc(fisheye_sequence).ground_truth
    est = read_tum(run / "trajectory.txt")
    assert len(est) >= 0.9 * SECONDS * 20
    assert np.ptp(gt.p_W_X, axis=0).max() > 0.3  # it really moved
    res = evaluate(gt, est, EvalConfig(align=Alignment.SE3))
    assert res.ate_stats()["rmse"] < MAX_ATE_M


def _kalibr_camera_block(cam) -> str:
    T_cam_imu = np.linalg.inv(cam.T_B_C)
    rows = "\n".join(f"  - [{', '.join(repr(float(v)) for v in r)}]" for r in T_cam_imu)
    return (f"  camera_model: pinhole\n  distortion_coeffs: [{', '.join(map(repr, cam.distortion))}]\n"
            f"  distortion_model: equidistant\n  intrinsics: [{cam.fx!r}, {cam.fy!r}, {cam.cx!r}, {cam.cy!r}]\n"
            f"  resolution: [{cam.width}, {cam.height}]\n  T_cam_imu:\n{rows}\n")


@pytest.mark.slow  # uses the rendered fisheye sequence
def test_a_tumvi_download_without_sensor_yaml_reads_its_dso_kalibr_calibration(fisheye_sequence: Path,
                                                                                 tmp_path: Path) -> None:
    import os

    from vio.datasets.euroc import open_euroc

    src, root = fisheye_sequence / "mav0", tmp_path / "dataset-room_512_16"
    for name in ("cam0", "cam1", "imu0", "mocap0"):
        (root / "mav0" / name).mkdir(parents=True)
        (root / "mav0" / name / "data.csv").write_bytes((src / name / "data.csv").read_bytes())
        if name.startswith("cam"):
            os.symlink(src / name / "data", root / "mav0" / name / "data")
    (root / "dso").mkdir()
    (root / "dso" / "camchain.yaml").write_text("cam0:\n" + _kalibr_camera_block(RIG.left)
                                                + "cam1:\n" + _kalibr_camera_block(RIG.right))
    (root / "dso" / "imu_config.yaml").write_text(
        "rostopic: /imu0\nupdate_rate: 200.0\naccelerometer_noise_density: 0.0028\n"
        "accelerometer_random_walk: 0.00086\ngyroscope_noise_density: 0.00016\ngyroscope_random_walk: 0.000022\n")
    seq = open_euroc(root)
    assert any("dso" in w for w in seq.warnings)
    for got, want in ((seq.rig.left, RIG.left), (seq.rig.right, RIG.right)):
        assert got.distortion_model is DistortionModel.EQUIDISTANT and got.distortion == want.distortion
        np.testing.assert_allclose(got.T_B_C, want.T_B_C, atol=1e-12)
    assert seq.imu_noise.acc_noise_density == 0.0028 and seq.imu_noise.rate_hz == 200.0
    assert seq.ground_truth_source == root / "mav0" / "mocap0" / "data.csv"
    # without the dso folder the missing sensor.yaml is an error naming the file
    (root / "dso" / "camchain.yaml").unlink()
    with pytest.raises(DatasetError, match="sensor.yaml"):
        open_euroc(root)
