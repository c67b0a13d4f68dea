"""GTSAM stereo-inertial backend: IMU preintegration, static/moving initialisation, fixed-lag smoother.

Modules: ``config`` (every knob), ``imu`` (preintegration parameters, batch integration),
``init`` / ``moving_init`` (the first state), ``framelog`` (per-frame IMU, the running
preintegration and IMU factor, frame poses), ``landmarks`` (stereo landmarks and their
factors), ``zupt`` (zero-velocity factors), ``window`` (the fixed-lag smoother), ``smoother``
(orchestration, guarded update, reset), ``posegraph`` (loop-closure pose graph).

Imports only numpy, scipy, gtsam and the vio kernel (never cv2, datasets or the
frontend: it cannot see ground truth). Input is plain typed data
(:class:`vio.types.FrameObservations`, :class:`vio.types.ImuBatch`), output numpy.
"""

from vio.backend.config import (
    BackendConfig,
    ImuConfig,
    InitMode,
    MovingInitConfig,
    PoseGraphConfig,
    PriorConfig,
    RobustKernel,
    StaticInitConfig,
    VisualConfig,
    ZuptConfig,
)
from vio.backend.framelog import FrameLog
from vio.backend.init import InitialState, Initializer, StaticInitializer
from vio.backend.landmarks import LandmarkTable
from vio.backend.smoother import FrameEstimate, Smoother

__all__ = ["BackendConfig", "FrameEstimate", "FrameLog", "ImuConfig", "InitMode", "InitialState", "Initializer",
           "LandmarkTable", "MovingInitConfig", "PoseGraphConfig", "PriorConfig", "RobustKernel", "Smoother",
           "StaticInitConfig", "StaticInitializer", "VisualConfig", "ZuptConfig"]
