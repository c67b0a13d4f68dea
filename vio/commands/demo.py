"""``vio demo``: synth -> run -> eval on the embedded default sequence, then print the ATE.

The generated sequence is cached by :func:`vio.sequences.synth_cached`
(``$XDG_CACHE_HOME/vio`` or ``~/.cache/vio``), so a second demo skips the rendering.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="generate a synthetic sequence, run the VIO on it and evaluate it",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("vio_demo"), help="folder for the run and its report")
    p.add_argument("--seconds", type=float, default=30.0, help="length of the synthetic sequence [s]")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic sequence")
    p.add_argument("--no-cache", action="store_true", help="regenerate the sequence even if cached")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from vio.datasets.euroc import open_euroc
    from vio.datasets.info import format_info, summarize
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import evaluate
    from vio.eval.report import write_report
    from vio.runner import run_dataset
    from vio.sequences import synth_cached

    dataset = synth_cached(args.seconds, args.seed, refresh=args.no_cache)
    seq = open_euroc(dataset)
    print(format_info(summarize(seq)))
    run_dir = run_dataset(dataset, Path(args.out) / "run")
    from vio.datasets.trajectory_io import read_tum

    est = read_tum(run_dir / "trajectory.txt")
    assert seq.ground_truth is not None  # the generator always writes it
    lines = []
    for align in (Alignment.POSYAW, Alignment.SE3):
        res = evaluate(seq.ground_truth, est, EvalConfig(align=align))
        out = Path(args.out) / f"eval_{align.value}"
        rep = write_report(res, out, inputs={"gt": str(dataset), "est": str(run_dir / "trajectory.txt")})
        lines.append(f"ATE RMSE ({align.value} aligned): {rep['ate']['rmse'] * 100:.2f} cm over {rep['pairs']} poses"
                     f"  -> report {out / 'report.html'}")
    print("\n".join(lines))
    return 0
