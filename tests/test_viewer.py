"""The Rerun recording of a run: written headless, read back, every entity where it should be."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main
from vio.datasets.trajectory_io import read_tum
from vio.viewer import ground_truth_in_estimate_frame, read_entities

pytest.importorskip("rerun")


def _ply_rows(path: Path) -> int:
    lines = path.read_text().splitlines()
    return len(lines) - lines.index("end_header") - 1


def test_vio_view_logs_every_frame_with_its_pose_tracks_and_the_map(synth_short_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "rec.rrd"
    assert main(["-q", "view", str(synth_short_run), "--out", str(out)]) == 0
    ent = read_entities(out)
    frames = json.loads((synth_short_run / "stats.json").read_text())["frames"]
    posed = len(read_tum(synth_short_run / "trajectory.txt"))
    assert ent["/world/body/cam0/image"] == frames
    assert ent["/world/body/cam0/image/tracks"] == frames
    assert ent["/status/tracks"] == frames
    assert ent["/world/body"] == posed > 0
    for static in ("/world/estimate", "/world/ground_truth", "/world/keyframes", "/world/landmarks"):
        assert ent[static] == 1, static
    assert _ply_rows(synth_short_run / "landmarks.ply") > 0


def test_every_nth_image_only_keeps_the_tracks_of_every_frame(synth_short_run: Path, tmp_path: Path) -> None:
    out = tmp_path / "rec.rrd"
    assert main(["-q", "view", str(synth_short_run), "--out", str(out), "--every", "4"]) == 0
    ent = read_entities(out)
    frames = json.loads((synth_short_run / "stats.json").read_text())["frames"]
    assert ent["/world/body/cam0/image"] == len(range(0, frames, 4))
    assert ent["/world/body/cam0/image/tracks"] == frames


def test_vio_run_viz_streams_the_same_entities_to_a_file(synth_short: Path, tmp_path: Path) -> None:
    rec = tmp_path / "live.rrd"
    run = tmp_path / "run"
    assert main(["-q", "run", str(synth_short), "--out", str(run), "--seconds", "2", "--no-loop-closure",
                 "--viz", str(rec)]) == 0
    ent = read_entities(rec)
    frames = json.loads((run / "stats.json").read_text())["frames"]
    assert ent["/world/body/cam0/image"] == frames
    assert 0 < ent["/world/body"] <= frames
    assert ent["/world/estimate"] == 1 and ent["/world/landmarks"] == 1


def test_ground_truth_is_brought_into_the_estimate_frame(synth_short_run: Path, synth_short: Path) -> None:
    from vio.datasets.euroc import open_euroc

    gt = open_euroc(synth_short).ground_truth
    est = read_tum(synth_short_run / "trajectory.txt")
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [3.0, -2.0, 0.5]
    moved = est.transformed(T)
    assert np.abs(moved.p_W_X - est.p_W_X).max() > 1.0
    gt_W = ground_truth_in_estimate_frame(gt, moved)
    i = np.searchsorted(gt_W.t_ns, moved.t_ns).clip(0, len(gt_W) - 1)
    assert np.sqrt(np.mean(np.sum((gt_W.p_W_X[i] - moved.p_W_X) ** 2, axis=1))) < 0.05


def test_a_folder_that_is_no_run_gets_a_one_line_error(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a run folder" in err[0] and str(tmp_path) in err[0]
