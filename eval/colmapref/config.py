"""Settings and inputs of a pycolmap reference reconstruction: matcher, mapper, thresholds, images."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from pathlib import Path

from vio.errors import VioError

REF_SENSOR = "cam0"
"""The camera whose poses form the reference trajectory (the rig's reference sensor)."""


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
