"""GTSAM stereo-inertial backend: IMU preintegration, static/moving initialisation, fixed-lag smoother.

Imports only numpy, scipy, gtsam and the vio kernel (never cv2, datasets or the
frontend: it cannot see ground truth). Input is plain typed data
(:class:`vio.types.FrameObservations`, :class:`vio.types.ImuBatch`), output numpy.
"""

from vio.backend.config import (
    BackendConfig,
    ImuConfig,
    InitMode,
    MovingInitConfig,
    PriorConfig,
    RobustKernel,
    StaticInitConfig,
    VisualConfig,
    ZuptConfig,
)
from vio.backend.init import InitialState, StaticInitializer
from vio.backend.smoother import FrameEstimate, Smoother

__all__ = ["BackendConfig", "FrameEstimate", "ImuConfig", "InitMode", "InitialState", "MovingInitConfig",
           "PriorConfig", "RobustKernel", "Smoother", "StaticInitConfig", "StaticInitializer", "VisualConfig",
           "ZuptConfig"]
