"""pycolmap reference reconstructions: conversions, pose-prior BA, selection, errors, the real static head."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.cli import main
from vio.errors import DatasetError, EvalError
from vio.eval import colmapref as cr
from vio.types import CameraModel, DistortionModel, Trajectory

pycolmap = pytest.importorskip("pycolmap")

EUROC_CAM0 = CameraModel(
    752, 480, 458.654, 457.296, 367.215, 248.375, DistortionModel.RADTAN,
    (-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05),
)
T_B_C0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])


def _sim3(
    scale: float, euler_deg: tuple[float, float, float], t: tuple[float, float, float]
) -> tuple[np.ndarray, float]:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
    T[:3, 3] = t
    return T, scale


@pytest.fixture(scope="module")
def synthetic_model(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    """A noise-free pycolmap-synthesised reconstruction (15 cam0 images) written as a binary model."""
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs = 1
    opts.num_cameras_per_rig = 1
    opts.num_frames_per_rig = 15
    opts.num_points3D = 200
    opts.camera_width, opts.camera_height = 752, 480
    opts.camera_model_id = pycolmap.CameraModelId.OPENCV
    opts.camera_params = [458.654, 457.296, 367.215, 248.375, -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    pycolmap.set_random_seed(0)
    rec = pycolmap.synthesize_dataset(opts)
    names = {}
    for k, image_id in enumerate(sorted(rec.reg_image_ids())):
        t_ns = 1_000_000_000 + k * 250_000_000
        rec.image(image_id).name = f"cam0/{t_ns}.png"
        names[f"cam0/{t_ns}.png"] = t_ns
    out = tmp_path_factory.mktemp("model")
    rec.write_binary(str(out))
    return out, names


def test_camera_poses_are_the_inverse_of_cam_from_world_and_sit_at_the_projection_centres(synthetic_model):
    model_dir, names = synthetic_model
    rec = cr.load_model(model_dir)
    cam = cr.camera_poses(rec, names)
    assert cam.frame == "C0" and len(cam) == 15
    assert np.all(np.diff(cam.t_ns) > 0)
    by_t = {names[rec.image(i).name]: rec.image(i) for i in rec.reg_image_ids()}
    for t, p, R in zip(cam.t_ns, cam.p_W_X, cam.R_W_X):
        image = by_t[int(t)]
        np.testing.assert_allclose(p, image.projection_center(), atol=1e-9)
        # a world point in front of the camera projects with cam_from_world = inv(T_W_C)
        X_W = p + R @ np.array([0.1, -0.2, 3.0])
        X_C = image.cam_from_world() * X_W
        np.testing.assert_allclose(X_C, [0.1, -0.2, 3.0], atol=1e-9)


def test_body_trajectory_applies_the_inverse_camera_extrinsic(synthetic_model):
    model_dir, names = synthetic_model
    cam = cr.camera_poses(cr.load_model(model_dir), names)
    ref = cr.ColmapReference(cam, T_B_C0, metric=True, model_dir=model_dir)
    body = ref.body_trajectory()
    assert body.frame == "B"
    assert not np.allclose(body.p_W_X, cam.p_W_X)  # the lever arm matters
    back = body.with_frame(T_B_C0, "C0")
    np.testing.assert_allclose(back.p_W_X, cam.p_W_X, atol=1e-12)
    np.testing.assert_allclose(back.R_W_X, cam.R_W_X, atol=1e-12)
    scaled = ref.body_trajectory(scale=2.0).with_frame(T_B_C0, "C0")
    np.testing.assert_allclose(scaled.p_W_X, 2.0 * cam.p_W_X, atol=1e-12)


def test_pose_prior_bundle_adjustment_keeps_consistent_priors_and_moves_drifted_ones(synthetic_model):
    model_dir, names = synthetic_model
    cam = cr.camera_poses(cr.load_model(model_dir), names)
    T, s = _sim3(2.5, (10.0, 20.0, 30.0), (1.0, 2.0, 3.0))
    prior_body = cam.transformed(T, s).with_frame(np.linalg.inv(T_B_C0), "B")  # metric, another world frame
    good = cr.refine_with_pose_priors(model_dir, names, prior_body, T_B_C0, prior_sigma_m=0.05, num_threads=1)
    assert good.summary["poses"] == 15
    assert good.summary["shift_m"]["max"] < 1e-6
    assert good.summary["rotation_deg"]["max"] < 1e-6

    drift = np.linspace(0.0, 1.0, len(prior_body))[:, None] * np.array([0.5, 0.0, 0.0])  # 0.5 m drift
    drifted = Trajectory(prior_body.t_ns, prior_body.p_W_X + drift, prior_body.R_W_X, "B")
    assert np.abs(drifted.p_W_X - prior_body.p_W_X).max() > 0.4
    bad = cr.refine_with_pose_priors(model_dir, names, drifted, T_B_C0, prior_sigma_m=0.05, num_threads=1)
    assert bad.summary["shift_m"]["rmse"] > 0.05
    assert bad.summary["shift_m"]["max"] > 100 * good.summary["shift_m"]["max"]


def test_pose_prior_bundle_adjustment_needs_three_matching_prior_poses(synthetic_model):
    model_dir, names = synthetic_model
    cam = cr.camera_poses(cr.load_model(model_dir), names)
    far_away_in_time = cam.time_shifted(10**12).with_frame(np.linalg.inv(T_B_C0), "B")
    with pytest.raises(EvalError, match="only 0 registered cam0 images have a prior"):
        cr.refine_with_pose_priors(model_dir, names, far_away_in_time, T_B_C0)


def test_compare_recovers_a_similarity_and_flags_a_scale_error_under_se3():
    rng = np.random.default_rng(3)
    t = np.arange(30, dtype=np.int64) * 100_000_000
    p = np.cumsum(rng.normal(0.0, 0.2, (30, 3)), axis=0)
    R = Rotation.from_rotvec(rng.normal(0.0, 0.3, (30, 3))).as_matrix()
    ref = Trajectory(t, p, R, "C0")
    T, s = _sim3(0.37, (5.0, -40.0, 90.0), (3.0, -1.0, 0.5))
    est = ref.transformed(T, s)
    assert np.abs(est.p_W_X - ref.p_W_X).max() > 1.0
    row = cr.compare_to_reference(ref, est, "est vs ref", with_scale=True)
    assert row.pairs == 30
    assert row.ate_m["rmse"] < 1e-9 and row.ate_rot_deg["rmse"] < 1e-6
    assert row.scale == pytest.approx(1.0 / 0.37, rel=1e-9)
    rigid = cr.compare_to_reference(ref, est, "est vs ref", with_scale=False)
    assert rigid.ate_m["rmse"] > 0.1
    table = cr.comparison_markdown([row, rigid])
    assert table.count("| est vs ref |") == 2 and "sim3" in table and "se3" in table


def test_compare_refuses_different_frames_and_too_few_matches():
    t = np.arange(5, dtype=np.int64) * 1_000_000_000
    a = Trajectory(t, np.zeros((5, 3)), np.tile(np.eye(3), (5, 1, 1)), "C0")
    with pytest.raises(Exception, match="frame"):
        cr.compare_to_reference(a, Trajectory(t, a.p_W_X, a.R_W_X, "B"), "x", True)
    with pytest.raises(EvalError, match="only 0 poses matched"):
        cr.compare_to_reference(a, a.time_shifted(500_000_000), "x", True)


def _moving_body(n: int = 60, dt_ns: int = 50_000_000, seed: int = 5) -> Trajectory:
    rng = np.random.default_rng(seed)
    t = 1_000_000_000 + np.arange(n, dtype=np.int64) * dt_ns
    p = np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0)
    R = Rotation.from_rotvec(np.cumsum(rng.normal(0.0, 0.02, (n, 3)), axis=0)).as_matrix()
    return Trajectory(t, p, R, "B")


def test_check_reference_makes_every_row_and_a_monocular_model_matches_after_sim3():
    gt = _moving_body()
    T, s = _sim3(0.3, (0.0, 10.0, 70.0), (2.0, 0.0, -1.0))
    cam = gt.with_frame(T_B_C0, "C0").subset(slice(0, None, 3)).transformed(T, s)  # every 3rd frame, COLMAP world
    drift = np.linspace(0.0, 1.0, len(gt))[:, None] * np.array([0.3, 0.0, 0.0])
    vio = Trajectory(gt.t_ns, gt.p_W_X + drift, gt.R_W_X, "B")
    checks = cr.check_reference(cam, metric=False, T_B_C0=T_B_C0, gt=gt, vio=vio)
    assert not checks.skipped
    rows = {(r.label, r.alignment): r for r in checks.rows}
    assert set(rows) == {("COLMAP vs VIO (VIO = reference)", "sim3"), ("COLMAP vs GT", "sim3"),
                         ("VIO vs GT", "sim3"), ("VIO vs GT", "se3")}
    exact = rows["COLMAP vs GT", "sim3"]
    assert exact.pairs == len(cam) and exact.ate_m["rmse"] < 1e-9
    assert exact.scale == pytest.approx(1.0 / 0.3, rel=1e-9)
    assert rows["VIO vs GT", "se3"].ate_m["rmse"] > 0.05  # the drift shows against the ground truth
    assert rows["VIO vs GT", "se3"].pairs == len(cam)  # on the registered stamps only
    assert checks.gt_motion_span_m == pytest.approx(cr.motion_span_m(gt.subset(slice(0, None, 3))
                                                                     .with_frame(T_B_C0, "C0")), rel=1e-12)


def test_check_reference_skips_a_static_reference_with_the_reason_and_keeps_the_rest():
    gt = _moving_body()
    still = Trajectory(gt.t_ns, np.zeros((len(gt), 3)) + [1.0, 2.0, 3.0], gt.R_W_X, "B")
    cam = still.with_frame(T_B_C0, "C0")
    checks = cr.check_reference(cam, metric=True, T_B_C0=T_B_C0, gt=still, vio=None)
    assert checks.rows == [] and len(checks.skipped) == 2  # COLMAP vs GT, se3 and sim3
    assert all("static trajectory" in reason for reason in checks.skipped)
    assert cr.association_tolerance_ns(gt) == 10_000_000  # half of 50 ms, capped at 10 ms
    assert cr.association_tolerance_ns(_moving_body(dt_ns=4_000_000)) == 2_000_000  # 200 Hz ground truth: half a step
    assert cr.association_tolerance_ns(_moving_body(dt_ns=1_000_000)) == 1_000_000  # at least 1 ms


def test_select_every_keeps_every_nth_frame_inside_the_span():
    t = np.arange(100, dtype=np.int64) * 50_000_000
    idx = cr.select_every(t, 5, start_ns=1_000_000_000, end_ns=2_000_000_000)
    np.testing.assert_array_equal(idx, [20, 25, 30, 35, 40])
    with pytest.raises(Exception, match="--every"):
        cr.select_every(t, 0)


def test_select_timestamps_finds_keyframes_and_counts_the_unmatched():
    t = np.arange(100, dtype=np.int64) * 50_000_000
    wanted = np.array([0, 250_000_400, 250_000_000, 4_950_000_000, 7_000_000_000, 1_234_000_000])
    idx, missing = cr.select_timestamps(t, wanted, max_diff_ns=1_000_000)
    np.testing.assert_array_equal(idx, [0, 5, 99])
    assert missing == 2


def test_colmap_camera_uses_the_opencv_model_with_the_principal_point_in_colmap_pixel_convention():
    model, params = cr.colmap_camera(EUROC_CAM0)
    assert model == "OPENCV"
    values = [float(v) for v in params.split(",")]
    # COLMAP's top-left pixel centre is (0.5, 0.5), OpenCV's/EuRoC's (0, 0)
    assert values == [458.654, 457.296, 367.215 + 0.5, 248.375 + 0.5,
                      -0.28340811, 0.07395907, 0.00019359, 1.76187114e-05]
    camera = pycolmap.Camera(model=model, width=752, height=480, params=values)
    uv = EUROC_CAM0.project(np.array([[0.3, -0.2, 2.0], [-1.0, 0.4, 3.0]]))
    rays = (np.array([0.15, -0.1, 1.0]), np.array([-1 / 3, 0.4 / 3, 1.0]))
    uv_colmap = np.array([camera.img_from_cam(r) for r in rays])
    np.testing.assert_allclose(uv_colmap, uv + 0.5, atol=1e-9)
    assert cr.colmap_camera(CameraModel(752, 480, 400, 400, 376, 240))[0] == "PINHOLE"


def test_a_missing_image_is_a_dataset_error_naming_the_file(tmp_path):
    images = [cr.RefImage(k, tmp_path / f"{k}.png") for k in range(5)]
    with pytest.raises(DatasetError, match=r"0\.png: image not found"):
        cr.build_reference(images, {"cam0": EUROC_CAM0}, tmp_path / "work")


def test_too_few_selected_images_is_an_eval_error(tmp_path, v101_head):
    src = sorted((v101_head / "mav0" / "cam0" / "data").iterdir())[:2]
    images = [cr.RefImage(int(p.stem), p) for p in src]
    with pytest.raises(EvalError, match="2 cam0 images selected; need at least 3"):
        cr.build_reference(images, {"cam0": EUROC_CAM0}, tmp_path / "work")


@pytest.mark.slow  # pycolmap SfM on the real head images
def test_the_real_static_head_fails_with_the_static_camera_reason_and_writes_nothing(tmp_path, v101_head, capsys):
    out = tmp_path / "ref"
    rc = main(["colmap-ref", str(v101_head), "--out", str(out), "--every", "5", "--matcher", "exhaustive",
               "--max-features", "1024", "--threads", "2"])
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert rc == 2
    assert "only 0 of 8 cam0 images registered" in err
    assert "camera looks static" in err
    assert not out.exists()
    assert not list(tmp_path.glob(".ref*"))


def test_failure_reasons_name_the_cause():
    none = {"verified_pairs": 0, "median_inliers_per_pair": 0.0, "median_feature_motion_px": None,
            "max_feature_motion_px": None}
    assert "no image pair could be matched" in cr.failure_reason(none)
    static = {"verified_pairs": 28, "median_inliers_per_pair": 900.0, "median_feature_motion_px": 0.2,
              "max_feature_motion_px": 0.9}
    assert "camera looks static (median feature motion 0.20 px" in cr.failure_reason(static)
    moving = {"verified_pairs": 3, "median_inliers_per_pair": 20.0, "median_feature_motion_px": 35.0,
              "max_feature_motion_px": 80.0}
    assert "3 verified pairs (median 20 inliers, median feature motion 35.0 px)" in cr.failure_reason(moving)


def test_a_pycolmap_lacking_a_needed_feature_or_too_old_is_refused_clearly(monkeypatch):
    from vio.errors import VioError

    monkeypatch.delattr(pycolmap, "VisualIndex")
    with pytest.raises(VioError, match="lacks VisualIndex"):
        cr.require_pycolmap()
    monkeypatch.undo()
    monkeypatch.setattr(pycolmap, "__version__", "0.6.1")
    with pytest.raises(VioError, match="0.6.1 is too old"):
        cr.require_pycolmap()


@pytest.mark.slow  # pycolmap SfM on the real head images
def test_the_real_static_head_reconstructs_as_a_stereo_rig_and_stays_put(tmp_path, v101_head, shared_data):
    out = tmp_path / "ref"
    gt = shared_data / "reference_trajectories" / "V1_01_groundtruth_tum.txt"
    rc = main(["colmap-ref", str(v101_head), "--out", str(out), "--every", "5", "--stereo", "--matcher", "exhaustive",
               "--max-features", "1024", "--threads", "2", "--gt", str(gt)])
    assert rc == 0
    import json

    report = json.loads((out / "colmap_report.json").read_text())
    assert report["stereo_rig"] and report["metric_scale"] and report["relaxed_initialisation"]
    assert report["registered_cam0"] >= 6  # of 8; a frame disconnected from the rest may be dropped
    assert report["mean_reprojection_error_px"] < 1.0
    assert report["motion_span"] < 0.005  # metres: the drone stands still (GT: ~1 mm of mocap jitter)
    assert report["gt_motion_span_m"] < 0.005
    assert any("static trajectory" in s for s in report["comparisons_skipped"])
    assert (out / "model" / "frames.bin").is_file() and (out / "colmap_trajectory.txt").is_file()
