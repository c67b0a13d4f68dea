"""One run of a plan, on whichever process or node executes it: VIO run, evaluation, ``batch.json``.

:func:`execute` writes a complete run folder: the ordinary run folder of
``vio run`` (:func:`vio.runner.run_dataset`), its evaluation in ``eval/``
(:func:`vio.eval.evaluate.evaluate`, ground truth from the dataset) and, last,
``batch.json`` (the run's labels, status, error and metrics). A folder without
``batch.json`` is unfinished: it is redone, reusing its VIO run when that is
complete (the evaluation failed or was interrupted). Errors never escape: a failed run
is a record with its one-line error (and ``error.txt`` with the traceback of
an unexpected one).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import socket
import tempfile
import time
import traceback
from pathlib import Path
from typing import Any

from vio.batch.plan import RunSpec

RECORD_FILE = "batch.json"


def _open_sequence(path: str) -> Any:
    """The dataset behind ``path`` (folder or bag) through the readers' single entry point."""
    from vio.datasets.open import open_dataset  # folders and bags

    return open_dataset(path)


def metrics_of(report: dict[str, Any], stats: dict[str, Any]) -> dict[str, float | None]:
    """Flat metrics of one run: ATE, every RPE, every segment drift, speed and memory."""
    from vio.eval.multirun import segment_key

    m: dict[str, float | None] = {
        "ate_m": (report.get("ate") or {}).get("rmse"),
        "ate_rot_deg": (report.get("ate_rot_deg") or {}).get("rmse"),
    }
    for r in report.get("rpe", []):
        tag = f"rpe_{r['delta']:g}{r['unit']}" + ("_all" if r.get("all_pairs") else "")
        m[f"{tag}_m"] = (r.get("trans") or {}).get("rmse")
        m[f"{tag}_deg"] = (r.get("rot_deg") or {}).get("rmse")
    for g in report.get("segments", []):
        m[segment_key(g["length_m"])] = (g.get("trans_pct") or {}).get("mean")
    for key in ("real_time_factor", "peak_rss_mb", "wall_time_s", "frames", "keyframes"):
        v = stats.get(key)
        m[key] = None if v is None else float(v)
    return m


def _evaluate(spec: RunSpec, run_dir: Path) -> dict[str, Any]:
    from vio.configtools import from_mapping
    from vio.datasets.trajectory_io import read_tum
    from vio.errors import EvalError
    from vio.eval.config import EvalConfig
    from vio.eval.evaluate import evaluate
    from vio.eval.report import write_report

    gt = read_tum(spec.gt_tum) if spec.gt_tum else _open_sequence(spec.dataset).ground_truth
    if gt is None or len(gt) == 0:
        raise EvalError(f"{spec.dataset}: no ground truth to evaluate against (give the sequence a 'gt' in the plan)")
    est = read_tum(run_dir / "trajectory.txt")
    res = evaluate(gt, est, from_mapping(EvalConfig, spec.eval_config))
    stats = json.loads((run_dir / "stats.json").read_text(encoding="utf-8"))
    loops = stats.get("loop_closures") if isinstance(stats.get("loop_closures"), list) else None
    return write_report(res, run_dir / "eval", inputs={"gt": spec.gt_tum or spec.dataset, "est": str(run_dir)},
                        loops=loops, plots=spec.eval_plots)


def _record(spec: RunSpec, status: str, error: str | None, metrics: dict[str, Any], t0: float, c0: float) -> dict:
    from vio import __version__

    return {"run_id": spec.run_id, "sequence": spec.sequence, "variant": spec.variant, "seed": spec.seed,
            "repetition": spec.repetition, "dataset": spec.dataset, "status": status, "error": error,
            "metrics": metrics, "batch_wall_s": time.perf_counter() - t0, "batch_cpu_s": time.process_time() - c0,
            "host": socket.gethostname(), "pid": os.getpid(), "vio_version": __version__}


def _finished_run(spec: RunSpec, dest: Path) -> bool:
    """Whether ``dest`` already holds the complete VIO run of ``spec`` (only its evaluation is missing).

    ``run_dataset`` writes its folder atomically, so a folder with ``stats.json`` and this run's
    configuration and span is complete (a run whose evaluation failed or was interrupted).
    """
    try:
        stats = json.loads((dest / "stats.json").read_text(encoding="utf-8"))
        config = (dest / "config.yaml").read_text(encoding="utf-8")
    except (OSError, ValueError):
        return False
    return (config == spec.config_yaml and (dest / "trajectory.txt").is_file()
            and stats.get("start_s") == spec.start_s and stats.get("seconds") == spec.seconds
            and stats.get("vio_version") == spec.vio_version)


def execute(spec: RunSpec, dest: Path) -> dict[str, Any]:
    """Run, evaluate and record ``spec`` into folder ``dest``; returns the record (never raises a VioError)."""
    from vio import __version__
    from vio.errors import VioError
    from vio.fsutil import atomic_write_text
    from vio.runner import run_dataset
    from vio.stats import jsonable

    t0, c0 = time.perf_counter(), time.process_time()
    dest = Path(dest)
    metrics: dict[str, Any] = {}
    error = None
    trace = None
    reused = False
    try:
        if spec.vio_version != __version__:
            raise VioError(f"this worker has vio {__version__}, the plan was expanded with {spec.vio_version}")
        if not Path(spec.dataset).exists():
            raise VioError(f"{spec.dataset}: sequence not found")
        reused = _finished_run(spec, dest)
        if not reused:
            with tempfile.TemporaryDirectory(prefix="vio-batch-cfg-") as tmp:
                cfg = Path(tmp) / "config.yaml"
                cfg.write_text(spec.config_yaml, encoding="utf-8")
                # run_dataset prints a summary line; the run folder holds the same numbers
                with contextlib.redirect_stdout(io.StringIO()):
                    run_dataset(Path(spec.dataset), dest, config_path=cfg, start_s=spec.start_s,
                                seconds=spec.seconds, show_progress=False)
        stats = json.loads((dest / "stats.json").read_text(encoding="utf-8"))
        metrics = metrics_of(_evaluate(spec, dest), stats)
    except VioError as err:
        error = str(err)
    except Exception as err:  # a bug: keep the traceback beside the record, go on with the plan
        error = f"{type(err).__name__}: {err}"
        trace = traceback.format_exc()
    rec = _record(spec, "ok" if error is None else "failed", error, metrics, t0, c0)
    rec["vio_run_reused"] = reused
    dest.mkdir(parents=True, exist_ok=True)
    if trace:
        atomic_write_text(dest / "error.txt", trace)
    atomic_write_text(dest / RECORD_FILE, json.dumps(jsonable(rec), indent=2) + "\n")
    return rec


def worker_setup() -> None:
    """Per-process set-up of a worker: INFO logs reach each run's ``run.log``, nothing the console.

    (Evaluation warnings are kept in each run's ``eval/report.json``.)
    """
    root = logging.getLogger()
    root.setLevel(logging.INFO)
    if not root.handlers:
        root.addHandler(logging.NullHandler())


def execute_in_process(spec_dict: dict[str, Any], dest: str) -> dict[str, Any]:
    """Process-pool entry point (plain arguments, picklable)."""
    worker_setup()
    return execute(RunSpec.from_dict(spec_dict), Path(dest))


def execute_packed(spec_dict: dict[str, Any]) -> tuple[dict[str, Any], dict[str, bytes]]:
    """Cluster entry point: run into a node-local temporary folder, return (record, files by relative path)."""
    worker_setup()
    spec = RunSpec.from_dict(spec_dict)
    with tempfile.TemporaryDirectory(prefix="vio-batch-") as tmp:
        dest = Path(tmp) / spec.run_id
        rec = execute(spec, dest)
        files = {str(f.relative_to(dest)): f.read_bytes() for f in sorted(dest.rglob("*")) if f.is_file()}
    return rec, files
