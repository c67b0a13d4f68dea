"""``vio compare``: several runs or report folders side by side (Markdown, CSV, LaTeX, plots)."""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "compare",
        help="compare several evaluated runs or report folders",
        description="Tables (mean ± std over runs sharing a label) and overlaid plots of several "
        "`vio eval` reports. Failed or missing runs are listed, not averaged.",
    )
    p.add_argument("inputs", nargs="+", type=Path, metavar="RUN_OR_REPORT", help="run folders or report folders")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--labels", nargs="+", default=None,
                   help="one label per input (equal labels = repeated runs of one configuration)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.errors import ConfigError, EvalError
    from vio.eval.compare import load_entry, to_markdown, write_comparison

    labels = args.labels
    if labels is not None and len(labels) != len(args.inputs):
        raise ConfigError(f"--labels: got {len(labels)} labels for {len(args.inputs)} inputs")
    entries = [load_entry(p, labels[k] if labels else None) for k, p in enumerate(args.inputs)]
    if not any(e.ok for e in entries):
        reasons = "; ".join(f"{e.path}: {e.error}" for e in entries)
        raise EvalError(f"no input has a report: {reasons}")
    comp = write_comparison(entries, args.out)
    print(to_markdown(comp))
    print(f"comparison: {args.out}")
    return 0
