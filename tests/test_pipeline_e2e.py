"""End to end: `vio synth` -> `vio run` -> evaluation, and the real standing-drone head.

Bounds are written here; the benchmark (`vio bench`) measures the real targets.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main
from vio.datasets.euroc import open_euroc
from vio.datasets.trajectory_io import read_tum
from vio.eval.config import Alignment, EvalConfig
from vio.eval.evaluate import evaluate

SECONDS = 8.0
SEED = 3
MAX_ATE_M = 0.02  # short synthetic run, SE3-aligned


@pytest.fixture(scope="module")
def synth_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("e2e") / "seq"
    assert main(["-q", "synth", str(out), "--seconds", str(SECONDS), "--seed", str(SEED), "--static-start", "1.0"]) == 0
    return out


@pytest.fixture(scope="module")
def run_dir(synth_dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("e2e_run") / "run"
    assert main(["-q", "run", str(synth_dataset), "--out", str(out), "--no-loop-closure"]) == 0
    return out


@pytest.mark.slow  # renders a sequence and runs the whole pipeline on it
def test_a_run_writes_every_output_file(run_dir: Path) -> None:
    for name in ("trajectory.txt", "trajectory_online.txt", "keyframes.txt", "landmarks.ply", "stats.json",
                 "config.yaml", "run.log"):
        assert (run_dir / name).is_file(), name
    stats = json.loads((run_dir / "stats.json").read_text())
    assert stats["frames"] == len(stats["tracked_features_per_frame"]) > 100
    assert stats["keyframes"] > 5
    assert set(stats["time_per_stage_ms"]) >= {"decode", "frontend", "backend"}
    assert stats["peak_rss_mb"] > 0 and stats["backend"]["resets"] == 0
    assert Path(stats["dataset"]).is_dir()


@pytest.mark.slow  # renders a sequence and runs the whole pipeline on it
def test_the_synthetic_run_is_accurate_against_the_exact_ground_truth(run_dir: Path, synth_dataset: Path) -> None:
    gt = open_euroc(synth_dataset).ground_truth
    est = read_tum(run_dir / "trajectory.txt")
    assert len(est) >= 0.9 * SECONDS * 20
    res = evaluate(gt, est, EvalConfig(align=Alignment.SE3))
    assert res.ate_stats()["rmse"] < MAX_ATE_M
    # the same estimate with a 20 cm lever-arm error (camera instead of body poses) fails: the check can fail
    T_lever = np.eye(4)
    T_lever[:3, 3] = [0.0, 0.2, 0.0]
    wrong = evaluate(gt, est.with_frame(T_lever, "B"), EvalConfig(align=Alignment.SE3))
    assert wrong.ate_stats()["rmse"] > MAX_ATE_M


@pytest.mark.slow  # renders a sequence and runs the whole pipeline on it
def test_the_online_estimate_is_causal_and_close_to_the_final_one(run_dir: Path) -> None:
    final = read_tum(run_dir / "trajectory.txt")
    online = read_tum(run_dir / "trajectory_online.txt")
    assert len(online) > 0.8 * len(final)
    common, i, j = np.intersect1d(final.t_ns, online.t_ns, return_indices=True)
    assert len(common) == len(online)
    gap = np.linalg.norm(final.p_W_X[i] - online.p_W_X[j], axis=1)
    assert np.median(gap) < 0.02


@pytest.mark.slow  # renders a sequence and runs the whole pipeline on it
def test_vio_eval_of_the_run_folder_writes_the_report(run_dir: Path) -> None:
    assert main(["-q", "eval", str(run_dir), "--align", "se3", "--no-plots"]) == 0
    rep = json.loads((run_dir / "eval" / "report.json").read_text())
    assert rep["align"] == "se3" and rep["pairs"] > 100 and rep["ate"]["rmse"] < MAX_ATE_M


@pytest.mark.slow  # renders a sequence and runs the whole pipeline on it
def test_the_online_estimate_of_a_shorter_run_is_identical_up_to_its_end(synth_dataset: Path, run_dir: Path,
                                                                          tmp_path: Path) -> None:
    """Determinism and causality: the causal estimate at a frame depends only on the data up to it."""
    again = tmp_path / "again"
    assert main(["-q", "run", str(synth_dataset), "--out", str(again), "--no-loop-closure", "--seconds", "3"]) == 0
    a = read_tum(again / "trajectory_online.txt")
    b = read_tum(run_dir / "trajectory_online.txt")
    n = len(a)
    assert n > 20
    np.testing.assert_array_equal(a.t_ns, b.t_ns[:n])
    np.testing.assert_allclose(a.p_W_X, b.p_W_X[:n], atol=1e-9)


def test_the_real_standing_drone_initialises_and_stays_within_2_cm_of_its_start(v101_head: Path, shared_data: Path,
                                                                                tmp_path: Path) -> None:
    out = tmp_path / "head"
    assert main(["-q", "run", str(v101_head), "--out", str(out)]) == 0
    gt = read_tum(shared_data / "reference_trajectories" / "V1_01_groundtruth_tum.txt")
    up_B_gt = gt.R_W_X[0].T @ np.array([0.0, 0.0, 1.0])  # the world's up axis seen from the body (Vicon truth)
    for name in ("trajectory.txt", "trajectory_online.txt"):
        traj = read_tum(out / name)
        assert len(traj) >= 15
        assert np.linalg.norm(traj.p_W_X - traj.p_W_X[0], axis=1).max() < 0.02
        # gravity alignment from the standstill: roll and pitch agree with the ground truth within 2 degrees
        up_B = traj.R_W_X[-1].T @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(np.arccos(np.clip(up_B @ up_B_gt, -1.0, 1.0))) < 2.0


def test_a_sequence_too_short_to_initialise_exits_2_and_writes_nothing(v101_head: Path, tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "short"
    assert main(["-q", "run", str(v101_head), "--out", str(out), "--seconds", "0.3"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "initialis" in err[0]
    assert not out.exists()
