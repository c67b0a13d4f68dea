"""``vio run`` with loop closure: the flag, the odometry-only trajectory and the stats keys."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vio.commands import run as run_cmd


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    run_cmd.add_parser(parser.add_subparsers())
    return parser.parse_args(["run", "DATA", *argv])


def test_loop_closure_is_on_by_default_and_can_be_turned_off() -> None:
    assert _parse([]).loop_closure is True
    assert _parse(["--no-loop-closure"]).loop_closure is False
    assert _parse(["--loop-closure"]).loop_closure is True


def test_a_run_writes_the_odometry_trajectory_and_the_loop_statistics(tmp_path: Path, v101_head: Path) -> None:
    out = run_cmd.run_dataset(v101_head, tmp_path / "run", show_progress=False)
    stats = json.loads((out / "stats.json").read_text())
    for key in ("loop_closures", "loop_closures_accepted", "loop_candidates", "loop_rejected", "loop"):
        assert key in stats
    assert isinstance(stats["loop_closures"], list)
    # 2 s of flight: nothing is old enough to be a loop candidate
    assert stats["loop_closures_accepted"] == 0 == len(stats["loop_closures"])
    assert stats["loop"]["keyframes"] == stats["keyframes"]
    odom = (out / "trajectory_odom.txt").read_text().splitlines()
    final = (out / "trajectory.txt").read_text().splitlines()
    assert [ln for ln in odom if not ln.startswith("#")] == [ln for ln in final if not ln.startswith("#")]
