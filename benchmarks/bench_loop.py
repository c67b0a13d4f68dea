"""Loop-closure benchmark: ATE with and without loop closure, false loops, cost.

``python benchmarks/bench_loop.py [--out bench_loop] [--datasets DIR] [--main-thread] [NAME ...]``
(``--datasets DIR``: use ``DIR/NAME`` when it exists instead of generating; each run folder
``OUT/NAME`` already holding a ``stats.json`` is re-evaluated, not re-run).

Sequences (generated once and cached by ``vio.sequences.synth_cached``):

* ``loop-90-seedS``: ``vio synth --loop --seconds 90 --seed S`` (closed path flown repeatedly),
* ``semireal-v101-145``: the real V1_01 ground truth (145 s, revisits its area) rendered in a
  synthetic room, with the real V1_01 IMU,
* ``norevisit-semireal-v101-50-90``: seconds 50-90 of the semi-real sequence (``vio run --start 50
  --seconds 40``, moving initialisation), where the flight does not come back to a place:
  ``revisits()`` finds no ground-truth pair >= 15 s apart with the cameras within 3 m and their
  optical axes within 60 deg (every default ``vio synth`` flight does revisit, so none qualifies;
  the first 40 s of V1_01 do not qualify either: a loop between views 1.8 m and 31 deg apart was
  found there and verified correct to 1.7 cm): any accepted loop is a false positive,
* ``repeated-texture-40-seed7``: the default synthetic flight (40 s, seed 7) in a room whose walls
  and floor repeat one 1 m texture patch (:func:`repeated_texture_dataset`).

Each sequence runs once through ``vio run`` (loop closure on); ``trajectory_odom.txt`` of the
same run is the odometry-only result (the loop closer never feeds back into the odometry, so
it equals a ``--no-loop-closure`` run). ATE: SE(3)-aligned RMSE (``vio.eval``).

Cost: ``stats.json``'s per-keyframe loop timings (ORB description + bag of words, then
recognition + verification; "CPU": the thread CPU time of the whole step). By default detection runs in its worker thread next to the
odometry, so these include waiting for the CPU and the GIL; ``--main-thread`` (with
``taskset -c 0``) measures the detection alone, one keyframe after the other.

False loops: an accepted loop is *false* when its relative pose ``T_match_query`` disagrees with
the ground truth relative pose of the two keyframes by more than 0.3 m or 5 deg (a loop between
two places that do not overlap fails this by construction).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

SEQUENCES = {
    "loop-90-seed0": dict(seconds=90.0, seed=0, loop=True),
    "loop-90-seed1": dict(seconds=90.0, seed=1, loop=True),
    "loop-90-seed2": dict(seconds=90.0, seed=2, loop=True),
    "semireal-v101-145": dict(seconds=145.0, seed=0, semi=True),
    "norevisit-semireal-v101-50-90": dict(seconds=145.0, seed=0, semi=True, run_start=50.0, run_seconds=40.0),
    "repeated-texture-40-seed7": dict(seconds=40.0, seed=7, repeated=True),
}
DEFAULT = ("loop-90-seed0", "loop-90-seed1", "loop-90-seed2", "semireal-v101-145", "norevisit-semireal-v101-50-90",
           "repeated-texture-40-seed7")
FALSE_TRANS_M, FALSE_ROT_DEG = 0.3, 5.0


TILE_M = 1.0  # period of the repeated wall/floor texture [m]


def repeated_texture_dataset(seconds: float, seed: int) -> Path:
    """A default synthetic flight in a room whose walls and floor repeat one 1 m texture patch.

    The scene generator has no such option: this benchmark wraps
    ``vio.datasets.scene.make_texture`` (in this process only) so that every wall and floor
    texture is its own top-left ``TILE_M`` x ``TILE_M`` patch tiled (the checker markers painted
    afterwards still break the symmetry a little, like real posters would).
    """
    from vio.sequences import cache_dir
    from vio.datasets import scene as scene_mod
    from vio.datasets.synthetic import SynthConfig, generate

    folder = cache_dir() / f"repeated-{seconds:g}s-seed{seed}-tile{TILE_M:g}"
    if (folder / "mav0" / "cam0" / "data.csv").is_file():
        return folder
    original = scene_mod.make_texture

    def tiled(rng, nu, nv, texel_m, brightness=1.0, style=scene_mod.SurfaceStyle.WALL):
        tex = original(rng, nu, nv, texel_m, brightness, style)
        if style in (scene_mod.SurfaceStyle.WALL, scene_mod.SurfaceStyle.FLOOR):
            n = max(8, int(round(TILE_M / texel_m)))
            patch = tex[:n, :n]
            tex = np.tile(patch, (-(-nv // n), -(-nu // n)))[:nv, :nu].copy()
        return tex

    scene_mod.make_texture = tiled
    try:
        generate(folder, SynthConfig(seconds=seconds, seed=seed))
    finally:
        scene_mod.make_texture = original
    return folder


def dataset(spec: dict) -> Path:
    from vio.sequences import find_shared, synth_cached, v101_paths

    if spec.get("repeated"):
        return repeated_texture_dataset(spec["seconds"], spec["seed"])
    if spec.get("semi"):
        v101_gt, v101_imu = v101_paths(find_shared(None))
        return synth_cached(spec["seconds"], spec["seed"], trajectory_tum=v101_gt, imu_csv=v101_imu)
    return synth_cached(spec["seconds"], spec["seed"], loop=spec.get("loop", False))


def ate(gt, path: Path) -> float:
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.config import Alignment, EvalConfig
    from vio.eval.evaluate import evaluate

    res = evaluate(gt, read_tum(path), EvalConfig(align=Alignment.SE3, rpe=()))
    return float(np.sqrt(np.mean(res.ate_trans_m ** 2)))


def classify_loops(gt, loops: list[dict]) -> list[dict]:
    """Ground-truth check of each accepted loop (body frame relative pose)."""
    from vio.trajectory import interpolate

    out = []
    for lp in loops:
        t = np.array([lp["match_t_ns"], lp["query_t_ns"]], np.int64)
        g = interpolate(gt, t).matrices()
        T_gt = np.linalg.inv(g[0]) @ g[1]
        dt = float(np.linalg.norm(np.asarray(lp["t_match_query_m"]) - T_gt[:3, 3]))
        R_est = Rotation.from_rotvec(lp["rotvec_match_query_rad"]).as_matrix()
        dr = float(np.degrees(np.linalg.norm(Rotation.from_matrix(R_est.T @ T_gt[:3, :3]).as_rotvec())))
        out.append({"query_kf": lp["query_kf"], "match_kf": lp["match_kf"], "inliers": lp["inliers"],
                    "err_m": dt, "err_deg": dr, "false": dt > FALSE_TRANS_M or dr > FALSE_ROT_DEG,
                    "gap_s": (lp["query_t_ns"] - lp["match_t_ns"]) * 1e-9})
    return out


def revisits(gt, R_B_C: np.ndarray, min_gap_s: float = 15.0, max_dist_m: float = 3.0, max_angle_deg: float = 60.0
              ) -> int:
    """Ground-truth revisits: 1 Hz samples i > j, t_i - t_j >= min_gap_s, camera within max_dist_m and
    optical axes within max_angle_deg (a sequence with 0 has no place a true loop could close)."""
    from vio.trajectory import interpolate

    t = np.arange(gt.t_ns[0], gt.t_ns[-1], 10**9, dtype=np.int64)
    T = interpolate(gt, t).matrices()
    p, z = T[:, :3, 3], (T[:, :3, :3] @ R_B_C)[:, :, 2]
    gap = (t[:, None] - t[None, :]) >= int(min_gap_s * 1e9)
    close = np.linalg.norm(p[:, None] - p[None, :], axis=2) <= max_dist_m
    aligned = (z @ z.T) >= np.cos(np.radians(max_angle_deg))
    return int((gap & close & aligned).sum())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("names", nargs="*", default=list(DEFAULT))
    ap.add_argument("--out", type=Path, default=Path("bench_loop"))
    ap.add_argument("--datasets", type=Path, default=None,
                    help="folder with already generated sequences named like the benchmark names (else generate)")
    ap.add_argument("--main-thread", action="store_true",
                    help="run loop detection in the main thread (loop.worker_thread: false): its per-keyframe "
                         "cost is then measured without sharing the CPU with the odometry (pin with taskset -c 0)")
    args = ap.parse_args()
    config = None
    if args.main_thread:
        args.out.mkdir(parents=True, exist_ok=True)
        config = args.out / "loop_main_thread.yaml"
        config.write_text("loop:\n  worker_thread: false\n")
    from vio.datasets.euroc import open_euroc
    from vio.datasets.trajectory_io import read_tum

    rows = []
    for name in args.names:
        spec = SEQUENCES[name]
        ds = args.datasets / name if args.datasets and (args.datasets / name).is_dir() else dataset(spec)
        run_dir = args.out / name
        if not (run_dir / "stats.json").is_file():
            cmd = [sys.executable, "-m", "vio", "-q", "run", str(ds), "--out", str(run_dir)]
            if config is not None:
                cmd += ["--config", str(config)]
            if spec.get("run_seconds"):
                cmd += ["--start", str(spec.get("run_start", 0.0)), "--seconds", str(spec["run_seconds"])]
            proc = subprocess.run(cmd, capture_output=True, text=True)
            if proc.returncode != 0:
                rows.append({"name": name, "failed": (proc.stderr.strip().splitlines() or ["?"])[-1]})
                continue
        stats = json.loads((run_dir / "stats.json").read_text())
        gt = open_euroc(ds).ground_truth
        if spec.get("run_seconds"):
            t_a = gt.t_ns[0] + int(spec.get("run_start", 0.0) * 1e9)
            keep = (gt.t_ns >= t_a) & (gt.t_ns <= t_a + int(spec["run_seconds"] * 1e9))
            gt = type(gt)(gt.t_ns[keep], gt.p_W_X[keep], gt.R_W_X[keep], gt.frame)
        loops = classify_loops(gt, stats["loop_closures"])
        seq = open_euroc(ds)
        lstat = stats.get("loop", {})
        row = {
            "name": name, "keyframes": stats["keyframes"],
            "ate_odom_m": ate(gt, run_dir / "trajectory_odom.txt"), "ate_lc_m": ate(gt, run_dir / "trajectory.txt"),
            "loops_accepted": stats["loop_closures_accepted"], "loop_candidates": stats["loop_candidates"],
            "loop_rejected": stats["loop_rejected"], "false_loops": sum(lp["false"] for lp in loops),
            "gt_revisit_pairs_1hz": revisits(gt, np.asarray(seq.rig.left.T_B_C)[:3, :3]),
            "loop_err_m_max": max((lp["err_m"] for lp in loops), default=None),
            "ms_features_mean": (lstat.get("ms_features") or {}).get("mean"),
            "ms_recognition_verification_mean": (lstat.get("ms_recognition_verification") or {}).get("mean"),
            "ms_loop_total_mean": (lstat.get("ms_total") or {}).get("mean"),
            "ms_loop_total_cpu_mean": (lstat.get("ms_total_cpu") or {}).get("mean"),
            "loop_worker_thread": lstat.get("worker_thread"),
            "posegraph_online_ms": lstat.get("posegraph_online_ms"),
            "posegraph_final_ms": lstat.get("posegraph_final_ms"),
            "online_jump_m": lstat.get("online_jump_m"),
            "loops": loops,
        }
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "loops"}), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_loop.json").write_text(json.dumps(rows, indent=2) + "\n")
    lines = ["| sequence | KFs | ATE odom [m] | ATE LC [m] | ratio | loops | false | candidates | rejected | "
             "features / recog+verif / total (CPU) [ms/KF] | pose graph online mean [ms] | GT revisits |", "|" + "---|" * 12]
    for r in rows:
        if "failed" in r:
            lines.append(f"| {r['name']} | FAILED: {r['failed']} |")
            continue
        pg = (r["posegraph_online_ms"] or {}).get("mean")
        lines.append(
            f"| {r['name']} | {r['keyframes']} | {r['ate_odom_m']:.4f} | {r['ate_lc_m']:.4f} | "
            f"{r['ate_lc_m'] / r['ate_odom_m']:.2f} | {r['loops_accepted']} | {r['false_loops']} | "
            f"{r['loop_candidates']} | {r['loop_rejected']} | {r['ms_features_mean'] or 0:.1f} / "
            f"{r['ms_recognition_verification_mean'] or 0:.1f} / {r['ms_loop_total_mean'] or 0:.1f}"
            f" ({r['ms_loop_total_cpu_mean'] or 0:.1f})"
            f"{' (worker thread)' if r['loop_worker_thread'] else ' (main thread)'} | {pg if pg is None else round(pg, 1)} | "
            f"{r['gt_revisit_pairs_1hz']} |")
    (args.out / "bench_loop.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
