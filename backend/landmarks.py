"""The landmark table: stereo tracks -> landmarks ``L(n)``, their stereo factors, outlier removal and forgetting.

Frames: W world, B body, Rl rectified left camera (``T_B_Rl`` from the camera).
A track becomes a landmark once it has valid stereo (disparity and row limits)
in ``min_keyframe_observations`` keyframes inside the window; it is initialised
by stereo triangulation from the pose of its first keyframe and gets one
``GenericStereoFactor3D`` (``Cal3_S2Stereo``, ``body_P_sensor = T_B_Rl``, robust
pixel noise) per keyframe. Explicit landmarks were chosen over
``SmartStereoProjectionPoseFactor`` (not benchmarked): they give the map and
per-factor outlier removal directly, and smart factors that reference
marginalised poses break the fixed-lag smoother (their linearisation keeps pointing at keys the
window has dropped).

Landmarks are stamped with their last observation [s, relative to the first
keyframe], at most ``max_landmark_span_s`` after their first one when that is set
(then a long track is cut into several landmarks); with ``marginalise_ended_tracks`` a
landmark whose track is missing from a keyframe is stamped with its first keyframe's time,
so it is marginalised together with that keyframe (nothing observes it again) instead of
joining the dense prior that keyframe leaves on the landmarks it saw. After an update, a
landmark whose new factors reproject worse than
``outlier_reproj_px`` (or lie closer than ``outlier_min_depth_m`` in front of a
camera) loses all its factors in the next update, a prior of
``removed_prior_sigma_m`` keeps its variable determined until it is
marginalised, and its track is ignored from then on.
"""

from __future__ import annotations

from collections.abc import Callable

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X

from vio.types import FrameObservations, RectifiedStereoCamera

from .config import RobustKernel, VisualConfig

_LANDMARK_CHR = "l"

# a landmark last seen this close to the lag boundary counts as (being) marginalised [s]
_LAG_TOLERANCE_S = 1e-3

Observation = tuple[int, np.ndarray]  # keyframe, (3,) stereo measurement uL uR v [px]
AddedFactor = tuple[int, int, np.ndarray]  # landmark number, keyframe, (3,) uL uR v [px]


_L_BASE = gtsam.symbol(_LANDMARK_CHR, 0)  # a Symbol key is the character in the top byte, the index below
_NO_POSITION = np.full(3, np.nan)
_NO_POSITION.setflags(write=False)


def L(n: int) -> int:
    """Landmark key ``l<n>``."""
    return _L_BASE | n


def _pixel_noise(vc: VisualConfig, dim: int = 3) -> gtsam.noiseModel.Base:
    base = gtsam.noiseModel.Isotropic.Sigma(dim, vc.pixel_sigma_px)
    if vc.robust_kernel is RobustKernel.HUBER:
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(vc.robust_k), base)
    if vc.robust_kernel is RobustKernel.CAUCHY:
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(vc.robust_k), base)
    return base


class LandmarkTable:
    """Landmarks of the window and the map of every landmark ever created.

    Args:
        camera: rectified stereo camera (intrinsics, baseline, ``T_B_Rl``).
        cfg: stereo factor and landmark settings.
        lag_s: the smoother's horizon [s].

    Attributes:
        K: the stereo calibration of every factor.
        body_P_cam: ``T_B_Rl`` as the factors' ``body_P_sensor``.
        outliers: landmarks removed as outliers so far.
    """

    def __init__(self, camera: RectifiedStereoCamera, cfg: VisualConfig, lag_s: float) -> None:
        self.camera = camera
        self.cfg = cfg
        self.lag_s = lag_s
        self.K = gtsam.Cal3_S2Stereo(camera.fx, camera.fy, 0.0, camera.cx, camera.cy, camera.baseline_m)
        self._T_B_Rl = np.asarray(camera.T_B_Rl, dtype=np.float64)
        self.body_P_cam = gtsam.Pose3(self._T_B_Rl)
        self._pix_noise = _pixel_noise(cfg)
        self._mono_noise = _pixel_noise(cfg, 2)
        self._K_mono = gtsam.Cal3_S2(camera.fx, camera.fy, 0.0, camera.cx, camera.cy)
        self._removed_prior_noise = gtsam.noiseModel.Isotropic.Sigma(3, cfg.removed_prior_sigma_m)
        self._next_lm = 0
        self._track_to_lm: dict[int, int] = {}  # track id -> landmark number (active or gone)
        self._lm_track: dict[int, int] = {}  # landmark number -> track id
        self._lm_t: dict[int, float] = {}  # landmark number -> window timestamp = last observation [s]
        self._lm_first: dict[int, float] = {}  # landmark number -> its first keyframe's time [s]
        self._lm_factors: dict[int, list[int]] = {}  # landmark number -> factor indices in the smoother
        self._lm_pos: dict[int, np.ndarray] = {}  # landmark number -> latest (3,) position in W
        self._pending: dict[int, list[tuple[int, float, np.ndarray]]] = {}  # track -> [(kf, t [s], uL uR v)]
        self._bad_tracks: set[int] = set()
        self._to_remove: list[int] = []  # factor indices to remove in the next update
        self._extra_factors: list = []  # priors on removed landmarks, for the next update
        self.outliers = 0

    # ------------------------------------------------------------------ measurements
    def stereo_valid(self, obs: FrameObservations) -> np.ndarray:
        """(N,) bool: rows of ``obs`` with a finite stereo pair inside the disparity and row limits."""
        vc = self.cfg
        uvl, uvr = obs.uv_left, obs.uv_right
        with np.errstate(invalid="ignore"):
            disp = uvl[:, 0] - uvr[:, 0]
            ok = np.isfinite(uvr).all(axis=1) & np.isfinite(uvl).all(axis=1)
            ok &= (disp >= vc.min_disparity_px) & (disp <= vc.max_disparity_px)
            ok &= np.abs(uvl[:, 1] - uvr[:, 1]) <= vc.max_row_diff_px
        return ok

    @staticmethod
    def measurements(obs: FrameObservations) -> np.ndarray:
        """(N, 3) stereo measurements uL, uR, v (the mean row of both views) [px]."""
        uvl, uvr = obs.uv_left, obs.uv_right
        return np.stack([uvl[:, 0], uvr[:, 0], 0.5 * (uvl[:, 1] + uvr[:, 1])], axis=1)

    def triangulate_W(self, meas: np.ndarray, T_W_B: np.ndarray) -> np.ndarray:
        """(N, 3) world points [m] from (N, 3) stereo measurements uL uR v and a (4, 4) body pose."""
        p_C = self.camera.backproject(meas[:, [0, 2]], meas[:, 0] - meas[:, 1])
        T_W_C = T_W_B @ self._T_B_Rl
        return p_C @ T_W_C[:3, :3].T + T_W_C[:3, 3]

    def stereo_factor(self, k_key: int, l_key: int, m: np.ndarray) -> gtsam.GenericStereoFactor3D:
        """Stereo factor of (3,) measurement uL uR v on pose key ``k_key`` and point key ``l_key``."""
        return self._factor(k_key, l_key, np.asarray(m, np.float64).tolist())

    def _factor(self, k_key: int, l_key: int, m: list[float]) -> gtsam.GenericStereoFactor3D:
        return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(m[0], m[1], m[2]), self._pix_noise, k_key, l_key,
                                           self.K, self.body_P_cam)

    # ------------------------------------------------------------------ per keyframe
    def start(self, k: int, t_rel: float, obs: FrameObservations) -> None:
        """Remember the valid stereo tracks of keyframe ``k`` (at ``t_rel`` [s]) as first observations."""
        ok = self.stereo_valid(obs)
        meas = self.measurements(obs)
        pending: dict[int, list[tuple[int, float, np.ndarray]]] = {}
        for tid, m in zip(obs.track_ids[ok].tolist(), meas[ok]):
            if tid not in self._bad_tracks:
                pending[tid] = [(k, t_rel, m)]
        self._pending = pending

    def add_keyframe(self, k: int, obs: FrameObservations, T_W_B_pred: np.ndarray,
                     kf_pose: Callable[[int], np.ndarray], graph: gtsam.NonlinearFactorGraph,
                     values: gtsam.Values, stamps: dict[int, float]) -> list[AddedFactor]:
        """Add the stereo factors of keyframe ``k`` (stamped ``stamps[X(k)]``) to ``graph``, new landmarks to
        ``values`` and ``stamps``.

        Existing landmarks come first (they tie the new keyframe to the window), then
        tracks that now have enough keyframes, up to ``max_landmarks_per_keyframe``.
        ``T_W_B_pred`` is keyframe k's predicted (4, 4) pose, ``kf_pose(j)`` the current
        estimate of an earlier keyframe. Returns the factors added, in graph order.
        """
        vc = self.cfg
        t_rel = stamps[X(k)]
        t_min = t_rel - self.lag_s + _LAG_TOLERANCE_S
        ok = self.stereo_valid(obs)
        meas = self.measurements(obs)
        meas_list = meas.tolist()  # plain floats: the factor constructor takes them twice as fast
        added: list[AddedFactor] = []
        new_pending: dict[int, list[tuple[int, float, np.ndarray]]] = {}
        budget = vc.max_landmarks_per_keyframe
        rows_old: list[tuple[int, int]] = []
        rows_new: list[tuple[int, int]] = []
        rows = np.flatnonzero(ok)
        bad, to_lm, lm_factors, lm_t = self._bad_tracks, self._track_to_lm, self._lm_factors, self._lm_t
        for row, tid in zip(rows.tolist(), obs.track_ids[rows].tolist()):
            if tid in bad:
                continue
            n = to_lm.get(tid)
            if n is not None and n in lm_factors and lm_t.get(n, -np.inf) >= t_min:
                rows_old.append((row, n))
            else:
                rows_new.append((row, tid))
        add, factor, xk = graph.add, self._factor, X(k)
        for row, n in rows_old[:budget]:
            add(factor(xk, _L_BASE | n, meas_list[row]))
            added.append((n, k, meas[row]))
            lm_t[n] = stamps[_L_BASE | n] = self._stamp(n, t_rel)
        budget -= min(budget, len(rows_old))
        first: dict[int, list[tuple[int, np.ndarray]]] = {}  # first keyframe -> [(landmark, uL uR v)] to triangulate
        pending = self._pending
        need = vc.min_keyframe_observations
        for row, tid in rows_new:
            m = meas[row]
            hist = pending.get(tid)
            hist = [] if hist is None else hist if hist[0][1] >= t_min else [h for h in hist if h[1] >= t_min]
            hist.append((k, t_rel, m))
            if len(hist) < need or budget <= 0:
                new_pending[tid] = hist
                continue
            n = self._next_lm
            self._next_lm += 1
            to_lm[tid] = n
            self._lm_track[n] = tid
            self._lm_first[n] = hist[0][1]
            first.setdefault(hist[0][0], []).append((n, hist[0][2]))
            ln = _L_BASE | n
            for j, _, mm in hist:
                add(factor(X(j), ln, mm.tolist()))
                added.append((n, j, mm))
            lm_factors[n] = []
            lm_t[n] = stamps[ln] = self._stamp(n, t_rel)
            budget -= 1
        for j0, rows in first.items():  # one triangulation per first keyframe, from its current pose
            p_W = self.triangulate_W(np.array([m0 for _, m0 in rows]), T_W_B_pred if j0 == k else kf_pose(j0))
            for (n, _), p in zip(rows, p_W):
                values.insert(_L_BASE | n, p)
                self._lm_pos[n] = p
        self._pending = new_pending
        if vc.marginalise_ended_tracks:
            self._end_lost_tracks(obs, t_min, stamps)
        return added

    def _end_lost_tracks(self, obs: FrameObservations, t_min: float, stamps: dict[int, float]) -> None:
        """Stamp the window's landmarks whose track ``obs`` no longer has with their first keyframe's time, so
        they leave the window with that keyframe instead of joining the prior it leaves on the landmarks it saw
        (just behind the lag boundary ``t_min`` [s], i.e. in this update, when that keyframe has left already)."""
        seen = set(obs.track_ids[np.isfinite(obs.uv_left).all(axis=1)].tolist())
        t_gone = t_min - 2 * _LAG_TOLERANCE_S
        lm_t, first = self._lm_t, self._lm_first
        for n, t in lm_t.items():
            if t >= t_min and self._lm_track.get(n) not in seen:
                t_first = first.get(n, t_gone)
                t_end = t_first if t_first >= t_min else t_gone
                if t_end != t:  # stamped once: an ended landmark keeps its first keyframe's time
                    lm_t[n] = stamps[L(n)] = t_end

    def _stamp(self, n: int, t_rel: float) -> float:
        """Window timestamp [s] of landmark ``n`` observed at ``t_rel``: the observation, at most
        ``max_landmark_span_s`` after its first one."""
        span = self.cfg.max_landmark_span_s
        return t_rel if span <= 0 else min(t_rel, self._lm_first[n] + span)

    def take_removals(self) -> list[int]:
        """Factor indices queued for removal (the queue is emptied)."""
        out, self._to_remove = self._to_remove, []
        return out

    def take_extra_factors(self) -> list:
        """Factors queued for the next update (the queue is emptied)."""
        out, self._extra_factors = self._extra_factors, []
        return out

    def register_factors(self, added: list[AddedFactor], indices: list[int], first: int) -> None:
        """Record the smoother's factor ``indices`` of ``added`` (the graph's factors from position ``first``)."""
        for i, (n, _j, _m) in enumerate(added):
            self._lm_factors.setdefault(n, []).append(int(indices[first + i]))

    def store(self, est: gtsam.Values, landmarks: list[int] | None = None) -> None:
        """Take the estimates of ``landmarks`` (default: every landmark in the window) from ``est``."""
        for n in (list(self._lm_t) if landmarks is None else set(landmarks)):
            if est.exists(L(n)):
                self._lm_pos[n] = np.asarray(est.atPoint3(L(n)))

    def reject_outliers(self, est: gtsam.Values, added: list[AddedFactor], kf_pose: Callable[[int], np.ndarray]) -> None:
        """Landmarks whose new factors reproject badly (or lie behind the camera) lose all their factors."""
        if not added:
            return
        c = self.camera
        n_list, k_list, m_list = zip(*added)
        ns = np.array(n_list)
        meas = np.array(m_list)
        pos = self._lm_pos
        P = np.array([pos.get(n, _NO_POSITION) for n in n_list])
        kf_ids, which = np.unique(np.array(k_list), return_inverse=True)
        T_C_W = np.array([np.linalg.inv(kf_pose(j) @ self._T_B_Rl) for j in kf_ids.tolist()])[which]
        p_C = np.einsum("nij,nj->ni", T_C_W[:, :3, :3], P) + T_C_W[:, :3, 3]
        z = p_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = np.stack([c.fx * p_C[:, 0] / z + c.cx, c.fx * (p_C[:, 0] - c.baseline_m) / z + c.cx,
                             c.fy * p_C[:, 1] / z + c.cy], axis=1)
            err = np.abs(pred - meas).max(axis=1)
        good = np.isfinite(err) & (err <= self.cfg.outlier_reproj_px) & (z > self.cfg.outlier_min_depth_m)
        for n in set(ns[~good].tolist()):
            if n not in self._lm_factors:
                continue
            self._to_remove.extend(self._lm_factors.pop(n))
            self._lm_t.pop(n, None)
            self._lm_first.pop(n, None)
            if est.exists(L(n)):  # keeps the variable determined until it is marginalised
                self._extra_factors.append(gtsam.PriorFactorPoint3(L(n), est.atPoint3(L(n)), self._removed_prior_noise))
            tid = self._lm_track.pop(n, None)
            if tid is not None:
                self._bad_tracks.add(tid)
                self._track_to_lm.pop(tid, None)
            self.outliers += 1

    def forget_marginalised(self, t_rel: float) -> None:
        """Drop the bookkeeping of landmarks that left the window at ``t_rel`` [s] (their estimate stays in the map)."""
        t_min = t_rel - self.lag_s
        for n in [n for n, t in self._lm_t.items() if t < t_min]:
            del self._lm_t[n]
            self._lm_first.pop(n, None)
            self._lm_factors.pop(n, None)
            tid = self._lm_track.pop(n, None)
            if tid is not None and self._track_to_lm.get(tid) == n:
                del self._track_to_lm[tid]

    def clear_window(self) -> None:
        """Forget every landmark of the window (a reset rebuilt the smoother without them); the map stays."""
        self._track_to_lm.clear()
        self._lm_track.clear()
        self._lm_factors.clear()
        self._lm_t.clear()
        self._lm_first.clear()
        self._pending.clear()
        self._to_remove = []

    # ------------------------------------------------------------------ queries
    def known_points(self, obs: FrameObservations, kf_pose: Callable[[int], np.ndarray]
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows of ``obs`` whose track has a 3-D position, those (K, 3) positions in W [m], and (K,) bool: the
        row has valid stereo here (else only its left pixel counts: the frontend may match stereo on
        keyframes only).

        A landmark gives its latest estimate; a track still waiting to become one is
        triangulated from its first keyframe (``kf_pose(j)``: that keyframe's (4, 4) pose).
        """
        rows: list[int] = []
        pts: list[np.ndarray | None] = []
        first: dict[int, list[tuple[int, np.ndarray]]] = {}  # first keyframe -> [(slot in pts, uL uR v)]
        seen = np.flatnonzero(np.isfinite(obs.uv_left).all(axis=1))
        for row, tid in zip(seen.tolist(), obs.track_ids[seen].tolist()):
            if tid in self._bad_tracks:
                continue
            n = self._track_to_lm.get(tid)
            if n is not None and n in self._lm_pos:
                rows.append(row)
                pts.append(self._lm_pos[n])
                continue
            hist = self._pending.get(tid)
            if hist:
                j, _, m = hist[0]
                first.setdefault(j, []).append((len(pts), m))
                rows.append(row)
                pts.append(None)
        for j, slots in first.items():  # one triangulation per first keyframe
            for (i, _), p in zip(slots, self.triangulate_W(np.array([m for _, m in slots]), kf_pose(j))):
                pts[i] = p
        if not rows:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, bool)
        r = np.asarray(rows, np.int64)
        return r, np.asarray(pts), self.stereo_valid(obs)[r]

    def mono_factor(self, k_key: int, l_key: int, uv: np.ndarray) -> gtsam.GenericProjectionFactorCal3_S2:
        """Left-image projection factor of (2,) rectified pixel ``uv`` on pose ``k_key`` and point ``l_key``."""
        return gtsam.GenericProjectionFactorCal3_S2(np.asarray(uv, float), self._mono_noise, k_key, l_key,
                                                    self._K_mono, self.body_P_cam)

    def reprojection_px(self, T_W_B: np.ndarray, P_W: np.ndarray, meas: np.ndarray,
                        stereo: np.ndarray | None = None) -> np.ndarray:
        """(K,) largest |error| over uL, uR, v [px] of (K, 3) world points seen as (K, 3) stereo measurements
        from the (4, 4) body pose ``T_W_B`` (inf behind the camera); rows where the (K,) bool ``stereo`` is
        False count uL and v only."""
        c = self.camera
        T_C_W = np.linalg.inv(T_W_B @ self._T_B_Rl)
        p_C = P_W @ T_C_W[:3, :3].T + T_C_W[:3, 3]
        z = p_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            pred = np.stack([c.fx * p_C[:, 0] / z + c.cx, c.fx * (p_C[:, 0] - c.baseline_m) / z + c.cx,
                             c.fy * p_C[:, 1] / z + c.cy], axis=1)
            d = np.abs(pred - meas)
            err = d.max(axis=1) if stereo is None else np.where(stereo, d.max(axis=1), d[:, [0, 2]].max(axis=1))
        return np.where(np.isfinite(err) & (z > self.cfg.outlier_min_depth_m), err, np.inf)

    def positions(self) -> np.ndarray:
        """(M, 3) positions in W [m] of every landmark ever created (latest estimates, creation order)."""
        if not self._lm_pos:
            return np.zeros((0, 3))
        return np.array([self._lm_pos[n] for n in sorted(self._lm_pos)])

    def __len__(self) -> int:
        """Landmarks ever created."""
        return len(self._lm_pos)

    def in_window(self, t_now: float) -> int:
        """Landmarks last observed within the lag before ``t_now`` [s]."""
        return sum(1 for t in self._lm_t.values() if t >= t_now - self.lag_s)
