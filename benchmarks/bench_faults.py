"""Fault injection: perturbed copies of a sequence against its clean run.

For each fault (dropped frames and blocks of frames, dropped right images, IMU gaps,
IMU starting late / ending early, camera-IMU time shifts, exposure changes, a
blackout, blur) a hard-linked copy of the sequence is written with
``vio.datasets.faults.inject``, run with ``vio run`` in its own process, and
evaluated against the ground truth (SE3 alignment). The table gives the exit
code, the health verdict, the share of frames that have a left image and got a
pose, the ATE and its ratio to the clean run, and the warnings the run raised.

    python benchmarks/bench_faults.py synth-60 semireal-v101-60 --out bench_faults

Sequences are ``vio bench`` names (generated and cached once) or ASL folders.
Nothing here asserts anything: this is a benchmark.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

from vio.datasets.faults import Fault, FaultKind, inject


def fault_set(duration_s: float) -> dict[str, list[Fault]]:
    """The standard faults for a sequence of ``duration_s`` seconds (windows in its middle)."""
    mid = duration_s / 2
    return {
        "clean": [],
        "drop 5% frames": [Fault(FaultKind.DROP_FRAMES, 0.0, None, 0.05)],
        "drop 1 s block": [Fault(FaultKind.DROP_BLOCK, mid, 1.0)],
        "drop 20% right images": [Fault(FaultKind.DROP_RIGHT, 0.0, None, 0.2)],
        "IMU gap 0.3 s": [Fault(FaultKind.IMU_GAP, mid, 0.3)],
        "IMU starts 2 s late": [Fault(FaultKind.IMU_GAP, -1.0, 3.0)],
        "IMU ends 3 s early": [Fault(FaultKind.IMU_GAP, duration_s - 3.0, None)],
        "IMU shift +20 ms": [Fault(FaultKind.IMU_SHIFT, value=0.020)],
        "IMU shift -20 ms": [Fault(FaultKind.IMU_SHIFT, value=-0.020)],
        "exposure x0.5 for 5 s": [Fault(FaultKind.EXPOSURE, mid - 2.5, 5.0, 0.5)],
        "exposure x1.6 for 5 s": [Fault(FaultKind.EXPOSURE, mid - 2.5, 5.0, 1.6)],
        "blackout 1.5 s": [Fault(FaultKind.BLACKOUT, mid, 1.5)],
        "blur sigma 2 px for 3 s": [Fault(FaultKind.BLUR, mid - 1.5, 3.0, 2.0)],
    }


def _left_frames(dataset: Path) -> int:
    mav = dataset / "mav0" if (dataset / "mav0").is_dir() else dataset
    rows = (mav / "cam0" / "data.csv").read_text().splitlines()
    return sum(1 for r in rows if r.strip() and not r.startswith("#"))


def _ate(run_dir: Path, gt) -> float | None:
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import evaluate

    est = read_tum(run_dir / "trajectory.txt")
    res = evaluate(gt, est, EvalConfig(align=Alignment.SE3, rpe=(), segments_m=()))
    return float((res.ate_trans_m ** 2).mean() ** 0.5)


def run_one(name: str, dataset: Path, gt, work: Path, extra_args: list[str]) -> dict:
    run_dir = work / "run"
    cmd = [sys.executable, "-m", "vio", "-q", "run", str(dataset), "--out", str(run_dir)] + extra_args
    proc = subprocess.run(cmd, capture_output=True, text=True)
    row: dict = {"fault": name, "exit": proc.returncode, "stderr": proc.stderr.strip().splitlines()[-3:]}
    if not (run_dir / "stats.json").is_file():
        return row
    stats = json.loads((run_dir / "stats.json").read_text())
    frames_left = _left_frames(dataset)
    row |= {
        "health": (stats.get("health") or {}).get("status"),
        "frames_left": frames_left,
        "frames_posed": stats.get("frames_estimated"),
        "posed_pct": 100.0 * (stats.get("frames_estimated") or 0) / max(frames_left, 1),
        "ate_m": _ate(run_dir, gt),
        "warnings": [w["message"] for w in stats.get("warnings") or []],
        "time_offset_s": stats.get("time_offset_s"),
    }
    return row


def bench_sequence(dataset: Path, gt, duration_s: float, extra_args: list[str], only: list[str] | None) -> list[dict]:
    rows = []
    clean_ate = None
    for name, faults in fault_set(duration_s).items():
        if only and name not in only and name != "clean":
            continue
        with tempfile.TemporaryDirectory(prefix="vio_fault_") as tmp:
            data = inject(dataset, Path(tmp) / "seq", faults, seed=0) if faults else dataset
            row = run_one(name, data, gt, Path(tmp), extra_args)
        if name == "clean":
            clean_ate = row.get("ate_m")
        if row.get("ate_m") is not None and clean_ate:
            row["ate_ratio"] = row["ate_m"] / clean_ate
        rows.append(row)
        print(f"[faults] {name}: exit {row['exit']}, {row.get('health')}, posed {row.get('posed_pct', 0):.1f} %, "
              f"ATE {row.get('ate_m')}", flush=True)
    return rows


def format_table(seq: str, rows: list[dict]) -> str:
    lines = [f"### {seq}", "", "| fault | exit | health | posed [%] | ATE [cm] | x clean | warnings |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        ate = "n/a" if r.get("ate_m") is None else f"{100 * r['ate_m']:.2f}"
        ratio = "" if r.get("ate_ratio") is None else f"{r['ate_ratio']:.2f}"
        warns = "; ".join(sorted({w[:70] for w in r.get("warnings", [])}))[:220] or "-"
        if r["exit"] != 0 and not r.get("warnings"):
            warns = " / ".join(r.get("stderr") or [])[:220]
        lines.append(f"| {r['fault']} | {r['exit']} | {r.get('health', 'n/a')} | {r.get('posed_pct', 0):.1f} | {ate} "
                     f"| {ratio} | {warns} |")
    return "\n".join(lines)


def main() -> int:
    from vio.sequences import open_named

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="+", help="vio bench names or ASL folders")
    ap.add_argument("--out", type=Path, default=Path("bench_faults"))
    ap.add_argument("--only", nargs="*", default=None, help="fault names to run (besides clean)")
    ap.add_argument("--run-args", default="", help="extra `vio run` arguments, e.g. '--no-loop-closure'")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    tables, everything = [], {}
    for name in args.sequences:
        dataset, seq, gt = open_named(name)
        duration = float(seq.frame_t_ns[-1] - seq.frame_t_ns[0]) * 1e-9
        rows = bench_sequence(Path(dataset), gt, duration, args.run_args.split(), args.only)
        everything[name] = rows
        tables.append(format_table(name, rows))
    text = "\n\n".join(tables)
    print(text)
    (args.out / "faults.md").write_text(text + "\n")
    (args.out / "faults.json").write_text(json.dumps(everything, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
