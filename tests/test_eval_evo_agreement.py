"""Our ATE/RPE equal evo's (test-only oracle) on every shared reference pair, to 1e-6 relative.

Both sides read the files with their own readers and associate with their own
code; the matched counts must agree too.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

evo_fi = pytest.importorskip("evo.tools.file_interface")
from evo import main_ape, main_rpe  # noqa: E402
from evo.core import geometry, metrics, sync  # noqa: E402

from vio.datasets.trajectory_io import read_trajectory  # noqa: E402
from vio.eval.align import umeyama  # noqa: E402
from vio.eval.config import Alignment, DeltaUnit, EvalConfig, RpeSpec  # noqa: E402
from vio.eval.evaluate import evaluate  # noqa: E402
from vio.eval.metrics import stats  # noqa: E402

REL = 1e-6
KEYS = ("rmse", "mean", "median", "std", "min", "max")

# name -> (gt file, its evo reader, est file, its evo reader)
PAIRS = {
    "V1_01_openvins": ("V1_01_groundtruth_tum.txt", "tum", "V1_01_openvins_tum.txt", "tum"),
    "V1_02_euroc_csv": ("V1_02_groundtruth_euroc.csv", "euroc", "V1_02_estimate_tum.txt", "tum"),
    "fr1_xyz": ("fr1_xyz_groundtruth_tum.txt", "tum", "fr1_xyz_rgbdslam_tum.txt", "tum"),
    "kitti00_orb": ("kitti00_groundtruth.txt", "kitti", "kitti00_orb.txt", "kitti"),
}

# per pair: RPE specs that stay fast in evo (all-pairs loops are Python there)
SPECS = {
    "V1_01_openvins": [RpeSpec(1, DeltaUnit.FRAMES), RpeSpec(1.0, DeltaUnit.METRES),
                       RpeSpec(1.0, DeltaUnit.METRES, True), RpeSpec(10, DeltaUnit.FRAMES, True)],
    "V1_02_euroc_csv": [RpeSpec(1, DeltaUnit.FRAMES), RpeSpec(0.5, DeltaUnit.METRES),
                        RpeSpec(0.5, DeltaUnit.METRES, True)],
    "fr1_xyz": [RpeSpec(1, DeltaUnit.FRAMES), RpeSpec(0.1, DeltaUnit.METRES),
                RpeSpec(0.2, DeltaUnit.METRES, True), RpeSpec(5, DeltaUnit.FRAMES, True)],
    "kitti00_orb": [RpeSpec(10, DeltaUnit.FRAMES), RpeSpec(100.0, DeltaUnit.METRES),
                    RpeSpec(50.0, DeltaUnit.METRES, True)],
}


def _evo_read(path: Path, kind: str):
    if kind == "tum":
        return evo_fi.read_tum_trajectory_file(str(path))
    if kind == "euroc":
        return evo_fi.read_euroc_csv_trajectory(str(path))
    return evo_fi.read_kitti_poses_file(str(path))


# The long pairs (V1_01: 2.9k poses, KITTI 00: 4.5k) take evo's Python all-pairs loops many seconds;
# the two short pairs exercise every code path in the fast set.
LONG_PAIRS = {"V1_01_openvins", "kitti00_orb"}


@pytest.fixture(scope="module", params=[pytest.param(n, marks=pytest.mark.slow) if n in LONG_PAIRS else n
                                        for n in sorted(PAIRS)])
def loaded(request, shared_data):
    name = request.param
    gt_name, gt_kind, est_name, est_kind = PAIRS[name]
    d = shared_data / "reference_trajectories"
    gt, est = read_trajectory(d / gt_name), read_trajectory(d / est_name)
    ref_e, est_e = _evo_read(d / gt_name, gt_kind), _evo_read(d / est_name, est_kind)
    for traj in (ref_e, est_e):
        # Our readers drop rows repeating the previous stamp (V1_02's estimate has 4);
        # evo keeps and double-counts them. Compare on the same poses.
        if hasattr(traj, "timestamps"):
            keep = np.concatenate(([True], np.diff(traj.timestamps) != 0))
            traj.reduce_to_ids(np.flatnonzero(keep))
    if est_kind != "kitti":
        ref_e, est_e = sync.associate_trajectories(ref_e, est_e, max_diff=0.01)
    return name, gt, est, ref_e, est_e


def _close(ours: dict, theirs: dict, what: str) -> None:
    for k in KEYS:
        a, b = ours[k], float(theirs[k])
        assert abs(a - b) <= REL * max(abs(b), 1e-12), f"{what} {k}: ours {a!r} evo {b!r}"


def _config(align: Alignment, specs, pairs_from_reference=True) -> EvalConfig:
    return EvalConfig(align=align, rpe=tuple(specs), pairs_from_reference=pairs_from_reference, segments_m=(1.0,))


@pytest.mark.parametrize("align", [Alignment.SE3, Alignment.SIM3])
def test_ate_translation_and_rotation_equal_evo_ape(loaded, align):
    name, gt, est, ref_e, est_e = loaded
    res = evaluate(gt, est, _config(align, []))
    assert res.association.pairs == ref_e.num_poses
    scale = align is Alignment.SIM3
    for relation, ours in [(metrics.PoseRelation.translation_part, res.ate_stats()),
                           (metrics.PoseRelation.rotation_angle_deg, res.ate_rot_stats())]:
        ev = main_ape.ape(copy.deepcopy(ref_e), copy.deepcopy(est_e), relation, align=True, correct_scale=scale)
        _close(ours, ev.stats, f"{name} {align.value} {relation.value}")


@pytest.mark.parametrize(
    "align, pairs_from_reference", [(Alignment.SE3, True), (Alignment.SE3, False), (Alignment.SIM3, True)]
)
def test_rpe_equals_evo_rpe_for_frames_and_metres_consecutive_and_all_pairs(loaded, align, pairs_from_reference):
    name, gt, est, ref_e, est_e = loaded
    specs = SPECS[name]
    res = evaluate(gt, est, _config(align, specs, pairs_from_reference))
    unit = {DeltaUnit.FRAMES: metrics.Unit.frames, DeltaUnit.METRES: metrics.Unit.meters}
    for r in res.rpe:
        s = r.spec
        for relation, errs in [(metrics.PoseRelation.translation_part, r.trans_m),
                               (metrics.PoseRelation.rotation_angle_deg, r.rot_deg)]:
            ev = main_rpe.rpe(copy.deepcopy(ref_e), copy.deepcopy(est_e), relation, delta=s.delta,
                              delta_unit=unit[s.unit], all_pairs=s.all_pairs, align=True,
                              correct_scale=align is Alignment.SIM3, pairs_from_reference=pairs_from_reference)
            assert len(errs) == len(ev.np_arrays["error_array"]), f"{name} {s.label}: pair counts differ"
            _close(stats(errs), ev.stats, f"{name} {align.value} {s.label} {relation.value}")


@pytest.mark.parametrize("with_scale", [False, True])
def test_umeyama_parameters_equal_evo_to_1e9(loaded, with_scale):
    name, gt, est, ref_e, est_e = loaded
    r_e, t_e, s_e = geometry.umeyama_alignment(est_e.positions_xyz.T, ref_e.positions_xyz.T, with_scale)
    r, t, s = umeyama(est_e.positions_xyz, ref_e.positions_xyz, with_scale)
    np.testing.assert_allclose(r, r_e, rtol=0, atol=1e-9)
    np.testing.assert_allclose(t, t_e, rtol=0, atol=1e-9)
    assert abs(s - s_e) <= 1e-9


def test_the_v1_01_openvins_evo_numbers_are_reproduced(shared_data):
    d = shared_data / "reference_trajectories"
    gt = read_trajectory(d / "V1_01_groundtruth_tum.txt")
    est = read_trajectory(d / "V1_01_openvins_tum.txt")
    se3 = evaluate(gt, est, _config(Alignment.SE3, []))
    sim3 = evaluate(gt, est, _config(Alignment.SIM3, []))
    # evo_ape tum V1_01_groundtruth_tum.txt V1_01_openvins_tum.txt -a / -as (evo 1.38.1)
    assert se3.ate_stats()["rmse"] == pytest.approx(0.052101961085978, rel=1e-9)
    assert sim3.ate_stats()["rmse"] == pytest.approx(0.051552790122478, rel=1e-9)
