"""``run_dataset`` with loop closure on and off: the switch reaches the pipeline, the odometry file is written."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from vio.runner import run_dataset


def _data_rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if not ln.startswith("#")]


def test_with_loop_closure_every_keyframe_is_queried_and_without_a_loop_the_final_is_the_odometry(
        tmp_path: Path, v101_head: Path) -> None:
    out = run_dataset(v101_head, tmp_path / "run", show_progress=False)
    stats = json.loads((out / "stats.json").read_text())
    assert stats["keyframes"] > 0
    # the detector ran at every keyframe of the odometry
    assert stats["loop"]["keyframes"] == stats["keyframes"]
    # 2 s of a standing drone: no keyframe is old enough to be a candidate, so no loop was closed ...
    assert stats["loop_closures_accepted"] == 0 == len(stats["loop_closures"])
    # ... and the corrected trajectory is the odometry itself
    assert _data_rows(out / "trajectory_odom.txt") == _data_rows(out / "trajectory.txt")


def test_turning_loop_closure_off_overrides_the_configuration_and_skips_the_detector(
        tmp_path: Path, v101_head: Path) -> None:
    out = run_dataset(v101_head, tmp_path / "run", show_progress=False, loop_closure=False)
    config = yaml.safe_load((out / "config.yaml").read_text())
    assert config["loop"]["enabled"] is False
    stats = json.loads((out / "stats.json").read_text())
    assert "loop" not in stats  # no detector statistics: the loop closer was never built
    assert stats["loop_closures_accepted"] == 0
    assert (out / "trajectory_odom.txt").is_file()
