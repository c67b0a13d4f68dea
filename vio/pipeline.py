"""The VIO pipeline: frames + IMU in, a trajectory and a map out.

Which folder owns which step:

* ``vio.datasets``  reads the EuRoC folder and decodes images lazily,
* ``vio.frontend``  rectifies, tracks and matches features (OpenCV),
* ``vio.backend``   preintegrates the IMU and smooths keyframe states (GTSAM),
* this module       wires them; it writes no files and never reads ground truth.
"""

from __future__ import annotations

import contextlib
import resource
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from vio.backend.smoother import FrameEstimate, Smoother
from vio.config import VioConfig
from vio.errors import InitError
from vio.frontend.tracker import StereoTracker
from vio.geometry import integrate_gyro
from vio.loopclosure import LoopClosure
from vio.types import ImuBatch, ImuNoise, RunResult, StereoFrame, StereoRig, Trajectory


class Sequence(Protocol):
    """What the pipeline needs of a dataset (``vio.datasets.euroc.EurocSequence`` is one)."""

    rig: StereoRig
    imu_noise: ImuNoise
    frame_t_ns: np.ndarray

    def frames_with_imu(self, start_s: float = 0.0, seconds: float | None = None) -> Iterator[tuple[StereoFrame, ImuBatch | None]]: ...

    def index_range(self, start_s: float = 0.0, seconds: float | None = None) -> range: ...


@dataclass(frozen=True)
class Progress:
    """Reported after every frame: ``done`` of ``total`` frames, the online estimate (None while initialising)."""

    done: int
    total: int
    estimate: FrameEstimate | None
    tracks: int


class Pipeline:
    """Stereo-inertial odometry over one sequence: ``Pipeline(config).run(sequence)``."""

    def __init__(self, config: VioConfig | None = None) -> None:
        self.config = config or VioConfig()

    def run(
        self,
        seq: Sequence,
        start_s: float = 0.0,
        seconds: float | None = None,
        progress: Callable[[Progress], None] | None = None,
    ) -> RunResult:
        """Estimate body poses T_W_B for the frames of ``seq`` in [start_s, start_s + seconds]."""
        cfg = self.config
        cv2.setNumThreads(cfg.threads)
        cv2.setRNGSeed(cfg.seed)
        tracker = StereoTracker(seq.rig, cfg.frontend)
        smoother = Smoother(tracker.camera, seq.imu_noise, cfg.backend)
        loop = LoopClosure(tracker.camera, cfg.loop, cfg.posegraph, cfg.seed) if cfg.loop.enabled else None
        frame_idx = seq.index_range(start_s, seconds)
        clock = StageClock()
        online = _PoseList()
        tracks: list[int] = []
        frames = seq.frames_with_imu(start_s, seconds)
        for done in range(1, len(frame_idx) + 1):
            with clock("decode"):
                frame, imu = next(frames)                    # StereoFrame, IMU since the last frame
            with clock("frontend"):
                R_pred = None if imu is None else integrate_gyro(imu, smoother.bias_gyro)
                obs = tracker.track(frame, R_pred)           # FrameObservations (rectified pixels)
            with clock("backend"):
                if imu is not None:
                    smoother.add_imu(imu)
                estimate = smoother.add_frame(obs)           # FrameEstimate, None while initialising
            if estimate is not None and loop is not None and estimate.is_keyframe:
                with clock("loop"):
                    loop.on_keyframe(estimate.kf_index, estimate.t_ns, tracker.last_left, obs, smoother.keyframes)
            if estimate is not None:
                online.append(estimate.t_ns, estimate.T_W_B if loop is None else loop.to_map(estimate.T_W_B))
            tracks.append(len(obs))
            if progress is not None:
                progress(Progress(done, len(frame_idx), estimate, len(obs)))
        t_ns = seq.frame_t_ns[frame_idx]
        duration_s = float(t_ns[-1] - t_ns[0]) * 1e-9 if len(t_ns) > 1 else 0.0
        return _finish(tracker, smoother, loop, online.trajectory(), clock, tracks, duration_s)


class StageClock:
    """Accumulated wall time per pipeline stage [ms]: ``with clock("frontend"): ...``."""

    def __init__(self) -> None:
        self.ms: dict[str, float] = {"decode": 0.0, "frontend": 0.0, "backend": 0.0, "loop": 0.0}
        self.t0 = time.perf_counter()

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        tic = time.perf_counter()
        try:
            yield
        finally:
            self.ms[stage] = self.ms.get(stage, 0.0) + (time.perf_counter() - tic) * 1e3

    def elapsed_s(self) -> float:
        return time.perf_counter() - self.t0


class _PoseList:
    """Timestamped (4, 4) poses collected one at a time."""

    def __init__(self) -> None:
        self.t_ns: list[int] = []
        self.T: list[np.ndarray] = []

    def append(self, t_ns: int, T_W_B: np.ndarray) -> None:
        self.t_ns.append(int(t_ns))
        self.T.append(T_W_B)

    def trajectory(self) -> Trajectory:
        if not self.t_ns:
            return Trajectory.empty()
        return Trajectory.from_matrices(np.asarray(self.t_ns, np.int64), np.stack(self.T))


def _finish(tracker: StereoTracker, smoother: Smoother, loop: LoopClosure | None, online: Trajectory,
            clock: StageClock, tracks: list[int], duration_s: float) -> RunResult:
    """Final estimates (loop-corrected when loop closure ran) and the run statistics."""
    wall_s = clock.elapsed_s()
    backend_stats = smoother.stats()
    if not smoother.initialised:
        reason = backend_stats.get("init_wait_reason") or "no reason recorded"
        raise InitError(f"the sequence ended before the estimator initialised ({reason})")
    trajectory_odom = smoother.trajectory()
    keyframes = smoother.keyframes()
    trajectory = trajectory_odom
    if loop is not None:
        trajectory, keyframes = loop.finish(keyframes, trajectory_odom)
    loop_stats = loop.stats() if loop is not None else {
        "loop_closures": [], "loop_closures_accepted": 0, "loop_candidates": 0, "loop_rejected": 0}
    total = len(tracks)
    stats = {
        "frames": total,
        "frames_estimated": len(trajectory),
        "keyframes": backend_stats.get("keyframes"),
        "sequence_duration_s": duration_s,
        "wall_time_s": wall_s,
        "real_time_factor": duration_s / wall_s if wall_s > 0 else None,
        "frames_per_s": total / wall_s if wall_s > 0 else None,
        "time_per_stage_ms": {k: {"total": v, "per_frame": v / max(total, 1)} for k, v in clock.ms.items()},
        "tracked_features_per_frame": tracks,
        "peak_rss_mb": peak_rss_mb(),
        "frontend": tracker.stats(),
        "backend": backend_stats,
    } | loop_stats
    return RunResult(
        trajectory=trajectory,
        trajectory_online=online,
        keyframes=keyframes,
        landmarks_W=smoother.landmarks(),
        loops=[] if loop is None else list(loop.loops),
        stats=stats,
        trajectory_odom=trajectory_odom,
    )


def peak_rss_mb() -> float:
    """Peak resident set size of this process [MiB].

    Linux: ``VmHWM`` of ``/proc/self/status`` (``ru_maxrss`` survives ``exec`` and would report a
    parent's peak for a freshly started child); elsewhere ``ru_maxrss``.
    """
    try:
        for line in open("/proc/self/status", encoding="ascii"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 1024.0 / (1024.0 if sys.platform == "darwin" else 1.0)
