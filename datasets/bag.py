"""ROS bag reader (ROS 1 ``.bag``, rosbag2 sqlite3 ``.db3`` and MCAP, file or folder) with the ASL reader's checks.

:func:`open_bag` reads the whole IMU stream, every image message's ``header.stamp`` (data time,
not the bag's log time), the first CameraInfo of each camera and ``/tf_static`` in one pass,
then checks what the ASL reader checks: stamps must not decrease (exact duplicates are dropped
with a warning), stereo frames are paired by exact header stamp (unpaired ones reported and
skipped), the IMU must cover the frames, the image size must match the calibration. Pixels are
decoded lazily: :meth:`BagSequence.frames_with_imu` walks the two image topics in log-time order
and decodes one stereo pair at a time. Nothing is converted to disk.

Every problem is a one-line :class:`~vio.errors.DatasetError` naming the bag and the topic.
Frames: body B = the IMU; the IMU messages are taken as body-frame samples.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vio.datasets.bag_calib import resolve_calibration
from vio.datasets.bag_image import decode_image
from vio.datasets.bag_topics import BagTopics, detect_topics
from vio.datasets.streamcheck import FRAME_DROP_FACTOR, Gap, StreamStats
from vio.datasets.imu_stream import imu_between, imu_gap_threshold_ns
from vio.datasets.rosmsg import ns_of, require_rosbags
from vio.errors import DatasetError, VioError
from vio.trajectory import span_indices
from vio.types import ImuBatch, ImuNoise, StereoFrame, StereoRig, Trajectory
from vio.warnings import warn

__all__ = ["BagSequence", "open_bag", "read_bag_ground_truth"]

MAX_LISTED = 5


@dataclass(frozen=True)
class BagSequence:
    """An opened bag; the same protocol as :class:`~vio.datasets.euroc.EurocSequence`.

    Attributes:
        root: the bag (file, or rosbag2 folder).
        topics: the topics used.
        rig, imu, imu_noise, frame_t_ns, ground_truth, ground_truth_source, warnings, cam_stats,
            imu_stats, unpaired_t_ns, frame_gaps: as in EurocSequence (stream ``path`` is
            ``BAG:TOPIC``).
        calibration_source: where the calibration came from (one line).
        timeshift_cam_imu_s: Kalibr's (cam0, cam1) ``timeshift_cam_imu`` [s] when a camchain was
            given, else None. Recorded only: no stamp is shifted by it.
        log_range_ns: (N, 2) int64 earliest / latest bag log time of each paired frame's two messages.
    """

    root: Path
    topics: BagTopics
    rig: StereoRig
    imu: ImuBatch
    imu_noise: ImuNoise
    frame_t_ns: np.ndarray
    ground_truth: Trajectory | None
    ground_truth_source: str | None
    warnings: list[str]
    cam_stats: tuple[StreamStats, StreamStats]
    imu_stats: StreamStats
    unpaired_t_ns: tuple[np.ndarray, np.ndarray]
    frame_gaps: tuple[Gap, ...]
    calibration_source: str
    timeshift_cam_imu_s: tuple[float, float] | None
    log_range_ns: np.ndarray = field(repr=False)

    @property
    def name(self) -> str:
        """The bag's name without extension."""
        return self.root.stem if self.root.suffix else self.root.name

    def __len__(self) -> int:
        return len(self.frame_t_ns)

    @property
    def duration_s(self) -> float:
        return float(self.frame_t_ns[-1] - self.frame_t_ns[0]) * 1e-9 if len(self) > 1 else 0.0

    def index_range(self, start_s: float = 0.0, seconds: float | None = None) -> range:
        """Indices of the frames in [first + start_s, first + start_s + seconds] (all after start if None)."""
        return span_indices(self.frame_t_ns, start_s, seconds)

    def frame(self, index: int) -> StereoFrame:
        """Decode paired frame ``index`` (0-based)."""
        n = len(self)
        if not -n <= index < n:
            raise VioError(f"frame index {index} out of range (sequence has {n} frames)")
        index %= n
        return next(self._iter(range(index, index + 1)))

    def frames(self, start_s: float = 0.0, seconds: float | None = None) -> Iterator[StereoFrame]:
        """Decode the frames of :meth:`index_range` one at a time, in order."""
        return self._iter(self.index_range(start_s, seconds))

    def frames_with_imu(
        self, start_s: float = 0.0, seconds: float | None = None
    ) -> Iterator[tuple[StereoFrame, ImuBatch | None]]:
        """Frames with the IMU batch covering [t_prev_frame, t_frame] (ends interpolated, never across an IMU
        gap: the estimator sees the hole); None first."""
        gap_ns = imu_gap_threshold_ns(self.imu.t_ns)
        prev: int | None = None
        for frame in self.frames(start_s, seconds):
            batch = None if prev is None else imu_between(self.imu, prev, frame.t_ns, gap_ns)
            prev = frame.t_ns
            yield frame, batch

    def _iter(self, idx: range) -> Iterator[StereoFrame]:
        if len(idx) == 0:
            return
        want = {int(self.frame_t_ns[i]): i for i in idx}
        lo = int(self.log_range_ns[idx.start : idx.stop, 0].min())
        hi = int(self.log_range_ns[idx.start : idx.stop, 1].max())
        size = (self.rig.left.width, self.rig.left.height)
        pending: dict[int, list[np.ndarray | None]] = {}
        nxt = idx.start
        cams = (self.topics.cam0, self.topics.cam1)
        with _Reader(self.root) as reader:
            for topic, _, msg in reader.messages(cams, start=lo, stop=hi + 1):
                i = want.get(ns_of(msg.header.stamp))
                if i is None or i < nxt:
                    continue
                k = cams.index(topic)
                slot = pending.setdefault(i, [None, None])
                if slot[k] is not None:  # a duplicate stamp: the first message wins, as at open
                    continue
                slot[k] = decode_image(msg, self.root, topic, size)
                while nxt in pending and pending[nxt][0] is not None and pending[nxt][1] is not None:
                    left, right = pending.pop(nxt)
                    yield StereoFrame(nxt, int(self.frame_t_ns[nxt]), left, right)  # type: ignore[arg-type]
                    nxt += 1
                if nxt == idx.stop:
                    return
        raise DatasetError(self.root, f"frame {nxt} ({int(self.frame_t_ns[nxt])} ns) of {cams[0]} / {cams[1]} was "
                           "indexed at open but not found again (the bag changed?)")


class _Reader:
    """rosbags' AnyReader with every library failure turned into a one-line DatasetError."""

    def __init__(self, path: Path) -> None:
        require_rosbags()
        self.path = path

    def __enter__(self) -> "_Reader":
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        try:
            self.any = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            self.any.open()
        except Exception as err:  # a file we cannot parse is bad input, whatever the library raises
            raise DatasetError(self.path, f"cannot open bag (corrupt or truncated?): {_why(err)}") from None
        self.types = {c.topic: c.msgtype for c in self.any.connections}
        return self

    def __exit__(self, *exc: Any) -> None:
        try:
            self.any.close()
        except Exception:  # closing a half-read corrupt file must not hide the first error
            logging.getLogger("vio").debug("closing %s failed", self.path)

    def messages(self, topics: tuple[str, ...], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[str, int, Any]]:
        """(topic, log time [ns], deserialised message) of ``topics`` in log-time order."""
        conns = [c for c in self.any.connections if c.topic in topics]
        gen = self.any.messages(connections=conns, start=start, stop=stop)
        count = 0
        while True:
            try:
                conn, log_t, raw = next(gen)
                msg = self.any.deserialize(raw, conn.msgtype)
            except StopIteration:
                return
            except Exception as err:  # truncated chunk, bad CRC, undecodable payload
                raise DatasetError(self.path, f"corrupt or truncated bag after {count} messages of "
                                   f"{', '.join(topics)}: {_why(err)}") from None
            count += 1
            yield conn.topic, int(log_t), msg


def _why(err: BaseException) -> str:
    text = " ".join(str(err).split()) or type(err).__name__
    return text if len(text) < 200 else text[:197] + "..."


def _stream_order(bag: Path, topic: str, t: np.ndarray, warnings: list[str]) -> np.ndarray:
    """Indices kept: error on a decreasing header stamp, drop exact duplicates with a warning."""
    if len(t) == 0:
        raise DatasetError(bag, f"topic {topic} has no messages")
    dt = np.diff(t)
    if np.any(dt < 0):
        i = int(np.argmax(dt < 0)) + 1
        raise DatasetError(bag, f"topic {topic}: header stamp {int(t[i])} of message {i + 1} is before the previous "
                           f"message's {int(t[i - 1])} (non-monotonic stamps, {int((dt < 0).sum())} place(s))")
    keep = np.concatenate([[True], dt > 0])
    if len(np.unique(t)) < 2 and len(t) > 1:
        raise DatasetError(bag, f"topic {topic}: all {len(t)} messages have header stamp {int(t[0])} (stamps not set)")
    if not keep.all():
        bad = np.flatnonzero(~keep)
        msg = (f"{bag}: topic {topic}: {len(bad)} message(s) with a duplicate header stamp dropped; messages "
               + ", ".join(str(int(i) + 1) for i in bad[:MAX_LISTED]) + (", ..." if len(bad) > MAX_LISTED else ""))
        warnings.append(msg)
        warn(msg)
    return np.flatnonzero(keep)


def _stats(bag: Path, topic: str, rows: int, t: np.ndarray, nominal: float, gaps: tuple[Gap, ...] = ()) -> StreamStats:
    med = float(np.median(np.diff(t))) if len(t) > 1 else float("nan")
    return StreamStats(Path(f"{bag}:{topic}"), rows, len(t), rows - len(t), int(t[0]), int(t[-1]), med,
                       1e9 / med if med > 0 else float("nan"), nominal, gaps)


def _ro(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


def _vec(v: Any) -> tuple[float, float, float]:
    return (float(v.x), float(v.y), float(v.z))


def _marker_T_BS(calib: Path | None, topic: str) -> tuple[np.ndarray, Path] | None:
    """The ASL folder's ``T_BS`` (marker -> body) for a ground-truth topic named like one of its folders."""
    if calib is None or not Path(calib).is_dir():
        return None
    from vio.datasets.euroc import find_mav0
    from vio.datasets.sensor_yaml import read_body_T_BS

    name = topic.strip("/").split("/")[0]
    yaml_path = find_mav0(calib) / name / "sensor.yaml"
    return (read_body_T_BS(yaml_path), yaml_path) if name and yaml_path.is_file() else None


def _ground_truth(bag: Path, topic: str, msgs: list[Any], imu_frame: str, warnings: list[str],
                  marker: tuple[np.ndarray, Path] | None = None) -> Trajectory | None:
    """Body poses of ground-truth messages.

    ``marker``: (T_BS, its file) of the ASL folder named like the topic; applied unless the messages
    already are the IMU frame's pose (child_frame_id = the IMU's frame, as ``vio convert`` writes).
    """
    from scipy.spatial.transform import Rotation

    t, p, q, child = [], [], [], set()
    for m in msgs:
        if hasattr(m, "transform"):
            pos, rot = m.transform.translation, m.transform.rotation
            child.add(m.child_frame_id)
        else:
            pos, rot = m.pose.position, m.pose.orientation
        t.append(ns_of(m.header.stamp))
        p.append(_vec(pos))
        q.append((float(rot.x), float(rot.y), float(rot.z), float(rot.w)))  # ROS order x y z w
    t_arr = np.asarray(t, np.int64)
    keep = _stream_order(bag, topic, t_arr, warnings)
    R = Rotation.from_quat(np.asarray(q)[keep]).as_matrix()
    traj = Trajectory(t_arr[keep], np.asarray(p)[keep], R, "B")
    if marker is not None and child != {imu_frame} and not np.allclose(marker[0], np.eye(4), atol=1e-12):
        # EuRoC's /vicon0 is the marker pose T_W_S; the body pose is T_W_B = T_W_S @ inv(T_BS).
        msg = f"{bag}: ground truth {topic} moved to the body frame with T_BS of {marker[1]}"
        warnings.append(msg)
        warn(msg)
        return traj.with_frame(np.linalg.inv(marker[0]), "B")
    if child and child != {imu_frame}:
        msg = (f"{bag}: ground truth {topic} is the pose of frame {', '.join(sorted(child))}, not the IMU frame "
               f"'{imu_frame}'; used as the body pose (no T_BS known: pass --calib ASL_DIR with a matching sensor.yaml)")
        warnings.append(msg)
        warn(msg)
    return traj


def open_bag(
    path: str | Path,
    *,
    cam0: str | None = None,
    cam1: str | None = None,
    imu: str | None = None,
    calib: str | Path | None = None,
    imu_calib: str | Path | None = None,
    gt_topic: str | None = None,
) -> BagSequence:
    """Open and validate a bag (``.bag``, ``.db3``, ``.mcap`` or a rosbag2 folder).

    Topics not given are detected by type (see :mod:`vio.datasets.bag_topics`); calibration
    from ``calib`` (Kalibr camchain-imucam.yaml or an ASL folder) or the bag's CameraInfo +
    /tf_static; IMU noise from ``imu_calib`` (Kalibr imu.yaml), the ASL folder or EuRoC defaults
    (with a warning). Raises DatasetError (one line: bag: reason naming the topic).
    """
    bag = Path(path)
    if not bag.exists():
        raise DatasetError(bag, "bag not found")
    hints: tuple[str | None, str | None, str | None] = (None, None, None)
    if calib is not None and not Path(calib).is_dir():
        from vio.datasets.kalibr import read_camchain

        hints = (*read_camchain(calib).rostopics, None)
    if imu_calib is not None:
        from vio.datasets.kalibr import read_kalibr_imu

        hints = (hints[0], hints[1], read_kalibr_imu(imu_calib)[1])
    warnings: list[str] = []
    with _Reader(bag) as reader:
        topics = detect_topics(bag, reader.types, cam0, cam1, imu, hints, gt_topic)
        cams = (topics.cam0, topics.cam1)
        stamps: dict[str, list[int]] = {c: [] for c in cams}
        logs: dict[str, list[int]] = {c: [] for c in cams}
        firsts: dict[str, Any] = {}
        imu_rows: list[tuple[int, float, float, float, float, float, float]] = []
        imu_frame = ""
        infos: dict[str, Any] = {}
        tf: list[Any] = []
        gt: list[Any] = []
        wanted = tuple(t for t in (*cams, topics.imu, topics.info0, topics.info1, topics.tf_static,
                                   topics.ground_truth) if t)
        for topic, log_t, msg in reader.messages(wanted):
            if topic in stamps:
                stamps[topic].append(ns_of(msg.header.stamp))
                logs[topic].append(log_t)
                firsts.setdefault(topic, msg)
            elif topic == topics.imu:
                w, a = msg.angular_velocity, msg.linear_acceleration
                imu_rows.append((ns_of(msg.header.stamp), *_vec(w), *_vec(a)))
                imu_frame = imu_frame or msg.header.frame_id.lstrip("/")
            elif topic in (topics.info0, topics.info1):
                infos.setdefault(topic, msg)
            elif topic == topics.tf_static:
                tf.append(msg)
            elif topic == topics.ground_truth:
                gt.append(msg)
    if not imu_rows:
        raise DatasetError(bag, f"topic {topics.imu} has no messages")
    t_cam = {c: np.asarray(stamps[c], np.int64) for c in cams}
    keeps = {c: _stream_order(bag, c, t_cam[c], warnings) for c in cams}
    rate = 1e9 / float(np.median(np.diff(t_cam[cams[0]][keeps[cams[0]]]))) if len(keeps[cams[0]]) > 1 else 20.0
    cal = resolve_calibration(bag, Path(calib) if calib else None, Path(imu_calib) if imu_calib else None,
                              (infos.get(topics.info0), infos.get(topics.info1)), tf, imu_frame, rate)
    for w in cal.warnings:
        warnings.append(w)
        warn(w)
    size = (cal.rig.left.width, cal.rig.left.height)
    for c in cams:
        decode_image(firsts[c], bag, c, size)  # encoding and size of the first message, before any work

    paired, i0, i1 = np.intersect1d(t_cam[cams[0]][keeps[cams[0]]], t_cam[cams[1]][keeps[cams[1]]],
                                    assume_unique=True, return_indices=True)
    t0k, t1k = t_cam[cams[0]][keeps[cams[0]]], t_cam[cams[1]][keeps[cams[1]]]
    only0, only1 = np.setdiff1d(t0k, paired, assume_unique=True), np.setdiff1d(t1k, paired, assume_unique=True)
    if len(paired) == 0:
        raise DatasetError(bag, f"{cams[0]} and {cams[1]} have no header stamp in common (cam0 {t0k[0]}..{t0k[-1]} ns, "
                           f"cam1 {t1k[0]}..{t1k[-1]} ns); stereo frames are paired by exact stamp")
    if len(only0) or len(only1):
        msg = (f"{bag}: {cams[0]} has {len(t0k)} frames, {cams[1]} {len(t1k)}; {len(paired)} paired by header stamp, "
               f"{len(only0)} only in {cams[0]}, {len(only1)} only in {cams[1]}; using the {len(paired)} paired frames")
        warnings.append(msg)
        warn(msg)
    l0 = np.asarray(logs[cams[0]], np.int64)[keeps[cams[0]]][i0]
    l1 = np.asarray(logs[cams[1]], np.int64)[keeps[cams[1]]][i1]
    log_range = np.stack([np.minimum(l0, l1), np.maximum(l0, l1)], axis=1)

    arr = np.asarray(imu_rows, dtype=np.float64)
    t_imu = np.asarray([r[0] for r in imu_rows], np.int64)  # exact ints (float64 would round ns)
    if not np.all(np.isfinite(arr[:, 1:])):
        i = int(np.argmax(~np.isfinite(arr[:, 1:]).all(axis=1)))
        raise DatasetError(bag, f"topic {topics.imu}: NaN or inf in message {i + 1}")
    keep_imu = _stream_order(bag, topics.imu, t_imu, warnings)
    imu_batch = ImuBatch(t_imu[keep_imu], arr[keep_imu, 1:4], arr[keep_imu, 4:7])
    if imu_batch.t_ns[0] > paired[0] or imu_batch.t_ns[-1] < paired[-1]:
        raise DatasetError(bag, f"topic {topics.imu} does not cover the image time span: IMU {imu_batch.t_ns[0]} .. "
                           f"{imu_batch.t_ns[-1]} ns, stereo frames {paired[0]} .. {paired[-1]} ns")
    drops: tuple[Gap, ...] = ()
    if len(paired) > 2:
        med = float(np.median(np.diff(paired)))
        idx = np.flatnonzero(np.diff(paired) > FRAME_DROP_FACTOR * med) + 1
        drops = tuple(Gap(int(i), int(i) + 1, int(paired[i]), int(paired[i] - paired[i - 1]),
                          float(paired[i] - paired[0]) * 1e-9) for i in idx)
        if drops:
            msg = f"{bag}: {len(drops)} dropped-frame gap(s) in the paired stereo frames (step > {FRAME_DROP_FACTOR} x median)"
            warnings.append(msg)
            warn(msg)
    ground_truth = _ground_truth(bag, topics.ground_truth, gt, imu_frame, warnings,
                                 _marker_T_BS(Path(calib) if calib else None, topics.ground_truth)) if gt else None
    return BagSequence(
        root=bag, topics=topics, rig=cal.rig, imu=imu_batch, imu_noise=cal.imu_noise,
        frame_t_ns=_ro(paired.astype(np.int64)), ground_truth=ground_truth,
        ground_truth_source=f"{bag}:{topics.ground_truth}" if ground_truth is not None else None,
        warnings=warnings,
        cam_stats=(_stats(bag, cams[0], len(t_cam[cams[0]]), t0k, cal.rig.left.rate_hz),
                   _stats(bag, cams[1], len(t_cam[cams[1]]), t1k, cal.rig.right.rate_hz)),
        imu_stats=_stats(bag, topics.imu, len(t_imu), imu_batch.t_ns, cal.imu_noise.rate_hz),
        unpaired_t_ns=(_ro(only0), _ro(only1)), frame_gaps=drops, calibration_source=cal.source,
        timeshift_cam_imu_s=cal.timeshift_cam_imu_s, log_range_ns=_ro(log_range),
    )


def read_bag_ground_truth(path: str | Path, gt_topic: str | None = None) -> Trajectory | None:
    """Only the ground truth of a bag (body poses from a TransformStamped/PoseStamped topic), or None.

    Reads the one ground-truth topic (``gt_topic`` or the one detected by name) and nothing else,
    so no calibration is needed (``vio eval`` of a run made from a bag).
    """
    from vio.datasets.bag_topics import GT_TYPES, ground_truth_topic

    bag = Path(path)
    if not bag.exists():
        raise DatasetError(bag, "bag not found")
    with _Reader(bag) as reader:
        topic = gt_topic or ground_truth_topic(reader.types)
        if topic is None:
            return None
        if reader.types.get(topic) not in GT_TYPES:
            raise DatasetError(bag, f"topic {topic} is {reader.types.get(topic, 'not in the bag')}, expected "
                               f"{' or '.join(GT_TYPES)}")
        msgs = [m for _, _, m in reader.messages((topic,))]
        child = {m.child_frame_id for m in msgs if hasattr(m, "child_frame_id")}
    return _ground_truth(bag, topic, msgs, next(iter(child)) if len(child) == 1 else "", []) if msgs else None
