"""The whole effective configuration of a run: one frozen dataclass per module.

Defaults are EuRoC values. ``load_config(path)`` overrides them from a YAML
file; unknown keys and wrong types fail with one line naming the key
(``ConfigError``). ``dump_config`` writes the full effective configuration,
derived from the dataclasses, so each parameter is declared in exactly one
place (beside its module's code).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import yaml

from vio.backend.config import BackendConfig
from vio.backend.posegraph import PoseGraphConfig
from vio.configtools import from_mapping, read_yaml, require, to_mapping
from vio.errors import ConfigError
from vio.frontend.config import FrontendConfig
from vio.frontend.loop import LoopConfig
from vio.dense.config import DenseConfig
from vio.health import HealthLimits
from vio.loopbounds import LoopBoundsConfig
from vio.recovery import RecoveryConfig


@dataclass(frozen=True)
class VioConfig:
    """Configuration of :class:`vio.pipeline.Pipeline`.

    Attributes:
        frontend: OpenCV tracking parameters.
        backend: GTSAM smoother parameters (calibration itself comes from the dataset).
        loop: loop-closure detection and verification (``vio.frontend.loop``).
        posegraph: global pose graph optimised when a loop is accepted (``vio.backend.posegraph``).
        health: when a run counts as degraded or untrusted (``vio.health``).
        dense: dense stereo depth, TSDF fusion and occupancy of ``vio map`` / ``vio run --dense`` (``vio.dense``).
        recovery: long tracking losses and resets: relocalisation, separate segments (``vio.recovery``).
        loop_bounds: redundant-keyframe culling of the place database and the online pose graph's window
            (``vio.loopbounds``): loop closure's memory and time per keyframe stay bounded on long runs.
        seed: seed of every random stream (RANSAC is seeded through OpenCV's RNG).
        threads: CPU threads a run may use: 1 keeps everything in the main thread (one-core timings);
            2 or more decode the next frames in a worker thread; 0: 2 where the machine has two cores or
            more, else 1. OpenCV's own parallel loops stay at one thread, so the trajectory is the same
            for every value.
        timeline_every_s: data time between two samples of ``stats["timeline"]`` (RSS, time per
            frame; ``vio.timeline``) [s]; 0: no timeline.
    """

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    backend: BackendConfig = field(default_factory=BackendConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    posegraph: PoseGraphConfig = field(default_factory=PoseGraphConfig)
    health: HealthLimits = field(default_factory=HealthLimits)
    dense: DenseConfig = field(default_factory=DenseConfig)
    recovery: RecoveryConfig = field(default_factory=RecoveryConfig)
    loop_bounds: LoopBoundsConfig = field(default_factory=LoopBoundsConfig)
    seed: int = 0
    threads: int = 0
    timeline_every_s: float = 10.0

    def __post_init__(self) -> None:
        require("", self, ("threads", "timeline_every_s"), lambda v: v >= 0, ">= 0")

    def effective_threads(self) -> int:
        """The thread count ``threads`` resolves to on this machine."""
        import os

        return self.threads or (2 if (os.cpu_count() or 1) >= 2 else 1)


def load_config(path: str | Path | None) -> VioConfig:
    """Defaults overridden by the YAML file at ``path`` (None: defaults)."""
    if path is None:
        return VioConfig()
    path = Path(path)
    data = read_yaml(path, "config")
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    try:
        cfg = from_mapping(VioConfig, data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from err
    return cfg  # every section checked its ranges when it was built


def dump_config(cfg: VioConfig) -> str:
    """The full effective configuration as YAML text."""
    return "# vio effective configuration (all keys; units in the key names)\n" + yaml.safe_dump(
        to_mapping(cfg), sort_keys=False
    )
