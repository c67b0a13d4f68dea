"""`vio eval` and `vio compare` end to end: report shape, files, and one-line errors on bad input."""

from __future__ import annotations

import base64
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from vio.cli import main

KEYS = {"rmse", "mean", "median", "std", "min", "max"}


@pytest.fixture(scope="module")
def refs(shared_data) -> Path:
    return shared_data / "reference_trajectories"


@pytest.fixture()
def small(tmp_path, refs) -> tuple[Path, Path]:
    """The first 400 poses of V1_01 ground truth and OpenVINS (keeps each CLI run quick)."""
    gt = tmp_path / "gt.txt"
    est = tmp_path / "est.txt"
    gt.write_text("".join((refs / "V1_01_groundtruth_tum.txt").read_text().splitlines(True)[:420]))
    est.write_text("".join((refs / "V1_01_openvins_tum.txt").read_text().splitlines(True)[:300]))
    return gt, est


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    errors = [line for line in err if "error:" in line]
    assert len(errors) == 1, err
    assert "Traceback" not in "\n".join(err)
    return errors[0]


def test_vio_eval_writes_a_report_with_the_evo_numbers_and_every_documented_key(tmp_path, refs, capsys):
    out = tmp_path / "rep"
    rc = main(["eval", "--gt", str(refs / "V1_01_groundtruth_tum.txt"), "--est", str(refs / "V1_01_openvins_tum.txt"),
               "--align", "se3", "--delta", "1", "--delta-unit", "m", "--out", str(out)])
    assert rc == 0
    stdout = capsys.readouterr().out
    assert "ATE translation" in stdout and "0.0521" in stdout
    rep = json.loads((out / "report.json").read_text())
    assert rep["align"] == "se3" and rep["pairs"] == 2760
    assert set(rep["ate"]) == KEYS and set(rep["ate_rot_deg"]) == KEYS
    assert rep["ate"]["rmse"] == pytest.approx(0.052101961085978, rel=1e-9)
    (r,) = rep["rpe"]
    assert (r["delta"], r["unit"], r["all_pairs"]) == (1.0, "m", False)
    assert set(r["trans"]) == KEYS and set(r["rot_deg"]) == KEYS
    assert [s["length_m"] for s in rep["segments"]] == [7.0, 14.0, 21.0, 28.0, 35.0]
    for s in rep["segments"]:
        assert {"trans_m", "trans_pct", "rot_deg_per_m"} <= set(s) and set(s["trans_pct"]) == KEYS
    a = rep["alignment"]
    assert np.asarray(a["rotation"]).shape == (3, 3) and len(a["translation_m"]) == 3 and a["scale"] == 1.0
    s = rep["association"]
    assert (s["matched"], s["gt_total"], s["est_total"], s["t_max_diff_s"]) == (2760, 2895, 2776, 0.01)
    assert len(s["gt_time_range_s"]) == 2 and len(s["est_time_range_s"]) == 2
    assert {"vio", "numpy", "scipy", "matplotlib"} <= set(rep["versions"])
    assert rep["schema_version"] == 1
    rows = (out / "per_pose_errors.csv").read_text().splitlines()
    assert rows[0].startswith("t_ns,t_s,trans_err_m,rot_err_deg,err_x_m,err_y_m,err_z_m")
    assert len(rows) == 2761
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") == 7 and "src='plots/" not in html
    png = html.split("data:image/png;base64,")[1].split("'")[0]
    assert base64.b64decode(png)[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "report.md").read_text()
    assert "SE(3) Umeyama" in md and "![trajectory](plots/trajectory.png)" in md
    assert {p.name for p in (out / "plots").iterdir()} == {
        f"{n}.png" for n in ("trajectory", "error_map", "ate", "xyz", "rpy", "segments", "rpe")}


def test_vio_eval_defaults_to_posyaw_and_states_it(tmp_path, small):
    gt, est = small
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--out", str(out), "--no-plots"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["align"] == "posyaw" and "4-DoF" in rep["alignment"]["statement"]
    assert [(r["delta"], r["unit"]) for r in rep["rpe"]] == [(1.0, "m"), (1.0, "s")]
    assert len(rep["config_sha256"]) == 64


def test_align_first_s_is_passed_through_and_recorded(tmp_path, small):
    gt, est = small
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--align", "se3", "--align-first-s", "3",
                 "--out", str(out), "--no-plots"]) == 0
    a = json.loads((out / "report.json").read_text())["alignment"]
    assert a["align_first_s"] == 3.0 and a["n_used"] == 61 and "first 3 s" in a["statement"]


def test_vio_eval_of_a_run_folder_reads_its_dataset_and_writes_run_eval(tmp_path, refs):
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(refs / "V1_01_openvins_tum.txt", run / "trajectory.txt")
    gt_copy = tmp_path / "gt.txt"
    shutil.copy(refs / "V1_01_groundtruth_tum.txt", gt_copy)
    loops = [{"query_t_ns": 1403715400000000000, "match_t_ns": 1403715300000000000}]
    (run / "stats.json").write_text(json.dumps({"dataset": str(gt_copy), "loop_closures": loops}))
    assert main(["eval", str(run), "--no-plots"]) == 0
    rep = json.loads((run / "eval" / "report.json").read_text())
    assert rep["pairs"] == 2760 and rep["loop_closures"] == 1


def test_no_segments_leaves_ate_and_rpe_only_and_the_same_numbers(tmp_path, small):
    gt, est = small
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--out", str(tmp_path / "all")]) == 0
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--no-segments", "--out", str(tmp_path / "bare")]) == 0
    full, bare = (json.loads((tmp_path / d / "report.json").read_text()) for d in ("all", "bare"))
    assert full["segments"] and bare["segments"] == []
    assert bare["ate"] == full["ate"] and bare["rpe"] == full["rpe"]
    plots = {p.stem for p in (tmp_path / "bare" / "plots").iterdir()}
    assert "segments" not in plots and {"ate", "rpe", "trajectory"} <= plots


def test_percent_segments_follow_the_ground_truth_path_length(tmp_path, small):
    gt, est = small
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--segments-pct", "--out", str(out), "--no-plots"]) == 0
    rep = json.loads((out / "report.json").read_text())
    L = rep["path_length_m"]["gt"]
    assert [s["length_m"] for s in rep["segments"]] == [round(L * p / 100, 1) for p in (10, 20, 30, 40, 50)]


def _corrupt(src: Path, dst: Path, how: str) -> None:
    lines = src.read_text().splitlines(True)
    if how == "unparsable":
        lines[5] = "1403715273.51214 0.87 2.18 abc -0.82 -0.10 -0.55 0.07\n"
    elif how == "nan":
        parts = lines[5].split()
        parts[2] = "nan"
        lines[5] = " ".join(parts) + "\n"
    elif how == "non_unit_quaternion":
        parts = lines[5].split()
        parts[4:8] = ["0.9", "0.5", "0.5", "0.5"]
        lines[5] = " ".join(parts) + "\n"
    elif how == "duplicate":
        lines.insert(6, lines[5])
    elif how == "unsorted":
        lines[5], lines[6] = lines[6], lines[5]
    elif how == "empty":
        lines = []
    dst.write_text("".join(lines))


@pytest.mark.parametrize("how", ["unparsable", "nan", "non_unit_quaternion", "duplicate", "unsorted", "empty"])
@pytest.mark.parametrize("which", ["gt", "est"])
def test_bad_input_is_one_line_exit_2_and_no_report(tmp_path, small, capsys, how, which):
    gt, est = small
    bad = tmp_path / f"bad_{which}.txt"
    _corrupt(gt if which == "gt" else est, bad, how)
    assert bad.read_text() != (gt if which == "gt" else est).read_text()
    out = tmp_path / "rep"
    args = ["eval", "--gt", str(bad if which == "gt" else gt), "--est", str(bad if which == "est" else est),
            "--out", str(out), "--no-plots"]
    assert main(args) == 2
    line = _one_line_error(capsys)
    assert str(bad) in line
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".rep")]


def test_time_ranges_that_do_not_overlap_name_both_ranges_and_a_hint(tmp_path, small, capsys):
    gt, est = small
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--t-offset", "1000", "--out", str(out)]) == 2
    line = _one_line_error(capsys)
    assert "do not overlap" in line and "ground truth [" in line and "estimate [" in line and "--t-offset" in line
    assert not out.exists()


def test_fewer_than_three_matches_is_an_error(tmp_path, small, capsys):
    gt, est = small
    two = tmp_path / "two.txt"
    two.write_text("".join(est.read_text().splitlines(True)[10:12]))
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(two), "--out", str(out)]) == 2
    assert "poses matched" in _one_line_error(capsys)
    assert not out.exists()


def test_vio_compare_tables_mean_and_std_of_repeated_runs_and_lists_failures(tmp_path, small, capsys):
    gt, est = small
    reps = []
    for k, align in enumerate(["se3", "posyaw", "sim3"]):
        out = tmp_path / f"r{k}"
        assert main(["eval", "--gt", str(gt), "--est", str(est), "--align", align, "--out", str(out), "--no-plots"]) == 0
        reps.append(out)
    missing = tmp_path / "never_ran"
    cmp_dir = tmp_path / "cmp"
    rc = main(["compare", *map(str, reps), str(missing), "--labels", "a", "b", "b", "c", "--out", str(cmp_dir)])
    assert rc == 0
    md = (cmp_dir / "summary.md").read_text()
    r1 = json.loads((reps[1] / "report.json").read_text())["ate"]["rmse"]
    r2 = json.loads((reps[2] / "report.json").read_text())["ate"]["rmse"]
    assert f"{np.mean([r1, r2]):.4f} ± {np.std([r1, r2], ddof=1):.4f}" in md
    assert "never_ran" in md and "not found" in md
    assert r"$\pm$" in (cmp_dir / "summary.tex").read_text()
    csv = (cmp_dir / "summary.csv").read_text()
    assert "failed: not found" in csv
    assert (cmp_dir / "trajectories.png").is_file() and (cmp_dir / "errors.png").is_file()


def test_a_euroc_folder_as_gt_uses_its_ground_truth_csv(tmp_path, tiny_euroc, refs):
    gt_dir = tiny_euroc / "mav0" / "state_groundtruth_estimate0"
    gt_dir.mkdir()
    shutil.copy(refs / "V1_02_groundtruth_euroc.csv", gt_dir / "data.csv")
    est = refs / "V1_02_estimate_tum.txt"
    a, b = tmp_path / "a", tmp_path / "b"
    common = ["--est", str(est), "--drop-duplicates", "--align", "se3", "--no-plots"]
    assert main(["eval", "--gt", str(tiny_euroc), *common, "--out", str(a)]) == 0
    assert main(["eval", "--gt", str(gt_dir / "data.csv"), *common, "--out", str(b)]) == 0
    ra, rb = (json.loads((p / "report.json").read_text()) for p in (a, b))
    assert ra["pairs"] == rb["pairs"] > 700
    assert ra["ate"]["rmse"] == pytest.approx(rb["ate"]["rmse"], rel=1e-12)


def test_a_euroc_folder_without_ground_truth_is_a_one_line_error(tmp_path, tiny_euroc, small, capsys):
    _, est = small
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(tiny_euroc), "--est", str(est), "--out", str(out)]) == 2
    assert "no ground truth" in _one_line_error(capsys)
    assert not out.exists()


def test_duplicate_stamps_in_a_real_estimate_fail_with_a_hint_unless_dropped(tmp_path, refs, capsys):
    args = ["eval", "--gt", str(refs / "V1_02_groundtruth_euroc.csv"), "--est", str(refs / "V1_02_estimate_tum.txt"),
            "--no-plots", "--out", str(tmp_path / "rep")]
    assert main(args) == 2
    line = _one_line_error(capsys)
    assert ":433: duplicate timestamp" in line and "--drop-duplicates" in line
    assert main([*args, "--drop-duplicates"]) == 0


def test_kitti_files_pair_with_a_times_file(tmp_path, refs):
    gt, est, times = tmp_path / "gt.txt", tmp_path / "est.txt", tmp_path / "times.txt"
    gt.write_text("".join((refs / "kitti00_groundtruth.txt").read_text().splitlines(True)[:300]))
    est.write_text("".join((refs / "kitti00_orb.txt").read_text().splitlines(True)[:300]))
    times.write_text("".join(f"{0.1 * k:.6f}\n" for k in range(300)))
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(est), "--times", str(times), "--align", "sim3",
                 "--delta", "10", "--delta-unit", "f", "--out", str(out), "--no-plots"]) == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["pairs"] == 300 and rep["association"]["gt_time_range_s"] == [0.0, pytest.approx(29.9)]
    assert rep["rpe"][0]["pairs"] == 29 and rep["alignment"]["scale_error_pct"] is not None


def test_a_short_trajectory_reports_na_never_nan_for_empty_rpe_and_segments(tmp_path, small):
    gt, est = small
    short = tmp_path / "short.txt"
    short.write_text("".join(est.read_text().splitlines(True)[:60]))
    out = tmp_path / "rep"
    assert main(["eval", "--gt", str(gt), "--est", str(short), "--delta", "5", "--out", str(out)]) == 0
    text = (out / "report.json").read_text()
    assert "NaN" not in text
    rep = json.loads(text)
    assert rep["rpe"][0]["pairs"] == 0 and rep["rpe"][0]["trans"] is None
    assert all(s["trans_pct"] is None for s in rep["segments"])
    assert any("n/a" in w for w in rep["warnings"])
    assert "| n/a |" in (out / "report.md").read_text()
