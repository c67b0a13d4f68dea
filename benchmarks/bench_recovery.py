"""Tracking-loss recovery: a long blackout on a revisiting sequence, with and without recovery.

For each blackout (default 3 s at 40 s of the ``loop-90`` sequence) a hard-linked perturbed copy
is written (``vio.datasets.faults``) and run with ``vio run`` in its own process: with recovery
(``vio.recovery``, the default) and with ``recovery.enabled: false`` (the IMU carries the loss, no
event), plus the clean sequence. The table gives the ATE (SE3) of ``trajectory.txt`` and its ratio
to the clean run, the ATE of the poses after the loss with the alignment fitted on the poses before
it only (what relocalisation is for), whether and when the run relocalised, the correction, the
segment count, the largest online pose-graph jump and the child's CPU time.

    python benchmarks/bench_recovery.py [loop-90] [--blackout 40 3] [--blackout 40 5] --out bench_recovery

Nothing here asserts anything: this is a benchmark.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from vio.datasets.faults import Fault, FaultKind, inject


def _cpu_children_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _ate_parts(run_dir: Path, gt, lost_from_ns: int | None, lost_to_ns: int | None) -> tuple[float, float | None]:
    """(ATE RMSE SE3 of trajectory.txt [m], RMSE [m] of the poses after the loss with the SE3 fitted
    on the poses before it only)."""
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import alignment_of, evaluate

    est = read_tum(run_dir / "trajectory.txt")
    cfg = EvalConfig(align=Alignment.SE3, rpe=(), segments_m=())
    ate = float((evaluate(gt, est, cfg).ate_trans_m ** 2).mean() ** 0.5)
    if lost_from_ns is None:
        return ate, None
    t = np.asarray(est.t_ns)
    before = est.subset(np.flatnonzero(t < lost_from_ns))
    after = est.subset(np.flatnonzero(t >= lost_to_ns))
    if len(after) == 0:
        return ate, None
    res = evaluate(gt, after, cfg, alignment=alignment_of(gt, before, cfg))
    return ate, float((res.ate_trans_m ** 2).mean() ** 0.5)


def run_one(name: str, dataset: Path, gt, work: Path, config: str, window: tuple[int, int] | None) -> dict:
    run_dir = work / "run"
    cfg_path = work / "config.yaml"
    cfg_path.write_text(config)
    cmd = [sys.executable, "-m", "vio", "-q", "run", str(dataset), "--out", str(run_dir), "--config", str(cfg_path)]
    cpu0 = _cpu_children_s()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    row: dict = {"case": name, "exit": proc.returncode, "cpu_s": _cpu_children_s() - cpu0,
                 "stderr": proc.stderr.strip().splitlines()[-3:]}
    if not (run_dir / "stats.json").is_file():
        return row
    stats = json.loads((run_dir / "stats.json").read_text())
    rec = stats.get("recovery") or {}
    events = rec.get("events") or []
    ev = events[0] if events else {}
    lo, hi = window if window else (None, None)
    ate, ate_after = _ate_parts(run_dir, gt, lo, hi)
    row |= {"ate_m": ate, "ate_after_loss_prefit_m": ate_after, "events": events, "segments": rec.get("segments"),
            "relocalised_after_loss_s": (None if ev.get("relocalised_t_ns") is None
                                         else (ev["relocalised_t_ns"] - ev["lost_to_t_ns"]) * 1e-9),
            "correction_m": ev.get("correction_m"), "loops": stats.get("loop_closures_accepted"),
            "online_jump_max_m": ((stats.get("loop") or {}).get("online_jump_m") or {}).get("max"),
            "warnings": [w["message"] for w in stats.get("warnings") or []]}
    return row


def bench_sequence(dataset: Path, gt, blackouts: list[tuple[float, float]]) -> list[dict]:
    t0 = int(_first_frame_ns(dataset))
    with tempfile.TemporaryDirectory(prefix="vio_recovery_") as tmp:
        rows = [run_one("clean", dataset, gt, _mk(Path(tmp) / "clean"), "", None)]
        for at, dur in blackouts:
            fault = Fault(FaultKind.BLACKOUT, at, dur)
            data = inject(dataset, Path(tmp) / f"seq_{at:g}_{dur:g}", [fault], seed=0)
            window = fault.window_ns(t0)
            for label, config in (("no recovery", "recovery:\n  enabled: false\n"), ("recovery", "")):
                name = f"blackout {dur:g} s at {at:g} s, {label}"
                rows.append(run_one(name, data, gt, _mk(Path(tmp) / name.replace(" ", "_")), config, window))
    clean = rows[0].get("ate_m")
    for r in rows:
        if r.get("ate_m") is not None and clean:
            r["ate_ratio"] = r["ate_m"] / clean
        print(f"[recovery] {r['case']}: exit {r['exit']}, ATE {r.get('ate_m')}, after-loss {r.get('ate_after_loss_prefit_m')}, "
              f"relocalised after {r.get('relocalised_after_loss_s')} s", flush=True)
    return rows


def _mk(p: Path) -> Path:
    p.mkdir(parents=True, exist_ok=True)
    return p


def _first_frame_ns(dataset: Path) -> int:
    mav = dataset / "mav0" if (dataset / "mav0").is_dir() else dataset
    rows = [r for r in (mav / "cam0" / "data.csv").read_text().splitlines() if r.strip() and not r.startswith("#")]
    return int(rows[0].split(",")[0])


def format_table(seq: str, rows: list[dict]) -> str:
    def cm(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.2f}"

    lines = [f"### {seq}", "", "| case | exit | ATE SE3 [cm] | x clean | after loss, pre-loss fit [cm] | relocalised "
             "[s after loss] | correction [cm] | segments | largest online jump [cm] | CPU [s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ratio = "" if r.get("ate_ratio") is None else f"{r['ate_ratio']:.2f}"
        rel = r.get("relocalised_after_loss_s")
        lines.append(f"| {r['case']} | {r['exit']} | {cm(r.get('ate_m'))} | {ratio} | {cm(r.get('ate_after_loss_prefit_m'))} "
                     f"| {'-' if rel is None else f'{rel:.2f}'} | {cm(r.get('correction_m'))} | {r.get('segments')} "
                     f"| {cm(r.get('online_jump_max_m'))} | {r['cpu_s']:.1f} |")
    return "\n".join(lines)


def main() -> int:
    from vio.sequences import open_named

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("sequences", nargs="*", default=["loop-90"], help="vio bench names or ASL folders")
    ap.add_argument("--blackout", nargs=2, type=float, action="append", metavar=("START_S", "SECONDS"),
                    help="blackout window (default: 40 3)")
    ap.add_argument("--out", type=Path, default=Path("bench_recovery"))
    args = ap.parse_args()
    blackouts = [tuple(b) for b in args.blackout] if args.blackout else [(40.0, 3.0)]
    args.out.mkdir(parents=True, exist_ok=True)
    tables, everything = [], {}
    for name in args.sequences:
        dataset, seq, gt = open_named(name)
        rows = bench_sequence(Path(dataset), gt, blackouts)
        everything[name] = rows
        tables.append(format_table(name, rows))
    text = "\n\n".join(tables)
    print(text)
    (args.out / "recovery.md").write_text(text + "\n")
    (args.out / "recovery.json").write_text(json.dumps(everything, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
