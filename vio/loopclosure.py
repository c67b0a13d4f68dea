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

With a saved map (``prior_map``, :mod:`vio.mapstore`), every keyframe is also matched against
the map's keyframes (same recognition, verification and consistency checks, no recent-keyframe
gap). Until the first match is accepted the run stays in its provisional odometry frame; the
first match gives ``T_map_odom`` (relocalisation) unless the estimator already started in the map's
frame (early frames posed in it, :mod:`vio.mapinit`, :meth:`LoopClosure.on_start`: relocalised at
its first estimate), and from then on every accepted match is an
anchor (a prior on the keyframe's pose in the map frame) of the pose graph
(:mod:`vio.backend.mapgraph`), so the output is in the map's frame and its drift stays bounded
where the map is re-observed. :meth:`LoopClosure.run_map` is what ``vio run`` saves to
``RUN_DIR/map/``: this run's keyframes, or with ``update_map`` the saved map extended by them.

After a long tracking loss or a smoother reset (:mod:`vio.recovery`, :meth:`LoopClosure.add_break`)
the keyframes from before it are candidates of the next queries at once, the odometry edges across
it are loose, and the first loop across it is optimised at once (relocalisation).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from vio import mapstore
from vio.backend.mapgraph import MapAnchor, optimize_in_map
from vio.backend.posegraph import (PoseGraphConfig, PoseGraphResult, correct_trajectory, odometry_sigmas,
                                   optimize_pose_graph, optimize_window)
from vio.frontend.loop import KeyframeFeatures, LoopConfig, LoopDetector, LoopResult
from vio.frontend.vocabulary import DEFAULT_PATH
from vio.loopbounds import KeyframeCuller, LoopBoundsConfig
from vio.mapinit import EarlyMapPoses, map_stats
from vio.mapreuse import MapReuse
from vio.stats import summarize
from vio.types import FrameObservations, KeyframeState, LoopConstraint, RectifiedStereoCamera, Trajectory


class LoopClosure:
    """Place recognition at keyframes, pose-graph optimisation when a loop is accepted.

    Args:
        camera: rectified stereo camera of the tracker.
        cfg: detector parameters; pg_cfg: pose-graph parameters; seed: RANSAC seed.
        prior_map: a saved map to localise in (checked against ``camera`` and the vocabulary:
            :class:`~vio.mapstore.MapError` naming ``map_path`` on a mismatch).
        update_map: :meth:`run_map` returns the prior map extended by this run's keyframes.
        start_t_ns: time of the run's first frame [ns] (relocalisation time in ``stats``).
    """

    def __init__(self, camera: RectifiedStereoCamera, cfg: LoopConfig | None = None,
                 pg_cfg: PoseGraphConfig | None = None, seed: int = 0, prior_map: mapstore.VioMap | None = None,
                 map_path: str | Path = "map", update_map: bool = False, start_t_ns: int | None = None,
                 bounds: LoopBoundsConfig | None = None) -> None:
        self.detector = LoopDetector(camera, cfg, seed=seed)
        self.culler = KeyframeCuller(bounds)  # redundant keyframes leave the place database (vio.loopbounds)
        self.windowed_solves = 0  # online pose-graph solves over the last keyframes only
        self.cpu_ms_states = self.cpu_ms_optimize = 0.0  # CPU of the online solves (main thread) [ms]
        self.camera = camera
        voc = self.detector.cfg.vocabulary
        self.vocabulary_sha256 = mapstore.file_sha256(Path(voc) if voc else DEFAULT_PATH)
        self.prior_map = prior_map
        self.map_path = str(map_path)
        self.update_map = update_map
        self.start_t_ns = start_t_ns
        self.map_matches: list[LoopConstraint] = []  # match_kf: a keyframe of the prior map
        self.anchors: list[MapAnchor] = []
        self.relocalised: tuple[int, int] | None = None  # (keyframe, t_ns of the keyframe it was applied at)
        self._map_inlier: np.ndarray | None = None
        self._last_T_odom: np.ndarray | None = None
        self._keyframes_odom: list[KeyframeState] = []
        self._keyframes_map: list[KeyframeState] = []
        if prior_map is not None:
            prior_map.check_compatible(camera, self.vocabulary_sha256, Path(map_path) / mapstore.HEADER)
            # sessions of a merged map may share timestamps: keep them 10^6 s apart for the
            # temporal-consistency test (matches of consecutive queries close in map time)
            t = prior_map.arrays["kf_t_ns"] + prior_map.arrays["kf_session"].astype(np.int64) * 10**15
            self.detector.set_map([KeyframeFeatures(j, int(t[j]), *prior_map.features(j))
                                   for j in range(prior_map.num_keyframes)])
        self.pg_cfg = pg_cfg or PoseGraphConfig()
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
        self._in_map_frame = False
        self.breaks: list[tuple[int, int]] = []  # (lost_from_t_ns, lost_to_t_ns) of each event
        self._break_sigmas = np.zeros(6)
        self._bridged = False  # an accepted loop crossed a break since the last optimisation
        rcfg = self.detector.cfg.reuse
        self.reuse = MapReuse(camera, rcfg, seed) if rcfg.enabled else None
        self.reuse_edges: list[LoopConstraint] = []  # map-reuse matches to this run's keyframes
        self.reuse_anchors: list[MapAnchor] = []  # ... and to the prior map's keyframes
        self._reuse_optimised = 0
        self.early = None if prior_map is None else EarlyMapPoses(self.detector, prior_map)  # on_early_frame
        self.start_in_map: dict | None = None  # the backend's start with the early frames' map poses
        self._reuse_anchor_inlier: np.ndarray | None = None

    def on_keyframe(self, kf: int, t_ns: int, left: np.ndarray, obs: FrameObservations,
                    keyframe_poses: Callable[[], list[KeyframeState]]) -> LoopConstraint | None:
        """Process keyframe ``kf`` (rectified uint8 left image, its frontend observations).

        Optimises the pose graph if a loop is accepted.

        ``keyframe_poses`` returns the current odometry keyframe states (all keyframes, index order).
        """
        self.kf_t_ns[kf] = int(t_ns)
        loop = self.collect(keyframe_poses)
        # until relocalised in a prior map, the first keyframes are processed at once (not one keyframe late)
        if self._executor is None or (self.prior_map is not None and self.relocalised is None
                                      and kf <= self.detector.cfg.consistency):
            return self._apply(kf, self.detector.process(kf, t_ns, left, obs), keyframe_poses) or loop
        self._pending = (kf, self._executor.submit(self.detector.process, kf, t_ns, left, obs))
        return loop

    def wants_early_frame(self) -> bool:
        """A frame before the first keyframe is wanted (:meth:`on_early_frame`)."""
        return self.early is not None and not self.kf_t_ns and self.detector.cfg.consistency > 1

    def on_early_frame(self, t_ns: int, left: np.ndarray, obs: FrameObservations) -> np.ndarray | None:
        """A frontend keyframe before the estimator starts (rectified uint8 left image, observations with stereo)
        queries the prior map (:mod:`vio.mapinit`; the first one starts the consistency chain the first keyframe
        completes); returns its (4, 4) pose T_map_B if verified, for the backend's start."""
        return self.early.query(t_ns, left, obs) if self.wants_early_frame() else None

    def on_start(self, t_ns: int, map_start: dict | None) -> None:
        """The estimator's first keyframe (``t_ns``); ``map_start``: its start in the prior map (``used``: its
        world frame is the map's, so the run is relocalised from its first estimate on)."""
        self.start_in_map = map_start
        if self.prior_map is not None and map_start and map_start.get("used") and self.relocalised is None:
            self.relocalised = (0, int(t_ns))
            self._in_map_frame = True

    def add_break(self, lost_from_t_ns: int, lost_to_t_ns: int, edge_sigmas: np.ndarray, lift_gap: bool) -> None:
        """A long tracking loss or a reset over [lost_from_t_ns, lost_to_t_ns] [ns] (:mod:`vio.recovery`).

        The pose-graph odometry edges across it get ``edge_sigmas`` (6,) (rot [rad], trans [m]); with
        ``lift_gap`` every keyframe from before it is a loop candidate from the next query on.
        """
        self.breaks.append((int(lost_from_t_ns), int(lost_to_t_ns)))
        self._break_sigmas = np.asarray(edge_sigmas, np.float64)
        if lift_gap:  # in the worker's queue when there is one: it runs before the next query, never during one
            if self._executor is None:
                self.detector.lift_gap(lost_from_t_ns)
            else:
                self._executor.submit(self.detector.lift_gap, int(lost_from_t_ns))

    def _weak_edges(self, t_ns: np.ndarray) -> dict[int, np.ndarray]:
        """Odometry edges k (keyframe times ``t_ns`` (N,) [ns]) that cross a break -> their sigmas."""
        out: dict[int, np.ndarray] = {}
        for lo, hi in self.breaks:
            for k in np.flatnonzero((t_ns[:-1] < hi) & (t_ns[1:] > lo)):
                out[int(k)] = self._break_sigmas
        return out

    def _crosses_break(self, lc: LoopConstraint) -> bool:
        tm, tq = self.kf_t_ns.get(lc.match_kf), self.kf_t_ns.get(lc.query_kf)
        return tm is not None and tq is not None and any(tm <= lo and tq >= hi for lo, hi in self.breaks)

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
            self._bridged = self._bridged or self._crosses_break(res.loop)
        if res.map is not None and res.map.loop is not None:
            lc = res.map.loop
            self.map_matches.append(lc)
            self.anchors.append(MapAnchor(lc.query_kf, self.prior_map.T_W_B[lc.match_kf] @ lc.T_match_query,
                                          lc.covariance))
        if self.reuse is not None and keyframe_poses is not None:
            keyframe_poses = self._reuse_at(kf, keyframe_poses)
        if keyframe_poses is not None:
            self._maybe_optimize(kf, keyframe_poses)  # also for loops still waiting for an optimisation
        # after map reuse, which queries with kf's features
        if self.culler.decide(kf, res, keyframe_poses, self.T_map_odom):
            self.detector.cull(kf)
        return res.loop

    def _maybe_optimize(self, kf: int, keyframe_poses: Callable[[], list[KeyframeState]]) -> None:
        n_constraints = len(self.loops) + len(self.anchors)
        n_reuse = len(self.reuse_edges) + len(self.reuse_anchors)
        if n_constraints == self._loops_optimised and n_reuse == self._reuse_optimised:
            return
        min_gap = self.pg_cfg.online_min_keyframes
        if self.reuse is not None and n_reuse != self._reuse_optimised:
            min_gap = min(min_gap, self.reuse.cfg.optimize_every_keyframes)
        first_anchor = bool(self.anchors) and self.relocalised is None
        if (not first_anchor and not self._bridged and self._last_opt_kf is not None
                and kf - self._last_opt_kf < min_gap):
            return
        self._last_opt_kf = kf
        self._loops_optimised = n_constraints
        self._reuse_optimised = n_reuse
        self._bridged = False
        tic, cpu0 = time.perf_counter(), time.thread_time()
        states = keyframe_poses()
        cpu1 = time.thread_time()
        T_odom = np.stack([k.T_W_B for k in states])
        weak = self._weak_edges(np.array([k.t_ns for k in states], np.int64))
        if first_anchor:
            self.relocalised = (self.anchors[0].query_kf, max(self.kf_t_ns.values()))
        initial = self._initial(T_odom)
        if self.anchors:
            T_map_B = optimize_in_map(T_odom, self._graph_loops(len(T_odom)), self._anchors(len(T_odom)), initial,
                                      self.pg_cfg, weak_edges=weak).T_map_B
        else:
            pg = optimize_window(T_odom, self._graph_loops(len(T_odom)), self.pg_cfg, initial,
                                 self.culler.cfg.posegraph_window_kf, weak_edges=weak)
            T_map_B = pg.T_map_B
            self.windowed_solves += pg.first_free > 0
        T_map_odom_new = T_map_B[-1] @ np.linalg.inv(T_odom[-1])
        self.jumps_m.append(float(np.linalg.norm((T_map_odom_new @ T_odom[-1])[:3, 3]
                                                 - (self.T_map_odom @ T_odom[-1])[:3, 3])))
        self.T_map_odom = T_map_odom_new
        self._last_T_map_B, self._last_T_odom = T_map_B, T_odom
        self.ms_optimize.append((time.perf_counter() - tic) * 1e3)
        self.cpu_ms_states += (cpu1 - cpu0) * 1e3  # fetching the keyframe states: O(keyframes)
        self.cpu_ms_optimize += (time.thread_time() - cpu1) * 1e3

    def _own_loops(self, n: int) -> list[LoopConstraint]:
        return [lc for lc in self.loops if lc.query_kf < n and lc.match_kf < n]

    def _graph_loops(self, n: int) -> list[LoopConstraint]:
        """The pose graph's edges besides odometry: this run's loops, then its map-reuse edges."""
        return self._own_loops(n) + [lc for lc in self.reuse_edges if lc.query_kf < n and lc.match_kf < n]

    def _anchors(self, n: int) -> list[MapAnchor]:
        """Anchors in the prior map: the place-recognition matches, then the map-reuse ones."""
        return [a for a in self.anchors + self.reuse_anchors if a.query_kf < n]

    def _reuse_at(self, kf: int, keyframe_poses: Callable[[], list[KeyframeState]]
                  ) -> Callable[[], list[KeyframeState]]:
        """Map reuse by projection for keyframe ``kf`` (:mod:`vio.mapreuse`); ``keyframe_poses``, memoised."""
        in_map = self.prior_map if self.relocalised is not None else None
        m, states = self.reuse.at_keyframe(kf, keyframe_poses, self.detector.keyframe_features(), self.T_map_odom,
                                           self._last_T_map_B, self._last_T_odom, in_map)
        if m is not None:
            (self.reuse_anchors if m.in_map else self.reuse_edges).append(m.constraint())
        return lambda: states

    def _initial(self, T_odom: np.ndarray) -> np.ndarray | None:
        """(N, 4, 4) initial guess of a graph over keyframe poses ``T_odom`` (None: the odometry).

        Without anchors: the last optimised poses, ``T_map_odom`` for newer keyframes. With anchors:
        the last optimisation's per-keyframe corrections applied to ``T_odom`` (``T_map_odom`` for
        newer keyframes), moved into the map frame by the first anchor if not there yet.
        """
        anchors = self._anchors(len(T_odom))
        if not anchors:
            if self._last_T_map_B is None:
                return None
            n_old = len(self._last_T_map_B)
            return np.concatenate([self._last_T_map_B, self.T_map_odom @ T_odom[n_old:]]) if n_old <= len(T_odom) \
                else None
        n_old = 0 if self._last_T_map_B is None else min(len(self._last_T_map_B), len(T_odom))
        C = np.repeat(self.T_map_odom[None], len(T_odom), axis=0)
        if n_old:
            C[:n_old] = self._last_T_map_B[:n_old] @ np.linalg.inv(self._last_T_odom[:n_old])
        init = C @ T_odom
        if not self._in_map_frame:  # provisional frame -> map frame, by the first anchor
            q = anchors[0].query_kf
            init = (anchors[0].T_map_B @ np.linalg.inv(init[q]))[None] @ init
            self._in_map_frame = True
        return init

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
        self._keyframes_odom = self._keyframes_map = keyframes
        if not keyframes:
            return trajectory_odom, keyframes
        T_odom = np.stack([k.T_W_B for k in keyframes])
        loops, anchors = self._graph_loops(len(keyframes)), self._anchors(len(keyframes))
        if not loops and not anchors:
            return trajectory_odom, keyframes
        if anchors:
            if self.relocalised is None:  # the first match arrived with the last keyframe
                self.relocalised = (anchors[0].query_kf, int(keyframes[-1].t_ns))
            res = optimize_in_map(T_odom, loops, anchors, self._initial(T_odom), self.pg_cfg,
                                  weak_edges=self._weak_edges(np.array([k.t_ns for k in keyframes])))
            n_match = len([a for a in self.anchors if a.query_kf < len(keyframes)])
            self._map_inlier, self._reuse_anchor_inlier = res.anchor_inlier[:n_match], res.anchor_inlier[n_match:]
            self.final = PoseGraphResult(res.T_map_B, res.loop_inlier, res.loop_inlier.astype(float), res.ms)
        else:
            self.final = optimize_pose_graph(T_odom, loops, self.pg_cfg,
                                             weak_edges=self._weak_edges(np.array([k.t_ns for k in keyframes])))
        pg = self.final
        kf_t = np.array([k.t_ns for k in keyframes], np.int64)
        traj = correct_trajectory(trajectory_odom, kf_t, T_odom, pg.T_map_B)
        corrected = [KeyframeState(k.kf_index, k.t_ns, pg.T_map_B[i], (pg.T_map_B[i][:3, :3] @ k.T_W_B[:3, :3].T)
                                   @ k.v_W, k.bias_acc, k.bias_gyro, k.covariance)
                     for i, k in enumerate(keyframes)]
        self._keyframes_map = corrected
        return traj, corrected

    def final_loops(self) -> list[tuple[LoopConstraint, bool]]:
        """(loop, kept by the final pose graph) for each loop of the final graph (after :meth:`finish`)."""
        loops = self._own_loops(len(self._keyframes_odom))
        inlier = None if self.final is None else self.final.loop_inlier
        return [(lc, bool(inlier is None or i >= len(inlier) or inlier[i])) for i, lc in enumerate(loops)]

    def landmarks_to_map(self, points_odom: np.ndarray) -> np.ndarray:
        """(M, 3) odometry-frame points [m] in the output frame: moved by the last keyframe's final
        correction once relocalised in a prior map (loops within a run leave them as they are)."""
        if self.relocalised is None or self.final is None or not self._keyframes_odom:
            return points_odom
        C = self.final.T_map_B[-1] @ np.linalg.inv(self._keyframes_odom[-1].T_W_B)
        return np.asarray(points_odom, np.float64).reshape(-1, 3) @ C[:3, :3].T + C[:3, 3]

    def run_map(self) -> mapstore.VioMap:
        """The map of this run (after :meth:`finish`): its keyframes with their features, poses in the
        output frame (the prior map's frame once relocalised), odometry and loop edges; with
        ``update_map`` and a relocalised run, the prior map extended by them (anchors become edges)."""
        feats = {f.kf: f for f in self.detector.keyframe_features()}
        pairs = [(ko, km) for ko, km in zip(self._keyframes_odom, self._keyframes_map) if ko.kf_index in feats]
        pos = {ko.kf_index: i for i, (ko, _) in enumerate(pairs)}
        edges: list[tuple[int, int, np.ndarray, np.ndarray, int, bool]] = []
        for i in range(len(pairs) - 1):
            Ta, Tb = pairs[i][0].T_W_B, pairs[i + 1][0].T_W_B
            edges.append((i, i + 1, np.linalg.inv(Ta) @ Tb, np.diag(odometry_sigmas(Ta, Tb, self.pg_cfg) ** 2),
                          mapstore.EDGE_ODOMETRY, True))
        inlier = None if self.final is None else self.final.loop_inlier
        for i, lc in enumerate(self._own_loops(len(self._keyframes_odom))):
            if lc.match_kf in pos and lc.query_kf in pos:
                edges.append((pos[lc.match_kf], pos[lc.query_kf], lc.T_match_query, _cov(lc.covariance),
                              mapstore.EDGE_LOOP, bool(inlier is None or inlier[i])))
        fs = [feats[ko.kf_index] for ko, _ in pairs]
        arrays = mapstore.build_arrays(
            np.array([ko.t_ns for ko, _ in pairs], np.int64), np.zeros(len(pairs), np.int16),
            np.array([km.T_W_B for _, km in pairs]).reshape(-1, 4, 4),
            [(f.uv, f.desc, f.p_Rl, f.words, f.weights) for f in fs], edges)
        session = {"keyframes": len(pairs), "in_map_frame": self.relocalised is not None,
                   "first_t_ns": int(pairs[0][0].t_ns) if pairs else None}
        own = mapstore.VioMap(self.camera, self.vocabulary_sha256, arrays, (session,))
        if not (self.update_map and self.prior_map is not None and self.relocalised is not None):
            return own
        matches = [lc for lc in self.map_matches if lc.query_kf < len(self._keyframes_odom)]  # as the anchors
        inl = self._map_inlier if self._map_inlier is not None else np.ones(len(matches), bool)
        cross = [(lc.match_kf, pos[lc.query_kf], lc.T_match_query, _cov(lc.covariance), bool(ok))
                 for lc, ok in zip(matches, inl) if lc.query_kf in pos]
        return mapstore.merge(self.prior_map, own, cross)

    def sizes(self) -> dict:
        """What grows with the run (``stats["timeline"]`` samples): place-database keyframes, loop constraints."""
        return {"place_db_keyframes": self.culler.kept, "loop_constraints": len(self.loops),
                "posegraph_cpu_ms": round(self.cpu_ms_optimize, 1),
                "posegraph_states_cpu_ms": round(self.cpu_ms_states, 1)}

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
            "map": self._map_stats(),
            "loop_closures": closures,
            "loop_closures_accepted": len(self.loops),
            "loop_candidates": d.candidates,
            "loop_rejected": d.rejected,
            "loop": d.stats() | {"posegraph_online_ms": summarize(self.ms_optimize),
                                 "worker_thread": self.detector.cfg.worker_thread,
                                 "worker_wait_ms": summarize(self.ms_wait),
                                 "posegraph_final_ms": None if self.final is None else self.final.ms,
                                 "online_jump_m": summarize(self.jumps_m),
                                 "online_jumps_over_1cm": int(sum(j > 0.01 for j in self.jumps_m)),
                                 "reuse": {"enabled": False} if self.reuse is None else self.reuse.stats(
                                     None if self.final is None else self.final.loop_inlier[len(self._own_loops(
                                         len(self._keyframes_odom))):], self._reuse_anchor_inlier),
                                 "place_db": self.culler.stats(),
                                 "posegraph_online_windowed": self.windowed_solves},
        }

    def _map_stats(self) -> dict | None:
        return None if self.prior_map is None else map_stats(
            self.prior_map, self.map_path, self.start_t_ns, self.relocalised, self.kf_t_ns, self.map_matches,
            self._map_inlier, self.early, self.start_in_map, self.detector.stats()["map"], self.update_map)


def _cov(cov: np.ndarray | None) -> np.ndarray:
    """A loop's (6, 6) covariance (the pose graph's default when it has none)."""
    return np.diag([1e-4] * 3 + [1e-3] * 3) if cov is None else np.asarray(cov, np.float64)
