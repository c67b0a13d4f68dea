"""``vio batch PLAN.yaml --out DIR``: many runs (sequences x variants x seeds x repetitions) and their report.

Runs are content-addressed: a second call skips what is done and resumes an
interrupted plan. Locally one process per core (``--jobs``), or one Ray task
per run (``--ray [ADDRESS]``). See :mod:`vio.batch`.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("batch", help="run a plan of many runs (local pool or Ray) and write a multi-run report",
                       description=__doc__.split("\n\n")[0],
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("plan", type=Path, help="plan file (YAML: sequences, variants, grid, seeds, repetitions)")
    p.add_argument("--out", type=Path, required=True, help="batch folder (runs/, results.csv, report/)")
    p.add_argument("--jobs", type=int, default=None, metavar="N", help="local processes (default: one per core)")
    p.add_argument("--ray", nargs="?", const="", default=None, metavar="ADDRESS",
                   help="run on a Ray cluster: its address ('auto', 'ray://host:10001'); no value starts a local one")
    p.add_argument("--max-runs", type=int, default=None, metavar="N",
                   help="start at most N of the runs still to do (the next call does the rest)")
    p.add_argument("--keep-failed", action="store_true", help="do not run failed runs again")
    p.add_argument("--dry-run", action="store_true", help="list the runs, their ids and whether they are done")
    p.add_argument("--report-only", action="store_true", help="only rewrite results.csv and report/ from DIR")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.batch.driver import read_record, run_plan
    from vio.batch.plan import expand, load_plan
    from vio.errors import ConfigError

    if args.jobs is not None and args.jobs < 1:
        raise ConfigError(f"--jobs: must be >= 1, got {args.jobs}")
    if args.max_runs is not None and args.max_runs < 0:
        raise ConfigError(f"--max-runs: must be >= 0, got {args.max_runs}")
    if args.dry_run:
        specs = expand(load_plan(args.plan))
        for s in specs:
            rec = read_record(args.out / "runs" / s.run_id, s.run_id)
            state = "pending" if rec is None else rec.get("status")
            print(f"{s.run_id}  {state:<8} {s.sequence} | {s.variant} | seed {s.seed} | rep {s.repetition}")
        print(f"{len(specs)} runs ({len({s.run_id for s in specs})} distinct)")
        return 0
    res = run_plan(args.plan, args.out, jobs=args.jobs, ray=args.ray is not None, ray_address=args.ray or None,
                   max_runs=0 if args.report_only else args.max_runs, retry_failed=not args.keep_failed,
                   quiet=args.quiet)
    failed = res.failed
    print(f"{len(res.executed)} runs now, {len(res.skipped)} done before, {len(failed)} failed, "
          f"{len(res.pending)} pending; results: {args.out / 'results.csv'}, report: {args.out / 'report' / 'summary.md'}")
    for s in failed:
        print(f"  failed: {s.sequence} | {s.variant} | seed {s.seed} | rep {s.repetition}: "
              f"{res.records[s.run_id].get('error')}")
    return 1 if failed else 0
