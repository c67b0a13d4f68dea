"""Bounds on loop closure's memory and time per keyframe over long runs: redundant-keyframe culling.

A run that keeps revisiting the same places would otherwise add every keyframe to the place
database (ORB descriptors, stereo points, bag of words: tens of kB each) and make every later
query, and every online pose-graph solve, larger. ORB-SLAM's answer is kept here at keyframe
level: a keyframe whose place is already covered by a kept keyframe is dropped from the place
database (its pose-graph node stays: the pose graph is built from the odometry keyframes), so the
database grows with the area explored, not with the time flown. A keyframe is redundant when

* its own query verified a match (PnP both ways, :class:`~vio.frontend.loop.LoopDetector`) to a kept
  keyframe: appearance and geometry both say it sees that place, or
* it follows an accepted loop by at most ``cull_after_loop_kf`` keyframes (the detector does not
  query those) and a kept keyframe is within ``cull_max_distance_m`` and ``cull_max_angle_deg`` of
  it. Its pose is placed through the loop: the match keyframe's pose composed with the loop
  transform and the odometry of the few keyframes since the loop's query, so the drift of the
  odometry since the match does not enter; the kept keyframes' poses are the loop-corrected ones
  of when they were kept (a kept keyframe hardly moves afterwards: its place was new then).

The online pose graph's bound (``posegraph_window_kf``, :func:`vio.backend.posegraph.optimize_window`)
is configured here too. Frames: ``B`` body (IMU); odometry poses ``T_odom_B`` (4, 4) [m].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from vio.configtools import require
from vio.frontend.loop import LoopResult
from vio.geometry import rotation_angle_rad
from vio.types import KeyframeState, LoopConstraint


@dataclass(frozen=True)
class LoopBoundsConfig:
    """Keyframe culling of the place database and the online pose graph's window.

    Attributes:
        cull_keyframes: drop redundant keyframes from the place database (the saved map keeps the others).
        cull_after_loop_kf: keyframes after an accepted loop tested by pose against the kept keyframes.
        cull_max_distance_m: a keyframe closer than this [m] to a kept one (and within the angle) is redundant.
        cull_max_angle_deg: ... and whose orientation differs by less than this [deg].
        posegraph_window_kf: the online pose graph optimises the last this many keyframes, older ones
            stay at their last optimised poses (0: all keyframes at every solve); the final graph of
            the run always takes all.
    """

    cull_keyframes: bool = True
    cull_after_loop_kf: int = 4
    cull_max_distance_m: float = 0.15
    cull_max_angle_deg: float = 10.0
    posegraph_window_kf: int = 150

    def __post_init__(self) -> None:
        s = "loop_bounds"
        require(s, self, ("cull_after_loop_kf", "posegraph_window_kf"), lambda v: v >= 0, ">= 0")
        require(s, self, ("cull_max_distance_m", "cull_max_angle_deg"), lambda v: v > 0, "> 0")


class KeyframeCuller:
    """Decides, per processed keyframe, whether the place database keeps it (see the module docstring).

    Call :meth:`decide` once per keyframe, in keyframe order, with its detection result.
    """

    def __init__(self, cfg: LoopBoundsConfig | None = None) -> None:
        self.cfg = cfg or LoopBoundsConfig()
        self._kept: dict[int, np.ndarray | None] = {}  # kept keyframe -> its (4, 4) map pose (None: not yet)
        self._unposed: list[tuple[int, np.ndarray]] = []  # kept keyframes and the correction when kept
        self._loop: LoopConstraint | None = None  # the last accepted loop of this run
        self.culled_verified = 0
        self.culled_pose = 0

    @property
    def kept(self) -> int:
        """Keyframes the place database keeps."""
        return len(self._kept)

    def decide(self, kf: int, res: LoopResult, keyframe_poses: Callable[[], list[KeyframeState]] | None,
               T_map_odom: np.ndarray | None = None) -> bool:
        """True: drop keyframe ``kf`` from the place database.

        ``keyframe_poses`` returns the odometry keyframe states (all keyframes, index order); it is
        called only for keyframes that follow an accepted loop (None: those are kept), which is also
        when the kept keyframes' map poses (``T_map_odom`` (4, 4) of when they were kept, default
        identity, times their odometry pose) are filled in: no call per kept keyframe.
        """
        cull = False
        if self.cfg.cull_keyframes:
            if res.verified is not None and res.verified[0] in self._kept:
                cull = True
                self.culled_verified += 1
            elif (self._loop is not None and keyframe_poses is not None
                  and 0 < kf - self._loop.query_kf <= self.cfg.cull_after_loop_kf
                  and self._covered(kf, self._loop, keyframe_poses)):
                cull = True
                self.culled_pose += 1
        if res.loop is not None:
            self._loop = res.loop
        if not cull:
            self._kept[kf] = None
            self._unposed.append((kf, np.eye(4) if T_map_odom is None else np.array(T_map_odom, np.float64)))
        return cull

    def _covered(self, kf: int, lc: LoopConstraint, keyframe_poses: Callable[[], list[KeyframeState]]) -> bool:
        """A kept keyframe is within the distance and angle of keyframe ``kf`` placed through loop ``lc``."""
        states = keyframe_poses()
        later = []
        for j, C in self._unposed:
            if j < len(states):
                self._kept[j] = C @ states[j].T_W_B
            else:
                later.append((j, C))
        self._unposed = later
        T_map_m = self._kept.get(lc.match_kf)
        if T_map_m is None or kf >= len(states) or lc.query_kf >= len(states):
            return False
        T_map_k = T_map_m @ lc.T_match_query @ np.linalg.inv(states[lc.query_kf].T_W_B) @ states[kf].T_W_B
        T = np.stack([v for v in self._kept.values() if v is not None])
        near = np.flatnonzero(np.linalg.norm(T[:, :3, 3] - T_map_k[:3, 3], axis=1) <= self.cfg.cull_max_distance_m)
        return any(np.degrees(rotation_angle_rad(T[j, :3, :3].T @ T_map_k[:3, :3])) <= self.cfg.cull_max_angle_deg
                   for j in near)

    def stats(self) -> dict:
        """``stats.json`` entries: keyframes kept in the place database and culled (by which test)."""
        return {"enabled": self.cfg.cull_keyframes, "kept": self.kept, "culled_verified": self.culled_verified,
                "culled_pose": self.culled_pose, "posegraph_window_kf": self.cfg.posegraph_window_kf}
