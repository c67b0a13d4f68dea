"""``vio batch`` driver: expand a plan, skip what is done, run the rest, keep ``results.csv`` current.

Layout of ``DIR``:

* ``plan.yaml``: a copy of the plan as given;
* ``runs/<run_id>/``: one folder per run: the run folder of ``vio run``, ``eval/`` and
  ``batch.json`` (its record; written last, so a folder without it is redone, keeping its
  VIO run when that is complete);
* ``results.csv``: one row per run of the plan, in plan order (rewritten after every run,
  so an interruption loses nothing that finished);
* ``report/``: the multi-run report (:mod:`vio.batch.report`).

A run is done when its folder's ``batch.json`` says ``ok``; failed runs are tried again
by the next invocation (``retry_failed=False`` keeps them).
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vio.batch.plan import Plan, RunSpec, expand, load_plan
from vio.batch.runner import RECORD_FILE

FIXED_COLUMNS = ("sequence", "variant", "seed", "repetition", "status", "ate_m", "ate_rot_deg", "rpe_1m_m", "rpe_1s_m")
TAIL_COLUMNS = ("real_time_factor", "peak_rss_mb", "wall_time_s", "frames", "keyframes", "run_id", "run_dir", "error")


@dataclass
class BatchResult:
    """What one invocation did: ``executed`` runs now, ``skipped`` done before, ``records`` by run id."""

    plan: Plan
    specs: list[RunSpec]
    executed: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    records: dict[str, dict[str, Any]] = field(default_factory=dict)

    @property
    def failed(self) -> list[RunSpec]:
        return [s for s in self.specs if (self.records.get(s.run_id) or {}).get("status") == "failed"]

    @property
    def pending(self) -> list[RunSpec]:
        return [s for s in self.specs if s.run_id not in self.records]


def read_record(run_dir: Path, run_id: str) -> dict[str, Any] | None:
    """The record in ``run_dir``, or None if the run is unfinished (or the folder belongs to another id)."""
    f = run_dir / RECORD_FILE
    try:
        rec = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and rec.get("run_id") == run_id else None


def _unique(specs: list[RunSpec]) -> list[RunSpec]:
    seen: set[str] = set()
    out = []
    for s in specs:
        if s.run_id not in seen:
            seen.add(s.run_id)
            out.append(s)
    return out


def results_csv(specs: list[RunSpec], records: dict[str, dict[str, Any]], runs_rel: str = "runs") -> str:
    """``results.csv``: one row per run in plan order; metric columns as the records have them."""
    extra: list[str] = []
    for rec in records.values():
        for k in (rec.get("metrics") or {}):
            if k not in FIXED_COLUMNS and k not in TAIL_COLUMNS and k not in extra:
                extra.append(k)
    cols = list(FIXED_COLUMNS) + extra + list(TAIL_COLUMNS)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for s in specs:
        rec = records.get(s.run_id)
        row: dict[str, Any] = {"sequence": s.sequence, "variant": s.variant, "seed": s.seed,
                               "repetition": s.repetition, "run_id": s.run_id, "run_dir": f"{runs_rel}/{s.run_id}"}
        if rec is None:
            row["status"] = "pending"
        else:
            row["status"] = rec.get("status")
            row["error"] = rec.get("error") or ""
            for k, v in (rec.get("metrics") or {}).items():
                row[k] = "" if v is None else (f"{v:.9g}" if isinstance(v, float) else v)
        w.writerow(row)
    return buf.getvalue()


def run_plan(plan_path: str | Path, out: str | Path, *, jobs: int | None = None, ray: bool = False,
             ray_address: str | None = None, max_runs: int | None = None, retry_failed: bool = True,
             quiet: bool = False, on_result: Callable[[dict[str, Any]], None] | None = None,
             report: bool = True) -> BatchResult:
    """Run every run of the plan at ``plan_path`` that is not done yet into ``out``.

    Args:
        jobs: local processes (default: one per core); ray / ray_address: run on a Ray cluster
            (address None: start a local one).
        max_runs: stop after starting this many runs (the rest stays pending for the next call).
        retry_failed: run failed runs again (else they keep their record).
        on_result: called in the driver with each new record (after its folder is written).
        report: write ``out/report`` at the end.
    """
    from vio.fsutil import atomic_write_text
    from vio.progress import progress_bar

    plan = load_plan(plan_path)
    specs = expand(plan)
    out = Path(out)
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    if Path(plan.path).resolve() != (out / "plan.yaml").resolve():
        shutil.copyfile(plan.path, out / "plan.yaml")
    result = BatchResult(plan, specs)
    todo = []
    for s in _unique(specs):
        rec = read_record(runs_dir / s.run_id, s.run_id)
        if rec is not None and (rec.get("status") == "ok" or not retry_failed):
            result.records[s.run_id] = rec
            result.skipped.append(s.run_id)
        else:
            todo.append(s)
    if max_runs is not None:
        todo = todo[:max_runs]

    def write_results() -> None:
        atomic_write_text(out / "results.csv", results_csv(specs, result.records))

    bar = progress_bar("vio batch", total=len(todo), unit="run", quiet=quiet)

    def on_done(rec: dict[str, Any]) -> None:
        result.records[rec["run_id"]] = rec
        result.executed.append(rec["run_id"])
        write_results()
        bar.update(1)
        nfail = sum(1 for r in result.executed if result.records[r].get("status") != "ok")
        bar.set_postfix_str(f"failed {nfail}" if nfail else "")
        if on_result is not None:
            on_result(rec)

    write_results()
    try:
        if todo and ray:
            from vio.batch.executors import run_ray

            run_ray(todo, runs_dir, on_done, address=ray_address)
        elif todo:
            from vio.batch.executors import run_local

            run_local(todo, runs_dir, on_done, jobs=jobs)
    finally:
        bar.close()
        write_results()
    if report and result.records:
        from vio.batch.report import write_batch_report

        write_batch_report(plan, specs, result.records, out / "report")
    return result
