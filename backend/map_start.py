"""A moving start in a prior map's frame: its settings and the checks of the map poses against the sensors.

The map poses ``T_map_B`` of two or more early keyframes (``vio run --map``: the first frames matched
against the saved map) are trusted only when their relative pose agrees with the stereo-only one
(:func:`map_frame`) and the map's gravity (its z is up) with the IMU's free-gravity estimate
(:func:`gravity_angle_deg`); :class:`vio.backend.moving_init.MovingInitializer` then starts in the map frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np
from scipy.spatial.transform import Rotation

from vio.configtools import require


@dataclass(frozen=True)
class MapStartConfig:
    """Start in a prior map's frame (``backend.moving_init.map_start``; EuRoC defaults).

    Attributes:
        enabled: use the early keyframes' map poses (with ``vio run --map``) to start in the map frame.
        keyframes, min_span_s: fewest keyframes and smallest span [s] of such a start (gravity comes from
            the map, so 3 keyframes leave the velocities and the gyro bias over-determined).
        max_disagreement_m, max_disagreement_deg: largest difference between two map-posed keyframes'
            relative map pose and their stereo-only relative pose [m], [deg].
        max_gravity_deg: largest angle between the map's gravity and the IMU's free-gravity estimate [deg].
        Either check failing: the start without the map (``backend.moving_init``'s own keyframes).
    """

    enabled: bool = True
    keyframes: int = 3
    min_span_s: float = 0.5
    max_disagreement_m: float = 0.05
    max_disagreement_deg: float = 2.0
    max_gravity_deg: float = 5.0

    def __post_init__(self) -> None:
        s = "backend.moving_init.map_start"
        require(s, self, ("keyframes",), lambda v: v >= 3, ">= 3")
        require(s, self, ("min_span_s", "max_disagreement_m", "max_disagreement_deg", "max_gravity_deg"),
                lambda v: v > 0, "> 0")


def map_frame(T_B0_B: list[np.ndarray], T_map_B: dict[int, np.ndarray], cfg: MapStartConfig
              ) -> tuple[np.ndarray | None, float, float]:
    """(T_map_B0 (4, 4) or None, largest disagreement [m], [deg]) of keyframe 0 in the map.

    ``T_B0_B``: (4, 4) stereo-only poses of the keyframes relative to the first; ``T_map_B``: index ->
    (4, 4) map pose of those posed in the map (two or more). None when a pair disagrees beyond ``cfg``.
    """
    dm = ddeg = 0.0
    for a, b in combinations(sorted(T_map_B), 2):  # relative motion: map poses vs stereo only
        D = np.linalg.inv(np.linalg.inv(T_map_B[a]) @ T_map_B[b]) @ np.linalg.inv(T_B0_B[a]) @ T_B0_B[b]
        dm = max(dm, float(np.linalg.norm(D[:3, 3])))
        ddeg = max(ddeg, float(np.degrees(Rotation.from_matrix(D[:3, :3]).magnitude())))
    if dm > cfg.max_disagreement_m or ddeg > cfg.max_disagreement_deg:
        return None, dm, ddeg
    each = [T_map_B[i] @ np.linalg.inv(T_B0_B[i]) for i in sorted(T_map_B)]  # keyframe 0, per map pose
    T = np.eye(4)
    T[:3, :3] = Rotation.from_matrix(np.stack([t[:3, :3] for t in each])).mean().as_matrix()
    T[:3, 3] = np.mean([t[:3, 3] for t in each], axis=0)
    return T, dm, ddeg


def gravity_angle_deg(g_free_B0: np.ndarray, g_map_B0: np.ndarray) -> float:
    """Angle [deg] between two (3,) gravity vectors (the IMU's estimate, the map's) in B0."""
    c = g_free_B0 @ g_map_B0 / (np.linalg.norm(g_free_B0) * np.linalg.norm(g_map_B0))
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
