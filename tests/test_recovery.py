"""Tracking loss and recovery: a 2.5 s blackout on a short rendered sequence.

The camera stands still for 4 s (static initialisation at 1 s), the lens is covered from 1.5 s to
4.0 s, then it flies off. After the loss it sees the scene of the keyframes from before it again,
which are only ~3 s old: only the recent-keyframe gap lifted for them (``vio.recovery``) lets the
run relocalise. With ``recovery.relocalise: false`` it cannot, and the poses after the loss go to a
separate, marked segment file.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vio.datasets.faults import Fault, FaultKind, inject
from vio.datasets.synthetic import SynthConfig, generate
from vio.datasets.trajectory_io import read_euroc_csv, read_tum
from vio.recovery import Recovery, RecoveryConfig, split_segments
from vio.runner import run_dataset
from vio.types import KeyframeState, LoopConstraint, TrackingStatus, Trajectory

pytestmark = pytest.mark.slow  # renders sequences and runs the pipeline (CI runs it; -m "not slow" skips)

T0_NS = SynthConfig().t0_ns
LOSS_S = (1.5, 2.5)  # blackout start [s after the first frame], duration [s]


@pytest.fixture(scope="module")
def blackout(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("recovery")
    clean = generate(root / "clean", SynthConfig(seconds=6.5, seed=3, static_start_s=4.0))
    return inject(clean, root / "blackout", [Fault(FaultKind.BLACKOUT, *LOSS_S)])


@pytest.fixture(scope="module")
def runs(blackout: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("recovery_runs")
    off = root / "no_relocalisation.yaml"
    off.write_text("recovery:\n  relocalise: false\n")
    return {"on": run_dataset(blackout, root / "on", show_progress=False),
            "off": run_dataset(blackout, root / "off", config_path=off, show_progress=False)}


def _stats(run: Path) -> dict:
    return json.loads((run / "stats.json").read_text())


def _frames(run: Path) -> list[dict[str, str]]:
    rows = (run / "frames.csv").read_text().splitlines()
    return [dict(zip(rows[0].split(","), r.split(","))) for r in rows[1:]]


def test_the_blackout_is_one_long_loss_event(runs: dict[str, Path]) -> None:
    frames = _frames(runs["on"])
    lost = [int(f["t_ns"]) for f in frames if f["tracking"] == "lost"]
    assert lost and (lost[-1] - lost[0]) * 1e-9 >= 2.0  # the fault took effect
    events = _stats(runs["on"])["recovery"]["events"]
    assert len(events) == 1 and events[0]["kind"] == "tracking lost"
    assert events[0]["lost_from_t_ns"] == lost[0] and events[0]["lost_to_t_ns"] > lost[-1]
    assert all(f["posed"] == "1" for f in frames if int(f["t_ns"]) >= events[0]["lost_from_t_ns"])  # IMU carried it


def test_after_the_loss_the_run_relocalises_in_the_frame_of_before_it(runs: dict[str, Path], blackout: Path) -> None:
    stats = _stats(runs["on"])
    ev = stats["recovery"]["events"][0]
    assert ev["relocalised_t_ns"] is not None and ev["relocalised_t_ns"] >= ev["lost_to_t_ns"]
    assert ev["segment"] == 0 and stats["recovery"]["segments"] == 1
    assert not list(runs["on"].glob("trajectory_segment_*.txt"))
    # the loop that relocalised crosses the loss: query after it, match before it
    crossing = [c for c in stats["loop_closures"] if c["query_t_ns"] == ev["relocalised_t_ns"]]
    assert crossing and crossing[0]["match_t_ns"] < ev["lost_from_t_ns"]
    flagged = [int(f["t_ns"]) for f in _frames(runs["on"]) if f["relocalised"] == "1"]
    assert ev["relocalised_t_ns"] in flagged
    # poses after the loss vs ground truth in the frame fitted before it: the part before the loss is a
    # standstill, where positions cannot fix a rotation, so the fit is the pose at its last frame
    est = read_tum(runs["on"] / "trajectory.txt")
    gt = read_euroc_csv(blackout / "mav0" / "state_groundtruth_estimate0" / "data.csv")
    t = np.asarray(est.t_ns)
    T_est = est.matrices()
    j = np.searchsorted(gt.t_ns, t)
    assert np.array_equal(np.asarray(gt.t_ns)[j], t)  # 200 Hz ground truth holds every frame time
    T_gt = gt.matrices()[j]
    p_gt = T_gt[:, :3, 3]
    k = int(np.flatnonzero(t < ev["lost_from_t_ns"])[-1])
    A = T_gt[k] @ np.linalg.inv(T_est[k])
    after = t >= ev["lost_to_t_ns"]
    err = np.linalg.norm((A[None] @ T_est[after])[:, :3, 3] - p_gt[after], axis=1)
    moved = np.linalg.norm(p_gt[after] - p_gt[k], axis=1).max()
    assert moved > 0.5  # the camera did fly off after the loss (1.6 m)
    assert err.max() < 0.015, err.max()  # 4.9 mm measured


def test_without_relocalisation_the_segments_are_separate_marked_files(runs: dict[str, Path]) -> None:
    stats = _stats(runs["off"])
    ev = stats["recovery"]["events"][0]
    assert ev["relocalised_t_ns"] is None and ev["segment"] == 1 and stats["recovery"]["segments"] == 2
    main, seg = runs["off"] / "trajectory.txt", runs["off"] / "trajectory_segment_1.txt"
    assert "segment 0 of 2" in main.read_text() and "NOT the frame of trajectory.txt" in seg.read_text()
    t_main, t_seg = read_tum(main).t_ns, read_tum(seg).t_ns
    assert t_main.max() < ev["lost_to_t_ns"] <= t_seg.min()
    assert len(t_main) + len(t_seg) == stats["frames_estimated"]
    assert not [f for f in _frames(runs["off"]) if f["relocalised"] == "1"]
    assert any("not relocalised" in w["message"] for w in stats["warnings"])


def _kf(i: int, t_s: float) -> KeyframeState:
    return KeyframeState(i, int(t_s * 1e9), np.eye(4), np.zeros(3), np.zeros(3), np.zeros(3))


def test_segments_follow_the_loops_that_connect_the_pieces() -> None:
    """Three losses and a reset: a loop from after the reset to the start brings that piece back; the
    pieces between stay apart; a reset at the frame where tracking returns is part of that loss."""
    rec = Recovery(RecoveryConfig(min_loss_s=1.0))
    losses = ((2.0, 3.5), (5.0, 6.5), (8.0, 9.5))
    for t in np.arange(0.0, 11.0, 0.5):
        status = TrackingStatus.LOST if any(a <= t < b for a, b in losses) else TrackingStatus.OK
        status = TrackingStatus.FEW_FEATURES if t == 4.5 else status  # few features is not lost
        rec.on_frame(int(t * 1e9), status, int(t >= 9.5) + int(t >= 10.0), True)
    assert [e.kind for e in rec.events] == ["tracking lost", "tracking lost", "tracking lost, reset", "reset"]
    kfs = [_kf(i, s) for i, s in enumerate((1.0, 4.0, 7.0, 9.0, 9.7, 10.5))]  # pieces 0, 1, 2, 2, 3, 4
    back = LoopConstraint(query_kf=5, match_kf=0, T_match_query=np.eye(4), num_inliers=40, score=0.1)
    rejected = LoopConstraint(query_kf=1, match_kf=0, T_match_query=np.eye(4), num_inliers=40, score=0.1)
    stats = rec.finish(kfs, kfs, [(back, True), (rejected, False)])
    assert stats["piece_segment"] == [0, 1, 2, 3, 0]  # the rejected loop connects nothing
    assert [e["segment"] for e in stats["events"]] == [1, 2, 3, 0]
    assert [e["relocalised_t_ns"] for e in stats["events"]] == [None, None, None, int(10.5e9)]
    assert stats["events"][3]["correction_m"] == 0.0
    traj = Trajectory.from_matrices(np.arange(0, 22, dtype=np.int64) * 500_000_000, np.tile(np.eye(4), (22, 1, 1)))
    parts = split_segments(traj, stats)
    assert sorted(parts) == [0, 1, 2, 3] and sum(len(p) for p in parts.values()) == 22
    assert parts[0].t_ns.tolist() == [t * 500_000_000 for t in (0, 1, 2, 3, 4, 5, 6, 20, 21)]
