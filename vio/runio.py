"""Writing a run directory of ``vio run`` (everything goes through one atomic folder).

Layout of ``RUN_DIR``:

* ``trajectory.txt``: TUM (t tx ty tz qx qy qz qw), body (= IMU) poses in the
  world frame, one per processed stereo frame, the best final estimate.
* ``trajectory_segment_N.txt``: TUM, only after a tracking loss or reset the run could not
  relocalise from (:mod:`vio.recovery`): the poses of segment N, in a frame of their own;
  ``trajectory.txt`` then holds segment 0 only (both say so in their ``#`` header).
* ``trajectory_odom.txt``: TUM, the odometry-only final estimate (before loop closure;
  equal to ``trajectory.txt`` when no loop was closed or loop closure is off).
* ``trajectory_online.txt``: TUM, the causal estimate as it was at each frame.
* ``keyframes.txt``: TUM, keyframe body poses.
* ``trajectory_cov.txt``: pose covariance of each ``trajectory_odom.txt`` pose (with
  ``backend.pose_covariance_every`` > 0): ``t[s]`` then the 36 values of a row-major 6x6 in ROS order
  ``[dp_W (x y z), dtheta_W (x y z)]``, position and small-angle rotation perturbations in the world frame.
* ``landmarks.ply``: ASCII PLY point cloud of the map, world frame [m].
* ``map/``: the saved map (``map.yaml`` + ``map.npz``, :mod:`vio.mapstore`; with loop closure on).
* ``stats.json``: counts, timings (ms), wall time, peak RSS, the dataset path.
* ``config.yaml``: the full effective configuration.
* ``frames.csv``: the per-frame health record (``vio.health``: tracking, tracks, stereo
  matches, keyframe, IMU status, posed, reset / loop-closure / relocalised flags).
* ``run.log``: the log of the run (INFO and above, whatever the console's verbosity).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from vio.datasets.trajectory_io import write_tum
from vio.mapstore import save_map
from vio.recovery import write_segments
from vio.health import write_frames_csv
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


def relocalisation_times(stats: dict[str, Any]) -> list[int]:
    """Data times [ns] at which the run was relocalised: in a prior map (``stats["map"]``) and after a
    tracking loss or a reset (``stats["recovery"]["events"]``)."""
    times = []
    reloc = ((stats.get("map") or {}).get("relocalisation")) or {}
    if reloc.get("t_ns") is not None:
        times.append(int(reloc["t_ns"]))
    for event in (stats.get("recovery") or {}).get("events") or []:
        if event.get("relocalised_t_ns") is not None:
            times.append(int(event["relocalised_t_ns"]))
    return times


def write_pose_covariances(path: Path, t_ns: np.ndarray, cov: np.ndarray) -> None:
    """``trajectory_cov.txt``: per line ``t[s]`` (9 decimals, as TUM) and a (6, 6) covariance row-major."""
    from vio.datasets.table import ns_to_seconds_str

    lines = ["# timestamp[s] then the row-major 6x6 pose covariance, ROS order [x y z rot_x rot_y rot_z]: "
             "position p_W [m^2] and small-angle rotation R = Exp(dtheta_W) R_hat [rad^2], both in world frame W"]
    flat = np.asarray(cov, np.float64).reshape(-1, 36).tolist()
    lines += [ns_to_seconds_str(t) + " " + " ".join(map(repr, row)) for t, row in zip(np.asarray(t_ns).tolist(), flat)]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def write_run(run_dir: Path, result: RunResult, config_yaml: str, log_text: str, extra_stats: dict[str, Any]) -> None:
    """Write every file of a run directory into ``run_dir`` (an already-created temporary folder)."""
    header = "vio estimate: body (IMU) frame B in world W (gravity along -z)"
    if result.stats.get("backend", {}).get("imu_mode") == "stereo-only":
        header = "vio estimate: body (IMU) frame B in world W = the first body pose (stereo only, no gravity alignment)"
    write_segments(run_dir, result.trajectory, header + ", final smoothed", result.stats.get("recovery"))
    odom = result.trajectory_odom if result.trajectory_odom is not None else result.trajectory
    write_tum(run_dir / "trajectory_odom.txt", odom, header=header + ", final smoothed odometry (no loop closure)")
    write_tum(run_dir / "trajectory_online.txt", result.trajectory_online, header=header + ", causal online")
    write_tum(run_dir / "keyframes.txt", keyframe_trajectory(result), header=header + ", keyframes")
    write_ply(run_dir / "landmarks.ply", result.landmarks_W)
    if result.pose_covariance is not None:
        write_pose_covariances(run_dir / "trajectory_cov.txt", *result.pose_covariance)
    if result.saved_map is not None:
        save_map(run_dir / "map", result.saved_map)
    stats = dict(result.stats) | extra_stats
    if result.health is not None:
        loops = [c["query_t_ns"] for c in stats.get("loop_closures") or [] if c.get("query_t_ns") is not None]
        write_frames_csv(run_dir / "frames.csv", result.health, loops, relocalisation_times(stats))
    (run_dir / "stats.json").write_text(json.dumps(jsonable(stats), indent=2) + "\n", encoding="utf-8")
    (run_dir / "config.yaml").write_text(config_yaml, encoding="utf-8")
    (run_dir / "run.log").write_text(log_text, encoding="utf-8")

