"""Loop closure inside the pipeline: detector (``vio.frontend.loop``) + global pose graph (``vio.backend.posegraph``).

The odometry (``Smoother``) keeps running in its own frame ``odom``; this module
keeps ``T_map_odom``, the correction of the latest keyframe after the last pose
graph optimisation. The online output is ``T_map_odom @ T_odom_B``: it moves
by the correction when a loop is accepted and is continuous otherwise. At the
end, :meth:`LoopClosure.finish` re-optimises the graph over the final smoothed
keyframes and corrects every frame (``posegraph.correct_trajectory``).

With ``LoopConfig.worker_thread`` the detection of keyframe k (ORB descriptors, BoW query, PnP:
OpenCV releases the GIL) runs in one worker thread while the odometry tracks the
next frames; its result is collected, and the pose graph optimised, when keyframe
k + 1 arrives (or at the end). Results are applied at that fixed point, so a run
stays deterministic; the correction just takes effect one keyframe later.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np
from scipy.spatial.transform import Rotation

from vio.backend.posegraph import PoseGraphConfig, PoseGraphResult, correct_trajectory, optimize_pose_graph
from vio.frontend.loop import LoopConfig, LoopDetector, LoopResult
from vio.stats import summarize
from vio.types import FrameObservations, KeyframeState, LoopConstraint, RectifiedStereoCamera, Trajectory


class LoopClosure:
    """Place recognition at keyframes, pose-graph optimisation when a loop is accepted.

    Args:
        camera: rectified stereo camera of the tracker.
        cfg: detector parameters; pg_cfg: pose-graph parameters; seed: RANSAC seed.
    """

    def __init__(self, camera: RectifiedStereoCamera, cfg: LoopConfig | None = None,
                 pg_cfg: PoseGraphConfig | None = None, seed: int = 0) -> None:
        self.detector = LoopDetector(camera, cfg, seed=seed)
        self.pg_cfg = (pg_cfg or PoseGraphConfig()).validated()
        self.T_map_odom = np.eye(4)
        self.loops: list[LoopConstraint] = []
        self.kf_t_ns: dict[int, int] = {}
        self._last_T_map_B: np.ndarray | None = None
        self.ms_optimize: list[float] = []
        self.jumps_m: list[float] = []
        self.final: PoseGraphResult | None = None
        self._last_opt_kf: int | None = None
        self._loops_optimised = 0
        self._executor = (ThreadPoolExecutor(1, thread_name_prefix="vio-loop")
                          if self.detector.cfg.worker_thread else None)
        self._pending: tuple[int, Future] | None = None
        self.ms_wait: list[float] = []

    def on_keyframe(self, kf: int, t_ns: int, left: np.ndarray, obs: FrameObservations,
                    keyframe_poses: Callable[[], list[KeyframeState]]) -> LoopConstraint | None:
        """Process keyframe ``kf`` (rectified uint8 left image, its frontend observations).

        Optimises the pose graph if a loop is accepted.

        ``keyframe_poses`` returns the current odometry keyframe states (all keyframes, index order).
        """
        self.kf_t_ns[kf] = int(t_ns)
        if self._executor is None:
            return self._apply(kf, self.detector.process(kf, t_ns, left, obs), keyframe_poses)
        loop = self.collect(keyframe_poses)
        self._pending = (kf, self._executor.submit(self.detector.process, kf, t_ns, left, obs))
        return loop

    def collect(self, keyframe_poses: Callable[[], list[KeyframeState]] | None = None) -> LoopConstraint | None:
        """Wait for the worker's pending keyframe (if any) and apply its result."""
        if self._pending is None:
            return None
        kf, fut = self._pending
        self._pending = None
        tic = time.perf_counter()
        res = fut.result()
        self.ms_wait.append((time.perf_counter() - tic) * 1e3)
        return self._apply(kf, res, keyframe_poses)

    def _apply(self, kf: int, res: LoopResult, keyframe_poses: Callable[[], list[KeyframeState]] | None
               ) -> LoopConstraint | None:
        if res.loop is not None:
            self.loops.append(res.loop)
        if keyframe_poses is not None:
            self._maybe_optimize(kf, keyframe_poses)  # also for loops still waiting for an optimisation
        return res.loop

    def _maybe_optimize(self, kf: int, keyframe_poses: Callable[[], list[KeyframeState]]) -> None:
        if len(self.loops) == self._loops_optimised:
            return
        if self._last_opt_kf is not None and kf - self._last_opt_kf < self.pg_cfg.online_min_keyframes:
            return
        self._last_opt_kf = kf
        self._loops_optimised = len(self.loops)
        tic = time.perf_counter()
        kfs = keyframe_poses()
        T_odom = np.stack([k.T_W_B for k in kfs])
        initial = None
        if self._last_T_map_B is not None:
            n_old = len(self._last_T_map_B)
            initial = np.concatenate([self._last_T_map_B, self.T_map_odom @ T_odom[n_old:]]) if n_old <= len(T_odom) \
                else None
        pg = optimize_pose_graph(T_odom, self.loops, self.pg_cfg, initial=initial)
        T_map_odom_new = pg.T_map_B[-1] @ np.linalg.inv(T_odom[-1])
        self.jumps_m.append(float(np.linalg.norm((T_map_odom_new @ T_odom[-1])[:3, 3]
                                                 - (self.T_map_odom @ T_odom[-1])[:3, 3])))
        self.T_map_odom = T_map_odom_new
        self._last_T_map_B = pg.T_map_B
        self.ms_optimize.append((time.perf_counter() - tic) * 1e3)

    def to_map(self, T_odom_B: np.ndarray) -> np.ndarray:
        """(4, 4) odometry pose -> (4, 4) pose in the loop-corrected map frame."""
        return self.T_map_odom @ T_odom_B

    def finish(self, keyframes: list[KeyframeState], trajectory_odom: Trajectory
               ) -> tuple[Trajectory, list[KeyframeState]]:
        """Final optimisation over the smoothed keyframes; corrected trajectory and keyframes."""
        self.collect(None)
        if self._executor is not None:
            self._executor.shutdown(wait=True)
            self._executor = None
        if not keyframes:
            return trajectory_odom, keyframes
        T_odom = np.stack([k.T_W_B for k in keyframes])
        loops = [lc for lc in self.loops if lc.query_kf < len(keyframes) and lc.match_kf < len(keyframes)]
        if not loops:
            return trajectory_odom, keyframes
        pg = optimize_pose_graph(T_odom, loops, self.pg_cfg)
        self.final = pg
        kf_t = np.array([k.t_ns for k in keyframes], np.int64)
        traj = correct_trajectory(trajectory_odom, kf_t, T_odom, pg.T_map_B)
        corrected = [KeyframeState(k.kf_index, k.t_ns, pg.T_map_B[i], (pg.T_map_B[i][:3, :3] @ k.T_W_B[:3, :3].T)
                                   @ k.v_W, k.bias_acc, k.bias_gyro, k.covariance)
                     for i, k in enumerate(keyframes)]
        return traj, corrected

    def stats(self) -> dict:
        """``stats.json`` entries (see ``vio run``)."""
        d = self.detector
        final_inlier = None if self.final is None else self.final.loop_inlier.tolist()
        closures = []
        for i, lc in enumerate(self.loops):
            closures.append({
                "query_kf": lc.query_kf, "match_kf": lc.match_kf,
                "query_t_ns": self.kf_t_ns.get(lc.query_kf), "match_t_ns": self.kf_t_ns.get(lc.match_kf),
                "inliers": lc.num_inliers, "score": lc.score,
                "t_match_query_m": lc.T_match_query[:3, 3].tolist(),
                "rotvec_match_query_rad": Rotation.from_matrix(lc.T_match_query[:3, :3]).as_rotvec().tolist(),
                "posegraph_inlier": None if final_inlier is None or i >= len(final_inlier) else final_inlier[i],
            })

        return {
            "loop_closures": closures,
            "loop_closures_accepted": len(self.loops),
            "loop_candidates": d.candidates,
            "loop_rejected": d.rejected,
            "loop": d.stats() | {"posegraph_online_ms": summarize(self.ms_optimize),
                                 "worker_thread": self.detector.cfg.worker_thread,
                                 "worker_wait_ms": summarize(self.ms_wait),
                                 "posegraph_final_ms": None if self.final is None else self.final.ms,
                                 "online_jump_m": summarize(self.jumps_m)},
        }
