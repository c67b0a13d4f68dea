"""``vio run DATASET``: stereo-inertial odometry over a EuRoC-format folder, written to a run folder."""

from __future__ import annotations

import argparse
import io
import logging
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("run", help="run the VIO on a EuRoC-format folder",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dataset", type=Path, help="EuRoC folder (the one containing mav0/)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default runs/<dataset name>)")
    p.add_argument("--config", type=Path, default=None, help="YAML overrides (see `vio config`)")
    p.add_argument("--start", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    p.add_argument("--seconds", type=float, default=None, metavar="N", help="process N seconds only")
    p.add_argument("--loop-closure", action=argparse.BooleanOptionalAction, default=True,
                   help="place recognition + pose-graph loop closure (trajectory_odom.txt keeps the odometry)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / Path(args.dataset).resolve().name
    result_dir = run_dataset(args.dataset, out, config_path=args.config, start_s=args.start, seconds=args.seconds,
                             loop_closure=args.loop_closure, show_progress=not args.quiet)
    print(f"run written to {result_dir}")
    return 0


def run_dataset(dataset: Path, out: Path, config_path: Path | None = None, start_s: float = 0.0,
                seconds: float | None = None, show_progress: bool = True, loop_closure: bool | None = None) -> Path:
    """Open ``dataset``, run the pipeline, write ``out`` atomically; returns ``out``.

    ``loop_closure`` overrides ``loop.enabled`` of the configuration (None: keep it).
    """
    from dataclasses import replace

    from vio import __version__
    from vio.config import dump_config, load_config
    from vio.datasets.euroc import open_euroc
    from vio.fsutil import atomic_output_dir
    from vio.pipeline import Pipeline, Progress
    from vio.progress import progress_bar
    from vio.runio import write_run

    config = load_config(config_path)
    if loop_closure is not None:
        config = replace(config, loop=replace(config.loop, enabled=loop_closure))
    seq = open_euroc(dataset)
    log_buffer = io.StringIO()
    handler = logging.StreamHandler(log_buffer)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root_logger = logging.getLogger()
    root_logger.addHandler(handler)
    for w in seq.warnings:
        logging.getLogger("vio").warning(w)
    bar = progress_bar(f"vio run {seq.name}", total=len(seq.index_range(start_s, seconds)), quiet=not show_progress)

    def on_progress(p: Progress) -> None:
        bar.update(1)
        if p.estimate is not None and p.done % 10 == 0:
            x, y, z = p.estimate.T_W_B[:3, 3]
            bar.set_postfix_str(f"tracks {p.tracks:3d}  p_W_B [{x:+.2f} {y:+.2f} {z:+.2f}] m")
        elif p.estimate is None:
            bar.set_postfix_str("initialising")

    try:
        result = Pipeline(config).run(seq, start_s=start_s, seconds=seconds, progress=on_progress)
    finally:
        bar.close()
        root_logger.removeHandler(handler)
    extra = {
        "dataset": str(Path(dataset).resolve()),
        "start_s": start_s,
        "seconds": seconds,
        "vio_version": __version__,
    }
    with atomic_output_dir(out) as tmp:
        write_run(tmp, result, dump_config(config), log_buffer.getvalue(), extra)
    s = result.stats
    print(f"{s['frames']} frames, {s['keyframes']} keyframes in {s['wall_time_s']:.1f} s "
          f"({s['frames_per_s']:.1f} frames/s, real-time factor {s['real_time_factor']:.2f}), "
          f"peak RSS {s['peak_rss_mb']:.0f} MiB")
    return Path(out)
