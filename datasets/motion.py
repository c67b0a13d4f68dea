"""Smooth analytic body trajectories for the synthetic generator.

Frames: world ``W`` is z-up with gravity ``g_W = (0, 0, -9.81)``; the body ``B`` is
the IMU frame. Like on EuRoC's MAV, body +x points up (the IMU reads +9.81 on x
at rest) and cam0 looks along body +z, so a "level" body with heading ``psi``
has ``x_B = e_z`` and ``z_B = (cos psi, sin psi, 0)``.

Motion is ``p(t) = P(sigma(t))`` and angles ``A(sigma(t))``: ``P`` and ``A`` are
sums of sinusoids in the *motion clock* ``sigma``, which stays 0 during the
static start and then accelerates to ``d sigma / dt = 1`` along a quintic
smoothstep (``sigma' = S(u)``, ``S(0) = S'(0) = S''(0) = 0``), so position,
velocity and acceleration are continuous (C2) and the start is exactly static.
Every derivative is analytic and vectorised over ``t_ns``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Level body attitude at heading 0: columns are the body axes in W.
# x_B = up, y_B = -y_W (x cross y = z), z_B = +x_W (forward, cam0 optical axis).
R_LEVEL_B = np.array([[0.0, 0.0, 1.0], [0.0, -1.0, 0.0], [1.0, 0.0, 0.0]])


def _clock(tau: np.ndarray, ramp_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Motion clock sigma(tau) and its first two derivatives.

    Args:
        tau: (N,) time since the end of the static start [s].
        ramp_s: duration of the smooth ramp from rest to unit clock speed [s].
    Returns:
        sigma [s], d sigma/dt [-], d^2 sigma/dt^2 [1/s], each (N,).
    """
    tau = np.asarray(tau, dtype=np.float64)
    u = np.clip(tau / ramp_s, 0.0, 1.0)
    s = np.where(tau <= 0, 0.0, np.where(tau >= ramp_s, tau - 0.5 * ramp_s, ramp_s * u**4 * (2.5 - 3.0 * u + u * u)))
    ds = u**3 * (10.0 - 15.0 * u + 6.0 * u * u)
    dds = np.where((tau > 0) & (tau < ramp_s), 30.0 * u * u * (1.0 - u) ** 2 / ramp_s, 0.0)
    return s, ds, dds


@dataclass(frozen=True)
class SineSeries:
    """``f(s) = offset + rate * s + sum_k amp_k sin(omega_k s + phase_k)`` and derivatives.

    Attributes:
        offset: value at s = 0 minus the sinusoid terms' value (any unit).
        rate: linear term [unit/s].
        amp, omega, phase: (K,) amplitudes [unit], angular frequencies [rad/s], phases [rad].
    """

    offset: float
    rate: float
    amp: tuple[float, ...]
    omega: tuple[float, ...]
    phase: tuple[float, ...]

    def eval(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Value and first/second derivative w.r.t. s, each (N,), at clock values (N,) [s]."""
        s = np.asarray(s, dtype=np.float64)
        a = np.asarray(self.amp)[:, None]
        w = np.asarray(self.omega)[:, None]
        ph = np.asarray(self.phase)[:, None]
        arg = w * s[None, :] + ph
        sn, cs = np.sin(arg), np.cos(arg)
        f = self.offset + self.rate * s + (a * sn).sum(0)
        df = self.rate + (a * w * cs).sum(0)
        ddf = -(a * w * w * sn).sum(0)
        return f, df, ddf


def _rz(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


def _ry(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 0, 0], R[:, 0, 2], R[:, 2, 0], R[:, 2, 2], R[:, 1, 1] = c, s, -s, c, 1.0
    return R


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    R = np.zeros((len(a), 3, 3))
    R[:, 1, 1], R[:, 1, 2], R[:, 2, 1], R[:, 2, 2], R[:, 0, 0] = c, -s, s, c, 1.0
    return R


@dataclass(frozen=True)
class SmoothMotion:
    """An analytic C2 body trajectory (static start, smooth ramp, sinusoidal motion).

    ``R_W_B = Rz(yaw) Ry(pitch) Rx(roll) R_LEVEL_B``: yaw turns about world z,
    pitch tilts the optical axis up/down, roll turns about the optical axis.

    Attributes:
        t0_ns: start of the trajectory (start of the static period) [ns].
        static_s: standstill duration [s]; ramp_s: ramp to full speed [s].
        x, y, z: position series [m] in W; yaw, pitch, roll: angle series [rad].
        period_s: the motion clock period after which the path repeats exactly
            (loop mode), or None.
    """

    t0_ns: int
    static_s: float
    ramp_s: float
    x: SineSeries
    y: SineSeries
    z: SineSeries
    yaw: SineSeries
    pitch: SineSeries
    roll: SineSeries
    period_s: float | None = None

    # -- internals
    def _clock(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        tau = (t_ns - np.int64(self.t0_ns)).astype(np.float64) * 1e-9 - self.static_s
        return _clock(tau, self.ramp_s)

    def _series(self, series: tuple[SineSeries, ...], t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Values, time derivatives and second time derivatives, each (N, len(series))."""
        s, ds, dds = self._clock(t_ns)
        f, df, ddf = zip(*(ser.eval(s) for ser in series))
        f, df, ddf = np.stack(f, 1), np.stack(df, 1), np.stack(ddf, 1)
        return f, df * ds[:, None], ddf * (ds * ds)[:, None] + df * dds[:, None]

    # -- public API
    def clock(self, t_ns: np.ndarray) -> np.ndarray:
        """(N,) motion clock sigma [s] at (N,) int64 times [ns] (0 during the static start)."""
        return self._clock(t_ns)[0]

    def position(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) body position p_W_B [m] at (N,) int64 times [ns]."""
        return self._series((self.x, self.y, self.z), t_ns)[0]

    def velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) body velocity v_W [m/s] in W at (N,) int64 times [ns]."""
        return self._series((self.x, self.y, self.z), t_ns)[1]

    def acceleration(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) body acceleration a_W [m/s^2] in W (gravity not included) at (N,) int64 times [ns]."""
        return self._series((self.x, self.y, self.z), t_ns)[2]

    def rotation(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3, 3) body attitude R_W_B at (N,) int64 times [ns]."""
        a = self._series((self.yaw, self.pitch, self.roll), t_ns)[0]
        return _rz(a[:, 0]) @ _ry(a[:, 1]) @ _rx(a[:, 2]) @ R_LEVEL_B

    def pose(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_W_B (N, 3, 3), p_W_B (N, 3) [m]) at (N,) int64 times [ns]."""
        return self.rotation(t_ns), self.position(t_ns)

    def angular_velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) body angular rate of B w.r.t. W, expressed in B [rad/s] (what a gyro reads)."""
        a, da, _ = self._series((self.yaw, self.pitch, self.roll), t_ns)
        Rz, Ry, Rx = _rz(a[:, 0]), _ry(a[:, 1]), _rx(a[:, 2])
        n = len(a)
        ez = np.tile([0.0, 0.0, 1.0], (n, 1))
        ey = np.tile([0.0, 1.0, 0.0], (n, 1))
        ex = np.tile([1.0, 0.0, 0.0], (n, 1))
        RzRy = Rz @ Ry
        w_W = (
            da[:, 0:1] * ez
            + da[:, 1:2] * np.einsum("nij,nj->ni", Rz, ey)
            + da[:, 2:3] * np.einsum("nij,nj->ni", RzRy, ex)
        )
        R_W_B = RzRy @ Rx @ R_LEVEL_B
        return np.einsum("nji,nj->ni", R_W_B, w_W)


LAP_S = 12.0  # nominal duration of one ellipse lap [s]
MIN_LOOP_LAP_S = 10.0  # shortest lap in loop mode (keeps yaw rates EuRoC-like) [s]
LOOP_LAPS = 2.2  # loop mode fits this many laps into the moving part


def min_loop_seconds(static_s: float, ramp_s: float) -> float:
    """Shortest sequence [s] for which loop mode revisits the start at least twice."""
    return static_s + 0.5 * ramp_s + LOOP_LAPS * MIN_LOOP_LAP_S


def make_motion(
    rng: np.random.Generator,
    *,
    t0_ns: int,
    seconds: float,
    static_s: float,
    loop: bool,
    center_W: tuple[float, float, float] = (0.0, 0.0, 1.4),
    ramp_s: float = 1.0,
) -> SmoothMotion:
    """A randomised EuRoC-like room flight (0.3-1 m/s, up to ~60 deg/s).

    The horizontal path is an ellipse (semi-axes ~1.6 x 1.1 m) around ``center_W``
    with superimposed wiggles; the heading turns once per ellipse lap (looking
    outwards, slightly ahead), with mild pitch and roll. With ``loop`` every
    frequency is a harmonic of the lap period, chosen so that the path closes
    exactly (same pose) at least twice within ``seconds`` (which must be at
    least :func:`min_loop_seconds`, else ValueError); otherwise the
    frequencies are incommensurate and the path never closes exactly.

    Args:
        rng: the trajectory's random stream.
        t0_ns: trajectory start [ns]; seconds: total duration [s];
        static_s: standstill at the start [s]; ramp_s: speed-up duration [s].
        center_W: (3,) centre of the flight in W [m].
    """
    moving = max(seconds - static_s - 0.5 * ramp_s, 1.0)
    lap = LAP_S
    if loop:
        lap = min(lap, moving / LOOP_LAPS)
        if lap < MIN_LOOP_LAP_S - 1e-9:
            raise ValueError(f"loop mode needs at least {min_loop_seconds(static_s, ramp_s):g} s, got {seconds:g} s")
    scale = min(1.0, lap / 12.0)  # keep speeds EuRoC-like on short loops
    w0 = 2.0 * np.pi / lap
    cx, cy, cz = center_W
    ph0 = rng.uniform(0, 2 * np.pi)
    sgn = 1.0 if rng.uniform() < 0.5 else -1.0
    if loop:
        wx2, wy2, wz, wz2, wyaw, wp, wr = 2 * w0, 3 * w0, 2 * w0, 3 * w0, 3 * w0, 4 * w0, 5 * w0
    else:
        golden = (1 + 5**0.5) / 2
        wx2, wy2, wz, wz2 = golden * w0, np.e * w0, 1.37 * w0, 2.71 * w0
        wyaw, wp, wr = np.pi * w0, 3.9 * w0, 5.3 * w0

    def ph() -> float:
        return float(rng.uniform(0, 2 * np.pi))

    a, b = 1.6 * scale, 1.1 * scale
    # x = cx + a cos(w0 s + ph0) + ..., written as sines: cos(x) = sin(x + pi/2).
    x = SineSeries(cx, 0.0, (a, 0.25 * scale), (w0, wx2), (ph0 + np.pi / 2, ph()))
    y = SineSeries(cy, 0.0, (sgn * b, 0.2 * scale), (w0, wy2), (ph0, ph()))
    z = SineSeries(cz, 0.0, (0.25 * scale, 0.1 * scale), (wz, wz2), (ph(), ph()))
    # Heading follows the lap (one turn per lap), looking outwards and a bit ahead.
    yaw0 = sgn * (ph0 + 0.6)
    yaw = SineSeries(yaw0, sgn * w0, (0.25,), (wyaw,), (ph(),))
    pitch = SineSeries(0.0, 0.0, (0.10,), (wp,), (ph(),))
    roll = SineSeries(0.0, 0.0, (0.08,), (wr,), (ph(),))
    return SmoothMotion(
        t0_ns=int(t0_ns), static_s=float(static_s), ramp_s=float(ramp_s),
        x=x, y=y, z=z, yaw=yaw, pitch=pitch, roll=roll, period_s=lap if loop else None,
    )


class SplineMotion:
    """Smooth interpolation of a sampled body trajectory (semi-real mode).

    Positions: a C2 cubic spline per axis (``scipy.interpolate.CubicSpline``,
    not-a-knot ends); attitude: ``scipy.spatial.transform.RotationSpline``
    (its first derivative is the body angular rate). Same interface as
    :class:`SmoothMotion`; times outside the samples are clamped to the ends.
    """

    period_s = None

    def __init__(self, t_ns: np.ndarray, p_W_B: np.ndarray, R_W_B: np.ndarray) -> None:
        from scipy.interpolate import CubicSpline
        from scipy.spatial.transform import Rotation, RotationSpline

        self.t0_ns = int(t_ns[0])
        self._t_end = float((int(t_ns[-1]) - self.t0_ns) * 1e-9)
        ts = (np.asarray(t_ns, dtype=np.int64) - self.t0_ns).astype(np.float64) * 1e-9
        self._pos = CubicSpline(ts, np.asarray(p_W_B, dtype=np.float64), axis=0)
        self._rot = RotationSpline(ts, Rotation.from_matrix(np.asarray(R_W_B, dtype=np.float64)))

    @classmethod
    def from_trajectory(cls, traj) -> "SplineMotion":
        """From a :class:`vio.types.Trajectory` of the body (N >= 4 poses)."""
        return cls(traj.t_ns, traj.p_W_X, traj.R_W_X)

    def _s(self, t_ns: np.ndarray) -> np.ndarray:
        t_ns = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        return np.clip((t_ns - np.int64(self.t0_ns)).astype(np.float64) * 1e-9, 0.0, self._t_end)

    def position(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) p_W_B [m]."""
        return self._pos(self._s(t_ns))

    def velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) v_W [m/s]."""
        return self._pos(self._s(t_ns), 1)

    def acceleration(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) a_W [m/s^2] (gravity not included)."""
        return self._pos(self._s(t_ns), 2)

    def rotation(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3, 3) R_W_B."""
        return self._rot(self._s(t_ns)).as_matrix().reshape(-1, 3, 3)

    def pose(self, t_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_W_B (N, 3, 3), p_W_B (N, 3) [m])."""
        return self.rotation(t_ns), self.position(t_ns)

    def angular_velocity(self, t_ns: np.ndarray) -> np.ndarray:
        """(N, 3) body angular rate in B [rad/s]."""
        return np.asarray(self._rot(self._s(t_ns), 1)).reshape(-1, 3)
