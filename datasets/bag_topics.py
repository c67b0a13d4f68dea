"""Which topics of a bag are the left camera, the right camera, the IMU, their CameraInfo and ground truth.

Detection by message type when a topic is not given: image topics are ``sensor_msgs/msg/Image``
or ``CompressedImage`` (a ``.../compressed`` topic is dropped when its raw topic is also there;
depth and disparity images are ignored); two of them are told apart by name (``cam0``/``left``/
``infra1`` vs ``cam1``/``right``/``infra2`` as a path or ``_``-separated word). The IMU is the one
``sensor_msgs/msg/Imu`` topic. Anything ambiguous is a one-line DatasetError listing the
candidates and the flag to pass.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from vio.errors import DatasetError

__all__ = ["IMAGE_TYPES", "GT_TYPES", "BagTopics", "detect_topics", "ground_truth_topic"]

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
IMU_TYPE = "sensor_msgs/msg/Imu"
INFO_TYPE = "sensor_msgs/msg/CameraInfo"
TF_TYPE = "tf2_msgs/msg/TFMessage"
GT_TYPES = ("geometry_msgs/msg/TransformStamped", "geometry_msgs/msg/PoseStamped")
_LEFT = {"cam0", "left", "l", "infra1", "camera0", "image0", "left_raw"}
_RIGHT = {"cam1", "right", "r", "infra2", "camera1", "image1", "right_raw"}
_NOT_INTENSITY = {"depth", "disparity", "mask", "segmentation"}
_GT_WORDS = ("groundtruth", "ground_truth", "vicon", "truth", "mocap", "leica", "gt")


@dataclass(frozen=True)
class BagTopics:
    """Topic names (None where absent). ``cam0`` is the left camera."""

    cam0: str
    cam1: str
    imu: str
    info0: str | None = None
    info1: str | None = None
    tf_static: str | None = None
    ground_truth: str | None = None


def _words(topic: str) -> set[str]:
    parts = [p for p in topic.lower().split("/") if p]
    return set(parts) | {w for p in parts for w in re.split(r"[_\-.]", p) if w}


def _listing(types: dict[str, str], names: list[str]) -> str:
    return ", ".join(f"{n} ({types[n].rsplit('/', 1)[-1]})" for n in names) or "none"


def _given(bag: Path, types: dict[str, str], topic: str, allowed: tuple[str, ...], flag: str) -> str:
    if topic not in types:
        cands = sorted(t for t, m in types.items() if m in allowed)
        raise DatasetError(bag, f"topic {topic} (given by {flag}) is not in the bag; "
                           f"{' / '.join(a.rsplit('/', 1)[-1] for a in allowed)} topics: {_listing(types, cands)}")
    if types[topic] not in allowed:
        raise DatasetError(bag, f"topic {topic} (given by {flag}) is {types[topic]}, expected "
                           f"{' or '.join(allowed)}")
    return topic


def _cameras(bag: Path, types: dict[str, str], cam0: str | None, cam1: str | None) -> tuple[str, str]:
    imgs = sorted(t for t, m in types.items() if m in IMAGE_TYPES and not (_words(t) & _NOT_INTENSITY))
    raw = {t for t in imgs if types[t] == IMAGE_TYPES[0]}
    imgs = [t for t in imgs if not (t.endswith("/compressed") and t[: -len("/compressed")] in raw)]
    if cam0 and cam1:
        return cam0, cam1
    left = [t for t in imgs if _words(t) & _LEFT and not _words(t) & _RIGHT]
    right = [t for t in imgs if _words(t) & _RIGHT and not _words(t) & _LEFT]
    if cam0:
        right = [t for t in (right if right else imgs) if t != cam0]
        left = [cam0]
    elif cam1:
        left = [t for t in (left if left else imgs) if t != cam1]
        right = [cam1]
    if len(left) == 1 and len(right) == 1 and left != right:
        return left[0], right[0]
    if not imgs:
        raise DatasetError(bag, f"no image topic (sensor_msgs/msg/Image or CompressedImage) in the bag; "
                           f"topics: {_listing(types, sorted(types))}")
    if len(imgs) == 1:
        raise DatasetError(bag, f"only one image topic ({imgs[0]}); stereo needs two (--cam0 TOPIC --cam1 TOPIC)")
    raise DatasetError(bag, f"cannot tell the left and right cameras apart among the image topics "
                       f"{_listing(types, imgs)}; pass --cam0 TOPIC --cam1 TOPIC")


def _info_for(image_topic: str, infos: list[str]) -> str | None:
    base = image_topic[: -len("/compressed")] if image_topic.endswith("/compressed") else image_topic
    ns = base.rsplit("/", 1)[0]
    if f"{ns}/camera_info" in infos:
        return f"{ns}/camera_info"
    return None


def ground_truth_topic(types: dict[str, str]) -> str | None:
    """The one TransformStamped/PoseStamped topic named like ground truth (vicon, groundtruth, ...), else None."""
    gts = [t for t, m in types.items() if m in GT_TYPES and any(
        w in _words(t) or (len(w) > 3 and w in t.lower()) for w in _GT_WORDS)]
    return gts[0] if len(gts) == 1 else None


def detect_topics(
    bag: Path,
    types: dict[str, str],
    cam0: str | None = None,
    cam1: str | None = None,
    imu: str | None = None,
    hints: tuple[str | None, str | None, str | None] = (None, None, None),
    gt_topic: str | None = None,
) -> BagTopics:
    """Resolve the topics of ``bag`` from ``types`` (topic -> message type).

    ``cam0``/``cam1``/``imu`` come from the command line (checked); ``hints`` (cam0, cam1, imu)
    from a calibration file (used when present in the bag). Raises DatasetError on a missing,
    wrong-typed or ambiguous topic, listing the candidates.
    """
    h0, h1, hi = (h if h in types else None for h in hints)
    cam0, cam1, imu = cam0 or h0, cam1 or h1, imu or hi
    if cam0:
        _given(bag, types, cam0, IMAGE_TYPES, "--cam0")
    if cam1:
        _given(bag, types, cam1, IMAGE_TYPES, "--cam1")
    left, right = _cameras(bag, types, cam0, cam1)
    if left == right:
        raise DatasetError(bag, f"--cam0 and --cam1 are the same topic {left}")
    if imu:
        _given(bag, types, imu, (IMU_TYPE,), "--imu")
    else:
        imus = sorted(t for t, m in types.items() if m == IMU_TYPE)
        if len(imus) != 1:
            what = "no sensor_msgs/msg/Imu topic in the bag" if not imus else \
                f"several IMU topics {', '.join(imus)}; pass --imu TOPIC"
            raise DatasetError(bag, what)
        imu = imus[0]
    infos = sorted(t for t, m in types.items() if m == INFO_TYPE)
    tf = "/tf_static" if types.get("/tf_static") == TF_TYPE else None
    if gt_topic:
        _given(bag, types, gt_topic, GT_TYPES, "--gt-topic")
    else:
        gt_topic = ground_truth_topic(types)
    return BagTopics(left, right, imu, _info_for(left, infos), _info_for(right, infos), tf, gt_topic)
