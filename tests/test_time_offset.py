"""Camera-IMU time offset: the Gauss-Newton solve on exact rotations, the IMU retiming, and whole runs with the
IMU clock shifted (the offset recovered, the stats keys) or not (nothing applied, output unchanged)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.backend.config import TimeOffsetConfig
from vio.backend.timeoffset import ImuRetimer, TimeOffsetEstimator, solve_time_offset
from vio.types import FrameObservations, ImuBatch, StereoFrame, TrackingStatus


def _omega(t: np.ndarray) -> np.ndarray:
    """(N, 3) smooth body rate [rad/s] with enough angular acceleration to see a shift."""
    t = np.asarray(t, np.float64)[:, None]
    return np.hstack([0.8 * np.sin(2.1 * t), 0.6 * np.cos(1.3 * t + 0.4), 0.5 * np.sin(3.1 * t + 1.0)])


def _rotations(t0: np.ndarray, t1: np.ndarray, steps: int = 200) -> Rotation:
    """Exact-enough rotations R_Bprev_Bcur over each [t0, t1] [s] (fine midpoint integration)."""
    R = Rotation.identity(len(t0))
    h = (t1 - t0) / steps
    for k in range(steps):
        R = R * Rotation.from_rotvec(_omega(t0 + (k + 0.5) * h) * h[:, None])
    return R


def _scene(td: float, bias: np.ndarray, noise: float = 0.0, seconds: float = 6.0, seed: int = 0):
    """Gyro at 200 Hz in an IMU clock running ``td`` late (t_imu = t_cam + td), frames at 20 Hz."""
    rng = np.random.default_rng(seed)
    t_cam = np.arange(0.2, seconds, 0.05)
    t_imu = np.arange(0.0, seconds + 0.3, 0.005)
    gyro = _omega(t_imu - td) + bias  # the sample stamped t_imu was taken at camera time t_imu - td
    R_vis = list(_rotations(t_cam[:-1], t_cam[1:]) * Rotation.from_rotvec(rng.normal(0, noise, (len(t_cam) - 1, 3))))
    return (t_imu * 1e9).astype(np.int64), gyro, (t_cam * 1e9).astype(np.int64), R_vis


@pytest.mark.parametrize("td", [0.015, -0.02, 0.0])
def test_solve_recovers_shift_and_bias(td: float) -> None:
    bias = np.array([0.01, -0.02, 0.005])
    t_g, w, t_c, R_vis = _scene(td, bias, noise=1e-4)
    sol = solve_time_offset(t_g, w, t_c[:-1], t_c[1:], Rotation.concatenate(R_vis), 0.0, np.zeros(3), 0.2)
    assert sol is not None
    est, sigma, b, used = sol
    assert used == len(R_vis)
    assert abs(est - td) < 5e-4, (est, td)
    assert 0 < sigma < 2e-4
    assert abs(est - td) < 4 * sigma  # the sigma is honest
    np.testing.assert_allclose(b, bias, atol=2e-3)


def _obs(t_ns: int, R: np.ndarray | None) -> FrameObservations:
    e = np.zeros((0, 2))
    return FrameObservations(t_ns=int(t_ns), track_ids=np.zeros(0, np.int64), uv_left=e, uv_right=e,
                             is_keyframe=False, status=TrackingStatus.OK, R_Cprev_Ccur=R)


def test_estimator_applies_only_a_significant_offset() -> None:
    R_B_C = Rotation.from_euler("xyz", [90, 0, 90], degrees=True).as_matrix()  # any camera mounting
    for td, expect_applied in ((0.018, True), (0.0, False)):
        t_g, w, t_c, R_vis = _scene(td, np.zeros(3), noise=2e-4, seed=3)
        est = TimeOffsetEstimator(R_B_C, TimeOffsetConfig(replay_s=0.0))
        est.add_imu(ImuBatch(t_g, w, np.zeros_like(w)))
        est.add_frame(_obs(t_c[0], None))
        for t, R in zip(t_c[1:], R_vis):
            est.add_frame(_obs(t, R_B_C.T @ R.as_matrix() @ R_B_C))  # in the camera frame, as the frontend gives it
        s = est.stats()
        assert s["time_offset_solves"] > 0 and s["time_offset_sigma_s"] < 5e-4
        if expect_applied:
            assert abs(s["time_offset_s"] - td) < 1e-3
        else:
            assert s["time_offset_s"] == 0.0 and est.offset_ns == 0  # within noise: nothing applied


def _run_estimator(td: float, cfg: TimeOffsetConfig, seconds: float) -> TimeOffsetEstimator:
    R_B_C = np.eye(3)
    t_g, w, t_c, R_vis = _scene(td, np.zeros(3), noise=2e-4, seconds=seconds, seed=4)
    est = TimeOffsetEstimator(R_B_C, cfg)
    est.add_imu(ImuBatch(t_g, w, np.zeros_like(w)))
    est.add_frame(_obs(t_c[0], None))
    for t, R in zip(t_c[1:], R_vis):
        est.add_frame(_obs(t, R.as_matrix()))
    return est


def test_solves_back_off_while_the_offset_is_settled() -> None:
    every = TimeOffsetConfig(replay_s=0.0, window_s=6.0, max_update_interval_s=1.0)  # a solve every second
    backoff = TimeOffsetConfig(replay_s=0.0, window_s=6.0, max_update_interval_s=8.0)
    plain, fewer = _run_estimator(0.0, every, 30.0), _run_estimator(0.0, backoff, 30.0)
    assert plain.solves >= 25
    assert fewer.solves <= 8  # 1, 2, 4, 8, 8, ... seconds apart
    assert plain.offset_ns == fewer.offset_ns == 0 and abs(fewer.estimate_s) < 1e-3
    shifted = _run_estimator(0.018, backoff, 12.0)  # a real offset is applied as before
    assert shifted.changes >= 1 and abs(shifted.offset_ns * 1e-9 - 0.018) < 1e-3


def _source(n: int = 8):
    t_imu = np.arange(0, 60_000_000 * (n + 1), 5_000_000, dtype=np.int64)
    g = np.stack([np.sin(t_imu * 1e-8), np.cos(t_imu * 1e-8), t_imu * 1e-10], axis=1)
    imu = ImuBatch(t_imu, g, g * 2)
    img = np.zeros((2, 2), np.uint8)
    prev = None
    for i in range(n):
        t = 100_000_000 + 50_000_000 * i
        yield StereoFrame(i, t, img, img), None if prev is None else imu.slice(prev, t)
        prev = t


def test_retimer_passes_through_and_shifts() -> None:
    plain = list(_source())
    same = list(ImuRetimer(_source(), lambda: 0))
    for (f0, b0), (f1, b1) in zip(plain, same):
        assert f0.t_ns == f1.t_ns
        assert (b0 is None and b1 is None) or np.array_equal(b0.t_ns, b1.t_ns)
    td = 12_000_000
    raw = []
    shifted = list(ImuRetimer(_source(), lambda: td, raw.append))
    assert [f.t_ns for f, _ in shifted] == [f.t_ns for f, _ in plain]
    t_all, i_all = np.unique(np.concatenate([b.t_ns for b in raw]), return_index=True)
    full = ImuBatch(t_all, np.concatenate([b.gyro_rad_s for b in raw])[i_all],
                    np.concatenate([b.acc_m_s2 for b in raw])[i_all])
    last_f, last_b = shifted[-1]
    assert last_b.t_ns[-1] == last_f.t_ns - td  # the IMU ends at the last frame's raw stamp: nothing to wait for
    for (f_prev, _), (f, b) in zip(shifted[:-2], shifted[1:-1]):
        assert b.t_ns[0] == f_prev.t_ns and b.t_ns[-1] == f.t_ns  # exactly the frame interval, in camera time
        g_raw, _ = full.interpolate(b.t_ns + td)
        np.testing.assert_allclose(b.gyro_rad_s, g_raw, atol=1e-12)  # the IMU of t_cam + td


def shift_imu(src: Path, dst: Path, shift_s: float) -> Path:
    """A hard-linked copy of a EuRoC folder with every IMU stamp plus ``shift_s``."""
    shutil.copytree(src, dst, copy_function=os.link)
    csv = dst / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text(encoding="utf-8").splitlines()
    out = [ln if ln.startswith("#") or not ln.strip() else
           f"{int(ln.split(',', 1)[0]) + int(round(shift_s * 1e9))},{ln.split(',', 1)[1]}" for ln in lines]
    csv.unlink()  # a new file: the original keeps its stamps
    csv.write_text("\n".join(out) + "\n", encoding="utf-8")
    return dst


def test_shifted_imu_run_recovers_offset(synth_short: Path, tmp_path: Path) -> None:
    from vio.cli import main

    data = shift_imu(synth_short, tmp_path / "shifted", 0.015)
    assert (synth_short / "mav0" / "imu0" / "data.csv").read_text() != (data / "mav0" / "imu0" / "data.csv").read_text()
    cfg = tmp_path / "c.yaml"
    cfg.write_text("backend:\n  time_offset:\n    min_pairs: 20\n    update_interval_s: 0.5\n", encoding="utf-8")
    out = tmp_path / "run"
    assert main(["-q", "run", str(data), "--out", str(out), "--no-loop-closure", "--config", str(cfg)]) == 0
    s = json.loads((out / "stats.json").read_text())
    assert abs(s["time_offset_s"] - 0.015) < 0.002, s["time_offset_s"]
    assert 0 < s["time_offset_sigma_s"] < 0.001
    assert s["time_offset_replayed"] is True
    assert "check synchronisation" in (out / "run.log").read_text()


def test_clean_run_applies_nothing(synth_short_run: Path) -> None:
    s = json.loads((synth_short_run / "stats.json").read_text())
    assert s["time_offset_s"] == 0.0 and s["time_offset_estimated"] is True
    est = s["time_offset_estimate_s"]
    assert est is None or abs(est) < 0.002


def test_time_offset_flag_sets_initial(tmp_path: Path) -> None:
    from vio.config import VioConfig
    from vio.errors import ConfigError
    from vio.runner import with_time_offset

    c = VioConfig()
    assert with_time_offset(c, None, None) is c
    assert with_time_offset(c, 0.01, (0.002, 0.002)).backend.time_offset.initial_s == 0.01
    assert with_time_offset(c, None, (0.002, 0.003)).backend.time_offset.initial_s == 0.002
    with pytest.raises(ConfigError, match="backend.time_offset.initial_s"):
        with_time_offset(c, 0.5, None)
