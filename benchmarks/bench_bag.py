"""Cost of reading a ROS bag against reading the same ASL folder, per stereo frame.

Usage: ``python benchmarks/bench_bag.py [--seconds 30] [--seed 0] [--dataset ASL_DIR] [--repeat 3]``

Converts the folder (default: the cached synthetic sequence of ``--seconds``/``--seed``, see
``vio.sequences.synth_cached``) to a ROS 1 ``.bag``, a rosbag2 ``.db3`` and a ``.mcap`` in a
temporary folder, then, for the folder and each bag, times what the pipeline pays for its
input: opening (validation; for a bag, the one pass over every message that indexes the
header stamps and reads the IMU) and decoding every stereo frame with its IMU batch
(``frames_with_imu``). CPU time of this process (``time.process_time``), best of ``--repeat``;
the folder's PNG decode is included, as it is in ``vio run``. Target: a bag costs at most 1 ms
per stereo frame more than the folder.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any, Callable


def _cpu(fn: Callable[[], Any]) -> tuple[float, Any]:
    c0 = time.process_time()
    out = fn()
    return time.process_time() - c0, out


def measure(open_fn: Callable[[], Any], repeat: int) -> dict[str, float]:
    """Best-of-``repeat`` CPU seconds of opening and of decoding every frame with its IMU."""
    best_open, best_iter, frames = float("inf"), float("inf"), 0
    for _ in range(repeat):
        t_open, seq = _cpu(open_fn)
        t_iter, frames = _cpu(lambda: sum(1 for _ in seq.frames_with_imu()))
        best_open, best_iter = min(best_open, t_open), min(best_iter, t_iter)
    return {"frames": frames, "open_s": best_open, "decode_s": best_iter,
            "ms_per_frame": (best_open + best_iter) / frames * 1e3}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dataset", type=Path, default=None, help="ASL folder (default: cached synthetic sequence)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    import cv2

    from vio.datasets.bag import open_bag
    from vio.datasets.bag_convert import asl_to_bag
    from vio.datasets.euroc import open_euroc
    from vio.sequences import synth_cached

    cv2.setNumThreads(1)
    folder = args.dataset or synth_cached(args.seconds, args.seed, quiet=True)
    rows = {"folder": measure(lambda: open_euroc(folder), args.repeat)}
    with tempfile.TemporaryDirectory(dir=Path(folder).parent) as tmp:
        for ext in ("bag", "db3", "mcap"):
            bag = Path(tmp) / f"seq.{ext}"
            t_conv, _ = _cpu(lambda: asl_to_bag(folder, bag))
            rows[ext] = measure(lambda: open_bag(bag, calib=folder), args.repeat) | {
                "convert_s": t_conv, "size_mb": bag.stat().st_size / 2**20}
    base = rows["folder"]["ms_per_frame"]
    print(f"{folder}: {rows['folder']['frames']} stereo frames, CPU ms per frame (open + decode), best of {args.repeat}")
    for name, r in rows.items():
        extra = f"  ({r['ms_per_frame'] - base:+.3f} ms vs folder; convert {r['convert_s']:.1f} s, {r['size_mb']:.0f} MiB)" \
            if name != "folder" else ""
        print(f"  {name:7s} open {r['open_s'] * 1e3 / r['frames']:.3f} + decode {r['decode_s'] * 1e3 / r['frames']:.3f} "
              f"= {r['ms_per_frame']:.3f} ms/frame{extra}")
    print(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
