"""vio: stereo visual-inertial SLAM for offline EuRoC-format runs."""

__version__ = "0.1.0"
