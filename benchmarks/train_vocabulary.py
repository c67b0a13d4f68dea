"""Train the shipped ORB bag-of-words vocabulary (``frontend/data/orb_vocabulary.npz``).

Reproducible: ``python benchmarks/train_vocabulary.py [--out PATH]`` gives the same file.

Training images (rectified left images, as the loop detector sees them):

* synthetic: for each scene seed in ``SCENE_SEEDS`` (1001..1004, never a benchmark
  seed: the benchmarks use ``vio synth --seed`` 0..9, whose scenes derive from
  those seeds), the default synthetic room ``Scene.default_room(seed)`` is
  rendered through the EuRoC V1_01 left camera from ``VIEWS_PER_SCENE`` random
  camera poses (``numpy.random.default_rng(TRAIN_SEED)``): position uniform in
  |x| < 2.2 m, |y| < 1.7 m, z in [0.6, 2.2] m, yaw uniform, pitch and roll
  uniform in +-25 deg and +-10 deg. Two random poses in the same room may view the
  same place: fine for a vocabulary.
* real: every left image of ``/work/shared/data/euroc_v101_head`` (40 frames of
  EuRoC V1_01).

Features: what the loop closer describes at run time: the frontend's corners
(``vio.frontend.features.detect_features`` with the default ``FrontendConfig``, grid-bucketed
FAST, up to 240 per image, standing in for the tracks) plus the ``LoopConfig().extra_corners``
strongest other FAST corners (``vio.frontend.loop.extra_corners``), described by
``vio.frontend.loop.describe`` (upright ORB, one pyramid level, 19 px patch).
Vocabulary: hierarchical k-majority, branching 10, depth 4 (10^4 words), seed 0,
10 iterations per node (``vio.frontend.vocabulary.train``).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

from vio.datasets.euroc import open_euroc
from vio.datasets.scene import Scene
from vio.frontend.config import FrontendConfig
from vio.frontend.features import detect_features
from vio.frontend.loop import LoopConfig, describe, extra_corners, make_descriptor
from vio.frontend.rectify import Rectifier
from vio.frontend.vocabulary import DEFAULT_PATH, train

ROOT = Path(__file__).resolve().parents[1]
EUROC = ROOT.parent / "shared" / "data" / "euroc_v101_head"
SCENE_SEEDS = (1001, 1002, 1003, 1004)
VIEWS_PER_SCENE = 60
TRAIN_SEED = 12345
BRANCHING, DEPTH, ITERATIONS, KMEANS_SEED = 10, 4, 10, 0


def _random_T_W_C(rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    p = np.array([rng.uniform(-2.2, 2.2), rng.uniform(-1.7, 1.7), rng.uniform(0.6, 2.2)])
    yaw, pitch, roll = rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(-25, 25)), np.radians(rng.uniform(-10, 10))
    # camera looking along +x of a level body: z_C = x_W, x_C = -y_W, y_C = -z_W
    R_W_C0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    R = Rotation.from_euler("zyx", [yaw, pitch, roll]).as_matrix() @ R_W_C0
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p
    return T


def training_images() -> list[np.ndarray]:
    """The rectified left training images (see the module docstring)."""
    seq = open_euroc(EUROC)
    rect = Rectifier(seq.rig)
    images = []
    rng = np.random.default_rng(TRAIN_SEED)
    for s in SCENE_SEEDS:
        scene = Scene.default_room(s)
        for _ in range(VIEWS_PER_SCENE):
            images.append(rect.remap(scene.render(_random_T_W_C(rng), seq.rig.left), 0))
    for frame, _ in seq.frames_with_imu():
        images.append(rect.remap(frame.left, 0))
    return images


def describe_images(images: list[np.ndarray]) -> list[np.ndarray]:
    """(N, 32) descriptors of each training image, as the loop closer makes them at a keyframe."""
    lcfg, fcfg = LoopConfig(), FrontendConfig()
    orb = make_descriptor(lcfg.descriptor_patch_px)
    fast = cv2.FastFeatureDetector_create(lcfg.extra_fast_threshold, nonmaxSuppression=True)
    out = []
    for image in images:
        tracks = detect_features(image, np.zeros((0, 2)), fcfg)
        uv = np.concatenate([tracks, extra_corners(fast, image, tracks, lcfg.extra_corners)])
        out.append(describe(orb, image, uv)[1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_PATH)
    args = ap.parse_args()
    t0 = time.perf_counter()
    images = training_images()
    descs = [d for d in describe_images(images) if len(d)]
    t1 = time.perf_counter()
    print(f"{len(images)} images, {sum(len(d) for d in descs)} descriptors ({t1 - t0:.0f} s)")
    voc = train(descs, BRANCHING, DEPTH, seed=KMEANS_SEED, iterations=ITERATIONS, meta={
        "script": "benchmarks/train_vocabulary.py", "scene_seeds": list(SCENE_SEEDS),
        "views_per_scene": VIEWS_PER_SCENE, "pose_seed": TRAIN_SEED, "euroc_images": "euroc_v101_head cam0 (40)",
        "features": "frontend corners (FrontendConfig defaults) + LoopConfig().extra_corners other FAST corners, "
                    "upright ORB (vio.frontend.loop.describe)"})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    voc.save(args.out)
    used = int((voc.idf > 0).sum())
    print(f"vocabulary {voc.num_words} words ({used} with idf > 0) -> {args.out} "
          f"({args.out.stat().st_size / 1e6:.2f} MB, {time.perf_counter() - t1:.0f} s)")


if __name__ == "__main__":
    main()
