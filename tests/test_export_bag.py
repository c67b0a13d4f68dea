"""``vio export RUN_DIR --bag``: a run folder with an exactly known motion, read back with rosbags and the mcap reader.

The odometry flies along world x at 0.5 m/s while yawing at 0.2 rad/s; the loop-corrected
trajectory is that motion behind a fixed correction T_map_odom; so every pose, twist, transform,
covariance, stamp and frame id in the bag has a known value.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vio.cli import main
from vio.datasets.table import ns_to_seconds_str
from vio.datasets.trajectory_io import write_tum
from vio.runio import write_ply
from vio.types import Trajectory

pytest.importorskip("rosbags")

T0 = 1_600_000_000_000_000_000
N = 21
DT_NS = 50_000_000
V, YAW_RATE = 0.5, 0.2
LANDMARKS = np.array([[1.0, 2.0, 3.0], [-1.5, 0.25, 2.0], [0.1, -0.2, 0.3]])


def _T(yaw: float, p: tuple[float, float, float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = p
    return T


T_MAP_ODOM = _T(0.1, (0.2, -0.1, 0.0))


def _run_folder(root: Path, with_cov: bool) -> tuple[Path, Trajectory, Trajectory]:
    run = root / "run"
    run.mkdir()
    t = T0 + DT_NS * np.arange(N, dtype=np.int64)
    s = (t - T0) * 1e-9
    odom = Trajectory.from_matrices(t, np.stack([_T(YAW_RATE * x, (V * x, 0.0, 1.0)) for x in s]))
    final = Trajectory.from_matrices(t, np.stack([T_MAP_ODOM @ T for T in odom.matrices()]))
    write_tum(run / "trajectory.txt", final)
    write_tum(run / "trajectory_odom.txt", odom)
    write_tum(run / "keyframes.txt", final.subset(slice(0, N, 5)))
    write_ply(run / "landmarks.ply", LANDMARKS)
    loops = [{"query_kf": 4, "match_kf": 0, "query_t_ns": int(t[20]), "match_t_ns": int(t[0]), "inliers": 50}]
    (run / "stats.json").write_text(json.dumps({"frames": N, "loop_closures": loops}))
    if with_cov:  # every other pose has a covariance: diag(i + 1, ..., i + 6) * 1e-4
        lines = [ns_to_seconds_str(ti) + " " + " ".join(repr(float(v)) for v in (np.diag(np.arange(1, 7) + i) * 1e-4).ravel())
                 for i, ti in enumerate(t.tolist()) if i % 2 == 0]
        (run / "trajectory_cov.txt").write_text("# timestamp[s] 6x6 pose covariance, row-major, x y z rx ry rz\n"
                                                + "\n".join(lines) + "\n")
    return run, odom, final


def _messages(bag: Path) -> dict[str, list[tuple[int, object]]]:
    from rosbags.highlevel import AnyReader

    out: dict[str, list[tuple[int, object]]] = {}
    with AnyReader([bag]) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        assert types == {"/vio/odometry": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage",
                         "/vio/path": "nav_msgs/msg/Path", "/vio/landmarks": "sensor_msgs/msg/PointCloud2",
                         "/vio/loop_closures": "visualization_msgs/msg/MarkerArray"}
        for conn, log_t, raw in r.messages():
            out.setdefault(conn.topic, []).append((log_t, r.deserialize(raw, conn.msgtype)))
    return out


def _ns(stamp: object) -> int:
    return int(stamp.sec) * 10**9 + int(stamp.nanosec)  # type: ignore[attr-defined]


def _matrix(tr: object) -> np.ndarray:
    t, q = tr.translation, tr.rotation  # type: ignore[attr-defined]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_matrix()
    T[:3, 3] = (t.x, t.y, t.z)
    return T


@pytest.mark.parametrize("ext", ["mcap", "db3", "bag"])
def test_every_exported_message_has_the_known_value(tmp_path: Path, ext: str) -> None:
    run, odom, final = _run_folder(tmp_path, with_cov=True)
    bag = tmp_path / f"out.{ext}"
    assert main(["-q", "export", str(run), "--bag", str(bag)]) == 0
    msgs = _messages(bag)
    assert {k: len(v) for k, v in msgs.items()} == {"/vio/odometry": N, "/tf": N, "/vio/path": 1,
                                                     "/vio/landmarks": 1, "/vio/loop_closures": 1}
    for i, (log_t, m) in enumerate(msgs["/vio/odometry"]):
        t = int(odom.t_ns[i])
        assert log_t == _ns(m.header.stamp) == t and (m.header.frame_id, m.child_frame_id) == ("odom", "base_link")
        p = m.pose.pose.position
        assert np.allclose([p.x, p.y, p.z], odom.p_W_X[i], atol=1e-12)
        yaw = YAW_RATE * (t - T0) * 1e-9
        tw = m.twist.twist
        assert np.allclose([tw.linear.x, tw.linear.y, tw.linear.z], [V * np.cos(yaw), -V * np.sin(yaw), 0], atol=1e-9)
        assert np.allclose([tw.angular.x, tw.angular.y, tw.angular.z], [0, 0, YAW_RATE], atol=1e-9)
        want = (np.diag(np.arange(1, 7) + i) * 1e-4).ravel() if i % 2 == 0 else np.r_[-1.0, np.zeros(35)]
        assert np.array_equal(m.pose.covariance, want)
        assert m.twist.covariance[0] == -1.0 and not np.any(m.twist.covariance[1:])
    for i, (log_t, m) in enumerate(msgs["/tf"]):
        a, b = m.transforms
        assert [(x.header.frame_id, x.child_frame_id) for x in (a, b)] == [("map", "odom"), ("odom", "base_link")]
        assert log_t == _ns(a.header.stamp) == _ns(b.header.stamp) == int(odom.t_ns[i])
        assert np.allclose(_matrix(a.transform), T_MAP_ODOM, atol=1e-9)
        assert np.allclose(_matrix(b.transform), odom.matrices()[i], atol=1e-12)
    t_end = int(final.t_ns[-1])
    log_t, path = msgs["/vio/path"][0]
    assert log_t == _ns(path.header.stamp) == t_end and path.header.frame_id == "map" and len(path.poses) == N
    assert [_ns(ps.header.stamp) for ps in path.poses] == final.t_ns.tolist()
    assert np.allclose([[ps.pose.position.x, ps.pose.position.y, ps.pose.position.z] for ps in path.poses],
                       final.p_W_X, atol=1e-12)
    log_t, cloud = msgs["/vio/landmarks"][0]
    assert log_t == t_end and cloud.header.frame_id == "odom" and (cloud.width, cloud.height) == (3, 1)
    assert [(f.name, f.offset, f.datatype) for f in cloud.fields] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
    assert np.array_equal(np.frombuffer(cloud.data.tobytes(), "<f4").reshape(-1, 3), LANDMARKS.astype(np.float32))
    log_t, markers = msgs["/vio/loop_closures"][0]
    (mk,) = markers.markers
    assert log_t == _ns(mk.header.stamp) == int(final.t_ns[20]) and mk.header.frame_id == "map" and mk.type == 5
    assert np.allclose([[q.x, q.y, q.z] for q in mk.points], final.p_W_X[[20, 0]], atol=1e-12)


def test_the_mcap_reader_sees_ros2_schemas_and_data_stamps(tmp_path: Path) -> None:
    from mcap.reader import make_reader
    from rosbags.typesys import Stores, get_typestore

    run, odom, _ = _run_folder(tmp_path, with_cov=False)
    bag = tmp_path / "custom.mcap"
    assert main(["-q", "export", str(run), "--bag", str(bag), "--map-frame", "world", "--odom-frame", "vo",
                 "--base-frame", "imu", "--prefix", "/est"]) == 0
    ts = get_typestore(Stores.ROS2_HUMBLE)
    seen: dict[str, int] = {}
    with open(bag, "rb") as fh:
        for schema, channel, message in make_reader(fh).iter_messages():
            assert channel.message_encoding == "cdr" and schema.encoding == "ros2msg"
            m = ts.deserialize_cdr(message.data, schema.name)
            hdr = m.header if hasattr(m, "header") else (m.transforms[0].header if hasattr(m, "transforms")
                                                         else m.markers[0].header)
            assert message.log_time == _ns(hdr.stamp)
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if schema.name == "nav_msgs/msg/Odometry":
                assert (m.header.frame_id, m.child_frame_id) == ("vo", "imu")
                assert m.pose.covariance[0] == -1.0 and not np.any(m.pose.covariance[1:])
            if schema.name == "tf2_msgs/msg/TFMessage":
                assert [x.child_frame_id for x in m.transforms] == ["vo", "imu"]
                assert m.transforms[0].header.frame_id == "world"
    assert seen == {"/est/odometry": N, "/tf": N, "/est/path": 1, "/est/landmarks": 1, "/est/loop_closures": 1}


def test_export_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run, _, _ = _run_folder(tmp_path, with_cov=False)
    (run / "landmarks.ply").unlink()
    capsys.readouterr()
    assert main(["-q", "export", str(run), "--bag", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith("landmarks.ply: not found (is this a vio run folder?)") and len(err.splitlines()) == 1
    assert main(["-q", "export", str(run), "--bag", str(tmp_path / "x.db3"), "--storage", "mcap"]) == 2
    assert not (tmp_path / "x.mcap").exists() and not (tmp_path / "x.db3").exists()
