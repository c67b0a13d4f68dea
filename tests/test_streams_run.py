"""Real sensor streams end to end: an IMU gap, no IMU (flag and missing imu0), and a moving start.

Short synthetic sequences; bounds are written here, the benchmark numbers are in the README.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main
from vio.datasets.euroc import open_euroc
from vio.datasets.trajectory_io import read_tum
from vio.eval.config import Alignment, EvalConfig
from vio.eval.evaluate import evaluate

MAX_ATE_M = 0.02  # 4 s synthetic runs, SE3-aligned


def _link_copy(src: Path, dst: Path) -> Path:
    """A copy of the ASL folder ``src`` with hard links (the csv files edited later are replaced, not written through)."""
    subprocess.run(["cp", "-al", str(src), str(dst)], check=True)
    return dst


def _drop_imu_rows(root: Path, lo_s: float, hi_s: float) -> int:
    """Remove the IMU rows in [first frame + lo_s, first frame + hi_s]; returns how many went."""
    t0 = int(open_euroc(root).frame_t_ns[0])
    p = root / "mav0" / "imu0" / "data.csv"
    lines = p.read_text().splitlines(keepends=True)
    keep = [ln for ln in lines if ln.startswith("#") or not ln.strip()
            or not t0 + lo_s * 1e9 <= int(ln.split(",", 1)[0]) <= t0 + hi_s * 1e9]
    p.unlink()  # a new file, not a write through the hard link
    p.write_text("".join(keep))
    return len(lines) - len(keep)


def _run(dataset: Path, out: Path, *extra: str) -> dict:
    assert main(["-q", "run", str(dataset), "--out", str(out), "--no-loop-closure", *extra]) == 0
    return json.loads((out / "stats.json").read_text())


def _ate(dataset: Path, run: Path) -> float:
    res = evaluate(open_euroc(dataset).ground_truth, read_tum(run / "trajectory.txt"), EvalConfig(align=Alignment.SE3))
    return float(res.ate_stats()["rmse"])


def _messages(stats: dict) -> list[str]:
    return [w["message"] if isinstance(w, dict) else str(w) for w in stats.get("warnings", [])]


@pytest.fixture(scope="module")
def no_imu_run(synth_short: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("streams") / "no_imu"
    _run(synth_short, out, "--no-imu")
    return out


@pytest.mark.slow  # runs the pipeline
def test_an_imu_gap_is_bridged_with_vision_and_named_in_the_warnings(synth_short: Path, tmp_path: Path) -> None:
    data = _link_copy(synth_short, tmp_path / "gap")
    assert _drop_imu_rows(data, 2.0, 2.3) > 50  # the gap is there
    assert len(open_euroc(data).imu_stats.gaps) == 1
    stats = _run(data, tmp_path / "run")
    backend = stats["backend"]
    assert backend["resets"] == 0
    assert backend["imu_status_frames"]["gap"] >= 5
    assert len(backend["imu_gaps"]) == 1 and backend["imu_gaps"][0]["t_end_ns"] is not None
    msgs = _messages(stats)
    assert any("IMU gap at +2.0" in m and "bridged with vision" in m for m in msgs), msgs
    assert any("IMU back at" in m for m in msgs), msgs
    assert stats["frames_estimated"] >= 0.99 * stats["frames"]
    assert _ate(data, tmp_path / "run") < MAX_ATE_M


@pytest.mark.slow  # runs the pipeline
def test_a_stereo_only_run_is_posed_and_bounded(synth_short: Path, no_imu_run: Path) -> None:
    stats = json.loads((no_imu_run / "stats.json").read_text())
    assert stats["backend"]["imu_mode"] == "stereo-only"
    assert stats["backend"]["imu_status_frames"]["none"] == stats["frames"]
    assert stats["frames_estimated"] == stats["frames"]
    header = (no_imu_run / "trajectory.txt").read_text().splitlines()[0]
    assert "first body pose" in header and "no gravity alignment" in header
    first = read_tum(no_imu_run / "trajectory.txt").matrices()[0]
    np.testing.assert_allclose(first, np.eye(4), atol=5e-3)  # world = the first body pose
    assert _ate(synth_short, no_imu_run) < MAX_ATE_M
    assert any("stereo-only mode" in m for m in _messages(stats))


@pytest.mark.slow  # runs the pipeline
def test_a_dataset_without_imu0_runs_stereo_only_with_a_warning(synth_short: Path, no_imu_run: Path,
                                                                 tmp_path: Path) -> None:
    data = _link_copy(synth_short, tmp_path / "no_imu0")
    shutil.rmtree(data / "mav0" / "imu0")
    stats = _run(data, tmp_path / "run")
    msgs = _messages(stats)
    assert any("imu0: folder not found; no IMU" in m for m in msgs), msgs
    assert any("stereo-only mode" in m and "the dataset has no IMU" in m for m in msgs), msgs
    # the same path as --no-imu: the same trajectory
    assert (tmp_path / "run" / "trajectory.txt").read_bytes() == (no_imu_run / "trajectory.txt").read_bytes()


@pytest.mark.slow  # renders a sequence and runs the pipeline
def test_a_moving_start_is_posed_from_the_first_frame(tmp_path: Path) -> None:
    data = tmp_path / "moving"
    assert main(["-q", "synth", str(data), "--seconds", "4", "--seed", "12", "--static-start", "0"]) == 0
    stats = _run(data, tmp_path / "run")
    assert stats["backend"]["imu_status_frames"]["uninitialised"] >= 10  # the moving start took a while
    est = read_tum(tmp_path / "run" / "trajectory.txt")
    assert len(est) == stats["frames"]
    assert est.t_ns[0] == open_euroc(data).frame_t_ns[0]
    assert any("posed by stereo odometry" in m for m in _messages(stats))
    assert _ate(data, tmp_path / "run") < MAX_ATE_M
