"""The backend on real streams, exact inputs: an IMU gap bridged by vision, stereo only, the gap rule itself."""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from backend_scenario import EUROC_NOISE, make_scenario, pose_errors  # noqa: E402

from vio.backend.config import BackendConfig, ImuConfig, VisualLinkConfig, ZuptConfig  # noqa: E402
from vio.backend.framelog import FrameLog  # noqa: E402
from vio.backend.imu import make_preintegration_params  # noqa: E402
from vio.backend.smoother import Smoother  # noqa: E402
from vio.backend.visual_link import link_factors  # noqa: E402
from vio.datasets.imu_stream import imu_between  # noqa: E402
from vio.types import ImuBatch  # noqa: E402

CFG = BackendConfig(zupt=ZuptConfig(enabled=False))
GAP_S = (4.0, 4.3)  # IMU removed in this span [s from the first frame]


@pytest.fixture(scope="module")
def exact():
    return make_scenario(seconds=7.0)


def _without_gap(sc) -> ImuBatch:
    t = sc.imu.t_ns
    rel = (t - sc.frame_t_ns[0]) * 1e-9
    keep = ~((rel >= GAP_S[0]) & (rel <= GAP_S[1]))
    return ImuBatch(t[keep], sc.imu.gyro_rad_s[keep], sc.imu.acc_m_s2[keep])


def _feed(sm: Smoother, sc, imu: ImuBatch | None) -> list:
    out = []
    for i, obs in enumerate(sc.obs):
        if imu is not None and i > 0:
            batch = imu_between(imu, int(sc.frame_t_ns[i - 1]), int(sc.frame_t_ns[i]), 25e6)
            if batch is not None:
                sm.add_imu(batch)
        elif imu is not None:
            sm.add_imu(ImuBatch(imu.t_ns[:1], imu.gyro_rad_s[:1], imu.acc_m_s2[:1]))
        out.append(sm.add_frame(obs))
    return out


def test_an_imu_gap_is_bridged_by_vision_without_integrating_across_it(exact) -> None:
    imu = _without_gap(exact)
    assert int(np.diff(imu.t_ns).max()) > 250_000_000  # the gap is there
    sm = Smoother(exact.camera, EUROC_NOISE, CFG)
    online = _feed(sm, exact, imu)
    st = sm.stats()
    assert st["resets"] == 0
    assert st["imu_status_frames"]["gap"] >= 5
    (gap,) = st["imu_gaps"]
    assert (gap["t_start_ns"] - exact.frame_t_ns[0]) * 1e-9 == pytest.approx(GAP_S[0], abs=0.06)
    assert gap["t_end_ns"] is not None and gap["visual_keyframes"] >= 1
    assert [o.imu_status for o in online if o is not None].count("gap") == st["imu_status_frames"]["gap"]
    tr = sm.trajectory()
    dp, ang = pose_errors(tr.t_ns, tr.matrices(), exact)
    assert len(tr) == len(exact.obs)
    assert dp.max() < 1e-3 and ang.max() < 0.02, (dp.max(), ang.max())


def test_holding_the_last_sample_across_the_gap_would_be_visibly_wrong(exact) -> None:
    """The negative control: with the gap rule off, the same input integrates across the gap and is worse."""
    sm = Smoother(exact.camera, EUROC_NOISE, BackendConfig(zupt=ZuptConfig(enabled=False), imu_gap_s=10.0))
    _feed(sm, exact, _without_gap(exact))
    assert sm.stats()["imu_status_frames"]["gap"] == 0
    tr = sm.trajectory()
    dp, _ = pose_errors(tr.t_ns, tr.matrices(), exact)
    assert dp.max() > 3e-3, dp.max()


def test_stereo_only_poses_every_frame_in_the_first_body_frame(exact) -> None:
    sm = Smoother(exact.camera, None, CFG)
    online = _feed(sm, exact, None)
    assert all(o is not None and o.imu_status == "none" for o in online)
    st = sm.stats()
    assert st["imu_mode"] == "stereo-only" and st["resets"] == 0
    tr = sm.trajectory()
    np.testing.assert_allclose(tr.matrices()[0], np.eye(4), atol=1e-6)  # world = the first body pose
    dp, ang = pose_errors(tr.t_ns, tr.matrices(), exact)
    assert dp.max() < 1e-3 and ang.max() < 0.02, (dp.max(), ang.max())


def test_a_hole_longer_than_the_gap_breaks_the_preintegration_until_the_next_keyframe() -> None:
    params = make_preintegration_params(EUROC_NOISE, ImuConfig())
    log = FrameLog(params, gap_ns=25_000_000)
    log.restart(gtsam.imuBias.ConstantBias(), 0)
    t = np.arange(0, 50_000_001, 5_000_000, dtype=np.int64)
    log.add_imu(ImuBatch(t, np.zeros((len(t), 3)), np.tile([0.0, 0.0, 9.81], (len(t), 1))))
    log.extend_to(50_000_000)
    assert not log.broken and log.frame_imu_ok
    log.record(50_000_000, 0, is_keyframe=False)
    log.extend_to(100_000_000)  # no IMU for 50 ms
    assert log.broken and not log.frame_imu_ok
    log.restart(gtsam.imuBias.ConstantBias(), 100_000_000)
    assert not log.broken


def test_the_bias_link_grows_with_the_random_walk_over_the_link() -> None:
    params = make_preintegration_params(EUROC_NOISE, ImuConfig())
    fs = link_factors(1, 0.36, np.eye(4), np.eye(4), params, VisualLinkConfig())
    sig = fs[2].noiseModel().sigmas()
    np.testing.assert_allclose(sig[:3], EUROC_NOISE.acc_random_walk * np.sqrt(0.36))
    np.testing.assert_allclose(sig[3:], EUROC_NOISE.gyro_random_walk * np.sqrt(0.36))
