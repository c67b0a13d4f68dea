"""ROS bags in: ASL folder -> bag (ROS 1, rosbag2 sqlite3, MCAP) -> ``vio run`` equals the folder's run,
bag -> ASL round trip, topic detection, and every bad input as a one-line error with exit code 2."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vio.cli import main
from vio.datasets.bag_convert import camera_info_msg, image_msg, imu_msg, transform_msg
from vio.datasets.bag_topics import detect_topics
from vio.datasets.euroc import open_euroc
from vio.datasets.rosmsg import build, header, open_bag_writer
from vio.datasets.trajectory_io import read_tum
from vio.errors import DatasetError

pytestmark = pytest.mark.slow  # renders sequences and runs the pipeline (CI runs it; -m "not slow" skips)

pytest.importorskip("rosbags")

SECONDS = 3.5


@pytest.fixture(scope="module")
def asl(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vio.datasets.synthetic import SynthConfig, generate

    return generate(tmp_path_factory.mktemp("asl") / "seq", SynthConfig(seconds=SECONDS, seed=5))


@pytest.fixture(scope="module")
def folder_run(asl: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs") / "folder"
    assert main(["-q", "run", str(asl), "--out", str(out), "--no-loop-closure"]) == 0
    return out


def _kalibr_files(asl: Path, where: Path, shift_s: float = 0.0025) -> tuple[Path, Path]:
    """A Kalibr camchain-imucam.yaml and imu.yaml holding the folder's calibration (``timeshift_cam_imu``
    ``shift_s``)."""
    seq = open_euroc(asl)
    blocks = []
    for k, cam in enumerate((seq.rig.left, seq.rig.right)):
        T = np.linalg.inv(cam.T_B_C)  # Kalibr's T_cam_imu maps IMU coordinates into the camera
        rows = "\n".join("    - [" + ", ".join(repr(float(v)) for v in r) + "]" for r in T)
        blocks.append(
            f"cam{k}:\n  T_cam_imu:\n{rows}\n  camera_model: pinhole\n"
            f"  distortion_coeffs: [{', '.join(repr(d) for d in cam.distortion)}]\n"
            f"  distortion_model: radtan\n  intrinsics: [{cam.fx!r}, {cam.fy!r}, {cam.cx!r}, {cam.cy!r}]\n"
            f"  resolution: [{cam.width}, {cam.height}]\n  rostopic: /cam{k}/image_raw\n  timeshift_cam_imu: {shift_s!r}\n")
    camchain = where / "camchain-imucam.yaml"
    camchain.write_text("".join(blocks))
    n = seq.imu_noise
    imu = where / "imu.yaml"
    imu.write_text(f"imu0:\n  accelerometer_noise_density: {n.acc_noise_density!r}\n  accelerometer_random_walk: "
                   f"{n.acc_random_walk!r}\n  gyroscope_noise_density: {n.gyro_noise_density!r}\n  gyroscope_random_walk: "
                   f"{n.gyro_random_walk!r}\n  rostopic: /imu0\n  update_rate: {n.rate_hz!r}\n")
    return camchain, imu


@pytest.mark.parametrize("ext, calib", [("bag", "asl"), ("db3", "camera_info"), ("mcap", "kalibr")])
def test_a_converted_bag_runs_to_the_folders_trajectory(asl: Path, folder_run: Path, tmp_path: Path, ext: str,
                                                        calib: str) -> None:
    bag = tmp_path / f"seq.{ext}"
    assert main(["-q", "convert", str(asl), str(bag)]) == 0
    assert bag.is_file()
    extra: list[str] = []
    if calib == "asl":
        extra = ["--calib", str(asl)]
    elif calib == "kalibr":
        camchain, imu = _kalibr_files(asl, tmp_path, shift_s=0.0)  # a Kalibr shift would start the offset elsewhere
        extra = ["--calib", str(camchain), "--imu-calib", str(imu)]
    out = tmp_path / "run"
    assert main(["-q", "run", str(bag), "--out", str(out), "--no-loop-closure", *extra]) == 0
    ref, est = read_tum(folder_run / "trajectory.txt"), read_tum(out / "trajectory.txt")
    assert len(ref) > 60 and np.array_equal(ref.t_ns, est.t_ns)
    if calib == "asl":  # the very same calibration numbers: the same bytes
        assert (out / "trajectory.txt").read_bytes() == (folder_run / "trajectory.txt").read_bytes()
    else:  # calibration through quaternions / an inverted T_cam_imu: rounding-level differences only
        assert np.abs(est.p_W_X - ref.p_W_X).max() < 1e-9
    assert ref.path_length_m() > 0.3  # the sequence moves, so equality is not trivial
    if ext == "bag":  # the run's ground truth comes from the bag's ground-truth topic
        assert main(["-q", "eval", str(out)]) == 0 and (out / "eval").is_dir()


def test_a_bag_reads_back_as_the_same_sequence_and_converts_back(asl: Path, tmp_path: Path) -> None:
    from vio.datasets.bag import open_bag

    bag = tmp_path / "seq.mcap"
    assert main(["-q", "convert", str(asl), str(bag)]) == 0
    src, seq = open_euroc(asl), open_bag(bag, calib=asl)
    assert np.array_equal(src.frame_t_ns, seq.frame_t_ns) and np.array_equal(src.imu.t_ns, seq.imu.t_ns)
    assert np.array_equal(src.imu.acc_m_s2, seq.imu.acc_m_s2) and np.array_equal(src.imu.gyro_rad_s, seq.imu.gyro_rad_s)
    a, b = src.frame(len(src) // 2), seq.frame(len(seq) // 2)
    assert a.t_ns == b.t_ns and np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    assert seq.ground_truth is not None and np.allclose(seq.ground_truth.p_W_X, src.ground_truth.p_W_X, atol=1e-12)
    frames = list(seq.frames(start_s=1.0, seconds=0.5))
    assert [f.t_ns for f in frames] == [int(t) for t in src.frame_t_ns[src.index_range(1.0, 0.5)]]
    back = tmp_path / "back"
    assert main(["-q", "convert", str(bag), str(back), "--calib", str(asl)]) == 0
    again = open_euroc(back)
    assert np.array_equal(again.frame_t_ns, src.frame_t_ns) and np.array_equal(again.imu.acc_m_s2, src.imu.acc_m_s2)
    assert np.array_equal(again.frame(3).left, src.frame(3).left)
    assert np.allclose(again.rig.right.T_B_C, src.rig.right.T_B_C, atol=0) and again.ground_truth is not None


def test_open_dataset_picks_the_reader_from_the_path(asl: Path, tmp_path: Path) -> None:
    from vio.datasets.bag import BagSequence
    from vio.datasets.euroc import EurocSequence
    from vio.datasets.open import open_dataset

    folder_bag = tmp_path / "rosbag2_folder"
    assert main(["-q", "convert", str(asl), str(folder_bag), "--storage", "sqlite3"]) == 0
    assert (folder_bag / "metadata.yaml").is_file() and (folder_bag / "rosbag2_folder.db3").is_file()
    assert isinstance(open_dataset(folder_bag, calib=asl), BagSequence)
    assert isinstance(open_dataset(asl), EurocSequence) and isinstance(open_dataset(asl / "mav0"), EurocSequence)
    assert main(["-q", "info", str(folder_bag), "--json"]) == 0


def test_kalibr_time_shift_is_recorded_not_applied(asl: Path, tmp_path: Path) -> None:
    from vio.datasets.bag import open_bag

    bag = tmp_path / "seq.bag"
    assert main(["-q", "convert", str(asl), str(bag)]) == 0
    camchain, imu = _kalibr_files(asl, tmp_path)
    seq = open_bag(bag, calib=camchain, imu_calib=imu)
    assert seq.timeshift_cam_imu_s == (0.0025, 0.0025)
    assert np.array_equal(seq.frame_t_ns, open_euroc(asl).frame_t_ns)
    assert any("NOT applied" in w for w in seq.warnings)


def test_a_kalibr_time_shift_is_where_the_run_starts_its_offset_estimate(asl: Path, tmp_path: Path) -> None:
    import yaml

    bag = tmp_path / "seq.mcap"
    assert main(["-q", "convert", str(asl), str(bag)]) == 0
    camchain, imu = _kalibr_files(asl, tmp_path)
    out = tmp_path / "run"
    assert main(["-q", "run", str(bag), "--out", str(out), "--no-loop-closure", "--seconds", "1.5",
                 "--calib", str(camchain), "--imu-calib", str(imu)]) == 0
    cfg = yaml.safe_load((out / "config.yaml").read_text())
    assert cfg["backend"]["time_offset"]["initial_s"] == 0.0025


# ----------------------------------------------------------------------------- topic detection


def test_topics_are_detected_by_type_and_told_apart_by_name() -> None:
    img, imu = "sensor_msgs/msg/Image", "sensor_msgs/msg/Imu"
    t = detect_topics(Path("x.bag"), {"/stereo/right/image_raw": img, "/stereo/left/image_raw": img,
                                      "/stereo/left/image_raw/compressed": "sensor_msgs/msg/CompressedImage",
                                      "/camera/depth/image": img, "/imu": imu,
                                      "/stereo/left/camera_info": "sensor_msgs/msg/CameraInfo"})
    assert (t.cam0, t.cam1, t.imu, t.info0, t.info1) == (
        "/stereo/left/image_raw", "/stereo/right/image_raw", "/imu", "/stereo/left/camera_info", None)
    t = detect_topics(Path("x.bag"), {"/camera/infra1/image_rect_raw": img, "/camera/infra2/image_rect_raw": img,
                                      "/camera/imu": imu})
    assert (t.cam0, t.cam1) == ("/camera/infra1/image_rect_raw", "/camera/infra2/image_rect_raw")
    with pytest.raises(DatasetError, match=r"cannot tell .*/a/image \(Image\), /b/image \(Image\); pass --cam0"):
        detect_topics(Path("x.bag"), {"/a/image": img, "/b/image": img, "/imu": imu})
    with pytest.raises(DatasetError, match="several IMU topics /imu, /imu2; pass --imu"):
        detect_topics(Path("x.bag"), {"/cam0/i": img, "/cam1/i": img, "/imu": imu, "/imu2": imu})


# ----------------------------------------------------------------------------- bad inputs


def _small_bag(path: Path, asl: Path, kind: str, *, topics: tuple[str, str] = ("/cam0/image_raw", "/cam1/image_raw"),
               encoding: str = "mono8", swap: int | None = None, frames: int = 8, compressed: bool = False,
               drop_right: int | None = None, dup_left: int | None = None, T_B_marker: np.ndarray | None = None) -> Path:
    """A short bag of the folder's first frames (a fixed gradient image).

    ``swap`` exchanges the cam0 stamps of frames swap, swap+1; ``drop_right`` leaves that frame out
    of cam1; ``dup_left`` writes that cam0 message twice; ``compressed``: PNG CompressedImage;
    ``T_B_marker``: also a /vicon0 marker pose T_W_B(t) @ T_B_marker per frame, T_W_B(t) = x-shift of t [s].
    """
    import cv2

    seq = open_euroc(asl)
    t_frames = [int(t) for t in seq.frame_t_ns[:frames]]
    stamps = list(t_frames)
    if swap is not None:
        stamps[swap], stamps[swap + 1] = stamps[swap + 1], stamps[swap]
    with open_bag_writer(path, kind) as w:
        ts = w.ts
        for tp in topics:
            w.topic(tp, "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image")
        w.topic("/cam0/camera_info", "sensor_msgs/msg/CameraInfo")
        w.topic("/cam1/camera_info", "sensor_msgs/msg/CameraInfo")
        w.topic("/imu0", "sensor_msgs/msg/Imu")
        w.topic("/tf_static", "tf2_msgs/msg/TFMessage")
        if T_B_marker is not None:
            w.topic("/vicon0", "geometry_msgs/msg/TransformStamped")
            for t in t_frames:
                T_W_B = np.eye(4)
                T_W_B[0, 3] = (t - t_frames[0]) * 1e-9
                w.write("/vicon0", t, transform_msg(w.ts, t, "world", "vicon", T_W_B @ T_B_marker))
        cams = (seq.rig.left, seq.rig.right)
        w.write("/tf_static", t_frames[0], build(ts, "tf2_msgs/msg/TFMessage", transforms=[
            transform_msg(ts, t_frames[0], "imu0", f"cam{k}", c.T_B_C) for k, c in enumerate(cams)]))
        for i, t in enumerate(seq.imu.t_ns.tolist()):
            if t <= t_frames[-1] + 100_000_000:
                w.write("/imu0", t, imu_msg(ts, t, seq.imu.gyro_rad_s[i], seq.imu.acc_m_s2[i], i))
        img = (np.add.outer(np.arange(cams[0].height), np.arange(cams[0].width)) % 256).astype(np.uint8)
        for i, t in enumerate(t_frames):
            for k, tp in enumerate(topics):
                if k == 1 and i == drop_right:
                    continue
                msg = image_msg(ts, stamps[i] if k == 0 else t, f"cam{k}", img, i)
                if encoding != "mono8":
                    msg = build(ts, "sensor_msgs/msg/Image", header=msg.header, height=msg.height, width=msg.width,
                                encoding=encoding, step=msg.step, data=msg.data)
                if compressed:
                    png = cv2.imencode(".png", img)[1].reshape(-1)
                    msg = build(ts, "sensor_msgs/msg/CompressedImage", header=msg.header, format="png", data=png)
                for _ in range(2 if k == 0 and i == dup_left else 1):
                    w.write(tp, t, msg)
                w.write(f"/cam{k}/camera_info", t, camera_info_msg(ts, t, f"cam{k}", cams[k]))
    return path


def test_unpaired_and_duplicate_frames_are_reported_and_compressed_images_decode(asl: Path, tmp_path: Path) -> None:
    from vio.datasets.bag import open_bag

    bag = _small_bag(tmp_path / "c.mcap", asl, "mcap", topics=("/left/image_raw/compressed", "/right/image_raw/compressed"),
                     compressed=True, drop_right=2, dup_left=5)
    seq = open_bag(bag, calib=asl)
    src = open_euroc(asl)
    assert (seq.topics.cam0, seq.topics.cam1) == ("/left/image_raw/compressed", "/right/image_raw/compressed")
    assert list(seq.frame_t_ns) == [int(t) for k, t in enumerate(src.frame_t_ns[:8]) if k != 2]
    assert list(seq.unpaired_t_ns[0]) == [int(src.frame_t_ns[2])] and len(seq.unpaired_t_ns[1]) == 0
    assert any("1 message(s) with a duplicate header stamp dropped" in w for w in seq.warnings)
    assert any("7 paired by header stamp" in w for w in seq.warnings)
    frames = list(seq.frames())
    assert [f.t_ns for f in frames] == list(seq.frame_t_ns) and [f.index for f in frames] == list(range(7))
    want = (np.add.outer(np.arange(480), np.arange(752)) % 256).astype(np.uint8)
    assert all(np.array_equal(f.left, want) and np.array_equal(f.right, want) for f in frames)


def test_a_marker_ground_truth_is_moved_to_the_body_with_the_asl_folders_T_BS(asl: Path, tmp_path: Path) -> None:
    import shutil

    from scipy.spatial.transform import Rotation

    from vio.datasets.bag import open_bag
    from vio.datasets.sensor_yaml import write_generic_yaml

    T_B_marker = np.eye(4)
    T_B_marker[:3, :3] = Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix()
    T_B_marker[:3, 3] = (0.05, -0.02, 0.1)
    bag = _small_bag(tmp_path / "v.bag", asl, "ros1", T_B_marker=T_B_marker)
    calib = tmp_path / "calib"
    shutil.copytree(asl / "mav0", calib / "mav0", ignore=shutil.ignore_patterns("data", "data.csv"))
    write_generic_yaml(calib / "mav0" / "vicon0" / "sensor.yaml", "visual-inertial", T_B_marker)
    as_marker = open_bag(bag).ground_truth  # no T_BS known: the marker pose, with a warning
    body = open_bag(bag, calib=calib).ground_truth
    assert as_marker is not None and body is not None and len(body) == 8
    assert np.abs(as_marker.p_W_X[:, 1:] - T_B_marker[1:3, 3]).max() < 1e-12  # the perturbation is there
    assert np.allclose(body.p_W_X[:, 0], (body.t_ns - body.t_ns[0]) * 1e-9, atol=1e-12)
    assert np.allclose(body.p_W_X[:, 1:], 0.0, atol=1e-12) and np.allclose(body.R_W_X, np.eye(3), atol=1e-12)


def _one_line_error(capsys: pytest.CaptureFixture[str], argv: list[str]) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize("kind, ext", [("ros1", "bag"), ("sqlite3", "db3"), ("mcap", "mcap")])
def test_a_good_small_bag_opens_then_a_truncated_one_is_a_one_line_error(
        asl: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], kind: str, ext: str) -> None:
    bag = _small_bag(tmp_path / f"s.{ext}", asl, kind)
    assert main(["-q", "info", str(bag)]) == 0
    data = bag.read_bytes()
    bag.write_bytes(data[: len(data) // 2])
    err = _one_line_error(capsys, ["-q", "run", str(bag), "--out", str(tmp_path / "r")])
    assert str(bag) in err and ("truncated" in err or "cannot open" in err)
    assert not (tmp_path / "r").exists()


def test_bad_bags_are_one_line_errors_naming_bag_and_topic(asl: Path, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    good = _small_bag(tmp_path / "good.mcap", asl, "mcap")
    err = _one_line_error(capsys, ["-q", "run", str(good), "--cam0", "/left/image", "--out", str(tmp_path / "r")])
    assert f"{good}: topic /left/image (given by --cam0) is not in the bag" in err and "/cam0/image_raw (Image)" in err

    ambiguous = _small_bag(tmp_path / "amb.mcap", asl, "mcap", topics=("/a/image", "/b/image"))
    err = _one_line_error(capsys, ["-q", "run", str(ambiguous), "--out", str(tmp_path / "r")])
    assert "cannot tell the left and right cameras apart" in err and "/a/image (Image), /b/image (Image)" in err
    assert main(["-q", "info", str(ambiguous), "--cam0", "/a/image", "--cam1", "/b/image", "--calib", str(asl)]) == 0

    yuv = _small_bag(tmp_path / "yuv.db3", asl, "sqlite3", encoding="yuv422")
    err = _one_line_error(capsys, ["-q", "run", str(yuv), "--out", str(tmp_path / "r")])
    assert f"{yuv}: topic /cam0/image_raw: unknown image encoding 'yuv422'" in err

    back = _small_bag(tmp_path / "back.bag", asl, "ros1", swap=3)
    err = _one_line_error(capsys, ["-q", "run", str(back), "--out", str(tmp_path / "r")])
    assert f"{back}: topic /cam0/image_raw: header stamp" in err and "message 5" in err and "non-monotonic" in err

    err = _one_line_error(capsys, ["-q", "run", str(tmp_path / "missing.mcap"), "--out", str(tmp_path / "r")])
    assert "missing.mcap: bag not found" in err
    err = _one_line_error(capsys, ["-q", "run", str(asl), "--cam0", "/x", "--out", str(tmp_path / "r")])
    assert "--cam0 applies to ROS bags" in err
    assert not (tmp_path / "r").exists()


def test_bag_images_of_every_supported_encoding_decode_to_gray(tmp_path: Path) -> None:
    import cv2

    from vio.datasets.bag_image import decode_image
    from vio.datasets.rosmsg import typestore

    ts = typestore(False)
    rng = np.random.default_rng(3)
    bgr = rng.integers(0, 256, (6, 8, 3), dtype=np.uint8)
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
    hdr = header(ts, 5, "cam0")

    def msg(enc: str, arr: np.ndarray, big: bool = False) -> object:
        raw = arr.astype(arr.dtype.newbyteorder(">" if big else "<")).tobytes()
        return build(ts, "sensor_msgs/msg/Image", header=hdr, height=6, width=8, encoding=enc, is_bigendian=big,
                     step=len(raw) // 6, data=np.frombuffer(raw, np.uint8))

    bag = tmp_path / "x.bag"
    assert np.array_equal(decode_image(msg("bgr8", bgr), bag, "/c", (8, 6)), gray)
    assert np.array_equal(decode_image(msg("rgb8", bgr[..., ::-1].copy()), bag, "/c", (8, 6)), gray)
    sixteen = gray.astype(np.uint16) * 257  # 8-bit values spread over 16 bits scale back exactly
    for big in (False, True):
        assert np.array_equal(decode_image(msg("mono16", sixteen, big), bag, "/c", (8, 6)), gray)
    ok, png = cv2.imencode(".png", gray)
    comp = build(ts, "sensor_msgs/msg/CompressedImage", header=hdr, format="png", data=png.reshape(-1))
    assert np.array_equal(decode_image(comp, bag, "/c", (8, 6)), gray)
    with pytest.raises(DatasetError, match=r"x.bag: topic /c: image at 0.000000005 s is 8x6 px, the calibration says 9x6"):
        decode_image(msg("mono8", gray), bag, "/c", (9, 6))
