"""pycolmap reference reconstructions of a synthetic sequence with exact ground truth.

One short ``vio synth`` sequence (seed ``SEED``), one monocular reconstruction through the
CLI (keyframe selection, ``--run`` comparison, ``--refine-from`` pose-prior BA) and one
stereo-rig reconstruction. A stand-in for a VIO run (the ground truth with seeded noise, in
another gravity-aligned world frame) must agree with COLMAP; the same trajectory with
drift or a scale error injected must not.

Golden numbers (seed 0, pycolmap 4.2.1, 2 threads; informative, the asserts use bounds):
mono 30/30 registered, COLMAP-vs-GT ATE (Sim3) ~2 mm; stereo rig SE3 ATE ~1-2 mm, scale 1 +- 0.1 %.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.cli import main
from vio.datasets.euroc import open_euroc
from vio.datasets.trajectory_io import read_tum, write_tum
from vio.eval import colmapref as cr
from vio.trajectory import associate
from vio.types import Trajectory

pytest.importorskip("pycolmap")
pytestmark = pytest.mark.slow  # every test here runs pycolmap SfM on a rendered sequence

SEED = 0
SECONDS = 7.0
START_S = 1.0  # after the standstill and most of the ramp
EVERY = 4  # -> 30 cam0 images
MAX_ATE_M = 0.01  # COLMAP vs exact ground truth: a reference must be this accurate to check a VIO
CHECK_ATE_M = 0.02  # VIO vs COLMAP consistency bound
FAST = ["--max-features", "1024", "--threads", "2", "--overlap", "6"]


@pytest.fixture(scope="module")
def synth(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vio.datasets.synthetic import SynthConfig, generate

    out = tmp_path_factory.mktemp("synth") / "seq"
    generate(out, SynthConfig(seconds=SECONDS, seed=SEED, static_start_s=0.5))
    return out


@pytest.fixture(scope="module")
def seq(synth: Path):
    return open_euroc(synth)


def _frame_gt(seq) -> Trajectory:
    """Ground-truth body poses at the selected camera stamps."""
    t = seq.frame_t_ns[seq.index_range(START_S)][::EVERY]
    i, _ = associate(seq.ground_truth, Trajectory(t, np.zeros((len(t), 3)), np.tile(np.eye(3), (len(t), 1, 1))), 1000)
    return seq.ground_truth.subset(i)


def _vio_like(gt: Trajectory, seed: int = 1) -> Trajectory:
    """The ground truth with 2 mm / 0.05 deg noise, in a world frame rotated 40 deg in yaw and shifted."""
    rng = np.random.default_rng(seed)
    p = gt.p_W_X + rng.normal(0.0, 0.002, gt.p_W_X.shape)
    R = Rotation.from_rotvec(np.radians(rng.normal(0.0, 0.05, (len(gt), 3)))).as_matrix()
    noisy = Trajectory(gt.t_ns, p, gt.R_W_X @ R, "B")
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", 40.0, degrees=True).as_matrix()
    T[:3, 3] = (0.3, -1.2, 0.1)
    return noisy.transformed(T)


def _drifted(traj: Trajectory) -> Trajectory:
    """Position drift growing to 0.25 m (plus 5 % scale drift) over the span."""
    s = np.linspace(0.0, 1.0, len(traj))[:, None]
    c = traj.p_W_X.mean(axis=0)
    p = c + (traj.p_W_X - c) * (1.0 + 0.05 * s) + s * np.array([0.2, -0.15, 0.0])
    return Trajectory(traj.t_ns, p, traj.R_W_X, traj.frame)


@pytest.fixture(scope="module")
def run_dir(seq, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A stand-in for a ``vio run`` directory: trajectory.txt and keyframes.txt (TUM, body)."""
    d = tmp_path_factory.mktemp("run")
    vio = _vio_like(_frame_gt(seq))
    write_tum(d / "trajectory.txt", vio, header="stand-in VIO estimate (noisy ground truth)")
    write_tum(d / "keyframes.txt", vio, header="stand-in keyframes")
    return d


@pytest.fixture(scope="module")
def mono(synth: Path, run_dir: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("colmap") / "ref"
    rc = main(["colmap-ref", str(synth), "--out", str(out), "--keyframes", str(run_dir), "--run", str(run_dir),
               "--refine-from", str(run_dir), *FAST])
    assert rc == 0
    return out


def test_the_cli_writes_model_trajectories_report_and_comparison_table(mono: Path):
    for name in ("colmap_trajectory.txt", "colmap_trajectory_cam0.txt", "colmap_report.json", "comparison.md",
                 "refinement.csv", "model/images.bin", "model/cameras.bin", "model/points3D.bin"):
        assert (mono / name).is_file(), name
    assert not (mono / "database.db").exists() and not (mono / "images").exists()
    report = json.loads((mono / "colmap_report.json").read_text())
    assert report["seconds"] > 0 and report["seconds"] >= sum(
        v for k, v in report["seconds_by_stage"].items() if k != "total") - 1e-6
    assert report["images"] == 30 and report["selection"].startswith("keyframes of")
    assert report["registered"] >= 0.95 * report["images"]
    assert report["points"] > 1000
    assert 0.0 < report["mean_reprojection_error_px"] < 1.0
    assert report["mean_track_length"] > 3.0
    assert report["intrinsics"] == "fixed" and report["camera_models"] == {"cam0": "OPENCV"}
    table = (mono / "comparison.md").read_text()
    for label in ("COLMAP vs VIO", "COLMAP vs GT", "VIO vs GT"):
        assert f"| {label}" in table


def test_colmap_matches_the_exact_ground_truth_within_a_centimetre_after_sim3(mono: Path, seq):
    cam = read_tum(mono / "colmap_trajectory_cam0.txt", frame="C0")
    gt_c0 = seq.ground_truth.with_frame(seq.rig.left.T_B_C, "C0")
    row = cr.compare_to_reference(gt_c0, cam, "COLMAP vs GT", with_scale=True)
    assert row.pairs == len(cam) >= 29
    assert row.ate_m["rmse"] < MAX_ATE_M and row.ate_m["max"] < 2 * MAX_ATE_M
    assert row.ate_rot_deg["rmse"] < 0.5
    # the body-frame file: metric lever arm (scaled to GT), also within the bound
    body = read_tum(mono / "colmap_trajectory.txt")
    row_b = cr.compare_to_reference(seq.ground_truth, body, "COLMAP body vs GT", with_scale=True)
    assert row_b.ate_m["rmse"] < MAX_ATE_M
    assert row_b.scale == pytest.approx(1.0, abs=0.01)


def test_a_vio_like_trajectory_passes_the_check_and_a_drifted_one_fails(mono: Path, run_dir: Path, seq):
    cam = read_tum(mono / "colmap_trajectory_cam0.txt", frame="C0")
    T_B_C0 = seq.rig.left.T_B_C
    vio = read_tum(run_dir / "trajectory.txt")
    good = cr.compare_to_reference(vio.with_frame(T_B_C0, "C0"), cam, "COLMAP vs VIO", with_scale=True)
    assert good.ate_m["rmse"] < CHECK_ATE_M
    bad_traj = _drifted(vio)
    assert np.abs(bad_traj.p_W_X - vio.p_W_X).max() > 0.2  # the corruption took
    bad = cr.compare_to_reference(bad_traj.with_frame(T_B_C0, "C0"), cam, "COLMAP vs drifted VIO", with_scale=True)
    assert bad.ate_m["rmse"] > CHECK_ATE_M
    report = json.loads((mono / "colmap_report.json").read_text())
    rows = {r["label"]: r for r in report["comparisons"]}
    assert rows["COLMAP vs VIO (VIO = reference)"]["ate_m"]["rmse"] == pytest.approx(good.ate_m["rmse"], rel=1e-6)


def test_pose_prior_bundle_adjustment_barely_moves_a_consistent_trajectory_but_moves_a_drifted_one(
    mono: Path, run_dir: Path, seq
):
    report = json.loads((mono / "colmap_report.json").read_text())
    ref = report["refinement"]
    assert ref["poses"] == report["registered_cam0"]
    assert ref["shift_m"]["rmse"] < 0.01
    rows = np.loadtxt(mono / "refinement.csv", delimiter=",", comments="#")
    assert rows.shape == (ref["poses"], 3)
    names = {f"cam0/{int(t)}.png": int(t) for t in rows[:, 0]}
    drifted = _drifted(read_tum(run_dir / "trajectory.txt"))
    moved = cr.refine_with_pose_priors(mono / "model", names, drifted, seq.rig.left.T_B_C, num_threads=2)
    assert moved.summary["shift_m"]["rmse"] > 3 * max(ref["shift_m"]["rmse"], 0.005)


def test_a_stereo_rig_reconstruction_is_metric_and_exposes_an_injected_scale_error(seq, tmp_path: Path):
    idx = np.asarray(seq.index_range(START_S))[:: 2 * EVERY]
    images = [cr.RefImage(int(seq.frame_t_ns[i]), seq.image_path(c, int(i)), f"cam{c}") for c in (0, 1) for i in idx]
    ref = cr.build_reference(
        images, {"cam0": seq.rig.left, "cam1": seq.rig.right}, tmp_path / "work",
        cr.ColmapConfig(matcher=cr.Matcher.EXHAUSTIVE, max_num_features=1024, num_threads=2),
    )
    assert ref.metric and ref.report["stereo_rig"]
    assert ref.report["registered"] == len(images)
    T_B_C0 = seq.rig.left.T_B_C
    gt_c0 = seq.ground_truth.with_frame(T_B_C0, "C0")
    se3 = cr.compare_to_reference(gt_c0, ref.camera_trajectory, "COLMAP vs GT", with_scale=False)
    assert se3.ate_m["rmse"] < MAX_ATE_M
    assert cr.compare_to_reference(gt_c0, ref.camera_trajectory, "x", with_scale=True).scale == pytest.approx(1.0, abs=0.01)
    # a VIO trajectory with a 3 % scale error: invisible to Sim(3), caught by SE(3) against the metric model
    vio = _vio_like(_frame_gt(seq))
    scaled = vio.transformed(np.eye(4), scale=1.03)
    assert np.abs(scaled.p_W_X - vio.p_W_X).max() > 0.03
    ok = cr.compare_to_reference(vio.with_frame(T_B_C0, "C0"), ref.camera_trajectory, "ok", with_scale=False)
    bad = cr.compare_to_reference(scaled.with_frame(T_B_C0, "C0"), ref.camera_trajectory, "bad", with_scale=False)
    assert ok.ate_m["rmse"] < CHECK_ATE_M < bad.ate_m["rmse"]


@pytest.fixture(scope="module")
def real_run(synth: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Our actual VIO pipeline (``vio run``) on the synthetic sequence."""
    out = tmp_path_factory.mktemp("vio") / "run"
    assert main(["-q", "run", str(synth), "--out", str(out)]) == 0
    return out


def test_our_vio_trajectory_matches_pycolmap_and_fails_once_drift_is_injected(mono: Path, real_run: Path, seq):
    cam = read_tum(mono / "colmap_trajectory_cam0.txt", frame="C0")
    T_B_C0 = seq.rig.left.T_B_C
    vio = read_tum(real_run / "trajectory.txt")
    row = cr.compare_to_reference(vio.with_frame(T_B_C0, "C0"), cam, "COLMAP vs VIO", with_scale=True)
    assert row.pairs >= 20  # VIO initialises ~1.5 s after the standstill ends
    assert row.ate_m["rmse"] < CHECK_ATE_M
    drifted = _drifted(vio)
    assert np.abs(drifted.p_W_X - vio.p_W_X).max() > 0.2
    bad = cr.compare_to_reference(drifted.with_frame(T_B_C0, "C0"), cam, "COLMAP vs drifted VIO", with_scale=True)
    assert bad.ate_m["rmse"] > CHECK_ATE_M


def test_the_global_mapper_also_recovers_the_ground_truth(seq, tmp_path: Path):
    idx = np.asarray(seq.index_range(START_S))[:: 2 * EVERY]
    images = [cr.RefImage(int(seq.frame_t_ns[i]), seq.image_path(0, int(i))) for i in idx]
    ref = cr.build_reference(
        images, {"cam0": seq.rig.left}, tmp_path / "work",
        cr.ColmapConfig(matcher=cr.Matcher.EXHAUSTIVE, mapper=cr.Mapper.GLOBAL, max_num_features=1024, num_threads=2),
    )
    assert ref.report["mapper"] == "global" and ref.report["registered"] == len(images)
    gt_c0 = seq.ground_truth.with_frame(seq.rig.left.T_B_C, "C0")
    assert cr.compare_to_reference(gt_c0, ref.camera_trajectory, "global vs GT", with_scale=True).ate_m["rmse"] < MAX_ATE_M
