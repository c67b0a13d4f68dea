"""The stages of a pycolmap reconstruction: image links, features, matching, mapping, clean-up.

Every stage runs on the CPU with the known calibration (intrinsics fixed unless
``ColmapConfig.refine_intrinsics``; rig extrinsics always fixed). :func:`vio.eval.colmapref.build_reference`
chains them.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vio.errors import DatasetError
from vio.eval.colmapref.access import colmap_camera, registered_count
from vio.eval.colmapref.config import REF_SENSOR, ColmapConfig, Mapper, Matcher, RefImage
from vio.types import CameraModel


def link_images(images: Sequence[RefImage], image_dir: Path) -> None:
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


def build_vocab_tree(pycolmap: Any, database_path: Path, out_path: Path, cfg: ColmapConfig) -> Path:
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


def apply_stereo_rig(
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


def extract_features(pycolmap: Any, database: Path, image_dir: Path, names: Sequence[str],
                     cameras: Mapping[str, CameraModel], sensors: Sequence[str], config: ColmapConfig) -> None:
    """SIFT features of every image, one COLMAP camera per sensor folder with the known intrinsics.

    With more than one sensor the images of one stamp are grouped into a rig frame
    (:func:`apply_stereo_rig`).
    """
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
            extraction_options=extraction, device=pycolmap.Device.cpu,
        )
    if len(sensors) > 1:
        apply_stereo_rig(pycolmap, database, cameras, sensors)


def match_images(pycolmap: Any, database: Path, work: Path, n_ref: int, config: ColmapConfig,
                 say: Callable[[str], None]) -> bool:
    """Match and geometrically verify image pairs (exhaustive, or sequential with loop detection).

    ``n_ref`` is the number of cam0 images; loop detection needs more of them than
    ``config.overlap + 1``. Returns whether loop detection was used.
    """
    device = pycolmap.Device.cpu
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = config.seed
    if config.matcher is Matcher.EXHAUSTIVE:
        say("matching all image pairs")
        pycolmap.match_exhaustive(str(database), matching_options=matching,
                                  verification_options=verification, device=device)
        return False
    loop_used = False
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = config.overlap
    pairing.num_threads = config.num_threads
    if config.loop_detection and n_ref > config.overlap + 1:
        say("building a vocabulary tree for loop detection")
        pairing.loop_detection = True
        pairing.loop_detection_period = config.loop_detection_period
        pairing.loop_detection_num_images = config.loop_detection_num_images
        pairing.vocab_tree_path = str(build_vocab_tree(pycolmap, database, work / "vocab_tree.bin", config))
        loop_used = True
    say("matching sequential image pairs" + (" with loop detection" if loop_used else ""))
    pycolmap.match_sequential(str(database), matching_options=matching, pairing_options=pairing,
                              verification_options=verification, device=device)
    return loop_used


def map_images(pycolmap: Any, database: Path, image_dir: Path, out_dir: Path, config: ColmapConfig, relaxed: bool) -> dict:
    """Incremental mapping; intrinsics fixed unless ``refine_intrinsics``, rig extrinsics always fixed.

    ``relaxed`` lowers the initial-pair and triangulation angle thresholds (COLMAP's
    16 deg initial triangulation angle cannot be met by a static stereo rig's baseline).
    """
    if config.mapper is Mapper.GLOBAL:
        return map_global(pycolmap, database, image_dir, out_dir, config)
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


def map_global(pycolmap: Any, database: Path, image_dir: Path, out_dir: Path, config: ColmapConfig) -> dict:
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


def largest_model(models: Mapping[int, Any]) -> tuple[Any, int]:
    """The reconstruction with the most registered cam0 images, and that count."""
    best, count = None, 0
    for rec in models.values():
        n = registered_count(rec)
        if best is None or n > count:
            best, count = rec, n
    return best, count


def drop_disconnected_frames(rec: Any, min_shared_ratio: float = 0.1, max_error_px: float = 4.0) -> list[str]:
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
