"""Dense mapping: stereo depth at keyframes fused into a TSDF, mesh and occupancy grids."""

from vio.dense.config import DenseConfig, Device
from vio.dense.mapping import DenseMapResult, build_dense_map, write_dense_map

__all__ = ["DenseConfig", "DenseMapResult", "Device", "build_dense_map", "write_dense_map"]
