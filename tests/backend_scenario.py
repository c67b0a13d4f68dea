"""Exact synthetic inputs for the backend tests (test helper, not a test module).

An analytic motion: a standstill of ``static_s`` seconds, then a quintic
smoothstep ramp into sums of sinusoids for the position and the rotation vector
(``R_W_B(t) = R0 Exp(phi(t))``). The IMU is exact: body rate ``J_r(phi) phi'``
and specific force ``R^T (a_W - g_W)`` (g_W = (0, 0, -9.81)), plus optional
white noise and constant biases. Landmarks are random world points in front of
the cameras, projected through the ideal rectified stereo camera into
``FrameObservations``. Body = IMU, EuRoC-like: body x up, camera looking along
world +y at rest.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np

from vio.types import FrameObservations, ImuBatch, ImuNoise, RectifiedStereoCamera

G = 9.81
T_B_C0 = np.array([
    [0.0148655429818, -0.999880929698, 0.00414029679422, -0.0216401454975],
    [0.999557249008, 0.0149672133247, 0.025715529948, -0.064676986768],
    [-0.0257744366974, 0.00375618835797, 0.999660727178, 0.00981073058949],
    [0.0, 0.0, 0.0, 1.0],
])
EUROC_NOISE = ImuNoise(gyro_noise_density=1.6968e-04, gyro_random_walk=1.9393e-05,
                       acc_noise_density=2.0e-3, acc_random_walk=3.0e-3, rate_hz=200.0)
R0 = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])  # columns: body x,y,z in W


def euroc_camera(T_B_Rl: np.ndarray = T_B_C0) -> RectifiedStereoCamera:
    return RectifiedStereoCamera(fx=436.24, fy=436.24, cx=364.44, cy=256.95, baseline_m=0.110,
                                 T_B_Rl=T_B_Rl, width=752, height=480)


def _smooth(tau: np.ndarray, T: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.clip(tau / T, 0.0, 1.0)
    inside = (tau > 0) & (tau < T)
    s = 6 * x**5 - 15 * x**4 + 10 * x**3
    ds = np.where(inside, (30 * x**4 - 60 * x**3 + 30 * x**2) / T, 0.0)
    dds = np.where(inside, (120 * x**3 - 180 * x**2 + 60 * x) / T**2, 0.0)
    return s, ds, dds


@dataclass(frozen=True)
class Motion:
    static_s: float = 1.5
    ramp_s: float = 1.0
    pos_amp: tuple[float, float, float] = (0.8, 0.5, 0.3)
    pos_w: tuple[float, float, float] = (0.9, 1.3, 1.7)
    rot_amp: tuple[float, float, float] = (0.25, 0.15, 0.1)  # about body x (= world z, yaw), y, z
    rot_w: tuple[float, float, float] = (0.7, 1.1, 0.9)

    def _sin(self, tau, amp, w):
        a, w = np.asarray(amp), np.asarray(w)
        tt = tau[:, None]
        return a * np.sin(w * tt), a * w * np.cos(w * tt), -a * w**2 * np.sin(w * tt)

    def _ramped(self, t, amp, w):
        tau = np.maximum(np.asarray(t, float) - self.static_s, 0.0)
        q, dq, ddq = self._sin(tau, amp, w)
        s, ds, dds = (v[:, None] for v in _smooth(tau, self.ramp_s))
        return s * q, ds * q + s * dq, dds * q + 2 * ds * dq + s * ddq

    def state(self, t: np.ndarray):
        """(R_W_B (N,3,3), p_W (N,3), v_W (N,3), a_W (N,3), omega_B (N,3)) at times t [s]."""
        p, v, a = self._ramped(t, self.pos_amp, self.pos_w)
        phi, dphi, _ = self._ramped(t, self.rot_amp, self.rot_w)
        R = np.array([R0 @ gtsam.Rot3.Expmap(ph).matrix() for ph in phi])
        om = np.array([gtsam.Rot3.ExpmapDerivative(ph) @ d for ph, d in zip(phi, dphi)])
        return R, p, v, a, om


@dataclass
class Scenario:
    camera: RectifiedStereoCamera
    imu: ImuBatch
    frame_t_ns: np.ndarray
    obs: list[FrameObservations]
    T_W_B_true: np.ndarray  # (F, 4, 4) at the frames
    v_W_true: np.ndarray
    landmarks_W: np.ndarray
    bias_acc: np.ndarray
    bias_gyro: np.ndarray

    def imu_between(self, t0_ns: int, t1_ns: int) -> ImuBatch:
        return self.imu.slice(t0_ns, t1_ns)

    def feed(self, smoother, n_frames: int | None = None, obs_override=None):
        """Run the frames through a smoother the pipeline way; returns the online estimates."""
        out = []
        n = len(self.obs) if n_frames is None else n_frames
        for i in range(n):
            if i > 0:
                smoother.add_imu(self.imu_between(int(self.frame_t_ns[i - 1]), int(self.frame_t_ns[i])))
            else:
                smoother.add_imu(ImuBatch(self.imu.t_ns[:1], self.imu.gyro_rad_s[:1], self.imu.acc_m_s2[:1]))
            o = self.obs[i] if obs_override is None else obs_override(i, self.obs[i])
            out.append(smoother.add_frame(o))
        return out


def make_scenario(seconds: float = 8.0, seed: int = 0, pixel_sigma: float = 0.0, imu_noise: bool = False,
                  bias_acc=(0.0, 0.0, 0.0), bias_gyro=(0.0, 0.0, 0.0), kf_every: int = 4,
                  max_features: int = 120, n_landmarks: int = 1500, motion: Motion | None = None,
                  camera: RectifiedStereoCamera | None = None, noise: ImuNoise = EUROC_NOISE,
                  gravity: float = G) -> Scenario:
    rng_imu, rng_pix, rng_lm = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
    motion = motion or Motion()
    camera = camera or euroc_camera()
    imu_rate = 200
    n_imu = int(round(seconds * imu_rate)) + 1
    t_imu_ns = np.arange(n_imu, dtype=np.int64) * (1_000_000_000 // imu_rate) + 1_000_000_000_000
    t_s = (t_imu_ns - t_imu_ns[0]) * 1e-9
    R, p, v, a, om = motion.state(t_s)
    f_B = np.einsum("nji,nj->ni", R, a + np.array([0.0, 0.0, gravity]))
    bias_acc, bias_gyro = np.asarray(bias_acc, float), np.asarray(bias_gyro, float)
    gyro = om + bias_gyro
    acc = f_B + bias_acc
    if imu_noise:
        gyro = gyro + rng_imu.normal(0, noise.gyro_noise_density * np.sqrt(imu_rate), gyro.shape)
        acc = acc + rng_imu.normal(0, noise.acc_noise_density * np.sqrt(imu_rate), acc.shape)
    imu = ImuBatch(t_imu_ns, gyro, acc)

    # landmarks in front of the camera (world +y), spread over a wide field of view
    lm = np.column_stack([rng_lm.uniform(-7, 7, n_landmarks), rng_lm.uniform(3.0, 10.0, n_landmarks),
                          rng_lm.uniform(-3, 4, n_landmarks)])
    step = imu_rate // 20
    fidx = np.arange(0, n_imu, step)
    T_true = np.zeros((len(fidx), 4, 4))
    T_true[:, :3, :3] = R[fidx]
    T_true[:, :3, 3] = p[fidx]
    T_true[:, 3, 3] = 1
    obs = []
    Tc = np.asarray(camera.T_B_Rl)
    for n, i in enumerate(fidx):
        T_W_C = T_true[n] @ Tc
        p_C = (lm - T_W_C[:3, 3]) @ T_W_C[:3, :3]
        z = p_C[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uL = camera.fx * p_C[:, 0] / z + camera.cx
            uR = camera.fx * (p_C[:, 0] - camera.baseline_m) / z + camera.cx
            vv = camera.fy * p_C[:, 1] / z + camera.cy
        vis = (z > 0.5) & (uL > 2) & (uL < camera.width - 2) & (uR > 2) & (vv > 2) & (vv < camera.height - 2)
        ids = np.flatnonzero(vis)[:max_features]
        uvl = np.column_stack([uL[ids], vv[ids]])
        uvr = np.column_stack([uR[ids], vv[ids]])
        if pixel_sigma > 0:
            uvl = uvl + rng_pix.normal(0, pixel_sigma, uvl.shape)
            uvr = uvr + rng_pix.normal(0, pixel_sigma, uvr.shape)
        obs.append(FrameObservations(t_ns=int(t_imu_ns[i]), track_ids=ids, uv_left=uvl, uv_right=uvr,
                                     is_keyframe=(n % kf_every == 0)))
    return Scenario(camera, imu, t_imu_ns[fidx], obs, T_true, v[fidx], lm, bias_acc, bias_gyro)


def pose_errors(est_t_ns: np.ndarray, est_T: np.ndarray, sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """Position [m] and rotation [deg] errors after aligning the first common pose (no fitting)."""
    idx = np.searchsorted(sc.frame_t_ns, est_t_ns)
    assert np.all(sc.frame_t_ns[idx] == est_t_ns)
    T_true = sc.T_W_B_true[idx]
    A = est_T[0] @ np.linalg.inv(T_true[0])
    aligned = np.einsum("ij,njk->nik", A, T_true)
    dp = np.linalg.norm(est_T[:, :3, 3] - aligned[:, :3, 3], axis=1)
    dR = np.einsum("nji,njk->nik", est_T[:, :3, :3], aligned[:, :3, :3])
    ang = np.degrees(np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)))
    return dp, ang
