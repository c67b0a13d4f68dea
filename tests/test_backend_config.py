"""Backend configuration: one validation style (ConfigError naming the dotted key), the knobs that
replaced literals take effect, and ``vio config`` prints them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vio.backend.config import (
    BackendConfig,
    ImuConfig,
    MovingInitConfig,
    PoseGraphConfig,
    PriorConfig,
    RobustMode,
    StaticInitConfig,
    VisualConfig,
    ZuptConfig,
)
from vio.backend.posegraph import optimize_pose_graph
from vio.config import VioConfig, dump_config, load_config
from vio.errors import ConfigError
from vio.types import LoopConstraint

BAD = [
    (ImuConfig, "gyro_noise_inflation", 0.0, "backend.imu.gyro_noise_inflation"),
    (StaticInitConfig, "average_s", 0.9, "backend.init.average_s"),
    (MovingInitConfig, "max_row_diff_px", -1.0, "backend.moving_init.max_row_diff_px"),
    (MovingInitConfig, "keyframes", 1, "backend.moving_init.keyframes"),
    (ZuptConfig, "vel_sigma_m_s", 0.0, "backend.zupt.vel_sigma_m_s"),
    (PriorConfig, "reset_inflation", float("nan"), "backend.prior.reset_inflation"),
    (VisualConfig, "removed_prior_sigma_m", 0.0, "backend.visual.removed_prior_sigma_m"),
    (VisualConfig, "outlier_min_depth_m", -0.1, "backend.visual.outlier_min_depth_m"),
    (BackendConfig, "relinearize_skip", 0, "backend.relinearize_skip"),
    (PoseGraphConfig, "default_loop_trans_var_m2", 0.0, "posegraph.default_loop_trans_var_m2"),
    (PoseGraphConfig, "inlier_probability", 1.0, "posegraph.inlier_probability"),
]


@pytest.mark.parametrize("cls, key, value, dotted", BAD, ids=[b[3] for b in BAD])
def test_every_backend_section_rejects_a_bad_value_naming_the_key(cls, key, value, dotted):
    cls()  # the defaults are valid
    with pytest.raises(ConfigError, match=rf"^{dotted}: "):
        cls(**{key: value})
    with pytest.raises(ConfigError, match=dotted):  # replace() cannot bypass the check either
        dataclasses.replace(cls(), **{key: value})


def test_a_bad_value_in_a_yaml_file_names_the_file_and_the_key(tmp_path):
    path = tmp_path / "cfg.yaml"
    path.write_text("backend:\n  visual:\n    removed_prior_sigma_m: -1\n")
    with pytest.raises(ConfigError, match=r"cfg.yaml.*backend.visual.removed_prior_sigma_m"):
        load_config(path)
    path.write_text("posegraph:\n  default_loop_rot_var_rad2: 0.5\nbackend:\n  moving_init:\n    max_row_diff_px: 1.5\n")
    cfg = load_config(path)
    assert cfg.posegraph.default_loop_rot_var_rad2 == 0.5 and cfg.backend.moving_init.max_row_diff_px == 1.5


def test_vio_config_prints_the_new_knobs():
    text = dump_config(VioConfig())
    for key in ("outlier_min_depth_m: 0.05", "removed_prior_sigma_m: 1.0", "max_row_diff_px: 2.0",
                "default_loop_rot_var_rad2: 0.0001", "default_loop_trans_var_m2: 0.001"):
        assert key in text


def test_the_default_loop_covariance_weighs_a_loop_without_one():
    """Drifted odometry along x; a loop says keyframe 9 is back at keyframe 0. Its default
    covariance decides how far the graph moves."""
    n = 10
    odom = np.repeat(np.eye(4)[None], n, axis=0)
    odom[:, 0, 3] = 0.01 * np.arange(n)  # 9 cm drift
    loop = LoopConstraint(query_kf=n - 1, match_kf=0, T_match_query=np.eye(4), num_inliers=50, score=1.0)

    def end_error(cfg: PoseGraphConfig) -> float:
        res = optimize_pose_graph(odom, [loop], cfg)
        return float(np.linalg.norm(res.T_map_B[-1][:3, 3]))

    tight = end_error(PoseGraphConfig(robust=RobustMode.NONE, default_loop_rot_var_rad2=1e-8,
                                      default_loop_trans_var_m2=1e-8))
    loose = end_error(PoseGraphConfig(robust=RobustMode.NONE, default_loop_rot_var_rad2=1e4,
                                      default_loop_trans_var_m2=1e4))
    assert tight < 0.01 < 0.08 < loose
