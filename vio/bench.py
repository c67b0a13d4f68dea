"""Benchmark runs: accuracy, speed and memory of the VIO on named sequences (the library side of ``vio bench``).

Each sequence (:mod:`vio.sequences`) is generated and cached, run in its own process (so
peak RSS is per sequence), then evaluated; one Markdown table and the rows as JSON are
written. This is a benchmark, not a test: nothing here asserts a time.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any


def evaluate_run(run_dir: Path, dataset: Path, gt_override: Path | None) -> dict[str, Any]:
    """SE(3) and posyaw reports of ``run_dir/trajectory.txt`` (written to ``run_dir/eval_<align>``), by alignment."""
    from vio.datasets.groundtruth import read_ground_truth
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, DeltaUnit, EvalConfig, RpeSpec
    from vio.eval.evaluate import evaluate
    from vio.eval.report import write_report

    gt = read_tum(gt_override) if gt_override else read_ground_truth(dataset)
    est = read_tum(run_dir / "trajectory.txt")
    out: dict[str, Any] = {}
    for align in (Alignment.SE3, Alignment.POSYAW):
        cfg = EvalConfig(align=align, rpe=(RpeSpec(1.0, DeltaUnit.METRES),))
        res = evaluate(gt, est, cfg)
        rep = write_report(res, run_dir / f"eval_{align.value}", inputs={"gt": str(gt_override or dataset)},
                           plots=align is Alignment.POSYAW)
        out[align.value] = rep
    return out


def run_bench(names: Sequence[str], out: Path, shared: Path | None = None, config: Path | None = None) -> list[dict[str, Any]]:
    """Run, evaluate and tabulate the named sequences; writes ``out/<name>/``, ``out/bench.json``, ``out/bench.md``.

    Each run is a ``vio run`` in its own process, so its peak RSS is its own. Returns one row per
    sequence (a failed run: ``{"name", "failed": last stderr line}``). Names of map-then-localise pairs
    (:data:`vio.mappair.PAIRS`) run their three sessions into ``out/<name>/`` and get a table of their own.
    """
    from vio.errors import VioError
    from vio.mappair import PAIRS, format_pairs, run_pair
    from vio.sequences import SEQUENCES, bench_dataset, find_shared
    from vio.timeline import soak_summary

    unknown = [s for s in names if s not in SEQUENCES and s not in PAIRS]
    if unknown:
        raise VioError(f"unknown benchmark sequence(s) {unknown}; known: {', '.join([*SEQUENCES, *PAIRS])}")
    shared_dir = find_shared(shared) if any(s in SEQUENCES for s in names) else shared
    rows = []
    pair_rows = [run_pair(PAIRS[n], Path(out) / n, shared, config) for n in names if n in PAIRS]
    for name in [n for n in names if n in SEQUENCES]:
        seq = SEQUENCES[name]
        dataset, gt_override = bench_dataset(seq, shared_dir)
        run_dir = Path(out) / name
        proc = vio_run(dataset, run_dir, config=config, label=f"[bench] {name}:")
        if proc.returncode != 0:
            err = last_stderr_line(proc)
            rows.append({"name": name, "failed": err})
            print(f"[bench] {name}: FAILED: {err}", flush=True)
            continue
        stats = json.loads((run_dir / "stats.json").read_text())
        ev = evaluate_run(run_dir, dataset, gt_override)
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
            "soak": soak_summary(stats.get("timeline") or []),
        })
        print(f"[bench] {name}: ATE se3 {rows[-1]['ate_se3_m']:.4f} m, RTF {rows[-1]['real_time_factor']:.2f}",
              flush=True)
    table = "\n\n".join(([format_table(rows)] if rows else []) + ([format_pairs(pair_rows)] if pair_rows else []))
    print(table)
    rows += pair_rows
    Path(out).mkdir(parents=True, exist_ok=True)
    (Path(out) / "bench.json").write_text(json.dumps(rows, indent=2) + "\n")
    (Path(out) / "bench.md").write_text(table + "\n")
    return rows


def vio_run(dataset: Path, out: Path, *extra: str, config: Path | None = None,
            label: str = "[bench]") -> subprocess.CompletedProcess:
    """``vio -q run DATASET --out OUT [extra] [--config CONFIG]`` in its own process (printed after ``label``)."""
    cmd = [sys.executable, "-m", "vio", "-q", "run", str(dataset), "--out", str(out), *extra]
    if config:
        cmd += ["--config", str(config)]
    print(f"{label} {' '.join(cmd)}", flush=True)
    return subprocess.run(cmd, capture_output=True, text=True)


def last_stderr_line(proc: subprocess.CompletedProcess) -> str:
    """The last line a finished child wrote to stderr (its one-line error), or "(no message)"."""
    return (proc.stderr.strip().splitlines() or ["(no message)"])[-1]


def format_table(rows: list[dict[str, Any]]) -> str:
    """Markdown table of benchmark rows."""
    head = ("| sequence | frames | KFs | ATE se3 [m] | ATE posyaw [m] | ATE rot [deg] | RPE 1 m [m] | RTF | "
            "decode / frontend / backend [ms/frame] | peak RSS [MiB] | resets | "
            "RSS at 10 / 50 / 100 % [MiB] | CPU ms/frame first / last 10 % |")
    return markdown_table(head, rows, _bench_row)


def _bench_row(r: dict[str, Any]) -> str:
    ms = r["ms_per_frame"]
    per = " / ".join(f"{ms.get(k, float('nan')):.1f}" for k in ("decode", "frontend", "backend"))
    rpe = "n/a" if r["rpe_1m_trans_m"] is None else f"{r['rpe_1m_trans_m']:.4f}"
    return (f"| {r['name']} | {r['frames']} | {r['keyframes']} | {r['ate_se3_m']:.4f} | {r['ate_posyaw_m']:.4f} | "
            f"{r['ate_rot_se3_deg']:.2f} | {rpe} | {r['real_time_factor']:.2f} | {per} | {r['peak_rss_mb']:.0f} | "
            f"{r['resets']} | {_soak_cells(r.get('soak') or {})} |")


def markdown_table(head: str, rows: list[dict[str, Any]], row: Callable[[dict[str, Any]], str]) -> str:
    """A Markdown table: ``head`` (the header line), its separator, then ``row(r)`` for each row, or a
    FAILED line for a row that holds ``failed``."""
    ncols = head.count("|") - 1
    lines = [head, "|" + "|".join(["---"] * ncols) + "|"]
    for r in rows:
        lines.append(f"| {r['name']} | FAILED: {r['failed']} |" + " |" * (ncols - 2) if "failed" in r else row(r))
    return "\n".join(lines)


def _soak_cells(soak: dict[str, Any]) -> str:
    """The two soak cells of a row (from :func:`vio.timeline.soak_summary`): RSS and CPU time per frame."""
    def f(v: float | None, fmt: str) -> str:
        return "n/a" if v is None else format(v, fmt)

    rss = " / ".join(f(soak.get(f"rss_mb_{p}"), ".0f") for p in (10, 50, 100))
    ms = " / ".join(f(soak.get(k), ".1f") for k in ("cpu_ms_per_frame_first10", "cpu_ms_per_frame_last10"))
    return f"{rss} | {ms}"
