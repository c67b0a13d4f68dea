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
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from vio.backend.smoother import FrameEstimate, Smoother
from vio.backend.timeoffset import ImuRetimer, TimeOffsetEstimator
from vio.config import VioConfig
from vio.errors import InitError
from vio.frontend.tracker import StereoTracker
from vio.geometry import integrate_gyro
from vio.health import HealthLog
from vio.prefetch import prefetch
from vio.loopclosure import LoopClosure
from vio.recovery import Recovery
from vio.timeline import Timeline
from vio.types import FrameObservations, ImuBatch, ImuNoise, RunResult, StereoFrame, StereoRig, Trajectory


class Sequence(Protocol):
    """What the pipeline needs of a dataset (``vio.datasets.euroc.EurocSequence`` is one)."""

    rig: StereoRig
    imu_noise: ImuNoise | None  # None: no IMU (the run is stereo-only)
    frame_t_ns: np.ndarray

    def frames_with_imu(self, start_s: float = 0.0, seconds: float | None = None) -> Iterator[tuple[StereoFrame, ImuBatch | None]]: ...

    def index_range(self, start_s: float = 0.0, seconds: float | None = None) -> range: ...


@dataclass(frozen=True)
class Progress:
    """Reported after every frame: ``done`` of ``total`` frames, the online estimate (None while initialising),
    the number of tracks, the frame's observations and its raw images (for a live viewer)."""

    done: int
    total: int
    estimate: FrameEstimate | None
    tracks: int
    obs: FrameObservations | None = None
    frame: StereoFrame | None = None


class Pipeline:
    """Stereo-inertial odometry over one sequence: ``Pipeline(config).run(sequence)``.

    ``prior_map`` (a ``vio.mapstore.VioMap`` read from ``map_path``): localise in a saved map
    (``vio.loopclosure``); ``update_map``: the result's ``saved_map`` extends it.
    """

    def __init__(self, config: VioConfig | None = None, prior_map: object | None = None,
                 map_path: str | Path = "map", update_map: bool = False) -> None:
        self.config = config or VioConfig()
        self.prior_map, self.map_path, self.update_map = prior_map, map_path, update_map

    def run(
        self,
        seq: Sequence,
        start_s: float = 0.0,
        seconds: float | None = None,
        progress: Callable[[Progress], None] | None = None,
    ) -> RunResult:
        """Estimate body poses T_W_B for the frames of ``seq`` in [start_s, start_s + seconds]."""
        cfg = self.config
        cv2.setNumThreads(1)  # OpenCV's parallel loops would make RANSAC draws depend on scheduling
        cv2.setRNGSeed(cfg.seed)
        tracker = StereoTracker(seq.rig, cfg.frontend)
        smoother = Smoother(tracker.camera, seq.imu_noise, cfg.backend, max_keyframe_gap_s=cfg.frontend.kf_max_gap_s)
        toff = TimeOffsetEstimator(tracker.camera.T_B_Rl[:3, :3], cfg.backend.time_offset if smoother.uses_imu
                                   else replace(cfg.backend.time_offset, estimate=False))  # no IMU: nothing to align
        frame_idx = seq.index_range(start_s, seconds)
        loop = LoopClosure(tracker.camera, cfg.loop, cfg.posegraph, cfg.seed, self.prior_map, self.map_path,
                           self.update_map, int(seq.frame_t_ns[frame_idx[0]]) if len(frame_idx) else None,
                           bounds=cfg.loop_bounds) if cfg.loop.enabled else None
        clock = StageClock()
        online = _PoseList()
        health = HealthLog()
        recovery = Recovery(cfg.recovery, loop)              # long losses / resets -> relocalise or split
        decoded = seq.frames_with_imu(start_s, seconds)
        if cfg.effective_threads() >= 2:
            decoded = prefetch(decoded, depth=4, prepare=lambda pair: pair[0].decode_right())  # 2nd core decodes
        frames = ImuRetimer(decoded, lambda: toff.offset_ns, toff.add_imu, cfg.backend.imu_gap_s * 1e9)  # camera time
        timeline = Timeline(cfg.timeline_every_s)           # RSS and time per frame every few seconds
        for done in range(1, len(frame_idx) + 1):
            with clock("decode"):
                frame, imu = next(frames)                    # StereoFrame, IMU since the last frame
                imu = imu if smoother.uses_imu else None     # stereo-only: no gyro prediction either
            with clock("frontend"):
                R_pred = None if imu is None else integrate_gyro(imu, smoother.bias_gyro)
                obs = tracker.track(frame, R_pred)           # FrameObservations (rectified pixels)
            with clock("backend"):
                if imu is not None:
                    smoother.add_imu(imu)
                estimate = smoother.add_frame(obs)           # FrameEstimate, None while initialising
                toff.add_frame(obs)                          # visual vs gyro rotation -> camera-IMU offset
                if toff.replay_due:                          # its first estimate: the backend redone with it
                    smoother = toff.replay(smoother)
            recovery.on_frame(obs.t_ns, obs.status, smoother.resets, estimate is not None)
            if estimate is not None and loop is not None and estimate.is_keyframe:
                with clock("loop"):
                    left = obs.image_left if obs.image_left is not None else tracker.rectify_left(frame.left)
                    if estimate.kf_index == 0:                 # started in a prior map's frame?
                        loop.on_start(estimate.t_ns, smoother.initial_state.map_start)
                    loop.on_keyframe(estimate.kf_index, estimate.t_ns, left, obs, smoother.keyframes)
            elif estimate is None and loop is not None and obs.is_keyframe and loop.wants_early_frame():
                with clock("loop"):                          # the first frame queries a prior map
                    left = obs.image_left if obs.image_left is not None else tracker.rectify_left(frame.left)
                    if (T_map_B := loop.on_early_frame(obs.t_ns, left, obs)) is not None:
                        smoother.add_map_pose(obs.t_ns, T_map_B)  # the moving start may begin in the map
            if estimate is not None:
                online.append(estimate.t_ns, estimate.T_W_B if loop is None else loop.to_map(estimate.T_W_B))
            health.add(frame.index, frame.t_ns, obs.status.value, len(obs), int(np.isfinite(obs.uv_right[:, 0]).sum()),
                       obs.is_keyframe, smoother.imu_status, smoother.resets)
            timeline.on_frame(obs.t_ns, done, smoother, loop)
            if progress is not None:
                progress(Progress(done, len(frame_idx), estimate, len(obs), obs, frame))
        t_ns = seq.frame_t_ns[frame_idx]
        duration_s = float(t_ns[-1] - t_ns[0]) * 1e-9 if len(t_ns) > 1 else 0.0
        result = _finish(tracker, smoother, loop, recovery, online.trajectory(), clock, health, duration_s)
        result.stats.update(toff.finish())                   # time_offset_s, time_offset_sigma_s
        result.stats["timeline"] = timeline.samples()
        return replace(result, pose_covariance=smoother.pose_covariances())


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


def _finish(tracker: StereoTracker, smoother: Smoother, loop: LoopClosure | None, recovery: Recovery,
            online: Trajectory, clock: StageClock, health: HealthLog, duration_s: float) -> RunResult:
    """Final estimates (loop-corrected when loop closure ran) and the run statistics."""
    wall_s = clock.elapsed_s()
    backend_stats = smoother.stats()
    if not smoother.initialised:
        reason = backend_stats.get("init_wait_reason") or "no reason recorded"
        raise InitError(f"the sequence ended before the estimator initialised ({reason})")
    trajectory_odom = smoother.trajectory()
    keyframes_odom = keyframes = smoother.keyframes()
    trajectory = trajectory_odom
    if loop is not None:
        trajectory, keyframes = loop.finish(keyframes, trajectory_odom)
    recovery_stats = recovery.finish(keyframes_odom, keyframes, [] if loop is None else loop.final_loops())
    loop_stats = loop.stats() if loop is not None else {
        "loop_closures": [], "loop_closures_accepted": 0, "loop_candidates": 0, "loop_rejected": 0}
    health.mark_posed(trajectory.t_ns)
    total = len(health)
    stats = {
        "frames": total,
        "frames_estimated": len(trajectory),
        "keyframes": backend_stats.get("keyframes"),
        "sequence_duration_s": duration_s,
        "wall_time_s": wall_s,
        "real_time_factor": duration_s / wall_s if wall_s > 0 else None,
        "frames_per_s": total / wall_s if wall_s > 0 else None,
        "time_per_stage_ms": {k: {"total": v, "per_frame": v / max(total, 1)} for k, v in clock.ms.items()},
        "tracked_features_per_frame": health.tracks,
        "peak_rss_mb": peak_rss_mb(),
        "frontend": tracker.stats(),
        "backend": backend_stats,
        "recovery": recovery_stats,
    } | loop_stats
    return RunResult(
        trajectory=trajectory,
        trajectory_online=online,
        keyframes=keyframes,
        landmarks_W=smoother.landmarks() if loop is None else loop.landmarks_to_map(smoother.landmarks()),
        loops=[] if loop is None else list(loop.loops),
        stats=stats,
        trajectory_odom=trajectory_odom,
        saved_map=None if loop is None else loop.run_map(),
        health=health,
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
