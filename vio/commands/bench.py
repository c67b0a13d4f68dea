"""``vio bench``: accuracy, speed and memory of the VIO on named sequences.

Each sequence is generated (and cached) with the synthetic generator, run in
its own process (so peak RSS is per sequence), then evaluated. Prints one table
and writes ``OUT/bench.json`` and ``OUT/bench.md``. This is a benchmark, not a
test: nothing here asserts a time.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any


@dataclass(frozen=True)
class BenchSequence:
    """A named benchmark sequence.

    Attributes:
        name: the name on the command line.
        seconds: synthetic length [s] (semi-real: span from the start of the ground truth).
        seed: generator seed.
        loop: closed path revisiting its start.
        semi_real: render along the real V1_01 ground truth with the real V1_01 IMU.
        real_head: the real shared EuRoC head (no rendering).
    """

    name: str
    seconds: float = 60.0
    seed: int = 0
    loop: bool = False
    semi_real: bool = False
    real_head: bool = False


SEQUENCES: dict[str, BenchSequence] = {s.name: s for s in (
    BenchSequence("synth-30", seconds=30.0),
    BenchSequence("synth-60", seconds=60.0),
    BenchSequence("synth-60-seed1", seconds=60.0, seed=1),
    BenchSequence("loop-90", seconds=90.0, loop=True),
    BenchSequence("semireal-v101-30", seconds=30.0, semi_real=True),
    BenchSequence("semireal-v101-60", seconds=60.0, semi_real=True),
    BenchSequence("semireal-v101-full", seconds=1000.0, semi_real=True),
    BenchSequence("real-head", real_head=True),
)}
DEFAULT = ("synth-60", "semireal-v101-60")


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark accuracy/speed/memory on named sequences",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("sequences", nargs="*", default=list(DEFAULT),
                   help=f"names among: {', '.join(SEQUENCES)}")
    p.add_argument("--out", type=Path, default=Path("bench"), help="folder for runs and the table")
    p.add_argument("--shared", type=Path, default=None,
                   help="the shared data folder (default: found next to the repository)")
    p.add_argument("--config", type=Path, default=None, help="YAML overrides for the runs")
    p.set_defaults(func=run)


def find_shared(explicit: Path | None) -> Path:
    """The folder holding ``euroc_v101_head`` and ``reference_trajectories``."""
    from vio.errors import VioError

    candidates = [explicit] if explicit else []
    here = Path(__file__).resolve()
    candidates += [p / "shared" / "data" for p in list(here.parents) + list(Path.cwd().resolve().parents) + [Path.cwd()]]
    for c in candidates:
        if c is not None and (c / "euroc_v101_head").is_dir():
            return c
    raise VioError("shared data folder not found (pass --shared DIR holding euroc_v101_head/)")


def _dataset(seq: BenchSequence, shared: Path) -> tuple[Path, Path | None]:
    """(EuRoC folder, ground-truth TUM override or None)."""
    from vio.commands.demo import synth_cached

    v101_gt = shared / "reference_trajectories" / "V1_01_groundtruth_tum.txt"
    if seq.real_head:
        return shared / "euroc_v101_head", v101_gt
    if seq.semi_real:
        imu = shared / "euroc_v101_head" / "mav0" / "imu0" / "data.csv"
        return synth_cached(seq.seconds, seq.seed, trajectory_tum=v101_gt, imu_csv=imu), None
    return synth_cached(seq.seconds, seq.seed, loop=seq.loop), None


def _evaluate(run_dir: Path, dataset: Path, gt_override: Path | None) -> dict[str, Any]:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, DeltaUnit, EvalConfig, RpeSpec
    from vio.eval.evaluate import evaluate
    from vio.eval.report import write_report

    gt = read_tum(gt_override) if gt_override else open_euroc(dataset).ground_truth
    est = read_tum(run_dir / "trajectory.txt")
    out: dict[str, Any] = {}
    for align in (Alignment.SE3, Alignment.POSYAW):
        cfg = EvalConfig(align=align, rpe=(RpeSpec(1.0, DeltaUnit.METRES),))
        res = evaluate(gt, est, cfg)
        rep = write_report(res, run_dir / f"eval_{align.value}", inputs={"gt": str(gt_override or dataset)},
                           plots=align is Alignment.POSYAW)
        out[align.value] = rep
    return out


def run(args: argparse.Namespace) -> int:
    from vio.errors import VioError

    unknown = [s for s in args.sequences if s not in SEQUENCES]
    if unknown:
        raise VioError(f"unknown benchmark sequence(s) {unknown}; known: {', '.join(SEQUENCES)}")
    shared = find_shared(args.shared)
    rows = []
    for name in args.sequences:
        seq = SEQUENCES[name]
        dataset, gt_override = _dataset(seq, shared)
        run_dir = Path(args.out) / name
        cmd = [sys.executable, "-m", "vio", "-q", "run", str(dataset), "--out", str(run_dir)]
        if args.config:
            cmd += ["--config", str(args.config)]
        print(f"[bench] {name}: {' '.join(cmd)}", flush=True)
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            err = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
            rows.append({"name": name, "failed": err})
            print(f"[bench] {name}: FAILED: {err}", flush=True)
            continue
        stats = json.loads((run_dir / "stats.json").read_text())
        ev = _evaluate(run_dir, dataset, gt_override)
        stage = stats.get("time_per_stage_ms", {})
        rows.append({
            "name": name,
            "frames": stats.get("frames"),
            "keyframes": stats.get("keyframes"),
            "duration_s": stats.get("sequence_duration_s"),
            "ate_se3_m": ev["se3"]["ate"]["rmse"],
            "ate_posyaw_m": ev["posyaw"]["ate"]["rmse"],
            "ate_rot_se3_deg": ev["se3"]["ate_rot_deg"]["rmse"],
            "rpe_1m_trans_m": (ev["posyaw"]["rpe"][0]["trans"] or {}).get("rmse") if ev["posyaw"]["rpe"] else None,
            "real_time_factor": stats.get("real_time_factor"),
            "frames_per_s": stats.get("frames_per_s"),
            "ms_per_frame": {k: v.get("per_frame") for k, v in stage.items()},
            "peak_rss_mb": stats.get("peak_rss_mb"),
            "resets": (stats.get("backend") or {}).get("resets"),
        })
        print(f"[bench] {name}: ATE se3 {rows[-1]['ate_se3_m']:.4f} m, RTF {rows[-1]['real_time_factor']:.2f}",
              flush=True)
    table = format_table(rows)
    print(table)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "bench.json").write_text(json.dumps(rows, indent=2) + "\n")
    (Path(args.out) / "bench.md").write_text(table + "\n")
    return 0 if all("failed" not in r for r in rows) else 1


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of benchmark rows."""
    head = ("| sequence | frames | KFs | ATE se3 [m] | ATE posyaw [m] | ATE rot [deg] | RPE 1 m [m] | RTF | "
            "decode / frontend / backend [ms/frame] | peak RSS [MiB] | resets |")
    ncols = head.count("|") - 1
    lines = [head, "|" + "|".join(["---"] * ncols) + "|"]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['name']} | FAILED: {r['failed']} |" + " |" * (ncols - 2))
            continue
        ms = r["ms_per_frame"]
        per = " / ".join(f"{ms.get(k, float('nan')):.1f}" for k in ("decode", "frontend", "backend"))
        rpe = "n/a" if r["rpe_1m_trans_m"] is None else f"{r['rpe_1m_trans_m']:.4f}"
        lines.append(
            f"| {r['name']} | {r['frames']} | {r['keyframes']} | {r['ate_se3_m']:.4f} | {r['ate_posyaw_m']:.4f} | "
            f"{r['ate_rot_se3_deg']:.2f} | {rpe} | {r['real_time_factor']:.2f} | {per} | {r['peak_rss_mb']:.0f} | "
            f"{r['resets']} |"
        )
    return "\n".join(lines)
