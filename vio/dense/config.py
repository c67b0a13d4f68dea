"""Parameters of the dense map (one frozen dataclass, nested stereo parameters).

Units are in the names: ``_m`` metres, ``_px`` rectified-image pixels.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from pathlib import Path

from vio.errors import ConfigError
from vio.frontend.dense_depth import StereoDepthConfig


class Device(enum.Enum):
    """Where the TSDF is integrated."""

    CPU = "cpu"  # Open3D's VoxelBlockGrid (hashed 16^3 blocks, multithreaded CPU kernels)
    CUDA = "cuda"  # the array TSDF of vio.dense.kernels on CuPy (dense volume on the GPU)
    NUMPY = "numpy"  # the same array TSDF on NumPy (slow; checks the CUDA code path without a GPU)


@dataclass(frozen=True)
class DenseConfig:
    """Dense stereo depth, TSDF fusion and occupancy.

    Attributes:
        stereo: semi-global matching and its depth range (``vio.frontend.dense_depth``).
        voxel_m: TSDF voxel edge [m]; voxel centres lie at integer multiples of it in the world frame.
        trunc_voxels: TSDF truncation distance in voxels (sdf is clipped to +-trunc_voxels * voxel_m).
        integrate_max_depth_m: depths beyond this are not fused into the TSDF (<= stereo.max_depth_m;
            the stereo error grows with the square of the depth).
        near_depth_m, near_weight: depths up to ``near_depth_m`` count ``near_weight`` times in the TSDF
            average, farther ones once (a coarse form of inverse-square weighting: near, precise depths
            set the surface where they exist, far ones fill what only they saw). ``near_weight`` 1
            weighs every depth alike.
        free_max_depth_m: free-space rays are cast to depths up to this (<= stereo.max_depth_m; they
            stop ``trunc`` before the surface, so they tolerate more depth noise than the TSDF); a
            ray whose surface lies farther (up to ``stereo.max_depth_m``) clears its first
            ``free_max_depth_m``.
        keyframe_stride: fuse every n-th keyframe.
        mesh_min_weight: voxels whose summed observation weight is smaller are not meshed (with the
            defaults: two near observations, or one near and one far, or three far).
        device: cpu (Open3D), cuda (CuPy) or numpy (the CuPy code on the CPU).
        occupied_min_weight: a voxel is occupied when the fused surface passes through it between two
            voxels whose summed weight is at least this (``mesh_min_weight`` by default: the occupied
            voxels are those the mesh passes through).
        footprint_radius_m: voxels within this distance of the body's path (the run's trajectory) are
            free: the vehicle flew through them (a ROS costmap clears the robot footprint the same way;
            0.3 m is the size of a small multirotor). 0 turns it off.
        free_min_hits: a voxel is free when not occupied and at least this many free-space rays
            (or in-front TSDF observations) crossed it.
        ray_stride_px: free-space rays are cast through every n-th pixel of each depth image.
        floor_z_m: floor height in the world frame [m] (None: estimated from the map).
        band_min_m, band_max_m: the 2-D occupancy grid projects the voxels between these heights
            above the floor [m].
        occupied_thresh, free_thresh: map_server thresholds written to map.yaml.
    """

    stereo: StereoDepthConfig = field(default_factory=StereoDepthConfig)
    voxel_m: float = 0.05
    trunc_voxels: float = 4.0
    integrate_max_depth_m: float = 4.25
    near_depth_m: float = 3.0
    near_weight: int = 2
    free_max_depth_m: float = 5.0
    keyframe_stride: int = 1
    mesh_min_weight: float = 3.0
    device: Device = Device.CPU
    occupied_min_weight: float = 3.0
    footprint_radius_m: float = 0.3
    free_min_hits: int = 2
    ray_stride_px: int = 8
    floor_z_m: float | None = None
    band_min_m: float = 0.2
    band_max_m: float = 1.8
    occupied_thresh: float = 0.65
    free_thresh: float = 0.196

    @property
    def trunc_m(self) -> float:
        """Truncation distance [m]."""
        return self.trunc_voxels * self.voxel_m

    def __post_init__(self) -> None:
        # Range checks when the dataclass is built, like every other config (ConfigError naming the key).
        if not self.voxel_m > 0:
            raise ConfigError(f"dense.voxel_m: must be > 0, got {self.voxel_m}")
        if not self.trunc_voxels >= 1:
            raise ConfigError(f"dense.trunc_voxels: must be >= 1, got {self.trunc_voxels}")
        if not 0 < self.integrate_max_depth_m <= self.stereo.max_depth_m:
            raise ConfigError(f"dense.integrate_max_depth_m: must be in (0, stereo.max_depth_m="
                              f"{self.stereo.max_depth_m}], got {self.integrate_max_depth_m}")
        if not 0 < self.free_max_depth_m <= self.stereo.max_depth_m:
            raise ConfigError(f"dense.free_max_depth_m: must be in (0, stereo.max_depth_m="
                              f"{self.stereo.max_depth_m}], got {self.free_max_depth_m}")
        if not self.footprint_radius_m >= 0:
            raise ConfigError(f"dense.footprint_radius_m: must be >= 0, got {self.footprint_radius_m}")
        if not self.near_depth_m > 0:
            raise ConfigError(f"dense.near_depth_m: must be > 0, got {self.near_depth_m}")
        for name in ("keyframe_stride", "ray_stride_px", "free_min_hits", "near_weight"):
            if getattr(self, name) < 1:
                raise ConfigError(f"dense.{name}: must be >= 1, got {getattr(self, name)}")
        if not self.band_max_m > self.band_min_m:
            raise ConfigError(f"dense.band_max_m: must exceed band_min_m ({self.band_min_m}), got {self.band_max_m}")
        if not 0 < self.free_thresh < self.occupied_thresh < 1:
            raise ConfigError("dense.free_thresh, dense.occupied_thresh: need 0 < free_thresh < occupied_thresh < 1")


def load_dense_config(path: Path | None) -> DenseConfig:
    """The ``dense`` section of a ``vio`` configuration file (None: defaults)."""
    from vio.config import load_config

    return load_config(path).dense
