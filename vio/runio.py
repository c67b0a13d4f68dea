"""Writing a run directory of ``vio run`` (everything goes through one atomic folder).

Layout of ``RUN_DIR``:

* ``trajectory.txt``: TUM (t tx ty tz qx qy qz qw), body (= IMU) poses in the
  world frame, one per processed stereo frame, the best final estimate.
* ``trajectory_odom.txt``: TUM, the odometry-only final estimate (before loop closure;
  equal to ``trajectory.txt`` when no loop was closed or loop closure is off).
* ``trajectory_online.txt``: TUM, the causal estimate as it was at each frame.
* ``keyframes.txt``: TUM, keyframe body poses.
* ``landmarks.ply``: ASCII PLY point cloud of the map, world frame [m].
* ``stats.json``: counts, timings (ms), wall time, peak RSS, the dataset path.
* ``config.yaml``: the full effective configuration.
* ``run.log``: the log of the run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vio.datasets.trajectory_io import write_tum
from vio.stats import jsonable
from vio.types import RunResult, Trajectory


def write_ply(path: Path, points_W: np.ndarray) -> None:
    """Write (M, 3) world points [m] as an ASCII PLY file."""
    points_W = np.asarray(points_W, dtype=np.float64).reshape(-1, 3)
    header = (
        "ply\nformat ascii 1.0\ncomment vio map, world frame, metres\n"
        f"element vertex {len(points_W)}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
    )
    body = "".join(f"{x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in points_W)
    path.write_text(header + body, encoding="utf-8")


def keyframe_trajectory(result: RunResult) -> Trajectory:
    """Keyframe body poses as a trajectory."""
    kfs = result.keyframes
    if not kfs:
        return Trajectory.empty()
    return Trajectory.from_matrices(np.array([k.t_ns for k in kfs], np.int64), np.stack([k.T_W_B for k in kfs]))


def write_run(run_dir: Path, result: RunResult, config_yaml: str, log_text: str, extra_stats: dict[str, Any]) -> None:
    """Write every file of a run directory into ``run_dir`` (an already-created temporary folder)."""
    header = "vio estimate: body (IMU) frame B in world W (gravity along -z)"
    write_tum(run_dir / "trajectory.txt", result.trajectory, header=header + ", final smoothed")
    odom = result.trajectory_odom if result.trajectory_odom is not None else result.trajectory
    write_tum(run_dir / "trajectory_odom.txt", odom, header=header + ", final smoothed odometry (no loop closure)")
    write_tum(run_dir / "trajectory_online.txt", result.trajectory_online, header=header + ", causal online")
    write_tum(run_dir / "keyframes.txt", keyframe_trajectory(result), header=header + ", keyframes")
    write_ply(run_dir / "landmarks.ply", result.landmarks_W)
    stats = dict(result.stats) | extra_stats
    (run_dir / "stats.json").write_text(json.dumps(jsonable(stats), indent=2) + "\n", encoding="utf-8")
    (run_dir / "config.yaml").write_text(config_yaml, encoding="utf-8")
    (run_dir / "run.log").write_text(log_text, encoding="utf-8")

