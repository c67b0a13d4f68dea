"""``vio bench``: accuracy, speed and memory of the VIO on named sequences and map pairs.

Argument parsing only; the work is :func:`vio.bench.run_bench` (prints one table and writes
``OUT/bench.json`` and ``OUT/bench.md``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from vio.mappair import PAIRS
from vio.sequences import DEFAULT_BENCH, SEQUENCES


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("bench", help="benchmark accuracy/speed/memory on named sequences",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("sequences", nargs="*", default=list(DEFAULT_BENCH),
                   help=f"names among: {', '.join(SEQUENCES)}; map-then-localise pairs: {', '.join(PAIRS)}")
    p.add_argument("--out", type=Path, default=Path("bench"), help="folder for runs and the table")
    p.add_argument("--shared", type=Path, default=None,
                   help="the shared data folder (default: found next to the repository)")
    p.add_argument("--config", type=Path, default=None, help="YAML overrides for the runs")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.bench import run_bench

    rows = run_bench(args.sequences, Path(args.out), shared=args.shared, config=args.config)
    return 0 if all("failed" not in r for r in rows) else 1
