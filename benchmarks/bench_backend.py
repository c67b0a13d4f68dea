"""Backend speed on a recorded frontend (not a test; prints process CPU ms per backend component).

    python benchmarks/bench_backend.py ~/.cache/vio/synth-60s-seed0-gen2 [--repeat 2] [--set backend.lag_s=1.5]

The frontend runs once over the EuRoC folder as the pipeline runs it (gyro prediction from the backend's
bias), and its observations and IMU batches are cached next to the sequence's cache entry
(``~/.cache/vio/backend-obs/<folder>.pkl``; ``--refresh`` rebuilds it). Then only the backend replays them
(``Smoother.add_imu`` / ``add_frame`` and the time-offset estimator, exactly the pipeline's backend stage,
without loop closure), ``--repeat`` times; the fastest run is printed:

* ``backend``: the whole replay (what the pipeline's ``backend`` stage clocks), total and per frame;
* ``isam2_update``: ``stats["backend"]["update_cpu_ms"]`` (the guarded iSAM2 update per keyframe);
* ``pose_covariance``: the marginals (``stats["backend"]["pose_covariance"]``);
* ``time_offset``: the camera-IMU offset solves;
* ``other``: the rest (factor building, preintegration, bookkeeping);
* the odometry ATE (posyaw, cm) when the folder has ground truth.

Times are process CPU time (``time.process_time``: a shared machine inflates wall time).
The recorded frontend is fixed, so two backend settings are compared on identical input. The full pipeline is
not such an A/B: the frontend's gyro prediction uses the backend's bias, and its tracks react chaotically to it
(a 1e-6 rad/s change of that bias moved synth-60's odometry ATE from 1.36 to 1.89 or 2.45 cm).
``--set KEY=VALUE`` overrides a backend knob (dotted path below ``backend``) for experiments.
"""

from __future__ import annotations

import argparse
import dataclasses
import pickle
import time
from pathlib import Path

import cv2
import numpy as np

from vio.backend.smoother import Smoother
from vio.backend.timeoffset import TimeOffsetEstimator
from vio.config import VioConfig
from vio.datasets.euroc import open_euroc
from vio.frontend.tracker import StereoTracker
from vio.geometry import integrate_gyro


def record(seq_dir: Path, cache: Path, cfg: VioConfig) -> dict:
    """Run the frontend once (with the backend's gyro bias, as the pipeline does) and pickle what the backend saw."""
    cv2.setNumThreads(1)
    cv2.setRNGSeed(cfg.seed)
    seq = open_euroc(seq_dir)
    tracker = StereoTracker(seq.rig, cfg.frontend)
    smoother = Smoother(tracker.camera, seq.imu_noise, cfg.backend, max_keyframe_gap_s=cfg.frontend.kf_max_gap_s)
    frames = []
    for frame, imu in seq.frames_with_imu(0.0, None):
        obs = tracker.track(frame, None if imu is None else integrate_gyro(imu, smoother.bias_gyro))
        if imu is not None:
            smoother.add_imu(imu)
        smoother.add_frame(obs)
        frames.append((imu, dataclasses.replace(obs, image_left=None)))
    data = {"camera": tracker.camera, "noise": seq.imu_noise, "gap_s": cfg.frontend.kf_max_gap_s, "frames": frames}
    cache.parent.mkdir(parents=True, exist_ok=True)
    tmp = cache.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(data))
    tmp.replace(cache)
    return data


def override(backend: object, assignments: list[str]) -> object:
    """``backend`` with ``a.b=value`` assignments applied (value parsed as the field's type)."""
    for item in assignments:
        key, value = item.split("=", 1)
        path = key.removeprefix("backend.").split(".")
        chain = [backend]
        for name in path[:-1]:
            chain.append(getattr(chain[-1], name))
        current = getattr(chain[-1], path[-1])
        parsed = value in ("1", "true", "True") if isinstance(current, bool) else type(current)(float(value))
        new = dataclasses.replace(chain[-1], **{path[-1]: parsed})
        for parent, name in zip(reversed(chain[:-1]), reversed(path[:-1])):
            new = dataclasses.replace(parent, **{name: new})
        backend = new
    return backend


def replay(data: dict, backend_cfg: object) -> tuple[dict, Smoother]:
    """One backend pass over the recorded frames; CPU seconds per component."""
    camera = data["camera"]
    smoother = Smoother(camera, data["noise"], backend_cfg, max_keyframe_gap_s=data["gap_s"])
    toff = TimeOffsetEstimator(camera.T_B_Rl[:3, :3], backend_cfg.time_offset if smoother.uses_imu
                               else dataclasses.replace(backend_cfg.time_offset, estimate=False))
    tic = time.process_time()
    for imu, obs in data["frames"]:
        if imu is not None:
            toff.add_imu(imu)
            smoother.add_imu(imu)
        smoother.add_frame(obs)
        toff.add_frame(obs)
    total = time.process_time() - tic
    st = smoother.stats()
    update = (st["update_cpu_ms"]["total"] or 0.0) * 1e-3
    cov = (st["pose_covariance"]["cpu_ms"]["total"] or 0.0) * 1e-3
    return {"backend": total, "isam2_update": update, "pose_covariance": cov, "time_offset": toff.solve_cpu_s,
            "other": total - update - cov - toff.solve_cpu_s, "keyframes": st["keyframes"],
            "covariances": st["pose_covariance"]["cpu_ms"]["count"], "time_offset_solves": toff.solves}, smoother


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("euroc", type=Path, help="EuRoC folder (e.g. a cached vio synth sequence)")
    ap.add_argument("--repeat", type=int, default=1)
    ap.add_argument("--refresh", action="store_true", help="record the frontend again")
    ap.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="backend knob overrides")
    args = ap.parse_args()
    cfg = VioConfig()
    seq_dir = args.euroc.expanduser().resolve()
    cache = Path("~/.cache/vio/backend-obs").expanduser() / f"{seq_dir.name}.pkl"
    data = pickle.loads(cache.read_bytes()) if cache.is_file() and not args.refresh else record(seq_dir, cache, cfg)
    backend_cfg = override(cfg.backend, args.set)
    runs = [replay(data, backend_cfg) for _ in range(max(args.repeat, 1))]
    best, smoother = min(runs, key=lambda r: r[0]["backend"])
    n = len(data["frames"])
    print(f"{seq_dir.name}: {n} frames, {best['keyframes']} keyframes, process CPU, fastest of {len(runs)}")
    for key in ("backend", "isam2_update", "pose_covariance", "time_offset", "other"):
        print(f"  {key:16s} {best[key]:7.3f} s  {best[key] * 1e3 / n:6.2f} ms/frame")
    print(f"  marginals {best['covariances']}, time-offset solves {best['time_offset_solves']}")
    gt = open_euroc(seq_dir).ground_truth
    if gt is not None and len(gt):
        from vio.eval.evaluate import evaluate

        r = evaluate(gt, smoother.trajectory())
        print(f"  odometry ATE {np.sqrt(np.mean(r.ate_trans_m ** 2)) * 100:.3f} cm (posyaw, no loop closure)")


if __name__ == "__main__":
    main()
