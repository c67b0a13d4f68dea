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
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = args.out or Path("runs") / Path(args.dataset).resolve().name
    result_dir = run_dataset(args.dataset, out, config_path=args.config, start_s=args.start, seconds=args.seconds)
    print(f"run written to {result_dir}")
    return 0


def run_dataset(dataset: Path, out: Path, config_path: Path | None = None, start_s: float = 0.0,
                seconds: float | None = None, show_progress: bool = True) -> Path:
    """Open ``dataset``, run the pipeline, write ``out`` atomically; returns ``out``."""
    from tqdm import tqdm

    from vio import __version__
    from vio.config import dump_config, load_config
    from vio.datasets.euroc import open_euroc
    from vio.fsutil import atomic_output_dir
    from vio.pipeline import Pipeline, Progress
    from vio.runio import write_run

    config = load_config(config_path)
    seq = open_euroc(dataset)
    log_buffer = io.StringIO()
    handler = logging.StreamHandler(log_buffer)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root_logger = logging.getLogger()
    root_logger.addHandler(handler)
    for w in seq.warnings:
        logging.getLogger("vio").warning(w)
    bar = tqdm(total=len(seq.index_range(start_s, seconds)), unit="frame", desc=f"vio run {seq.name}",
               disable=not show_progress, leave=False)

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
        "loop_closures": [],
    }
    with atomic_output_dir(out) as tmp:
        write_run(tmp, result, dump_config(config), log_buffer.getvalue(), extra)
    s = result.stats
    print(f"{s['frames']} frames, {s['keyframes']} keyframes in {s['wall_time_s']:.1f} s "
          f"({s['frames_per_s']:.1f} frames/s, real-time factor {s['real_time_factor']:.2f}), "
          f"peak RSS {s['peak_rss_mb']:.0f} MiB")
    return Path(out)
