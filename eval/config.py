"""Configuration of the evaluation (``vio eval``): typed, frozen, EuRoC defaults.

Every mode is an ``Enum``; :func:`vio.configtools.from_mapping` fills
:class:`EvalConfig` from a YAML mapping (unknown keys are fatal).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from vio.errors import ConfigError


class Alignment(enum.Enum):
    """How the estimate is aligned to the ground truth before ATE/RPE."""

    SE3 = "se3"  #: Umeyama rotation + translation (evo ``-a``)
    SIM3 = "sim3"  #: Umeyama rotation + translation + scale (evo ``-as``)
    POSYAW = "posyaw"  #: 4-DoF: yaw about world z + translation (VIO, gravity observable)
    NONE = "none"  #: no alignment


class DeltaUnit(enum.Enum):
    """Unit of an RPE pair distance (``--delta-unit``)."""

    FRAMES = "f"  #: index distance in matched poses
    METRES = "m"  #: travelled path length [m]
    SECONDS = "s"  #: elapsed time [s]


@dataclass(frozen=True)
class RpeSpec:
    """One RPE evaluation: pairs ``delta`` apart (in ``unit``), consecutive or all pairs."""

    delta: float = 1.0
    unit: DeltaUnit = DeltaUnit.METRES
    all_pairs: bool = False

    def __post_init__(self) -> None:
        if not self.delta > 0:
            raise ConfigError(f"rpe.delta: must be > 0, got {self.delta}")
        if self.unit is DeltaUnit.FRAMES and float(self.delta) != int(self.delta):
            raise ConfigError(f"rpe.delta: must be an integer for unit 'f', got {self.delta}")

    @property
    def label(self) -> str:
        unit = {DeltaUnit.FRAMES: "frames", DeltaUnit.METRES: "m", DeltaUnit.SECONDS: "s"}[self.unit]
        delta = int(self.delta) if self.unit is DeltaUnit.FRAMES else self.delta
        return f"{delta:g} {unit}" + (" (all pairs)" if self.all_pairs else "")


EUROC_SEGMENTS_M: tuple[float, ...] = (7.0, 14.0, 21.0, 28.0, 35.0)
"""Default sub-trajectory lengths [m] (the EuRoC convention of OpenVINS' ov_eval)."""

RPG_SEGMENTS_PCT: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0)
"""Sub-trajectory lengths in % of the ground-truth path length (rpg_trajectory_evaluation)."""


@dataclass(frozen=True)
class EvalConfig:
    """Everything that changes an evaluation number (all echoed in ``report.json``).

    Attributes:
        align: alignment of the estimate onto the ground truth (default 4-DoF posyaw for VIO).
        align_first_s: align on the matched poses of the first ``align_first_s`` seconds only (None: all).
        t_max_diff_s: association tolerance [s] (evo ``--t_max_diff``).
        t_offset_s: added to the estimate's timestamps before association [s] (evo ``--t_offset``).
        rpe: the RPE evaluations to run.
        rel_delta_tol: relative tolerance of all-pairs RPE in metres/seconds (evo ``rel_delta_tol``).
        pairs_from_reference: choose RPE pairs on the ground truth (True) or on the aligned estimate
            (False, evo's default without ``--pairs_from_reference``).
        segments_m: rpg-style sub-trajectory lengths [m].
        segments_pct: if set, lengths in % of the ground-truth path length instead of ``segments_m``.
        segment_tol: a segment end is accepted within ``segment_tol * length`` of the wanted length
            (rpg's ``max_dist_diff`` = 0.2 L).
        min_pairs: fewer matched poses is an error.
        min_match_ratio: a warning below this share of the shorter trajectory matched.
    """

    align: Alignment = Alignment.POSYAW
    align_first_s: float | None = None
    t_max_diff_s: float = 0.01
    t_offset_s: float = 0.0
    rpe: tuple[RpeSpec, ...] = field(
        default_factory=lambda: (RpeSpec(1.0, DeltaUnit.METRES), RpeSpec(1.0, DeltaUnit.SECONDS))
    )
    rel_delta_tol: float = 0.1
    pairs_from_reference: bool = True
    segments_m: tuple[float, ...] = EUROC_SEGMENTS_M
    segments_pct: tuple[float, ...] | None = None
    segment_tol: float = 0.2
    min_pairs: int = 3
    min_match_ratio: float = 0.5

    def __post_init__(self) -> None:
        if not self.t_max_diff_s >= 0:
            raise ConfigError(f"eval.t_max_diff_s: must be >= 0, got {self.t_max_diff_s}")
        if self.align_first_s is not None and not self.align_first_s >= 0:
            raise ConfigError(f"eval.align_first_s: must be >= 0, got {self.align_first_s}")
        if any(not s > 0 for s in self.segments_m):
            raise ConfigError(f"eval.segments_m: lengths must be > 0, got {list(self.segments_m)}")
        if self.segments_pct is not None and any(not 0 < p <= 100 for p in self.segments_pct):
            raise ConfigError(f"eval.segments_pct: must be in (0, 100], got {list(self.segments_pct)}")
        if not 0 <= self.rel_delta_tol:
            raise ConfigError(f"eval.rel_delta_tol: must be >= 0, got {self.rel_delta_tol}")
        if self.min_pairs < 3:
            raise ConfigError(f"eval.min_pairs: must be >= 3, got {self.min_pairs}")
