"""Map benchmark: map one session, localise a second one in it; refusal of another room; load speed and size.

``python benchmarks/bench_map.py [--seconds 60] [--semi-real] [--config FILE] [--out bench_map]``

The pair's three runs (A, B in A's map, B alone) and their evaluation are :func:`vio.mappair.run_pair`,
which ``vio bench map-synth-pair`` / ``map-semireal-pair`` also run; this script adds the other room,
``--update-map``, the load benchmark and, with ``--b-starts``, B from later (moving) starts. Pairs (rendered once and cached in ``vio.sequences.cache_dir()``):

* synthetic: two ``vio synth --scene-seed 2001`` flights through the same room (session A
  ``--seed 0``, session B ``--seed 1``: another path, other noise, starting elsewhere), in one
  ground-truth world frame; the other room is ``--scene-seed 2002 --seed 3`` (half as long).
  Scene seeds 2001/2002 are not among the vocabulary's training rooms (1001-1004).
* ``--semi-real``: the real V1_01 ground truth and IMU rendered in one room (``--scene-seed 2001``
  encloses the whole flight): A = seconds 0-S of V1_01, B = seconds S-2S (the Vicon frame is
  shared; B starts in flight, so it uses the moving initialisation).

Steps: ``vio run A`` (writes ``A/map``); ``vio run B --map A`` (localised); ``vio run B`` without a
map (B's own accuracy); ``vio run OTHER --map A`` (must not relocalise, and fails with
``--require-map``); ``vio run B --map A --update-map`` (the merged map's size). ATE: RMSE after
SE(3) alignment; "B in A's map" applies the alignment of A onto its ground truth to B, fitting
nothing on B (``vio eval B --align-from A``). Targets: B relocalised within 1 s of its first
frame (and of its first estimate), that ATE <= 1.5 cm and <= ATE(A) + ATE(B alone).

Map load time: a map of ``--load-minutes`` (10) minutes is synthesised by repeating A's keyframes
(A's keyframe rate, descriptors and all), saved, and loaded (``load_map``, best of 3; CPU time
``time.process_time``, the machine is shared) and indexed for place recognition (``set_map``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path

import numpy as np

from vio.datasets.trajectory_io import read_tum
from vio.bench import last_stderr_line, vio_run
from vio.mappair import OTHER_SCENE, PAIR_LABEL, MapPair, run_later_start, run_pair, session
from vio.mapstore import ARRAYS, VioMap, load_map, save_map


def load_benchmark(a_map: VioMap, minutes: float, folder: Path, first_t_ns: int) -> dict:
    """Save a ``minutes``-long map made by repeating ``a_map``'s keyframes; time loading and indexing it."""
    from vio.frontend.loop import KeyframeFeatures, LoopDetector
    from vio.mapstore import build_arrays

    k = a_map.num_keyframes
    span_s = (a_map.arrays["kf_t_ns"][-1] - first_t_ns) * 1e-9
    reps = int(np.ceil(minutes * 60 / max(span_s, 1e-9)))
    feats = [a_map.features(i) for i in range(k)] * reps
    n = len(feats)
    t = first_t_ns + np.arange(n, dtype=np.int64) * int(minutes * 60e9 / n)
    T = np.tile(a_map.T_W_B, (reps, 1, 1))
    edges = [(i, i + 1, np.eye(4), np.eye(6) * 1e-4, 0, True) for i in range(n - 1)]
    big = VioMap(a_map.camera, a_map.vocabulary_sha256,
                 build_arrays(t, np.zeros(n, np.int16), T, feats, edges), ({"synthesised": True},))
    shutil.rmtree(folder, ignore_errors=True)
    save_map(folder, big)
    best_cpu = best_wall = np.inf
    for _ in range(3):
        cpu, wall = time.process_time(), time.perf_counter()
        loaded = load_map(folder)
        best_cpu, best_wall = min(best_cpu, time.process_time() - cpu), min(best_wall, time.perf_counter() - wall)
    assert loaded.equals(big)
    det = LoopDetector(a_map.camera)
    cpu = time.process_time()
    ta = loaded.arrays["kf_t_ns"]
    det.set_map([KeyframeFeatures(j, int(ta[j]), *loaded.features(j)) for j in range(n)])
    index_cpu = time.process_time() - cpu
    size = (folder / ARRAYS).stat().st_size
    return {"minutes": minutes, "keyframes": n, "file_mb": size / 2**20, "bytes_per_keyframe": size / n,
            "load_cpu_s": best_cpu, "load_wall_s": best_wall, "index_cpu_s": index_cpu}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each session [s]")
    ap.add_argument("--semi-real", action="store_true", help="the V1_01 pair instead of the synthetic one")
    ap.add_argument("--shared", type=Path, default=None, help="shared data folder (semi-real)")
    ap.add_argument("--config", type=Path, default=None, help="YAML overrides for every run")
    ap.add_argument("--load-minutes", type=float, default=10.0)
    ap.add_argument("--out", type=Path, default=Path("bench_map"))
    ap.add_argument("--b-starts", type=float, nargs="*", default=[],
                    help="also run B from these later starts [s] (other moving starts), --b-seconds long")
    ap.add_argument("--b-seconds", type=float, default=30.0)
    args = ap.parse_args()
    pair = MapPair("map-semireal-pair" if args.semi_real else "map-synth-pair", args.semi_real, args.seconds)
    out = args.out / ("semireal" if args.semi_real else "synth")
    out.mkdir(parents=True, exist_ok=True)
    cpu = time.process_time()
    rows = run_pair(pair, out, args.shared, args.config)  # A, B in A's map, B alone (vio.mappair)
    if "failed" in rows:
        print(json.dumps(rows, indent=2))
        return 1
    a_run = out / "A"
    a_map = load_map(a_run)
    rows["A_keyframes"] = a_map.num_keyframes
    rows["A_map_bytes_per_keyframe"] = (a_run / "map" / ARRAYS).stat().st_size / a_map.num_keyframes

    other_ds = session(args.seconds / 2, 3, OTHER_SCENE)
    rows["other"] = str(other_ds)
    vio_run(other_ds, out / "other_in_A", "--map", str(a_run), config=args.config, label=PAIR_LABEL)
    om = json.loads((out / "other_in_A" / "stats.json").read_text())["map"]
    rows["other_room_relocalised"] = om["relocalised"]
    rows["other_room_rejections"] = om["recognition"]["rejections"]
    req = vio_run(other_ds, out / "other_in_A_required", "--map", str(a_run), "--require-map", config=args.config,
                  label=PAIR_LABEL)
    rows["other_room_require_map"] = (f"refused (exit {req.returncode}): {last_stderr_line(req)}"
                                      if req.returncode else "ran (unexpected)")

    vio_run(Path(rows["B"]), out / "B_update", "--map", str(a_run), "--update-map", config=args.config,
            label=PAIR_LABEL)
    merged = load_map(out / "B_update")
    rows["merged_keyframes"] = merged.num_keyframes
    rows["merged_sessions"] = len(merged.sessions)
    rows["load"] = load_benchmark(a_map, args.load_minutes, out / "map_10min", int(read_tum(a_run / "trajectory.txt").t_ns[0]))
    rows["later_starts"] = [run_later_start(pair, out, s, args.b_seconds, args.shared, args.config)
                            for s in args.b_starts]
    rows["cpu_s_this_process"] = time.process_time() - cpu  # the runs are child processes: not included
    ok_ate = rows["ate_B_in_A_with_A_alignment_m"] <= min(0.015, rows["ate_A_m"] + rows["ate_B_alone_m"])
    rel = rows["B_relocalisation"] or {}  # 0.0 s is a success: test for None, not falsiness

    def within_1s(key: str) -> bool:
        return rel.get(key) is not None and rel[key] <= 1.0

    rows["targets"] = {"relocalised_within_1s_of_the_first_frame": within_1s("after_start_s"),
                       "relocalised_within_1s_of_the_first_estimate": within_1s("after_first_keyframe_s"),
                       "ate": bool(ok_ate), "other_room_refused": not om["relocalised"],
                       "load_under_1s": rows["load"]["load_wall_s"] < 1.0}
    (out / "bench_map.json").write_text(json.dumps(rows, indent=2) + "\n")
    print(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
