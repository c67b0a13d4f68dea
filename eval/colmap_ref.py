"""pycolmap reference reconstructions: an independent, bundle-adjusted check of a trajectory.

Structure-from-motion (SIFT features, sequential or exhaustive matching, incremental
mapping with full bundle adjustment) through pycolmap >= 4 builds a reconstruction of
selected frames; its camera poses, converted to the body frame, are a reference for our
VIO estimate where no motion capture exists.

Conventions:

* pycolmap's ``Image.cam_from_world()`` is ``T_C_W`` (world -> camera); it is read as a
  3x4 matrix (``Rigid3d.matrix()``), so no quaternion order is ever involved.
  ``T_W_C0 = inv(T_C0_W)`` and ``T_W_B = T_W_C0 @ inv(T_B_C0)``.
* Image names are exact and carry the timestamp: ``cam0/<t_ns>.png``; the name -> ``t_ns``
  map is kept, never inferred from order.
* The known calibration is used as COLMAP's ``OPENCV`` (radtan: fx fy cx cy k1 k2 p1 p2),
  with the principal point moved by +0.5 px (COLMAP's pixel-centre convention),
  ``OPENCV_FISHEYE`` (equidistant) or ``PINHOLE`` model, one camera per folder
  (``cam0/``, ``cam1/``). Intrinsics are **fixed** by default (``refine_intrinsics``).
* Monocular SfM has no scale: its world frame is arbitrary up to a similarity, so it is
  compared with Sim(3). With ``cam1`` added as a rig whose ``cam1_from_cam0`` is the
  known (fixed) extrinsic, the reconstruction is metric and SE(3) comparison is valid.

This module imports only numpy, scipy, pycolmap and the vio kernel; reading datasets and
writing TUM files is the caller's job (``vio colmap-ref``).
"""

from __future__ import annotations

import enum
import math
import os
import shutil
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vio.errors import DatasetError, EvalError, VioError
from vio.types import CameraModel, DistortionModel, Trajectory

PYCOLMAP_MIN_VERSION = (4, 0)
REF_SENSOR = "cam0"


class Matcher(enum.Enum):
    """Which image pairs are matched."""

    SEQUENTIAL = "sequential"  # neighbours in time (+ vocabulary-tree loop detection)
    EXHAUSTIVE = "exhaustive"  # all pairs (small sets only)


class Mapper(enum.Enum):
    """Which structure-from-motion pipeline builds the model."""

    INCREMENTAL = "incremental"  # COLMAP's incremental mapper (default; most robust)
    GLOBAL = "global"  # GLOMAP-style global SfM (rotation averaging + global positioning + BA)


@dataclass(frozen=True)
class ColmapConfig:
    """Settings of a reference reconstruction (defaults suit EuRoC-like 752x480 sequences).

    Attributes:
        matcher: pair selection.
        mapper: incremental or global SfM.
        overlap: sequential matching: number of following images each image is matched with.
        loop_detection: sequential matching: also match visually similar older images,
            retrieved with a vocabulary tree built from this sequence's own descriptors.
        loop_detection_period: run loop detection every this many images.
        loop_detection_num_images: retrieved candidates per query.
        vocab_num_words: visual words of the self-built vocabulary tree.
        max_num_features: SIFT features per image.
        sift_first_octave: first SIFT octave; -1 (COLMAP's default) upsamples the image
            twice for more small-scale features at ~5x the extraction time; 0 is enough
            for EuRoC-size images.
        refine_intrinsics: let bundle adjustment refine focal length and distortion
            (default False: the calibration is trusted and held fixed).
        num_threads: worker threads for every pycolmap stage (-1: all cores).
        seed: pycolmap's random seed (RANSAC, initial pair).
        min_registered_fraction: fail unless at least this fraction of the cam0 images registers.
        min_registered: and at least this many.
        colmap_log_level: pycolmap/glog minimum level (0 info, 1 warning, 2 error).
    """

    matcher: Matcher = Matcher.SEQUENTIAL
    mapper: Mapper = Mapper.INCREMENTAL
    overlap: int = 10
    loop_detection: bool = True
    loop_detection_period: int = 10
    loop_detection_num_images: int = 20
    vocab_num_words: int = 1024
    max_num_features: int = 4096
    sift_first_octave: int = 0
    refine_intrinsics: bool = False
    num_threads: int = -1
    seed: int = 0
    min_registered_fraction: float = 0.5
    min_registered: int = 3
    colmap_log_level: int = 1

    def __post_init__(self) -> None:
        if not isinstance(self.matcher, Matcher):
            object.__setattr__(self, "matcher", Matcher(self.matcher))
        if not isinstance(self.mapper, Mapper):
            object.__setattr__(self, "mapper", Mapper(self.mapper))
        if self.overlap < 1:
            raise VioError(f"colmap: overlap must be >= 1, got {self.overlap}")
        if not 0.0 <= self.min_registered_fraction <= 1.0:
            raise VioError(f"colmap: min_registered_fraction must be in [0, 1], got {self.min_registered_fraction}")
        if self.min_registered < 2:
            raise VioError(f"colmap: min_registered must be >= 2, got {self.min_registered}")


@dataclass(frozen=True)
class RefImage:
    """One image handed to COLMAP.

    Attributes:
        t_ns: capture time [ns].
        path: source image file.
        sensor: camera folder name, ``"cam0"`` or ``"cam1"``.
    """

    t_ns: int
    path: Path
    sensor: str = REF_SENSOR

    @property
    def name(self) -> str:
        """Exact COLMAP image name: ``<sensor>/<t_ns><suffix>``."""
        return f"{self.sensor}/{int(self.t_ns)}{Path(self.path).suffix or '.png'}"


@dataclass(frozen=True)
class ColmapReference:
    """A reference reconstruction.

    Attributes:
        camera_trajectory: cam0 poses ``T_W_C0`` of the registered cam0 images in
            COLMAP's world frame (frame ``"C0"``), sorted by time; metric iff ``metric``.
        T_B_C0: (4, 4) cam0 -> body extrinsic [m].
        metric: True when the scale is metric (stereo rig with the known baseline).
        model_dir: folder holding the COLMAP binary model (cameras/images/points3D.bin ...).
        report: JSON-serialisable summary (see :func:`build_reference`).
    """

    camera_trajectory: Trajectory
    T_B_C0: np.ndarray
    metric: bool
    model_dir: Path
    report: dict[str, Any] = field(default_factory=dict)

    def body_trajectory(self, scale: float = 1.0) -> Trajectory:
        """Body poses ``T_W_B = T_W_C0 @ inv(T_B_C0)`` after scaling COLMAP's world by ``scale``.

        For a monocular (non-metric) model the lever arm ``T_B_C0`` is metric while the
        reconstruction is not: pass the metric scale (e.g. from :func:`sim3_scale_to`)
        or accept a lever-arm error of ``|t_B_C0| * |1 - 1/s|``.
        """
        cam = self.camera_trajectory
        if scale != 1.0:
            cam = cam.transformed(np.eye(4), scale=scale)
        return cam.with_frame(np.linalg.inv(self.T_B_C0), "B")


# ----------------------------------------------------------------------------- pycolmap access


def _pycolmap() -> Any:
    """Import pycolmap and check it is a 4.x build with the features used here."""
    try:
        import pycolmap
    except ImportError as err:  # pragma: no cover - pycolmap is a declared dependency
        raise VioError("colmap: pycolmap is not installed (pip install 'pycolmap>=4')") from err
    version = tuple(int(p) for p in pycolmap.__version__.split(".")[:2] if p.isdigit())
    if version < PYCOLMAP_MIN_VERSION:
        raise VioError(
            f"colmap: pycolmap {pycolmap.__version__} is too old; need >= "
            f"{'.'.join(map(str, PYCOLMAP_MIN_VERSION))} (Image.cam_from_world() method, rigs, frames)"
        )
    needed = ("extract_features", "match_sequential", "match_exhaustive", "incremental_mapping",
              "RigConfig", "apply_rig_config", "VisualIndex", "Reconstruction")
    missing = [n for n in needed if not hasattr(pycolmap, n)]
    if missing:
        raise VioError(f"colmap: pycolmap {pycolmap.__version__} lacks {', '.join(missing)}")
    return pycolmap


class _ColmapLogLevel:
    """Temporarily set glog's minimum level (pycolmap logs every step at INFO)."""

    def __init__(self, pycolmap: Any, level: int) -> None:
        self._logging = pycolmap.logging
        self._level = level

    def __enter__(self) -> None:
        self._old = self._logging.minloglevel
        self._logging.minloglevel = self._level

    def __exit__(self, *exc: object) -> None:
        self._logging.minloglevel = self._old


def colmap_camera(cam: CameraModel) -> tuple[str, str]:
    """COLMAP camera model name and parameter string for a calibrated camera."""
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5) (its SIFT keypoints too);
    # OpenCV/Kalibr/EuRoC at (0, 0): the principal point shifts by half a pixel.
    k = ",".join(repr(float(v)) for v in (cam.fx, cam.fy, cam.cx + 0.5, cam.cy + 0.5))
    d = ",".join(repr(float(v)) for v in cam.distortion)
    if cam.distortion_model is DistortionModel.RADTAN:
        return "OPENCV", f"{k},{d}"
    if cam.distortion_model is DistortionModel.EQUIDISTANT:
        return "OPENCV_FISHEYE", f"{k},{d}"
    return "PINHOLE", k


def _rigid3d_matrix(rigid: Any) -> np.ndarray:
    """(4, 4) homogeneous matrix of a pycolmap Rigid3d."""
    T = np.eye(4)
    T[:3, :4] = np.asarray(rigid.matrix(), dtype=np.float64)
    return T


def camera_poses(reconstruction: Any, name_to_t_ns: Mapping[str, int], sensor: str = REF_SENSOR) -> Trajectory:
    """Poses ``T_W_C`` of the registered images of one sensor, sorted by time.

    Args:
        reconstruction: a ``pycolmap.Reconstruction``.
        name_to_t_ns: exact image name -> timestamp [ns]; images not in it are ignored.
        sensor: image-name folder (``"cam0"``) of the camera whose poses are wanted.
    Returns:
        Trajectory of frame ``"C0"`` (cam0) or ``"C1"``, in COLMAP's world frame.
    """
    t, T = [], []
    prefix = f"{sensor}/"
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        if not image.name.startswith(prefix) or image.name not in name_to_t_ns:
            continue
        T_C_W = _rigid3d_matrix(image.cam_from_world())
        t.append(int(name_to_t_ns[image.name]))
        T.append(np.linalg.inv(T_C_W))
    order = np.argsort(np.asarray(t, dtype=np.int64), kind="stable")
    t_ns = np.asarray(t, dtype=np.int64)[order]
    mats = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)[order]
    frame = "C" + sensor.removeprefix("cam") if sensor.startswith("cam") else sensor
    return Trajectory.from_matrices(t_ns, mats, frame=frame)


# ----------------------------------------------------------------------------- selection


def select_every(
    t_ns: np.ndarray, every: int = 1, start_ns: int | None = None, end_ns: int | None = None
) -> np.ndarray:
    """Indices of every ``every``-th frame inside ``[start_ns, end_ns]``.

    Args:
        t_ns: (N,) int64 frame timestamps [ns], increasing.
        every: keep one frame in ``every`` (>= 1), starting with the first in range.
        start_ns, end_ns: optional inclusive time range [ns].
    """
    if every < 1:
        raise VioError(f"colmap: --every must be >= 1, got {every}")
    t_ns = np.asarray(t_ns, dtype=np.int64)
    keep = np.ones(len(t_ns), dtype=bool)
    if start_ns is not None:
        keep &= t_ns >= start_ns
    if end_ns is not None:
        keep &= t_ns <= end_ns
    return np.flatnonzero(keep)[::every]


def select_timestamps(t_ns: np.ndarray, wanted_ns: np.ndarray, max_diff_ns: int = 1_000_000) -> tuple[np.ndarray, int]:
    """Indices of the frames nearest to ``wanted_ns`` (e.g. a run's keyframes).

    Args:
        t_ns: (N,) int64 frame timestamps [ns], increasing.
        wanted_ns: (M,) int64 timestamps [ns] to find.
        max_diff_ns: a wanted stamp with no frame closer than this is dropped.
    Returns:
        (unique sorted frame indices, number of wanted stamps without a frame).
    """
    t_ns = np.asarray(t_ns, dtype=np.int64)
    wanted = np.asarray(wanted_ns, dtype=np.int64).reshape(-1)
    if len(t_ns) == 0 or len(wanted) == 0:
        return np.zeros(0, dtype=np.int64), len(wanted)
    j = np.clip(np.searchsorted(t_ns, wanted), 1, len(t_ns) - 1) if len(t_ns) > 1 else np.zeros(len(wanted), int)
    if len(t_ns) > 1:
        left = j - 1
        j = np.where(np.abs(t_ns[left] - wanted) <= np.abs(t_ns[j] - wanted), left, j)
    ok = np.abs(t_ns[j] - wanted) <= max_diff_ns
    return np.unique(j[ok]), int(np.count_nonzero(~ok))


# ----------------------------------------------------------------------------- reconstruction


def _link_images(images: Sequence[RefImage], image_dir: Path) -> None:
    """Place every image under ``image_dir/<name>`` (symlink, or copy where links fail)."""
    for img in images:
        src = Path(img.path)
        if not src.is_file():
            raise DatasetError(src, "image not found")
        dst = image_dir / img.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.symlink(src.resolve(), dst)
        except OSError:
            shutil.copyfile(src, dst)


def _build_vocab_tree(pycolmap: Any, database_path: Path, out_path: Path, cfg: ColmapConfig) -> Path:
    """Build a vocabulary-tree index from the database's own SIFT descriptors.

    pycolmap's loop detection needs a vocabulary tree; the default one is downloaded
    from the internet, which an offline tool cannot do, so we train a small one here.
    """
    db = pycolmap.Database.open(str(database_path))
    try:
        images = sorted(db.read_all_images(), key=lambda im: im.image_id)
        descs = [db.read_descriptors(im.image_id).to_float() for im in images]
        keypoints = [db.read_keypoints(im.image_id) for im in images]
    finally:
        db.close()
    train = np.concatenate([d.data for d in descs if d.data.size], axis=0)
    rng = np.random.default_rng(cfg.seed)
    max_train = 200_000
    if len(train) > max_train:
        train = train[np.sort(rng.choice(len(train), max_train, replace=False))]
    words = int(min(cfg.vocab_num_words, max(16, len(train) // 40)))
    index = pycolmap.VisualIndex.create(128, 64)
    build = pycolmap.VisualIndex.BuildOptions()
    build.num_visual_words = words
    build.num_iterations = 25
    build.num_rounds = 1
    build.num_threads = cfg.num_threads
    sift = pycolmap.FeatureExtractorType.SIFT
    index.build(build, pycolmap.FeatureDescriptorsFloat(sift, np.ascontiguousarray(train)))
    add = pycolmap.VisualIndex.IndexOptions()
    add.num_threads = cfg.num_threads
    for image, desc, kp in zip(images, descs, keypoints):
        if len(kp) == 0:
            continue
        # database keypoints are affine (x, y, a11, a12, a21, a22); the index wants (x, y, scale, angle)
        a11, a21 = kp[:, 2], kp[:, 3]
        kp4 = np.stack([kp[:, 0], kp[:, 1], np.hypot(a11, a21), np.arctan2(a21, a11)], axis=1)
        kps = pycolmap.keypoints_from_matrix(np.ascontiguousarray(kp4, dtype=np.float32))
        index.add(add, image.image_id, kps, desc)
    index.prepare()
    index.write(str(out_path))
    return out_path


def _feature_motion_px(pycolmap: Any, database_path: Path, sensor: str = REF_SENSOR) -> dict[str, Any]:
    """Statistics of the verified matches, for diagnosing a failed reconstruction.

    Returns the number of verified pairs and the median over pairs of the median
    pixel displacement of inlier matches between two images of ``sensor``.
    """
    db = pycolmap.Database.open(str(database_path))
    try:
        names = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, geoms = db.read_two_view_geometries()
        kp_cache: dict[int, np.ndarray] = {}
        motions, inliers = [], []
        for pair_id, geom in zip(pair_ids, geoms):
            i1, i2 = pycolmap.pair_id_to_image_pair(pair_id)
            m = np.asarray(geom.inlier_matches)
            if not (names[i1].startswith(sensor + "/") and names[i2].startswith(sensor + "/")):
                continue
            inliers.append(len(m))
            if len(m) == 0:
                continue
            for i in (i1, i2):
                if i not in kp_cache:
                    kp_cache[i] = np.asarray(db.read_keypoints(i))[:, :2]
            d = np.linalg.norm(kp_cache[i1][m[:, 0]] - kp_cache[i2][m[:, 1]], axis=1)
            motions.append(float(np.median(d)))
    finally:
        db.close()
    return {
        "verified_pairs": len(inliers),
        "median_inliers_per_pair": float(np.median(inliers)) if inliers else 0.0,
        "median_feature_motion_px": float(np.median(motions)) if motions else None,
        "max_feature_motion_px": float(np.max(motions)) if motions else None,
    }


STATIC_MAX_MOTION_PX = 2.0


def _looks_static(diag: dict[str, Any]) -> bool:
    """Every verified cam0 pair moves its features by less than ``STATIC_MAX_MOTION_PX`` (median)."""
    return diag["max_feature_motion_px"] is not None and diag["max_feature_motion_px"] < STATIC_MAX_MOTION_PX


def _failure_reason(diag: dict[str, Any]) -> str:
    motion = diag.get("median_feature_motion_px")
    if diag["verified_pairs"] == 0:
        return "no image pair could be matched and verified (too little texture or overlap; try a smaller --every)"
    if _looks_static(diag):
        return (f"the camera looks static (median feature motion {motion:.2f} px between matched images, "
                f"max {diag['max_feature_motion_px']:.2f} px): no baseline to triangulate from; "
                "choose a span where the camera moves (--start/--seconds)")
    motion_text = "n/a" if motion is None else f"{motion:.1f} px"
    return (f"{diag['verified_pairs']} verified pairs (median {diag['median_inliers_per_pair']:.0f} inliers, "
            f"median feature motion {motion_text}) were not enough to chain the images")


def _map(pycolmap: Any, database: Path, image_dir: Path, out_dir: Path, config: ColmapConfig, relaxed: bool) -> dict:
    """Incremental mapping; intrinsics fixed unless ``refine_intrinsics``, rig extrinsics always fixed.

    ``relaxed`` lowers the initial-pair and triangulation angle thresholds (COLMAP's
    16 deg initial triangulation angle cannot be met by a static stereo rig's baseline).
    """
    if config.mapper is Mapper.GLOBAL:
        return _map_global(pycolmap, database, image_dir, out_dir, config)
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    options.ba_refine_focal_length = config.refine_intrinsics
    options.ba_refine_extra_params = config.refine_intrinsics
    options.ba_refine_principal_point = False
    options.ba_refine_sensor_from_rig = False
    options.mapper.abs_pose_refine_focal_length = config.refine_intrinsics
    options.mapper.abs_pose_refine_extra_params = config.refine_intrinsics
    options.min_model_size = max(3, min(10, config.min_registered))
    if relaxed:
        options.mapper.init_min_tri_angle = 1.0
        options.mapper.init_max_forward_motion = 1.0
        options.mapper.init_min_num_inliers = 50
        options.mapper.filter_min_tri_angle = 0.5
        options.triangulation.min_angle = 0.5
        options.structure_less_registration_fallback = False
    out_dir.mkdir(exist_ok=True)
    return pycolmap.incremental_mapping(str(database), str(image_dir), str(out_dir), options)


def _map_global(pycolmap: Any, database: Path, image_dir: Path, out_dir: Path, config: ColmapConfig) -> dict:
    """Global SfM (GLOMAP in COLMAP 4) with the same fixed intrinsics and rig, on the CPU."""
    options = pycolmap.GlobalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    options.min_model_size = max(3, min(10, config.min_registered))
    m = options.mapper
    m.num_threads = config.num_threads
    m.random_seed = config.seed
    m.refine_sensor_from_rig = False
    m.rotation_averaging.refine_sensor_from_rig = False
    m.global_positioning.refine_sensor_from_rig = False
    m.global_positioning.use_gpu = False
    m.global_positioning.random_seed = config.seed
    m.bundle_adjustment.refine_focal_length = config.refine_intrinsics
    m.bundle_adjustment.refine_extra_params = config.refine_intrinsics
    m.bundle_adjustment.refine_principal_point = False
    m.bundle_adjustment.refine_sensor_from_rig = False
    m.bundle_adjustment.ceres.use_gpu = False
    out_dir.mkdir(exist_ok=True)
    return pycolmap.global_mapping(str(database), str(image_dir), str(out_dir), options)


def _largest(models: Mapping[int, Any]) -> tuple[Any, int]:
    """The reconstruction with the most registered cam0 images, and that count."""
    best, count = None, 0
    for rec in models.values():
        n = sum(rec.image(i).name.startswith(REF_SENSOR + "/") for i in rec.reg_image_ids())
        if best is None or n > count:
            best, count = rec, n
    return best, count


def _drop_disconnected_frames(rec: Any, min_shared_ratio: float = 0.1, max_error_px: float = 4.0) -> list[str]:
    """De-register frames that share almost no 3D points with any other frame.

    A stereo frame can triangulate points on its own and so "register" anywhere, with a
    low reprojection error, disconnected from the rest (seen on the static EuRoC head:
    one frame 1.6 km away). A frame whose points seen by other frames number less than
    ``min_shared_ratio`` times the median over frames is removed, then points with fewer
    than two observations or a mean reprojection error above ``max_error_px`` are deleted.
    Returns the names of the removed images.
    """
    frame_of = {i: rec.image(i).frame_id for i in rec.reg_image_ids()}
    shared: dict[int, int] = {f: 0 for f in set(frame_of.values())}
    for point in rec.points3D.values():
        frames = {frame_of[e.image_id] for e in point.track.elements if e.image_id in frame_of}
        if len(frames) >= 2:
            for f in frames:
                shared[f] += 1
    if len(shared) < 3:
        return []
    limit = min_shared_ratio * float(np.median(list(shared.values())))
    bad = sorted(f for f, n in shared.items() if n < limit)
    removed = sorted(rec.image(i).name for i, f in frame_of.items() if f in bad)
    for f in bad:
        rec.deregister_frame(f)
    if bad:
        rec.update_point_3d_errors()
        for pid in list(rec.point3D_ids()):
            point = rec.point3D(pid)
            if point.track.length() < 2 or point.error > max_error_px:
                rec.delete_point3D(pid)
    return removed


def build_reference(
    images: Sequence[RefImage],
    cameras: Mapping[str, CameraModel],
    work_dir: str | Path,
    config: ColmapConfig = ColmapConfig(),
    progress: Callable[[str], None] | None = None,
) -> ColmapReference:
    """Run SfM on the given images with the known calibration.

    Args:
        images: cam0 images (and, for a stereo rig, cam1 images with the same stamps).
        cameras: sensor name -> calibration (``CameraModel.T_B_C`` used for the rig and
            the body conversion); must hold ``"cam0"`` and every sensor in ``images``.
        work_dir: empty or new folder; receives ``images/`` (links), ``database.db``,
            ``model/`` (COLMAP binary model of the largest reconstruction).
        config: settings.
        progress: called with a short stage description.
    Returns:
        The reference; ``report`` holds ``images``, ``registered``, ``points``,
        ``mean_reprojection_error_px``, ``mean_track_length``, ``seconds`` and more.
    Raises:
        DatasetError: an image file is missing.
        EvalError: too few images registered (the message says how many and why).
        VioError: bad arguments or an unusable pycolmap.
    """
    pycolmap = _pycolmap()
    say = progress or (lambda _msg: None)
    work = Path(work_dir)
    t_start = time.perf_counter()
    sensors = sorted({img.sensor for img in images})
    if REF_SENSOR not in sensors:
        raise VioError("colmap: no cam0 images selected")
    for s in sensors:
        if s not in cameras:
            raise VioError(f"colmap: no calibration for sensor {s!r}")
    names = [img.name for img in images]
    if len(set(names)) != len(names):
        raise VioError("colmap: duplicate image (same sensor and timestamp) in the selection")
    n_ref = sum(img.sensor == REF_SENSOR for img in images)
    if n_ref < max(2, config.min_registered):
        raise EvalError(f"colmap: {n_ref} cam0 images selected; need at least {max(2, config.min_registered)}")
    stereo = len(sensors) > 1
    name_to_t_ns = {img.name: int(img.t_ns) for img in images}

    work.mkdir(parents=True, exist_ok=True)
    image_dir = work / "images"
    _link_images(images, image_dir)
    database = work / "database.db"
    if database.exists():
        database.unlink()
    device = pycolmap.Device.cpu
    seconds: dict[str, float] = {}

    with _ColmapLogLevel(pycolmap, config.colmap_log_level):
        pycolmap.set_random_seed(config.seed)
        # 1. features, one camera per sensor folder with the known intrinsics
        say(f"extracting features from {len(images)} images")
        t0 = time.perf_counter()
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = config.num_threads
        extraction.sift.max_num_features = config.max_num_features
        extraction.sift.first_octave = config.sift_first_octave
        for sensor in sensors:
            model, params = colmap_camera(cameras[sensor])
            reader = pycolmap.ImageReaderOptions(camera_model=model, camera_params=params)
            sensor_names = sorted(n for n in names if n.startswith(sensor + "/"))
            pycolmap.extract_features(
                str(database), str(image_dir), image_names=sensor_names,
                camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
                extraction_options=extraction, device=device,
            )
        if stereo:
            _apply_stereo_rig(pycolmap, database, cameras, sensors)
        seconds["extract"] = time.perf_counter() - t0

        # 2. matching
        t0 = time.perf_counter()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = config.num_threads
        verification = pycolmap.TwoViewGeometryOptions()
        verification.ransac.random_seed = config.seed
        loop_used = False
        if config.matcher is Matcher.EXHAUSTIVE:
            say("matching all image pairs")
            pycolmap.match_exhaustive(str(database), matching_options=matching,
                                      verification_options=verification, device=device)
        else:
            pairing = pycolmap.SequentialPairingOptions()
            pairing.overlap = config.overlap
            pairing.num_threads = config.num_threads
            if config.loop_detection and n_ref > config.overlap + 1:
                say("building a vocabulary tree for loop detection")
                pairing.loop_detection = True
                pairing.loop_detection_period = config.loop_detection_period
                pairing.loop_detection_num_images = config.loop_detection_num_images
                pairing.vocab_tree_path = str(_build_vocab_tree(pycolmap, database, work / "vocab_tree.bin", config))
                loop_used = True
            say("matching sequential image pairs" + (" with loop detection" if loop_used else ""))
            pycolmap.match_sequential(str(database), matching_options=matching, pairing_options=pairing,
                                      verification_options=verification, device=device)
        seconds["match"] = time.perf_counter() - t0

        # 3. incremental mapping with fixed (or refined) intrinsics and a fixed rig
        say(f"{config.mapper.value} mapping")
        t0 = time.perf_counter()
        needed = max(config.min_registered, math.ceil(config.min_registered_fraction * n_ref))
        relaxed = stereo and _looks_static(_feature_motion_px(pycolmap, database))
        if relaxed:
            say("the camera looks static: initialising from the stereo baseline")
        models = _map(pycolmap, database, image_dir, work / "sparse", config, relaxed=relaxed)
        best, registered_ref = _largest(models)
        if registered_ref < needed and stereo and not relaxed:
            # A static rig still has the stereo baseline: retry with a small initial triangulation angle.
            say(f"only {registered_ref} cam0 images registered; retrying with the stereo-baseline initialisation")
            models = _map(pycolmap, database, image_dir, work / "sparse_relaxed", config, relaxed=True)
            best, registered_ref = _largest(models)
            relaxed = True
        seconds["map"] = time.perf_counter() - t0

    if best is None or registered_ref < needed:
        diag = _feature_motion_px(pycolmap, database)
        reason = _failure_reason(diag)
        if stereo and relaxed:
            reason += " (also with the stereo-baseline initialisation)"
        raise EvalError(f"colmap: only {registered_ref} of {n_ref} cam0 images registered (need {needed}): {reason}")

    dropped = _drop_disconnected_frames(best)
    registered_ref = sum(best.image(i).name.startswith(REF_SENSOR + "/") for i in best.reg_image_ids())
    if dropped:
        say(f"dropped {len(dropped)} images of frames disconnected from the rest")
    if registered_ref < needed:
        raise EvalError(f"colmap: only {registered_ref} of {n_ref} cam0 images registered (need {needed}) after "
                        f"dropping {len(dropped)} images of disconnected frames")
    model_dir = work / "model"
    model_dir.mkdir(exist_ok=True)
    best.write_binary(str(model_dir))
    cam_traj = camera_poses(best, name_to_t_ns, REF_SENSOR)
    for d in (work / "sparse", work / "sparse_relaxed"):
        shutil.rmtree(d, ignore_errors=True)
    seconds["total"] = time.perf_counter() - t_start
    report: dict[str, Any] = {
        "images": len(images),
        "registered": int(best.num_reg_images()),
        "images_cam0": n_ref,
        "registered_cam0": registered_ref,
        "registered_fraction": registered_ref / n_ref,
        "points": int(best.num_points3D()),
        "motion_span": motion_span_m(cam_traj),
        "path_length": cam_traj.path_length_m(),
        "mean_reprojection_error_px": float(best.compute_mean_reprojection_error()),
        "mean_track_length": float(best.compute_mean_track_length()),
        "mean_observations_per_image": float(best.compute_mean_observations_per_reg_image()),
        "seconds": seconds["total"],
        "seconds_by_stage": seconds,
        "models": len(models),
        "matcher": config.matcher.value,
        "mapper": config.mapper.value,
        "loop_detection": loop_used,
        "stereo_rig": stereo,
        "relaxed_initialisation": relaxed,
        "dropped_disconnected": dropped,
        "metric_scale": stereo,
        "intrinsics": "refined" if config.refine_intrinsics else "fixed",
        "camera_models": {s: colmap_camera(cameras[s])[0] for s in sensors},
        "seed": config.seed,
        "max_num_features": config.max_num_features,
        "sift_first_octave": config.sift_first_octave,
        "pycolmap_version": pycolmap.__version__,
        "colmap_version": str(getattr(pycolmap, "COLMAP_version", "?")),
        "unregistered_cam0": sorted(set(n for n in names if n.startswith(REF_SENSOR + "/"))
                                    - {best.image(i).name for i in best.reg_image_ids()}),
    }
    return ColmapReference(cam_traj, cameras[REF_SENSOR].T_B_C, stereo, model_dir, report)


def _apply_stereo_rig(
    pycolmap: Any, database: Path, cameras: Mapping[str, CameraModel], sensors: Sequence[str]
) -> None:
    """Group same-stamp images into rig frames, cam0 the reference, ``cam_from_rig`` known."""
    T_B_C0 = cameras[REF_SENSOR].T_B_C
    rig_cams = [pycolmap.RigConfigCamera(ref_sensor=True, image_prefix=f"{REF_SENSOR}/")]
    for s in sensors:
        if s == REF_SENSOR:
            continue
        T_Cs_C0 = np.linalg.inv(cameras[s].T_B_C) @ T_B_C0
        rig_cams.append(pycolmap.RigConfigCamera(image_prefix=f"{s}/", cam_from_rig=pycolmap.Rigid3d(T_Cs_C0[:3, :4])))
    db = pycolmap.Database.open(str(database))
    try:
        pycolmap.apply_rig_config([pycolmap.RigConfig(cameras=rig_cams)], db)
    finally:
        db.close()


def load_model(model_dir: str | Path) -> Any:
    """Read a COLMAP binary model folder into a ``pycolmap.Reconstruction``."""
    pycolmap = _pycolmap()
    model_dir = Path(model_dir)
    if not (model_dir / "images.bin").is_file():
        raise DatasetError(model_dir, "not a COLMAP binary model (images.bin missing)")
    rec = pycolmap.Reconstruction()
    rec.read_binary(str(model_dir))
    return rec


# ----------------------------------------------------------------------------- pose-prior refinement


@dataclass(frozen=True)
class RefinementResult:
    """How far pose-prior bundle adjustment moved each prior pose.

    Attributes:
        t_ns: (N,) int64 timestamps of the refined cam0 images [ns].
        shift_m: (N,) distance between the prior and the refined cam0 centre [m].
        rotation_deg: (N,) angle between the prior and the refined cam0 orientation [deg].
        camera_trajectory: refined cam0 poses ``T_W_C0`` in the prior's world frame.
        summary: JSON-serialisable statistics (rmse/median/max of both, counts, settings).
    """

    t_ns: np.ndarray
    shift_m: np.ndarray
    rotation_deg: np.ndarray
    camera_trajectory: Trajectory
    summary: dict[str, Any]


def refine_with_pose_priors(
    model_dir: str | Path,
    name_to_t_ns: Mapping[str, int],
    prior_body: Trajectory,
    T_B_C0: np.ndarray,
    prior_sigma_m: float = 0.05,
    max_diff_ns: int = 1_000_000,
    out_model_dir: str | Path | None = None,
    num_threads: int = -1,
) -> RefinementResult:
    """Bundle-adjust a reconstruction with our trajectory as position priors.

    pycolmap 4 pose priors constrain positions only (``PosePrior.position`` and its
    covariance; no orientation). The pose-prior bundle adjuster first Sim(3)-aligns the
    model to the prior positions, then minimises reprojection error plus the prior terms
    (intrinsics fixed). How far each image then sits from its prior (metres, and degrees
    for the unconstrained orientation) scores our estimate's consistency with the images.

    Args:
        model_dir: COLMAP binary model (from :func:`build_reference`).
        name_to_t_ns: exact image name -> timestamp [ns].
        prior_body: our body trajectory ``T_W_B`` (frame B, metric).
        T_B_C0: (4, 4) cam0 -> body extrinsic [m].
        prior_sigma_m: standard deviation of each position prior [m].
        max_diff_ns: a cam0 image gets a prior from the nearest pose within this time.
        out_model_dir: where to write the refined binary model (optional).
        num_threads: Ceres threads (-1: all).
    """
    pycolmap = _pycolmap()
    needed = ("PosePrior", "PosePriorBundleAdjustmentOptions", "create_pose_prior_bundle_adjuster")
    if not all(hasattr(pycolmap, n) for n in needed):
        raise VioError(f"colmap: pycolmap {pycolmap.__version__} has no pose-prior bundle adjustment")
    rec = load_model(model_dir)
    prior_cam = prior_body.with_frame(np.asarray(T_B_C0, dtype=np.float64), "C0")
    t_prior = prior_cam.t_ns
    priors, image_ids, stamps, prior_idx = [], [], [], []
    cov = np.eye(3) * prior_sigma_m**2
    for image_id in rec.reg_image_ids():
        image = rec.image(image_id)
        if not image.name.startswith(REF_SENSOR + "/") or image.name not in name_to_t_ns:
            continue
        t = int(name_to_t_ns[image.name])
        j = int(np.argmin(np.abs(t_prior - t))) if len(t_prior) else -1
        if j < 0 or abs(int(t_prior[j]) - t) > max_diff_ns:
            continue
        priors.append(pycolmap.PosePrior(
            position=prior_cam.p_W_X[j].copy(), position_covariance=cov,
            coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN, corr_data_id=image.data_id,
        ))
        image_ids.append(image_id)
        stamps.append(t)
        prior_idx.append(j)
    if len(priors) < 3:
        raise EvalError(f"colmap: only {len(priors)} registered cam0 images have a prior pose within "
                        f"{max_diff_ns * 1e-6:.1f} ms; need at least 3 for pose-prior bundle adjustment")
    ba = pycolmap.BundleAdjustmentOptions()
    ba.refine_focal_length = False
    ba.refine_extra_params = False
    ba.refine_principal_point = False
    ba.refine_sensor_from_rig = False
    ba.print_summary = False
    ba.ceres.solver_options.num_threads = num_threads
    prior_opts = pycolmap.PosePriorBundleAdjustmentOptions()
    prior_opts.alignment_ransac.max_error = 3.0 * prior_sigma_m
    prior_opts.alignment_ransac.random_seed = 0
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in rec.reg_image_ids():
        config.add_image(image_id)
    adjuster = pycolmap.create_pose_prior_bundle_adjuster(ba, prior_opts, config, priors, rec)
    summary = adjuster.solve()
    if summary is not None and not summary.is_solution_usable():
        raise EvalError(f"colmap: pose-prior bundle adjustment failed ({summary.termination_type.name})")
    if out_model_dir is not None:
        Path(out_model_dir).mkdir(parents=True, exist_ok=True)
        rec.write_binary(str(out_model_dir))

    order = np.argsort(stamps, kind="stable")
    t_ns = np.asarray(stamps, dtype=np.int64)[order]
    T_W_C = np.stack([np.linalg.inv(_rigid3d_matrix(rec.image(image_ids[k]).cam_from_world())) for k in order])
    jj = np.asarray(prior_idx)[order]
    shift = np.linalg.norm(T_W_C[:, :3, 3] - prior_cam.p_W_X[jj], axis=1)
    R_rel = np.einsum("nji,njk->nik", prior_cam.R_W_X[jj], T_W_C[:, :3, :3])
    rot = np.degrees(Rotation.from_matrix(R_rel).magnitude())
    refined = Trajectory.from_matrices(t_ns, T_W_C, frame="C0")
    stats = {
        "method": "pycolmap pose-prior bundle adjustment (position priors; intrinsics fixed)",
        "prior_sigma_m": prior_sigma_m,
        "poses": int(len(t_ns)),
        "termination": summary.termination_type.name if summary is not None else "n/a",
        "shift_m": _stats(shift),
        "rotation_deg": _stats(rot),
        "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
    }
    return RefinementResult(t_ns, shift, rot, refined, stats)


def _stats(x: np.ndarray) -> dict[str, float]:
    x = np.asarray(x, dtype=np.float64)
    if len(x) == 0:
        return {"rmse": float("nan"), "mean": float("nan"), "median": float("nan"), "max": float("nan")}
    return {
        "rmse": float(np.sqrt(np.mean(x**2))),
        "mean": float(np.mean(x)),
        "median": float(np.median(x)),
        "max": float(np.max(x)),
    }


# ----------------------------------------------------------------------------- comparisons


@dataclass(frozen=True)
class Comparison:
    """ATE of one trajectory against a reference, on cam0 poses at common timestamps.

    Attributes:
        label: row name, e.g. ``"COLMAP vs GT"``.
        alignment: alignment used (``sim3`` for monocular SfM, ``se3`` for a metric model).
        pairs: matched poses.
        scale: Sim(3) scale of the alignment (1 for SE(3)).
        ate_m: translation ATE statistics [m] (rmse, mean, median, std, min, max).
        ate_rot_deg: rotation ATE statistics [deg].
    """

    label: str
    alignment: str
    pairs: int
    scale: float
    ate_m: dict[str, float]
    ate_rot_deg: dict[str, float]

    def as_dict(self) -> dict[str, Any]:
        return {"label": self.label, "alignment": self.alignment, "pairs": self.pairs, "scale": self.scale,
                "ate_m": self.ate_m, "ate_rot_deg": self.ate_rot_deg}


def compare(
    reference: Trajectory,
    estimate: Trajectory,
    label: str,
    with_scale: bool,
    max_diff_ns: int = 1_000_000,
    min_pairs: int = 3,
    min_span_m: float = 0.05,
) -> Comparison:
    """Align ``estimate`` onto ``reference`` (Sim(3) or SE(3), Umeyama) and compute the ATE.

    Both trajectories must describe the same moving frame (use cam0: a monocular model's
    lever arm to the body is not metric). The reference should be metric, since the
    ATE is in its units.

    Args:
        reference: (N) poses, the metric reference (GT or VIO), frame C0.
        estimate: (M) poses to check, frame C0.
        label: row name.
        with_scale: Sim(3) if True, else SE(3).
        max_diff_ns: association tolerance [ns].
        min_pairs: fewer matched poses is an error.
        min_span_m: a reference moving less than this [m] is an error (degenerate alignment).
    """
    from vio.eval.align import align
    from vio.eval.config import Alignment
    from vio.eval.metrics import ate_errors, stats
    from vio.trajectory import associate

    if reference.frame != estimate.frame:
        raise VioError(f"colmap: comparing frame {estimate.frame!r} with frame {reference.frame!r}")
    i_ref, j_est = associate(reference, estimate, max_diff_ns=max_diff_ns)
    if len(i_ref) < min_pairs:
        raise EvalError(
            f"colmap: {label}: only {len(i_ref)} poses matched within {max_diff_ns * 1e-6:.1f} ms "
            f"(reference {len(reference)} poses, estimate {len(estimate)}); need {min_pairs}"
        )
    ref, est = reference.subset(i_ref), estimate.subset(j_est)
    span = motion_span_m(ref)
    if span < min_span_m:
        raise EvalError(
            f"colmap: {label}: the reference moves only {span:.4f} m (< {min_span_m} m) over the matched poses: "
            "a static trajectory has no well-defined alignment"
        )
    method = Alignment.SIM3 if with_scale else Alignment.SE3
    result = align(ref, est, method)
    trans, rot, _ = ate_errors(ref, result.apply(est))
    return Comparison(label, method.value, int(len(i_ref)), float(result.scale), stats(trans) or {}, stats(rot) or {})


def motion_span_m(traj: Trajectory) -> float:
    """Largest distance of a position from the mean position [trajectory units]."""
    if len(traj) == 0:
        return 0.0
    return float(np.linalg.norm(traj.p_W_X - traj.p_W_X.mean(axis=0), axis=1).max())


def metric_scale(reference: Trajectory, camera_trajectory: Trajectory, max_diff_ns: int = 1_000_000) -> float:
    """Sim(3) scale that brings a monocular model's cam0 trajectory to the reference's metres."""
    return compare(reference, camera_trajectory, "scale", with_scale=True, max_diff_ns=max_diff_ns).scale


def comparison_markdown(rows: Sequence[Comparison], title: str = "Reference comparison") -> str:
    """A markdown table of several comparisons side by side (metres and degrees)."""
    lines = [
        f"# {title}",
        "",
        "ATE on cam0 poses at the registered image timestamps; the estimate is aligned onto the reference.",
        "",
        "| comparison | align | pairs | scale | ATE rmse [m] | mean [m] | median [m] | max [m] "
        "| rot rmse [deg] | rot max [deg] |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        a, q = r.ate_m, r.ate_rot_deg
        lines.append(
            f"| {r.label} | {r.alignment} | {r.pairs} | {r.scale:.4f} | {a['rmse']:.4f} | {a['mean']:.4f} | "
            f"{a['median']:.4f} | {a['max']:.4f} | {q['rmse']:.3f} | {q['max']:.3f} |"
        )
    return "\n".join(lines) + "\n"
