"""Frontend speed on the real shared EuRoC images (not a test; prints CPU ms per stage).

    python benchmarks/bench_frontend.py [--repeat 3] [--threads 1] [--outlier pnp] [--detector fast]
    python benchmarks/bench_frontend.py --euroc ~/.cache/vio/synth-60s-seed0-gen2 --frames 400
    python benchmarks/bench_frontend.py --euroc DIR --set klt_backward_window_px=15 --set klt_tracked_levels=2

``--set KEY=VALUE`` overrides a FrontendConfig field for ``--euroc`` (the example: every temporal
track on the full pyramid and a backward check with the forward window, the slower variant).

Times are this thread's CPU time (``thread_time``: a shared machine inflates wall time), the
fastest of ``--repeat`` runs.

Two sequences, both 752x480:

* ``standing``: the 40 real V1_01 stereo frames as recorded (drone on the floor), with the
  real gyro rotation between frames.
* ``--euroc DIR``: the first ``--frames`` stereo frames of any EuRoC folder (e.g. a cached
  ``vio synth`` sequence), decoded up front, with the gyro rotation integrated from its IMU
  (zero bias).
* ``rotating``: real frame pairs, rectified, then re-rendered under a known camera rotation
  that oscillates at up to ~60 deg/s (pure rotation, infinite homography warp), fed through
  a distortion-free rig with the exact gyro rotation: image motion of 10-25 px per frame,
  so KLT iterates and features leave and enter the view.

PNG decoding (``cv2.imread``) is timed separately: it is part of the system budget
(>= 40 stereo frames/s on one core including decoding and the backend).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from vio.configtools import from_mapping
from vio.datasets.euroc import open_euroc
from vio.datasets.sensor_yaml import read_camera_yaml
from vio.frontend import Detector, FrontendConfig, OutlierRejection, StereoTracker
from vio.frontend.rectify import Rectifier
from vio.frontend.tracker import STAGES
from vio.geometry import integrate_gyro
from vio.types import CameraModel, StereoFrame, StereoRig

ROOT = Path(__file__).resolve().parents[2] / "shared" / "data" / "euroc_v101_head"


def load(root: Path) -> tuple[StereoRig, list[StereoFrame], float]:
    mav = root / "mav0"
    rig = StereoRig(read_camera_yaml(mav / "cam0" / "sensor.yaml"), read_camera_yaml(mav / "cam1" / "sensor.yaml"))
    names = sorted(p.name for p in (mav / "cam0" / "data").iterdir() if p.suffix == ".png")
    t0 = time.perf_counter()
    frames = [StereoFrame(i, int(Path(n).stem), cv2.imread(str(mav / "cam0" / "data" / n), cv2.IMREAD_GRAYSCALE),
                          cv2.imread(str(mav / "cam1" / "data" / n), cv2.IMREAD_GRAYSCALE))
              for i, n in enumerate(names)]
    decode_ms = (time.perf_counter() - t0) * 1e3 / len(frames)
    return rig, frames, decode_ms


def rotating_sequence(rig: StereoRig, frames: list[StereoFrame], n: int) -> tuple[StereoRig, list, list]:
    """(pinhole rig, frames, R_Bprev_Bcur list) of real images re-rendered under a known oscillating rotation."""
    rect = Rectifier(rig)
    cam = rect.camera
    K = np.array([[cam.fx, 0, cam.cx], [0, cam.fy, cam.cy], [0, 0, 1.0]])
    T_B_L = np.asarray(cam.T_B_Rl)
    T_L_R = np.eye(4)
    T_L_R[0, 3] = cam.baseline_m
    pin = StereoRig(*(CameraModel(cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy, T_B_C=T)
                      for T in (T_B_L, T_B_L @ T_L_R)))
    base = [rect.rectify_pair(f.left, f.right) for f in frames[:1]][0]
    out, gyro = [], []
    R_prev = np.eye(3)
    for k in range(n):
        s = k / 20.0
        R_C_C0 = Rotation.from_euler("yx", [8.0 * np.sin(2 * np.pi * 0.5 * s), 3.0 * np.sin(2 * np.pi * 0.7 * s)],
                                     degrees=True).as_matrix()  # current camera <- first camera
        Hm = K @ R_C_C0 @ np.linalg.inv(K)
        imgs = [cv2.warpPerspective(im, Hm, (cam.width, cam.height), flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_REFLECT) for im in base]
        out.append(StereoFrame(k, k * 50_000_000, imgs[0], imgs[1]))
        R_cur_prev = R_C_C0 @ R_prev.T
        gyro.append(T_B_L[:3, :3] @ R_cur_prev.T @ T_B_L[:3, :3].T)
        R_prev = R_C_C0
    return pin, out, gyro


def gyro_rotations(root: Path, frames: list[StereoFrame]) -> list[np.ndarray]:
    d = np.loadtxt(root / "mav0" / "imu0" / "data.csv", delimiter=",", comments="#")
    t, w = d[:, 0].astype(np.int64), d[:, 1:4]
    bias = w[(t >= frames[0].t_ns) & (t < frames[0].t_ns + 250_000_000)].mean(axis=0)
    out = [np.eye(3)]
    for a, b in zip(frames, frames[1:]):
        m = (t >= a.t_ns) & (t <= b.t_ns)
        out.append(Rotation.from_rotvec((w[m].mean(axis=0) - bias) * (b.t_ns - a.t_ns) * 1e-9).as_matrix())
    return out


def euroc_frames(root: Path, n: int) -> tuple[StereoRig, list[StereoFrame], list, float]:
    """(rig, first ``n`` decoded frames, gyro rotations R_Bprev_Bcur, decode CPU ms per pair) of a EuRoC folder."""
    seq = open_euroc(root)
    frames, gyro = [], []
    t0 = time.thread_time()
    for _, (f, imu) in zip(range(n), seq.frames_with_imu()):
        f.decode_right()  # decoded here (deferred otherwise), so the tracker's stages exclude decoding
        frames.append(f)
        gyro.append(None if imu is None else integrate_gyro(imu, None))
    return seq.rig, frames, gyro, (time.thread_time() - t0) * 1e3 / max(len(frames), 1)


def run(name: str, rig: StereoRig, frames: list, gyro: list, cfg: FrontendConfig, repeat: int) -> None:
    best = None
    for _ in range(repeat):
        tracker = StereoTracker(rig, cfg)
        for f, R in zip(frames, gyro):
            tracker.track(f, R)
        stats = tracker.stats()
        if best is None or stats["cpu_ms_per_stage"]["total"]["mean"] < best["cpu_ms_per_stage"]["total"]["mean"]:
            best = stats
    ms = best["cpu_ms_per_stage"]
    cells = "  ".join(f"{k} {ms[k]['mean']:5.2f}" for k in STAGES)
    feats = np.mean(best["features_per_frame"])
    stereo = np.mean(best["stereo_matches_per_frame"])
    stereo_mode = "kf-stereo" if cfg.stereo_on_keyframes_only else "all-stereo"
    print(f"{name:9s} {cfg.outlier_rejection.value:12s} {cfg.detector.value:10s} {stereo_mode:10s} | {cells} | "
          f"p95 total {ms['total']['p95']:5.2f} | tracks {feats:5.1f} stereo/frame {stereo:5.1f} kf {best['keyframes']}")


def frontend_config(pairs: list[str]) -> FrontendConfig:
    """FrontendConfig with ``KEY=VALUE`` overrides, each value read as YAML (as a config file's would be)."""
    return from_mapping(FrontendConfig, {k: yaml.safe_load(v) for k, _, v in (p.partition("=") for p in pairs)},
                        "frontend")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=ROOT)
    ap.add_argument("--repeat", type=int, default=3, help="runs per case; the fastest is reported")
    ap.add_argument("--threads", type=int, default=1, help="cv2.setNumThreads (1 = the one-core budget)")
    ap.add_argument("--outlier", choices=[m.value for m in OutlierRejection], action="append")
    ap.add_argument("--detector", choices=[d.value for d in Detector], action="append")
    ap.add_argument("--frames", type=int, default=80, help="length of the rotating (or the --euroc) sequence")
    ap.add_argument("--stereo-skip-after-failures", type=int, default=FrontendConfig().stereo_skip_after_failures,
                    help="FrontendConfig.stereo_skip_after_failures (a huge value disables the skipping)")
    ap.add_argument("--no-kf-stereo", action="store_true",
                    help="skip the stereo_on_keyframes_only variant (default: time both)")
    ap.add_argument("--euroc", type=Path, default=None, help="time this EuRoC folder instead (see above)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="FrontendConfig override for --euroc (repeatable), e.g. klt_backward_window_px=15")
    args = ap.parse_args()
    cv2.setNumThreads(args.threads)
    if args.euroc is not None:
        cfg = frontend_config(args.set)  # a wrong key fails before the frames are decoded
        rig, frames, gyro, decode_ms = euroc_frames(args.euroc, args.frames)
        print(f"cv2 {cv2.__version__}, threads {cv2.getNumThreads()}, decode {decode_ms:.2f} ms CPU per stereo pair")
        print("stage means in CPU ms per stereo frame (fastest of --repeat runs)")
        run(args.euroc.name[:9], rig, frames, gyro, cfg, args.repeat)
        return
    rig, frames, decode_ms = load(args.data)
    gyro = gyro_rotations(args.data, frames)
    pin, rot_frames, rot_gyro = rotating_sequence(rig, frames, args.frames)
    print(f"cv2 {cv2.__version__}, threads {cv2.getNumThreads()}, PNG decode {decode_ms:.2f} ms per stereo pair")
    print("stage means in ms per stereo frame (fastest of --repeat runs)")
    outliers = [OutlierRejection(m) for m in (args.outlier or ["pnp"])]
    detectors = [Detector(d) for d in (args.detector or ["fast"])]
    stereo_modes = [False] if args.no_kf_stereo else [False, True]
    for det in detectors:
        for mode in outliers:
            for kf_only in stereo_modes:
                cfg = FrontendConfig(outlier_rejection=mode, detector=det, stereo_on_keyframes_only=kf_only,
                                     stereo_skip_after_failures=args.stereo_skip_after_failures)
                run("standing", rig, frames, gyro, cfg, args.repeat)
                run("rotating", pin, rot_frames, rot_gyro, cfg, args.repeat)


if __name__ == "__main__":
    main()
