"""Real sensor streams in the smoother: frames before the IMU initialisation, IMU status and gap episodes.

A moving start (or an IMU that starts after the first image) leaves the frames before
the initialisation without an IMU state. :class:`PreinitOdometry` runs a nested
stereo-only :class:`vio.backend.smoother.Smoother` (the same no-IMU keyframe path that
bridges IMU gaps) on those frames in its own world ``V`` = the first body pose; at the
initialisation their poses become relative to the initialisation frame's body B0,
``T_B0_B = inv(T_V_B0) @ T_V_B``, and in W they are ``T_W_B0 @ T_B0_B`` with keyframe 0's
(smoothed) pose. Frames inside a static initialisation window keep the initial pose.

:class:`StreamLog` keeps each frame's IMU status and the IMU-gap episodes (warned with
their times); also here: the stereo-only initial state and the gap warning texts.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from vio.errors import EstimatorError
from vio.types import FrameObservations, ImuNoise, RectifiedStereoCamera, Trajectory
from vio.warnings import warn

from .config import BackendConfig
from .init import InitialState

# noise model of the (unobserved) bias variables of a stereo-only run: EuRoC's ADIS16448 densities
NOMINAL_NOISE = ImuNoise(1.6968e-4, 1.9393e-5, 2.0e-3, 3.0e-3)


def stereo_only_state(t_ns: int) -> InitialState:
    """The first state without an IMU: the body at the world origin, axes aligned (no gravity), at rest."""
    z = np.zeros(3)
    return InitialState(t_ns=int(t_ns), R_W_B=np.eye(3), p_W=z, v_W=z, bias_acc=z, bias_gyro=z,
                        window_start_ns=int(t_ns), acc_std_m_s2=float("nan"), gyro_norm_rad_s=float("nan"))


def _rel(t_ns: int, t_first_ns: int | None) -> float:
    return (int(t_ns) - int(t_first_ns if t_first_ns is not None else t_ns)) * 1e-9


def gap_text(t_ns: int, t_first_ns: int | None) -> str:
    """Warning for the first frame of an IMU gap at ``t_ns`` [ns]."""
    return (f"backend: IMU gap at +{_rel(t_ns, t_first_ns):.3f} s (t = {int(t_ns)} ns): no IMU factor across it; "
            "bridged with vision (motion-only stereo poses, keyframes joined by a visual link)")


def gap_back_text(gap: dict, t_first_ns: int | None) -> str:
    """Warning for the frame where the IMU is back after ``gap`` (a :class:`StreamLog` gap episode)."""
    dur = (gap["t_end_ns"] - gap["t_start_ns"]) * 1e-9
    return (f"backend: IMU back at +{_rel(gap['t_end_ns'], t_first_ns):.3f} s: a {dur:.3f} s IMU gap was bridged "
            f"with vision ({gap['frames']} frames, {gap['visual_keyframes']} visual keyframes)")


class PreinitOdometry:
    """Stereo-only poses of the frames before the IMU initialisation.

    Args:
        camera: rectified stereo camera.
        cfg: the backend configuration (its stereo-only copy runs the nested smoother).
    """

    def __init__(self, camera: RectifiedStereoCamera, cfg: BackendConfig, max_keyframe_gap_s: float | None = None
                 ) -> None:
        self.camera = camera
        self.cfg = replace(cfg, use_imu=False)
        self.max_keyframe_gap_s = max_keyframe_gap_s
        self._sm = None
        self._failed = False

    def add_frame(self, obs: FrameObservations) -> None:
        """Track one frame before the initialisation (a failure only costs these poses, with a warning)."""
        if self._failed:
            return
        if self._sm is None:
            from .smoother import Smoother  # the smoother owns this object

            self._sm = Smoother(self.camera, None, self.cfg, nested=True, max_keyframe_gap_s=self.max_keyframe_gap_s)
        try:
            self._sm.add_frame(obs)
        except EstimatorError as err:
            warn(f"backend: stereo odometry before the IMU initialisation failed ({err}); the frames before "
                 "the initialisation get no pose", t_ns=obs.t_ns)
            self._sm, self._failed = None, True

    def finish(self, state: InitialState, t_first_ns: int | None) -> Trajectory:
        """Poses ``T_B0_B`` relative to the initialisation frame's body of the frames before the static window of
        ``state`` (all pre-initialisation frames of a moving start): in W they are ``T_W_B0 @ T_B0_B``, which
        follows the smoothed first keyframe. Empty when there are none or the stereo odometry has no pose at
        ``state.t_ns``."""
        sm, self._sm = self._sm, None
        if sm is None or not sm.initialised:
            return Trajectory.empty()
        traj = sm.trajectory()
        hit = np.flatnonzero(traj.t_ns == int(state.t_ns))
        sel = traj.t_ns < int(state.window_start_ns)
        if len(hit) == 0 or not np.any(sel):
            return Trajectory.empty()
        T = traj.matrices()
        out = Trajectory.from_matrices(traj.t_ns[sel], np.linalg.inv(T[hit[0]]) @ T[sel])
        warn(f"backend: the IMU initialised at +{_rel(state.t_ns, t_first_ns):.3f} s; the {len(out)} frames before "
             f"it (from +{_rel(out.t_ns[0], t_first_ns):.3f} s) are posed by stereo odometry and expressed in the "
             "gravity-aligned world", t_ns=state.t_ns)
        return out


class StreamLog:
    """The IMU status of each frame (:data:`vio.backend.framelog.IMU_STATUSES`) and the IMU-gap episodes.

    A gap episode opens at the first frame whose IMU since the last keyframe has a gap and
    closes at the first frame whose IMU factor is whole again; both ends are warned with
    their time. ``t_first_ns`` is the first frame the smoother saw (warnings give times from it).
    """

    def __init__(self, uses_imu: bool) -> None:
        self.status = "uninitialised" if uses_imu else "none"
        self.t_first_ns: int | None = None
        self._counts: dict[str, int] = {}
        self._gaps: list[dict] = []
        self._open: dict | None = None

    def frame(self, t_ns: int) -> None:
        """A new frame arrives (before its status is known)."""
        if self.t_first_ns is None:
            self.t_first_ns = int(t_ns)

    def count(self) -> None:
        """The latest frame is done with :attr:`status`."""
        self._counts[self.status] = self._counts.get(self.status, 0) + 1

    def open_gap(self, t_ns: int) -> None:
        """The frame at ``t_ns`` [ns] is in an IMU gap."""
        self.status = "gap"
        if self._open is None:
            self._open = {"t_start_ns": int(t_ns), "t_end_ns": None, "frames": 0, "visual_keyframes": 0}
            self._gaps.append(self._open)
            warn(gap_text(t_ns, self.t_first_ns), t_ns=t_ns)
        self._open["frames"] += 1

    def visual_keyframe(self) -> None:
        """The frame of the open gap became a keyframe joined by vision."""
        if self._open is not None:
            self._open["visual_keyframes"] += 1

    def imu_ok(self, t_ns: int) -> None:
        """The frame at ``t_ns`` [ns] is IMU-propagated (closes an open gap)."""
        self.status = "ok"
        if self._open is not None:
            g, self._open = self._open, None
            g["t_end_ns"] = int(t_ns)
            warn(gap_back_text(g, self.t_first_ns), t_ns=t_ns)

    def stats(self, statuses: tuple[str, ...]) -> dict:
        """Frames per status and the gap episodes (``t_end_ns`` None: the IMU never came back)."""
        return {"imu_status_frames": {s: self._counts.get(s, 0) for s in statuses},
                "imu_gaps": [dict(g) for g in self._gaps]}
