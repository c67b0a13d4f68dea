"""Moving-start initialisation: stereo-only poses, then gravity / velocity / gyro-bias alignment.

Over the newest keyframes (at least ``keyframes`` of them, spanning at least ``min_span_s``):

1. Stereo-only relative poses: tracks seen with valid stereo in consecutive
   keyframes give 3-D point pairs in the rectified left camera; a Kabsch fit
   (with one trimming round) chains initial poses, then a small batch
   Levenberg-Marquardt problem (``GenericStereoFactor3D``, Huber) over all
   keyframes and landmarks refines them, in the frame of the first body ``B0``.
2. Gyro bias: least squares on ``Log(dR_vision^T dR_imu(b_g))`` over consecutive
   keyframes (IMU re-integrated for each candidate bias).
3. Gravity and velocities: with the poses fixed, ``p_j = p_i + v_i dt + g dt^2/2 + R_i dP``
   and ``v_j = v_i + g dt + R_i dV`` are linear in (v_0..v_n, g_B0); solved by least
   squares, then re-solved with |g| fixed to the configured magnitude.
4. The world frame is gravity-aligned (``gravity_aligned_rotation``, same yaw
   gauge as the static start) with the origin at the first keyframe; the state
   of the *last* buffered keyframe is returned. The accelerometer bias starts at 0.

With a prior map (``vio run --map``) the pipeline hands over the map poses ``T_map_B`` of early
keyframes (:meth:`MovingInitializer.add_map_pose`). Once two keyframes of the newest
``map_start.keyframes`` (spanning ``map_start.min_span_s``) have one, their relative map pose must agree with
the stereo-only one, the map's gravity (its z is up) with the free-gravity estimate of step 3;
then the velocities are solved with that gravity and the state is returned in the map's frame
(``InitialState.map_start["used"]``). A refusal leaves the buffer untouched: the start without the map.
"""

from __future__ import annotations

import logging
from dataclasses import replace

import gtsam
import numpy as np
from gtsam.symbol_shorthand import X
from scipy.optimize import least_squares

from vio.types import FrameObservations, ImuBatch, RectifiedStereoCamera

from .config import MovingInitConfig
from .imu import integrate_batch
from .init import InitialState, gravity_aligned_rotation
from .map_start import gravity_angle_deg, map_frame

logger = logging.getLogger("vio.backend.init")


def stereo_points(camera: RectifiedStereoCamera, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """(N, 3) points in the rectified left camera [m] from (N, 2) rectified left/right pixels."""
    v = 0.5 * (uv_left[:, 1] + uv_right[:, 1])  # the mean row of the two views
    return camera.backproject(np.column_stack([uv_left[:, 0], v]), uv_left[:, 0] - uv_right[:, 0])


def kabsch(P: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """(4, 4) T minimising sum |P - (R Q + t)|^2 for (N, 3) point sets."""
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    H = (Q - cq).T @ (P - cp)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cp - R @ cq
    return T


class MovingInitializer:
    """Buffers keyframes while moving and aligns stereo poses with the IMU.

    Args:
        camera: rectified stereo camera (``T_B_Rl``).
        params: the preintegration parameters the smoother uses.
        cfg: moving-start settings.
        gravity_m_s2: gravity magnitude [m/s^2].
    """

    def __init__(self, camera: RectifiedStereoCamera, params: gtsam.PreintegrationCombinedParams,
                 cfg: MovingInitConfig, gravity_m_s2: float) -> None:
        self.camera = camera
        self.params = params
        self.cfg = cfg
        self.g = abs(float(gravity_m_s2))
        self._T_B_C = np.asarray(camera.T_B_Rl, dtype=np.float64)
        self._batches: list[ImuBatch] = []
        self._kfs: list[FrameObservations] = []
        self.last_reason = "collecting keyframes for a moving start"
        self.map_poses: dict[int, np.ndarray] = {}  # keyframe t_ns -> (4, 4) T_map_B from a prior map
        self.map_rejections: list[str] = []  # why map starts were refused

    def add_imu(self, batch: ImuBatch) -> None:
        if len(batch):
            self._batches.append(batch)

    def _valid(self, obs: FrameObservations) -> tuple[np.ndarray, np.ndarray]:
        with np.errstate(invalid="ignore"):
            d = obs.uv_left[:, 0] - obs.uv_right[:, 0]
            ok = np.isfinite(obs.uv_right).all(axis=1) & (d >= self.cfg.min_disparity_px)
            ok &= np.abs(obs.uv_left[:, 1] - obs.uv_right[:, 1]) <= self.cfg.max_row_diff_px
        return obs.track_ids[ok], np.flatnonzero(ok)

    def add_map_pose(self, t_ns: int, T_map_B: np.ndarray) -> None:
        """A buffered keyframe's (4, 4) body pose in a prior map's gravity-aligned frame (z up) [m]."""
        self.map_poses[int(t_ns)] = np.asarray(T_map_B, np.float64)

    def add_keyframe(self, obs: FrameObservations) -> InitialState | None:
        """Buffer a keyframe; returns the initial state once the alignment succeeds."""
        self._kfs.append(obs)
        state = self._map_start()
        if state is not None:
            return state
        # the newest keyframes that are both enough and long enough: a fixed count alone would
        # never span min_span_s when keyframes come quickly
        while (len(self._kfs) > self.cfg.keyframes
               and (self._kfs[-1].t_ns - self._kfs[1].t_ns) * 1e-9 >= self.cfg.min_span_s):
            self._kfs.pop(0)
        if len(self._kfs) < self.cfg.keyframes:
            self.last_reason = f"moving start: {len(self._kfs)}/{self.cfg.keyframes} keyframes"
            return None
        span = (self._kfs[-1].t_ns - self._kfs[0].t_ns) * 1e-9
        if span < self.cfg.min_span_s:
            self.last_reason = f"moving start: keyframes span {span:.2f} s < {self.cfg.min_span_s} s"
            return None
        t0 = self._kfs[0].t_ns
        self._batches = [b for b in self._batches if b.t_ns[-1] > t0]
        try:
            state = self._align()
        except (np.linalg.LinAlgError, RuntimeError, ValueError, IndexError) as err:
            self.last_reason = f"moving start: alignment failed ({str(err).strip().splitlines()[0][:100]})"
            self._kfs.pop(0)
            state = None
        if state is None:
            logger.info("moving-start attempt rejected: %s", self.last_reason)
        elif self.map_poses:  # started without the map although it had poses in it: say why
            state = replace(state, map_start={"used": False, "rejections": self.map_rejections[-5:]})
        return state

    # ------------------------------------------------------------------ start in a prior map
    def _map_window(self) -> list[FrameObservations] | None:
        """The newest buffered keyframes, at least ``map_start.keyframes`` spanning ``map_start.min_span_s``."""
        kfs, ms = self._kfs, self.cfg.map_start
        n = ms.keyframes
        while n <= len(kfs) and (kfs[-1].t_ns - kfs[-n].t_ns) * 1e-9 < ms.min_span_s:
            n += 1
        return kfs[-n:] if n <= len(kfs) else None

    def _map_start(self) -> InitialState | None:
        """The initial state in the prior map's frame once two window keyframes are posed in it, else None.

        Leaves the buffer as it is, so a refused map start falls back to the start without the map.
        """
        if not self.cfg.map_start.enabled or len(self.map_poses) < 2:
            return None
        kfs = self._map_window()
        posed = [] if kfs is None else [i for i, o in enumerate(kfs) if int(o.t_ns) in self.map_poses]
        if len(posed) < 2:
            return None
        reason = self.last_reason
        try:
            state, why = self._align_in_map(kfs, posed)
        except (np.linalg.LinAlgError, RuntimeError, ValueError, IndexError) as err:
            state, why = None, f"alignment failed ({str(err).strip().splitlines()[0][:100]})"
        self.last_reason = reason
        if state is None:
            self.map_rejections.append(why)
            logger.info("start in the prior map refused: %s", why)
        return state

    def _align_in_map(self, kfs: list[FrameObservations], posed: list[int]) -> tuple[InitialState | None, str]:
        """Stereo poses of ``kfs``, checked against the map poses of ``posed`` (indices into ``kfs``); gravity
        from the map (checked against the IMU's own estimate), then gyro bias and velocities."""
        cfg = self.cfg
        T = self._visual_poses(kfs)
        if T is None:
            return None, self.last_reason
        T_map_B0, dm, ddeg = map_frame(T, {i: self.map_poses[int(kfs[i].t_ns)] for i in posed}, cfg.map_start)
        if T_map_B0 is None:
            return None, f"map poses disagree with the stereo motion by {dm:.3f} m / {ddeg:.2f} deg"
        R_map_B0 = T_map_B0[:3, :3]
        R = [t[:3, :3] for t in T]
        p = [t[:3, 3] for t in T]
        bg = self._gyro_bias(R, kfs)
        pims = self._pims(bg, kfs)
        _, g_free = solve_velocities(pims, R, p, None)
        g_map = R_map_B0.T @ np.array([0.0, 0.0, -self.g])  # the map's z is up
        ratio = float(np.linalg.norm(g_free)) / self.g
        angle = gravity_angle_deg(g_free, g_map)
        if not (cfg.min_gravity_ratio <= ratio <= cfg.max_gravity_ratio) or angle > cfg.map_start.max_gravity_deg:
            return None, f"the IMU's gravity ({ratio:.2f} g) is {angle:.1f} deg from the map's"
        v_B0, _ = solve_velocities(pims, R, p, g_map)
        k = len(kfs) - 1
        logger.info("moving start in the prior map over %d keyframes (%d posed in it): poses agree to %.3f m / "
                    "%.2f deg, gravity to %.2f deg", len(kfs), len(posed), dm, ddeg, angle)
        info = {"used": True, "keyframes": len(kfs), "map_poses": len(posed), "disagreement_m": dm,
                "disagreement_deg": ddeg, "gravity_angle_deg": angle, "gravity_ratio": ratio,
                "map_pose_t_ns": [int(kfs[i].t_ns) for i in posed], "rejections": self.map_rejections[-5:]}
        return InitialState(
            t_ns=int(kfs[k].t_ns), R_W_B=R_map_B0 @ R[k], p_W=R_map_B0 @ p[k] + T_map_B0[:3, 3],
            v_W=R_map_B0 @ v_B0[k], bias_acc=np.zeros(3), bias_gyro=bg, window_start_ns=int(kfs[k].t_ns),
            acc_std_m_s2=float("nan"), gyro_norm_rad_s=float("nan"), moving=True, map_start=info), ""

    # ------------------------------------------------------------------ steps
    def _visual_poses(self, kfs: list[FrameObservations] | None = None) -> list[np.ndarray] | None:
        """(4, 4) T_B0_Bi for every keyframe of ``kfs`` (default: the buffered ones), or None (reason set)."""
        kfs = self._kfs if kfs is None else kfs
        T_C0_Ci = [np.eye(4)]
        for a, b in zip(kfs[:-1], kfs[1:]):
            ida, ra = self._valid(a)
            idb, rb = self._valid(b)
            common, ia, ib = np.intersect1d(ida, idb, return_indices=True)
            if len(common) < self.cfg.min_tracks:
                self.last_reason = f"moving start: only {len(common)} stereo tracks between keyframes"
                return None
            Pa = stereo_points(self.camera, a.uv_left[ra[ia]], a.uv_right[ra[ia]])
            Pb = stereo_points(self.camera, b.uv_left[rb[ib]], b.uv_right[rb[ib]])
            keep = (Pa[:, 2] < self.cfg.max_depth_m) & (Pb[:, 2] < self.cfg.max_depth_m)
            Pa, Pb = Pa[keep], Pb[keep]
            if len(Pa) < self.cfg.min_tracks:
                self.last_reason = f"moving start: only {len(Pa)} near stereo tracks"
                return None
            T = kabsch(Pa, Pb)
            r = np.linalg.norm(Pa - (Pb @ T[:3, :3].T + T[:3, 3]), axis=1)
            inl = r <= 3.0 * np.median(r) + 1e-9
            T = kabsch(Pa[inl], Pb[inl])
            T_C0_Ci.append(T_C0_Ci[-1] @ T)
        # batch refinement with stereo factors (camera frames, then to body)
        K = gtsam.Cal3_S2Stereo(self.camera.fx, self.camera.fy, 0.0, self.camera.cx, self.camera.cy,
                                self.camera.baseline_m)
        noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(1.345),
                                               gtsam.noiseModel.Isotropic.Sigma(3, 1.0))
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-6)))
        for i, T in enumerate(T_C0_Ci):
            values.insert(X(i), gtsam.Pose3(T))
        seen: dict[int, int] = {}
        for i, obs in enumerate(kfs):
            ids, rows = self._valid(obs)
            for tid, row in zip(ids.tolist(), rows.tolist()):
                key = gtsam.symbol("m", tid)
                if tid not in seen:
                    p = stereo_points(self.camera, obs.uv_left[row:row + 1], obs.uv_right[row:row + 1])[0]
                    if p[2] > self.cfg.max_depth_m:
                        continue
                    seen[tid] = i
                    values.insert(key, T_C0_Ci[i][:3, :3] @ p + T_C0_Ci[i][:3, 3])
                v = 0.5 * (obs.uv_left[row, 1] + obs.uv_right[row, 1])
                graph.add(gtsam.GenericStereoFactor3D(
                    gtsam.StereoPoint2(float(obs.uv_left[row, 0]), float(obs.uv_right[row, 0]), float(v)),
                    noise, X(i), key, K))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(20)
        est = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
        T_C_B = np.linalg.inv(self._T_B_C)
        return [self._T_B_C @ est.atPose3(X(i)).matrix() @ T_C_B for i in range(len(kfs))]

    def _pims(self, bias_gyro: np.ndarray, kfs: list[FrameObservations] | None = None
              ) -> list[gtsam.PreintegratedCombinedMeasurements]:
        bias = gtsam.imuBias.ConstantBias(np.zeros(3), np.asarray(bias_gyro, float))
        out = []
        kfs = self._kfs if kfs is None else kfs
        for a, b in zip(kfs[:-1], kfs[1:]):
            pim = gtsam.PreintegratedCombinedMeasurements(self.params, bias)
            for batch in self._batches:
                lo, hi = max(int(batch.t_ns[0]), a.t_ns), min(int(batch.t_ns[-1]), b.t_ns)
                if hi > lo:
                    integrate_batch(pim, batch, lo, hi)
            if abs(pim.deltaTij() - (b.t_ns - a.t_ns) * 1e-9) > 1e-3:
                raise ValueError("IMU does not cover the keyframes")
            out.append(pim)
        return out

    def _gyro_bias(self, R: list[np.ndarray], kfs: list[FrameObservations] | None = None) -> np.ndarray:
        """(3,) gyro bias [rad/s] that best maps the IMU's rotations onto the visual ones ``R`` (R_B0_Bi)."""
        dR_vis = [R[i].T @ R[i + 1] for i in range(len(R) - 1)]

        def rot_res(bg: np.ndarray) -> np.ndarray:
            pims = self._pims(bg, kfs)
            return np.concatenate([gtsam.Rot3.Logmap(gtsam.Rot3(dv.T @ pm.deltaRij().matrix()))
                                   for dv, pm in zip(dR_vis, pims)])

        return least_squares(rot_res, np.zeros(3), method="lm", x_scale=0.01).x

    def _align(self) -> InitialState | None:
        T = self._visual_poses()
        if T is None:
            return None
        R = [t[:3, :3] for t in T]
        p = [t[:3, 3] for t in T]
        bg = self._gyro_bias(R)
        pims = self._pims(bg)
        n = len(T)
        _, g_B0 = solve_velocities(pims, R, p, None)
        ratio = float(np.linalg.norm(g_B0)) / self.g
        if not (self.cfg.min_gravity_ratio <= ratio <= self.cfg.max_gravity_ratio):
            self.last_reason = f"moving start: estimated |g| is {ratio:.2f} g (needs more motion or better tracks)"
            self._kfs.pop(0)
            return None
        g_B0 = g_B0 / np.linalg.norm(g_B0) * self.g
        v_B0, g_B0 = solve_velocities(pims, R, p, g_B0)
        R_W_B0 = gravity_aligned_rotation(-g_B0)
        k = n - 1
        logger.info("moving-start initialisation over %d keyframes: |g| %.3f g, gyro bias %s rad/s",
                    n, ratio, np.round(bg, 4).tolist())
        return InitialState(
            t_ns=int(self._kfs[k].t_ns), R_W_B=R_W_B0 @ R[k], p_W=R_W_B0 @ p[k], v_W=R_W_B0 @ v_B0[k],
            bias_acc=np.zeros(3), bias_gyro=bg, window_start_ns=int(self._kfs[k].t_ns),
            acc_std_m_s2=float("nan"), gyro_norm_rad_s=float("nan"), moving=True,
        )


def solve_velocities(pims: list[gtsam.PreintegratedCombinedMeasurements], R: list[np.ndarray], p: list[np.ndarray],
                     g_fixed: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """((n, 3) velocities in B0 [m/s], (3,) gravity in B0 [m/s^2]) by linear least squares.

    ``R``, ``p``: the n keyframes' R_B0_Bi and p_B0_Bi; ``pims``: the n - 1 preintegrations between them;
    ``g_fixed``: a known gravity in B0 (then returned as is), or None to estimate it too.
    """
    n = len(R)
    nv = 3 * n + (0 if g_fixed is not None else 3)
    rows, rhs = [], []
    for i, pm in enumerate(pims):
        dt = pm.deltaTij()
        Ri = R[i]
        # position: v_i dt + g dt^2/2 = p_j - p_i - R_i dP
        A = np.zeros((3, nv))
        A[:, 3 * i:3 * i + 3] = dt * np.eye(3)
        b = p[i + 1] - p[i] - Ri @ pm.deltaPij()
        if g_fixed is None:
            A[:, 3 * n:] = 0.5 * dt * dt * np.eye(3)
        else:
            b = b - 0.5 * dt * dt * g_fixed
        rows.append(A)
        rhs.append(b)
        # velocity: v_j - v_i - g dt = R_i dV
        A = np.zeros((3, nv))
        A[:, 3 * (i + 1):3 * (i + 1) + 3] = np.eye(3)
        A[:, 3 * i:3 * i + 3] = -np.eye(3)
        b = Ri @ pm.deltaVij()
        if g_fixed is None:
            A[:, 3 * n:] = -dt * np.eye(3)
        else:
            b = b + dt * g_fixed
        rows.append(A)
        rhs.append(b)
    x, *_ = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)
    g = x[3 * n:] if g_fixed is None else g_fixed
    return x[:3 * n].reshape(n, 3), g


__all__ = ["MovingInitializer", "kabsch", "stereo_points"]
