"""A run folder as ROS messages in a bag (``vio export RUN_DIR --bag OUT.mcap``), for RViz / Foxglove / rosbag tools.

Topics (``prefix`` default ``/vio``; frame names configurable, REP 105 layout)::

    {prefix}/odometry       nav_msgs/msg/Odometry, frame odom -> child base_link, one per pose of
                            trajectory_odom.txt (the odometry; trajectory.txt when absent)
    /tf                     tf2_msgs/msg/TFMessage per pose: map -> odom (the loop-closure
                            correction T_map_odom = T_map_B inv(T_odom_B)) and odom -> base_link
    {prefix}/path           nav_msgs/msg/Path in map, trajectory.txt (the best estimate), once at its end
    {prefix}/landmarks      sensor_msgs/msg/PointCloud2 (x y z float32) of landmarks.ply, in odom
                            (the map points are not moved by loop closure), once at the end
    {prefix}/loop_closures  visualization_msgs/msg/MarkerArray, one LINE_LIST per accepted loop of
                            stats.json (query keyframe -> match keyframe, keyframes.txt positions),
                            at the query keyframe's time

base_link is the body (= IMU) frame B. Every stamp is a data time (the pose's frame time), and
each message's log time equals its header stamp.

Odometry covariance (ROS order x y z rot_x rot_y rot_z, row-major 6x6): the pose covariance comes
from ``trajectory_cov.txt`` (one line per pose: ``timestamp[s]`` then the 36 values, matched by
exact timestamp) when the run folder has it; otherwise, and for the twist, it is "unknown" by the
ROS convention: element 0 is -1, the rest 0. The twist (body-frame linear and angular velocity)
is a central finite difference of consecutive odometry poses.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vio.datasets.bag_convert import transform_msg
from vio.datasets.rosmsg import build, header, kind_for_output, open_bag_writer
from vio.errors import DatasetError
from vio.types import Trajectory

__all__ = ["ExportFrames", "ExportSummary", "export_run", "read_ply_points", "read_pose_covariances"]

UNKNOWN_COV = np.concatenate([[-1.0], np.zeros(35)])


@dataclass(frozen=True)
class ExportFrames:
    """Frame ids and topic prefix of an export."""

    map: str = "map"
    odom: str = "odom"
    base: str = "base_link"
    prefix: str = "/vio"


@dataclass(frozen=True)
class ExportSummary:
    """What :func:`export_run` wrote: ``counts`` topic -> messages; ``covariance`` "trajectory_cov.txt" or "unknown"."""

    path: Path
    kind: str
    counts: dict[str, int]
    covariance: str
    loops: int


def read_ply_points(path: Path) -> np.ndarray:
    """(M, 3) float64 vertices of an ASCII PLY file as ``vio run`` writes it [m]."""
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise DatasetError(path, f"cannot read PLY: {err}") from None
    try:
        end = lines.index("end_header")
    except ValueError:
        raise DatasetError(path, "not a PLY file (no end_header line)") from None
    head = lines[:end]
    if "format ascii 1.0" not in head:
        raise DatasetError(path, "only ASCII PLY files are supported")
    count = next((int(ln.split()[2]) for ln in head if ln.startswith("element vertex")), 0)
    rows = lines[end + 1 : end + 1 + count]
    try:
        pts = np.array([[float(v) for v in r.split()[:3]] for r in rows], dtype=np.float64).reshape(-1, 3)
    except ValueError:
        raise DatasetError(path, "malformed vertex line") from None
    if len(pts) != count:
        raise DatasetError(path, f"header says {count} vertices, file has {len(pts)}")
    return pts


def read_pose_covariances(path: Path) -> dict[int, np.ndarray]:
    """``trajectory_cov.txt`` -> {t_ns: (36,) row-major 6x6 covariance in ROS order (x y z rot_x rot_y rot_z)}."""
    from vio.datasets.table import float_columns, read_table, seconds_column_ns

    table = read_table(path, 37)
    t = seconds_column_ns(table, 0)
    vals = float_columns(table, slice(1, 37))
    return {int(ti): v for ti, v in zip(t.tolist(), vals)}


def _pose(ts: Any, T: np.ndarray) -> Any:
    x, y, z, w = Rotation.from_matrix(T[:3, :3]).as_quat()  # ROS quaternions are x y z w, like scipy
    return build(ts, "geometry_msgs/msg/Pose",
                 position=build(ts, "geometry_msgs/msg/Point", x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                 orientation=build(ts, "geometry_msgs/msg/Quaternion", x=float(x), y=float(y), z=float(z), w=float(w)))


def body_twist(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """(N, 3) linear velocity [m/s] and (N, 3) angular rate [rad/s], both in the body frame, by central differences."""
    n = len(traj)
    v, w = np.zeros((n, 3)), np.zeros((n, 3))
    if n < 2:
        return v, w
    t = traj.t_ns.astype(np.float64) * 1e-9
    lo, hi = np.maximum(np.arange(n) - 1, 0), np.minimum(np.arange(n) + 1, n - 1)
    dt = (t[hi] - t[lo])[:, None]
    v_W = (traj.p_W_X[hi] - traj.p_W_X[lo]) / dt
    v = np.einsum("nji,nj->ni", traj.R_W_X, v_W)  # R_W_B^T v_W
    R_rel = np.einsum("nji,njk->nik", traj.R_W_X[lo], traj.R_W_X[hi])  # R_B(lo)_B(hi)
    w = Rotation.from_matrix(R_rel).as_rotvec() / dt
    return v, w


def _cloud(ts: Any, t_ns: int, frame: str, pts: np.ndarray) -> Any:
    fields = [build(ts, "sensor_msgs/msg/PointField", name=n, offset=4 * i, datatype=7, count=1)  # 7 = FLOAT32
              for i, n in enumerate("xyz")]
    data = np.ascontiguousarray(pts, dtype="<f4").reshape(-1).view(np.uint8)
    return build(ts, "sensor_msgs/msg/PointCloud2", header=header(ts, t_ns, frame), height=1, width=len(pts),
                 fields=fields, is_bigendian=False, point_step=12, row_step=12 * len(pts), data=data, is_dense=True)


def _loop_marker(ts: Any, t_ns: int, frame: str, i: int, a: np.ndarray, b: np.ndarray) -> Any:
    pts = [build(ts, "geometry_msgs/msg/Point", x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in (a, b)]
    return build(ts, "visualization_msgs/msg/Marker", header=header(ts, t_ns, frame), ns="loop_closures", id=i,
                 type=5, action=0, pose=_pose(ts, np.eye(4)),  # 5 = LINE_LIST, 0 = ADD
                 scale=build(ts, "geometry_msgs/msg/Vector3", x=0.02),
                 color=build(ts, "std_msgs/msg/ColorRGBA", r=1.0, g=0.2, b=0.1, a=1.0), points=pts)


def _read_run(run: Path) -> tuple[Trajectory, Trajectory, Trajectory, np.ndarray, list[dict[str, Any]]]:
    from vio.datasets.trajectory_io import read_tum

    for name in ("trajectory.txt", "keyframes.txt", "landmarks.ply", "stats.json"):
        if not (run / name).is_file():
            raise DatasetError(run / name, "not found (is this a vio run folder?)")
    final = read_tum(run / "trajectory.txt", "B")
    odom = read_tum(run / "trajectory_odom.txt", "B") if (run / "trajectory_odom.txt").is_file() else final
    kfs = read_tum(run / "keyframes.txt", "B")
    try:
        stats = json.loads((run / "stats.json").read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise DatasetError(run / "stats.json", f"cannot read: {err}") from None
    loops = stats.get("loop_closures") or []
    if len(final) == 0:
        raise DatasetError(run / "trajectory.txt", "no poses to export")
    return final, odom, kfs, read_ply_points(run / "landmarks.ply"), loops


def export_run(run_dir: str | Path, out: str | Path, storage: str | None = None,
               frames: ExportFrames = ExportFrames()) -> ExportSummary:
    """Write the run folder ``run_dir`` as ROS messages into the bag ``out`` (atomically)."""
    run = Path(run_dir)
    kind = kind_for_output(out, storage)
    final, odom, kfs, pts, loops = _read_run(run)
    cov_path = run / "trajectory_cov.txt"
    covs = read_pose_covariances(cov_path) if cov_path.is_file() else {}
    v_B, w_B = body_twist(odom)
    T_odom, T_map = odom.matrices(), final.matrices()
    map_at = {int(t): i for i, t in enumerate(final.t_ns)}
    kf_at = {int(t): p for t, p in zip(kfs.t_ns, kfs.p_W_X)}
    p = frames.prefix.rstrip("/")
    topics = {"odom": f"{p}/odometry", "tf": "/tf", "path": f"{p}/path", "cloud": f"{p}/landmarks",
              "loops": f"{p}/loop_closures"}
    counts = dict.fromkeys(topics.values(), 0)
    with open_bag_writer(out, kind) as w:
        ts = w.ts
        w.topic(topics["odom"], "nav_msgs/msg/Odometry")
        w.topic(topics["tf"], "tf2_msgs/msg/TFMessage")
        w.topic(topics["path"], "nav_msgs/msg/Path")
        w.topic(topics["cloud"], "sensor_msgs/msg/PointCloud2")
        w.topic(topics["loops"], "visualization_msgs/msg/MarkerArray")

        def put(key: str, t_ns: int, msg: Any) -> None:
            w.write(topics[key], t_ns, msg)
            counts[topics[key]] += 1

        loop_at = sorted((int(lc["query_t_ns"]), k, lc) for k, lc in enumerate(loops))
        li = 0
        for i, t in enumerate(odom.t_ns.tolist()):
            while li < len(loop_at) and loop_at[li][0] <= t:
                _put_loop(ts, put, loop_at[li], kf_at, frames.map, run)
                li += 1
            pose_cov = covs.get(t, UNKNOWN_COV)
            twist = build(ts, "geometry_msgs/msg/Twist", linear=_vec3(ts, v_B[i]), angular=_vec3(ts, w_B[i]))
            put("odom", t, build(
                ts, "nav_msgs/msg/Odometry", header=header(ts, t, frames.odom, i), child_frame_id=frames.base,
                pose=build(ts, "geometry_msgs/msg/PoseWithCovariance", pose=_pose(ts, T_odom[i]),
                           covariance=np.asarray(pose_cov, np.float64)),
                twist=build(ts, "geometry_msgs/msg/TwistWithCovariance", twist=twist, covariance=UNKNOWN_COV.copy())))
            tfs = [transform_msg(ts, t, frames.odom, frames.base, T_odom[i])]
            if t in map_at:
                T_map_odom = T_map[map_at[t]] @ np.linalg.inv(T_odom[i])
                tfs.insert(0, transform_msg(ts, t, frames.map, frames.odom, T_map_odom))
            put("tf", t, build(ts, "tf2_msgs/msg/TFMessage", transforms=tfs))
        for item in loop_at[li:]:
            _put_loop(ts, put, item, kf_at, frames.map, run)
        t_end = int(max(final.t_ns[-1], odom.t_ns[-1]))
        poses = [build(ts, "geometry_msgs/msg/PoseStamped", header=header(ts, int(t), frames.map), pose=_pose(ts, T))
                 for t, T in zip(final.t_ns.tolist(), T_map)]
        put("path", t_end, build(ts, "nav_msgs/msg/Path", header=header(ts, t_end, frames.map), poses=poses))
        put("cloud", t_end, _cloud(ts, t_end, frames.odom, pts))
    return ExportSummary(Path(out), kind, counts, "trajectory_cov.txt" if covs else "unknown", len(loops))


def _vec3(ts: Any, v: np.ndarray) -> Any:
    return build(ts, "geometry_msgs/msg/Vector3", x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _put_loop(ts: Any, put: Any, item: tuple[int, int, dict[str, Any]], kf_at: dict[int, np.ndarray], frame: str,
              run: Path) -> None:
    t, k, lc = item
    a, b = kf_at.get(int(lc["query_t_ns"])), kf_at.get(int(lc["match_t_ns"]))
    if a is None or b is None:
        raise DatasetError(run / "stats.json", f"loop_closures[{k}]: keyframe time not in keyframes.txt")
    put("loops", t, build(ts, "visualization_msgs/msg/MarkerArray", markers=[_loop_marker(ts, t, frame, k, a, b)]))
