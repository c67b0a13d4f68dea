"""Speed of the synthetic generator: a full ``vio synth`` sequence, timed.

Usage: ``python benchmarks/bench_synth.py [--seconds 30] [--threads 1] [--motion-blur] [--out DIR]``

Reports wall time and process CPU time (``time.process_time``, all threads of
this process) of :func:`vio.datasets.synthetic.generate`, including scene
texturing, ray precomputation and PNG writing, plus a per-stage split measured
on a sample of frames. ``--threads 1`` (default) pins OpenCV to one thread so
the number is a one-core figure. Target: 30 s of stereo (600 pairs, 1200 PNGs)
in under 60 s on one core.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    ap.add_argument("--motion-blur", action="store_true")
    ap.add_argument("--out", type=Path, default=None, help="output folder (default: a temporary one, removed)")
    args = ap.parse_args()

    import cv2
    import numpy as np

    from vio.datasets.scene import Scene
    from vio.datasets.synthetic import SynthConfig, euroc_rig, generate

    cv2.setNumThreads(args.threads)
    cfg = SynthConfig(seconds=args.seconds, motion_blur=args.motion_blur)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "seq"
        w0, c0 = time.perf_counter(), time.process_time()
        generate(out, cfg)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        n = len(list((out / "mav0/cam0/data").glob("*.png")))
        size_mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6

    # Stage split on a sample of frames (same scene and camera as generate).
    c = time.process_time()
    scene = Scene.default_room(1)
    t_scene = time.process_time() - c
    rig = euroc_rig()
    from vio.datasets import scene as scene_mod

    scene_mod._rays_for_intrinsics.cache_clear()
    c = time.process_time()
    scene.camera_rays(rig.left)
    t_rays = time.process_time() - c
    T = np.eye(4)
    T[:3, 3] = (0.0, 0.0, 1.4)
    T[:3, :3] = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # camera looking along +x
    reps = 40
    c = time.process_time()
    for i in range(reps):
        T[:3, :3] = cv2.Rodrigues(np.array([0.0, 0.0, 0.15 * i]))[0] @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        img = scene.render(T, rig.left)
    t_render = (time.process_time() - c) / reps
    c = time.process_time()
    for _ in range(reps):
        cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
                                   cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB])
    t_png = (time.process_time() - c) / reps
    result = {
        "seconds_of_data": args.seconds,
        "stereo_frames": n,
        "pngs": 2 * n,
        "opencv_threads": args.threads,
        "motion_blur": args.motion_blur,
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "cpu_ms_per_image": round(1000 * cpu / max(1, 2 * n), 2),
        "output_mb": round(size_mb, 1),
        "stage_cpu": {
            "scene_texturing_s": round(t_scene, 2),
            "ray_precompute_per_camera_s": round(t_rays, 2),
            "render_ms_per_image": round(1000 * t_render, 2),
            "png_ms_per_image": round(1000 * t_png, 2),
        },
    }
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
