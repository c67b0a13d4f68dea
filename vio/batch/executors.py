"""Executors of a plan's runs: a local process pool, or one Ray task per run on a cluster.

Both take the runs still to do and call ``on_done(record)`` in the driver as
each finishes. The local pool writes each run folder in place (its workers see
``DIR``); Ray tasks write into a node-local temporary folder and return the
record and the folder's files by value, which the driver writes into ``DIR``
(atomically, so a task retried after a lost worker writes its folder once).
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

from vio.batch.plan import RunSpec
from vio.batch.runner import RECORD_FILE, execute_in_process, execute_packed

OnDone = Callable[[dict[str, Any]], None]

PRELOAD = ["vio.pipeline", "vio.runner", "vio.eval.evaluate", "vio.eval.report", "vio.batch.runner"]
"""Imported once by the fork server, so each fresh run process starts without re-importing OpenCV/GTSAM."""


def _pool(jobs: int) -> ProcessPoolExecutor:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, max_tasks_per_child=1)


def run_local(specs: Sequence[RunSpec], runs_dir: Path, on_done: OnDone, jobs: int | None = None) -> None:
    """Run ``specs`` in a pool of ``jobs`` processes (default: one per core), one fresh process per run.

    A fresh process per run keeps each run's peak RSS its own and leaves no state between runs.
    A worker process that dies (killed, out of memory) breaks the pool: the runs in flight then
    are started again in a new pool, and a run in flight at two such deaths is recorded as failed.
    """
    jobs = jobs or os.cpu_count() or 1
    pool = _pool(jobs)
    pending: dict[Future, RunSpec] = {}
    queue = list(specs)
    lost: dict[str, int] = {}
    try:
        # submit only as workers free up, so an interruption leaves the rest unstarted
        while queue or pending:
            while queue and len(pending) < jobs:
                spec = queue.pop(0)
                pending[pool.submit(execute_in_process, spec.to_dict(), str(runs_dir / spec.run_id))] = spec
            done, _ = wait(pending, return_when=FIRST_COMPLETED)
            if any(isinstance(f.exception(), BrokenProcessPool) for f in done):
                # every run in flight in a broken pool fails; collect them all before the new pool starts
                done = set(done) | wait(pending)[0]
                pool.shutdown(wait=False, cancel_futures=True)
                pool = _pool(jobs)
            for fut in done:
                spec = pending.pop(fut)
                err = fut.exception()
                if err is None:
                    on_done(fut.result())
                    continue
                lost[spec.run_id] = lost.get(spec.run_id, 0) + 1
                if isinstance(err, BrokenProcessPool) and lost[spec.run_id] < 2:
                    queue.insert(0, spec)
                    continue
                rec = failed_record(spec, f"worker process lost: {type(err).__name__}: {err}")
                _write_record(runs_dir / spec.run_id, rec)
                on_done(rec)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def failed_record(spec: RunSpec, error: str) -> dict[str, Any]:
    """The record of a run that never returned one."""
    return {"run_id": spec.run_id, "sequence": spec.sequence, "variant": spec.variant, "seed": spec.seed,
            "repetition": spec.repetition, "dataset": spec.dataset, "status": "failed", "error": error,
            "metrics": {}, "vio_version": spec.vio_version}


def _write_record(dest: Path, rec: dict[str, Any]) -> None:
    import json

    from vio.fsutil import atomic_write_text

    dest.mkdir(parents=True, exist_ok=True)
    atomic_write_text(dest / RECORD_FILE, json.dumps(rec, indent=2) + "\n")


def _write_files(dest: Path, files: dict[str, bytes]) -> None:
    from vio.fsutil import atomic_output_dir

    with atomic_output_dir(dest) as tmp:
        # batch.json last inside the temporary folder; the rename makes the whole folder appear at once
        for rel, data in sorted(files.items(), key=lambda kv: kv[0] == RECORD_FILE):
            f = tmp / rel
            f.parent.mkdir(parents=True, exist_ok=True)
            f.write_bytes(data)


def _ray_task(spec_dict: dict[str, Any]) -> tuple[dict[str, Any], dict[str, bytes]]:
    """One run on a Ray worker; the record also names the node that ran it."""
    import json

    import ray

    from vio.stats import jsonable

    rec, files = execute_packed(spec_dict)
    rec["ray_node_id"] = ray.get_runtime_context().get_node_id()
    files[RECORD_FILE] = (json.dumps(jsonable(rec), indent=2) + "\n").encode()
    return rec, files


def run_ray(specs: Sequence[RunSpec], runs_dir: Path, on_done: OnDone, address: str | None = None,
            max_retries: int = 3) -> None:
    """Run ``specs`` as Ray tasks (one CPU each) on the cluster at ``address`` (None: start a local one).

    Ray re-runs a task whose worker process or node died up to ``max_retries`` times (its
    ``max_retries``; application errors are not retried: they are records). A task whose
    retries are exhausted is recorded as failed. The sequences must be at a path every
    node sees, and every node needs the same vio installed (a mismatch is a failed run).
    """
    from vio.errors import VioError

    try:
        import ray
    except ImportError:
        raise VioError("--ray needs Ray: pip install vio[cluster]") from None
    started = False
    if not ray.is_initialized():
        ray.init(address=address, logging_level="WARNING", log_to_driver=False)
        started = True
    try:
        # max_calls=1: a fresh worker process per run, as in the local pool (own peak RSS, no leftover state)
        task = ray.remote(num_cpus=1, max_retries=max_retries, max_calls=1)(_ray_task)
        refs = {task.remote(spec.to_dict()): spec for spec in specs}
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                spec = refs[ref]
                try:
                    rec, files = ray.get(ref)
                except ray.exceptions.RayError as err:
                    rec = failed_record(spec, f"ray task lost after {max_retries} retries: "
                                              f"{str(err).splitlines()[0] if str(err) else type(err).__name__}")
                    files = {}
                if files:
                    _write_files(runs_dir / spec.run_id, files)
                else:
                    _write_record(runs_dir / spec.run_id, rec)
                on_done(rec)
    finally:
        if started:
            ray.shutdown()
