"""``vio synth OUT_DIR``: write a synthetic EuRoC sequence with exact ground truth.

A textured room rendered through the real EuRoC V1_01 stereo calibration
(752x480 radtan, 20 Hz), a 200 Hz IMU with EuRoC noise and bias random walk,
and a 17-column ground truth with the true biases. ``--loop`` flies a closed
path that revisits its start at least twice. ``--trajectory GT_TUM --imu
IMU_CSV`` (semi-real) renders along a real trajectory and copies the real IMU
rows as-is (ground-truth biases unknown: written as zeros). ``--scene-seed N``
fixes the room, so sessions with other ``--seed`` values fly other paths
through the same room, in the same ground-truth world frame (map, then
localise). ``--rig tumvi`` renders through TUM-VI's 512x512 equidistant
fisheye pair instead (BMI160 IMU noise, ground truth in ``mocap0`` as TUM-VI
ships it). The folder is written atomically: an interrupted run leaves nothing
behind.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "synth",
        help="generate a synthetic EuRoC sequence (images, IMU, exact ground truth)",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("out_dir", type=Path, metavar="OUT_DIR", help="output folder (gets OUT_DIR/mav0/...)")
    p.add_argument("--seconds", type=float, default=30.0, help="sequence length [s] (default 30)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--scene-seed", type=int, default=None, metavar="N",
                   help="room seed (default: drawn from --seed); same N + other --seed = another flight "
                        "through the same room, same ground-truth world frame")
    p.add_argument("--loop", action="store_true", help="closed path revisiting the start at least twice (>= 24.5 s)")
    p.add_argument("--static-start", type=float, default=2.0, metavar="S",
                   help="standstill at the start [s] for static initialisation (default 2.0)")
    p.add_argument("--motion-blur", action="store_true", help="render motion blur (4 samples over 6 ms; slower)")
    p.add_argument("--trajectory", type=Path, default=None, metavar="GT_TUM",
                   help="semi-real: render along this body trajectory (TUM); needs --imu")
    p.add_argument("--imu", type=Path, default=None, metavar="IMU_CSV",
                   help="semi-real: copy this EuRoC imu0/data.csv (rows covering the span); needs --trajectory")
    p.add_argument("--rig", choices=("euroc", "tumvi"), default="euroc",
                   help="euroc: V1_01 752x480 radtan pair (default); tumvi: TUM-VI 512x512 equidistant fisheye pair, "
                        "BMI160 IMU, ground truth in mocap0 (simulated flights only)")
    p.add_argument("--start", type=float, default=0.0, metavar="S",
                   help="semi-real: skip the first S seconds of --trajectory (with --scene-seed, windows share one room)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from vio.datasets.synthetic import SynthConfig, generate
    from vio.errors import ConfigError

    if (args.trajectory is None) != (args.imu is None):
        raise ConfigError("--trajectory and --imu go together (semi-real mode)")
    cfg = SynthConfig(
        seconds=args.seconds, seed=args.seed, scene_seed=args.scene_seed, start_s=args.start, loop=args.loop, static_start_s=args.static_start,
        motion_blur=args.motion_blur, rig=args.rig,
        trajectory_tum=None if args.trajectory is None else str(args.trajectory),
        imu_csv=None if args.imu is None else str(args.imu),
    )
    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        if getattr(args, "quiet", False):
            return
        if bar is None:
            from vio.progress import progress_bar

            bar = progress_bar("vio synth", total=total)
        bar.update(done - bar.n)

    t0 = time.perf_counter()
    try:
        out = generate(args.out_dir, cfg, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    n = len(list((out / "mav0" / "cam0" / "data").glob("*.png")))
    print(f"wrote {out} ({cfg.mode.value}: {n} stereo frames, {time.perf_counter() - t0:.1f} s)")
    return 0
