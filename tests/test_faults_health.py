"""Fault-injected copies of a sequence and the run's health record (frames.csv, warnings, verdict, exit)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vio.cli import main
from vio.datasets.faults import Fault, FaultKind, inject
from vio.health import FRAMES_CSV_COLUMNS, HealthLimits, HealthLog, frames_table, verdict


def _stamps(csv: Path) -> list[int]:
    return [int(r.split(",")[0]) for r in csv.read_text().splitlines() if r.strip() and not r.startswith("#")]


def test_every_fault_changes_only_its_copy(tiny_euroc: Path, tmp_path: Path) -> None:
    src = tiny_euroc / "mav0"
    before = {p: p.read_bytes() for p in src.rglob("*") if p.is_file()}
    cam = _stamps(src / "cam0" / "data.csv")
    imu = _stamps(src / "imu0" / "data.csv")
    t0 = cam[0]
    cases = {
        "block": [Fault(FaultKind.DROP_BLOCK, 0.1, 0.1)],
        "right": [Fault(FaultKind.DROP_RIGHT, 0.0, None, 1.0)],
        "gap": [Fault(FaultKind.IMU_GAP, 0.1, 0.2)],
        "shift": [Fault(FaultKind.IMU_SHIFT, value=0.015)],
        "black": [Fault(FaultKind.BLACKOUT, 0.0, 0.06)],
        "blur": [Fault(FaultKind.BLUR, 0.0, 0.06, 2.0)],
        "dark": [Fault(FaultKind.EXPOSURE, 0.0, 0.06, 0.5)],
    }
    out = {k: inject(tiny_euroc, tmp_path / k, f) / "mav0" for k, f in cases.items()}
    assert {p: p.read_bytes() for p in src.rglob("*") if p.is_file()} == before  # the source is untouched
    block = _stamps(out["block"] / "cam0" / "data.csv")
    assert block == [t for t in cam if not (t0 + 100_000_000 <= t <= t0 + 200_000_000)] and len(block) < len(cam)
    assert _stamps(out["right"] / "cam1" / "data.csv") == [] and _stamps(out["right"] / "cam0" / "data.csv") == cam
    gap = np.diff(_stamps(out["gap"] / "imu0" / "data.csv"))
    assert gap.max() >= 190_000_000 and len(gap) < len(imu) - 1
    assert _stamps(out["shift"] / "imu0" / "data.csv") == [t + 15_000_000 for t in imu]
    name = (src / "cam0" / "data.csv").read_text().splitlines()[1].split(",")[1].strip()
    orig = cv2.imread(str(src / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
    assert not cv2.imread(str(out["black"] / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE).any()
    dark = cv2.imread(str(out["dark"] / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
    assert abs(float(dark.mean()) - 0.5 * float(orig.mean())) < 1.0
    blur = cv2.imread(str(out["blur"] / "cam0" / "data" / name), cv2.IMREAD_GRAYSCALE)
    assert cv2.Laplacian(blur, cv2.CV_64F).var() < 0.5 * cv2.Laplacian(orig, cv2.CV_64F).var()


def _log(posed: list[bool], resets: list[int], tracking: list[str] | None = None) -> HealthLog:
    log = HealthLog()
    for i, r in enumerate(resets):
        log.add(i, 1_000_000_000 + i * 50_000_000, (tracking or ["ok"] * len(resets))[i], 100, 90, i % 5 == 0, "ok", r)
    log.mark_posed(np.asarray([t for t, p in zip(log.t_ns, posed) if p], np.int64))
    return log


def test_the_verdict_names_what_went_wrong_and_when() -> None:
    n = 200
    assert verdict(_log([True] * n, [0] * n), []).status == "ok"
    posed = [True] * n
    posed[100:103] = [False] * 3
    v = verdict(_log(posed, [0] * n), [])
    assert v.status == "degraded" and "3 of 200 frames have no pose" in v.reasons[0] and "5.00 s" in v.reasons[0]
    v = verdict(_log([True] * n, [0] * n, ["lost"] * 120 + ["ok"] * 80), [])
    assert v.status == "untrusted" and "dead reckoning" in v.reasons[0]
    v = verdict(_log([i < 80 for i in range(n)], [0] * n), [])
    assert v.status == "untrusted" and "only 80 of 200" in v.reasons[0]
    resets = [0] * 50 + [1] * 50 + [12] * 100
    assert verdict(_log([True] * n, resets), []).status == "untrusted"
    v = verdict(_log([True] * n, [0] * 150 + [1] * 50), [{"message": "IMU gap"}])
    assert v.status == "degraded" and any("reset 1 time" in r for r in v.reasons) and any("1 warning" in r for r in v.reasons)
    assert verdict(_log([True] * n, [0] * n), [], HealthLimits(untrusted_resets=1)).status == "ok"


def test_frames_csv_flags_resets_loops_and_relocalisations_at_their_frames() -> None:
    log = _log([True] * 10, [0, 0, 0, 1, 1, 1, 2, 2, 2, 2])
    text = frames_table(log, loop_t_ns=[log.t_ns[4] + 10], relocalised_t_ns=[log.t_ns[7]])
    lines = text.splitlines()
    assert lines[0] == "# " + ",".join(FRAMES_CSV_COLUMNS)
    rows = [dict(zip(FRAMES_CSV_COLUMNS, ln.split(","))) for ln in lines[1:]]
    assert [r["reset"] for r in rows] == ["0", "0", "0", "1", "0", "0", "1", "0", "0", "0"]
    assert [i for i, r in enumerate(rows) if r["loop_closure"] == "1"] == [4]
    assert [i for i, r in enumerate(rows) if r["relocalised"] == "1"] == [7]


def test_the_events_of_frames_csv_become_spans_and_instants(tmp_path: Path) -> None:
    from vio.health import read_events

    log = _log([True] * 10, [0, 0, 0, 1, 1, 1, 1, 1, 1, 1], ["ok", "lost", "lost", "ok"] + ["ok"] * 6)
    log.imu[6:8] = ["gap", "gap"]
    (tmp_path / "frames.csv").write_text(frames_table(log, [], [log.t_ns[9]]))
    ev = read_events(tmp_path / "frames.csv")
    t = log.t_ns
    assert {"kind": "lost", "t0_ns": t[1], "t1_ns": t[2]} in ev
    assert {"kind": "imu_gap", "t0_ns": t[6], "t1_ns": t[7]} in ev
    assert {"kind": "reset", "t0_ns": t[3], "t1_ns": t[3]} in ev
    assert {"kind": "relocalised", "t0_ns": t[9], "t1_ns": t[9]} in ev and len(ev) == 4
    assert read_events(tmp_path / "absent.csv") == []


def test_a_run_writes_its_health_record_and_run_log_even_when_quiet(synth_short_run: Path) -> None:
    lines = (synth_short_run / "frames.csv").read_text().splitlines()
    stats = json.loads((synth_short_run / "stats.json").read_text())
    assert lines[0] == "# " + ",".join(FRAMES_CSV_COLUMNS)
    assert len(lines) - 1 == stats["frames"]
    assert sum(ln.split(",")[7] == "1" for ln in lines[1:]) == stats["frames_estimated"]
    assert stats["health"]["status"] in ("ok", "degraded") and isinstance(stats["warnings"], list)
    assert "INFO" in (synth_short_run / "run.log").read_text()  # the fixture ran with -q


def test_a_degraded_run_exits_zero_and_says_so_on_stderr(synth_short: Path, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    data = inject(synth_short, tmp_path / "black", [Fault(FaultKind.BLACKOUT, 2.0, 0.5)])
    assert main(["-q", "run", str(data), "--out", str(tmp_path / "run"), "--no-loop-closure"]) == 0
    err = capsys.readouterr().err
    assert "degraded" in err and "tracking lost" in err
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    assert stats["health"]["status"] == "degraded"
    jumps = [w for w in stats["warnings"] if "image brightness changed" in w["message"]]
    assert jumps and abs(jumps[0]["t_s"] - 2.0) < 0.06  # named, with the time of the first dark frame
    assert main(["-q", "eval", str(tmp_path / "run"), "--no-plots"]) == 0
    assert json.loads((tmp_path / "run" / "eval" / "report.json").read_text())["run_events"]["lost"] >= 1
    lost = [ln for ln in (tmp_path / "run" / "frames.csv").read_text().splitlines()[1:] if ln.split(",")[2] == "lost"]
    t_lost = [(int(ln.split(",")[1]) - 1_600_000_000_000_000_000) * 1e-9 for ln in lost]
    assert lost and min(t_lost) >= 2.0 - 1e-6 and max(t_lost) <= 2.6


def test_a_run_whose_output_cannot_be_trusted_exits_non_zero_with_the_reason(
        synth_short: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    data = inject(synth_short, tmp_path / "covered", [Fault(FaultKind.BLACKOUT, 1.2, None)])  # lens covered to the end
    code = main(["-q", "run", str(data), "--out", str(tmp_path / "run"), "--no-loop-closure"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "cannot be trusted" in err[0] and "tracking lost in" in err[0] and "dead reckoning" in err[0]
    assert json.loads((tmp_path / "run" / "stats.json").read_text())["health"]["status"] == "untrusted"


def test_left_images_without_a_right_partner_still_get_a_pose(synth_short: Path, tmp_path: Path) -> None:
    from vio.datasets.euroc import open_euroc

    data = inject(synth_short, tmp_path / "noright", [Fault(FaultKind.DROP_RIGHT, 1.5, None, 0.3)], seed=1)
    seq = open_euroc(data)
    left_only = [i for i in range(len(seq)) if seq.cam_files[1][i] is None]
    assert left_only and seq.frame(left_only[0]).right is None  # the perturbation took
    assert len(seq) == len(open_euroc(synth_short))  # no frame with a left image is lost
    out = tmp_path / "run"
    assert main(["-q", "run", str(data), "--out", str(out), "--no-loop-closure"]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["frames_estimated"] == stats["frames"] == len(seq)
    rows = [ln.split(",") for ln in (out / "frames.csv").read_text().splitlines()[1:]]
    assert all(rows[i][4] == "0" and rows[i][5] == "0" for i in left_only)  # no stereo, never a keyframe
    assert main(["-q", "eval", str(out), "--no-plots", "--align", "se3"]) == 0
    assert json.loads((out / "eval" / "report.json").read_text())["ate"]["rmse"] < 0.02
