"""Soak benchmark: a long run must keep memory flat and its time per frame constant.

Usage: ``python benchmarks/bench_soak.py [SEQUENCE | --dataset DIR] [--seconds N] [--every S] [--no-loop-closure]
[--out DIR]``
or ``python benchmarks/bench_soak.py --from-run RUN_DIR [--dataset DIR]`` (summarise a finished run).

Runs ``vio run`` in a child process on a long synthetic loop flight (``soak-10min`` by default,
generated once and cached, see :mod:`vio.sequences`), then prints from ``stats["timeline"]``
(:mod:`vio.timeline`): RSS at 10 / 50 / 100 % of the run, wall and CPU time per frame in each tenth
of the run, the real-time factor (wall and CPU), the ATE, and two verdicts: RSS flat (growth from
50 % to 100 % under 5 %) and time per frame grown (CPU, last tenth over the second by more than 10 %).
CPU time (the child's user + system time, all its threads) is the figure to trust on a shared
machine; the load average before and after is recorded. A benchmark, not a test: nothing asserts.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequence", nargs="?", default="soak-10min", help="bench sequence name (vio.sequences.SEQUENCES)")
    ap.add_argument("--dataset", type=Path, default=None, help="a EuRoC folder instead of a named sequence")
    ap.add_argument("--seconds", type=float, default=None, help="process only the first N seconds")
    ap.add_argument("--every", type=float, default=None, help="timeline_every_s [s] (default: the config's)")
    ap.add_argument("--config", type=Path, default=None, help="vio config YAML")
    ap.add_argument("--no-loop-closure", action="store_true", help="odometry only (what the keyframe database costs)")
    ap.add_argument("--from-run", type=Path, default=None, help="summarise this finished run folder; no new run")
    ap.add_argument("--out", type=Path, default=Path("soak_out"))
    args = ap.parse_args()

    from vio.bench import evaluate_run
    from vio.timeline import soak_summary

    dataset = args.dataset
    if dataset is None and args.from_run is None:
        from vio.sequences import SEQUENCES, bench_dataset, find_shared

        dataset, _ = bench_dataset(SEQUENCES[args.sequence], find_shared(None))
    load_before = os.getloadavg()
    cpu_s = None
    if args.from_run is None:
        run_dir = args.out / "run"
        cmd = [sys.executable, "-m", "vio", "-q", "run", str(dataset), "--out", str(run_dir)]
        if args.seconds is not None:
            cmd += ["--seconds", str(args.seconds)]
        cmd += _config_args(args.config, args.every, args.out) + ["--no-loop-closure"] * args.no_loop_closure
        print(f"[soak] {' '.join(cmd)}", flush=True)
        ru0, w0 = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        ru1, wall_s = resource.getrusage(resource.RUSAGE_CHILDREN), time.perf_counter() - w0
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return 1
        cpu_s = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    else:
        run_dir = args.from_run
        stats0 = json.loads((run_dir / "stats.json").read_text())
        dataset = dataset or Path(stats0.get("dataset", ""))
    load_after = os.getloadavg()
    stats = json.loads((run_dir / "stats.json").read_text())
    samples = stats.get("timeline") or []
    soak = soak_summary(samples)
    ev = evaluate_run(run_dir, Path(dataset), None)
    duration = stats.get("sequence_duration_s") or 0.0
    result = {
        "dataset": str(dataset), "frames": stats.get("frames"), "keyframes": stats.get("keyframes"),
        "duration_s": duration, "wall_time_s": stats.get("wall_time_s"), "real_time_factor": stats.get("real_time_factor"),
        "child_cpu_s": cpu_s, "cpu_real_time_factor": duration / cpu_s if cpu_s else None,
        "peak_rss_mb": stats.get("peak_rss_mb"), "ate_se3_m": ev["se3"]["ate"]["rmse"],
        "ate_posyaw_m": ev["posyaw"]["ate"]["rmse"], "loops_accepted": stats.get("loop_closures_accepted"),
        "load_before": load_before, "load_after": load_after, "soak": soak,
        "place_db": (stats.get("loop") or {}).get("place_db"),
        "posegraph_online_ms": (stats.get("loop") or {}).get("posegraph_online_ms"),
        "posegraph_final_ms": (stats.get("loop") or {}).get("posegraph_final_ms"),
        "online_jump_m": (stats.get("loop") or {}).get("online_jump_m"),
    }
    text = format_report(result, samples)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "soak.json").write_text(json.dumps(result, indent=2) + "\n")
    (args.out / "soak.md").write_text(text + "\n")
    return 0


def _config_args(config: Path | None, every: float | None, out: Path) -> list[str]:
    """``--config`` for the child: the given file, with ``timeline_every_s`` overridden when ``every`` is set."""
    if every is None:
        return ["--config", str(config)] if config else []
    import yaml

    data = yaml.safe_load(config.read_text()) if config else {}
    data = data or {}
    data["timeline_every_s"] = float(every)
    out.mkdir(parents=True, exist_ok=True)
    fd, path = tempfile.mkstemp(suffix=".yaml", prefix="soak_config_", dir=out)
    with os.fdopen(fd, "w") as f:
        yaml.safe_dump(data, f)
    return ["--config", path]


def format_report(r: dict, samples: list[dict]) -> str:
    """Markdown: the summary lines, then one row per tenth of the run."""
    from vio.timeline import at_fraction, tenths

    s = r["soak"]

    def f(v: float | None, fmt: str = ".1f") -> str:
        return "n/a" if v is None else format(v, fmt)

    lines = [
        f"dataset {r['dataset']}: {r['frames']} frames, {f(r['duration_s'])} s of data, {r['keyframes']} keyframes, "
        f"{r['loops_accepted']} loops accepted, {s['samples']} timeline samples",
        f"real-time factor: wall {f(r['real_time_factor'], '.2f')}, CPU {f(r['cpu_real_time_factor'], '.2f')} "
        f"(child CPU {f(r['child_cpu_s'])} s, wall {f(r['wall_time_s'])} s)",
        f"ATE se3 {f(r['ate_se3_m'], '.4f')} m, posyaw {f(r['ate_posyaw_m'], '.4f')} m",
        f"RSS at 10 / 50 / 100 %: {f(s.get('rss_mb_10'))} / {f(s.get('rss_mb_50'))} / {f(s.get('rss_mb_100'))} MiB "
        f"(peak {f(r['peak_rss_mb'])} MiB); growth 50 -> 100 %: {f(_pct(s.get('rss_growth_50_100')), '+.1f')} % -> "
        f"RSS flat: {_yes(s.get('rss_flat'))}",
        f"CPU ms/frame 2nd tenth {f((s.get('cpu_ms_per_frame_tenths') or [None, None])[1], '.2f')}, last tenth "
        f"{f(s.get('cpu_ms_per_frame_last10'), '.2f')}: {f(_pct(s.get('cpu_growth_2nd_to_last10')), '+.1f')} % -> "
        f"time per frame grows: {_yes(s.get('time_grows'))}",
        f"load average (1/5/15 min) before {_load(r['load_before'])}, after {_load(r['load_after'])}",
    ]
    if r.get("place_db"):
        db, pg, jump = r["place_db"], r.get("posegraph_online_ms") or {}, r.get("online_jump_m") or {}
        lines.append(f"place database: {db['kept']} keyframes kept, culled {db['culled_verified']} (verified match) + "
                     f"{db['culled_pose']} (pose after a loop); online pose graph (window {db['posegraph_window_kf']} "
                     f"keyframes): {pg.get('count', 0)} solves, mean {f(pg.get('mean'))} ms, max {f(pg.get('max'))} ms "
                     f"(wall); final {f(r.get('posegraph_final_ms'))} ms; largest online jump "
                     f"{f(None if jump.get('max') is None else 100 * jump['max'], '.2f')} cm")
    lines += [
        "",
        "| tenth | data time [s] | wall ms/frame | CPU ms/frame | RSS at end [MiB] | keyframes "
        "| place-database keyframes | landmarks in window | pose graph CPU ms/frame: solve + states |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    wall, cpu = tenths(samples, "ms_per_frame"), tenths(samples, "cpu_ms_per_frame")
    t_end = samples[-1]["t_s"] if samples else 0.0
    prev: dict = {}
    for i in range(10):
        end = at_fraction(samples, (i + 1) / 10.0) or {}
        pg = "n/a"
        if end.get("posegraph_cpu_ms") is not None and end.get("frame", 0) > prev.get("frame", 0):
            n = end["frame"] - prev.get("frame", 0)
            pg = (f"{(end['posegraph_cpu_ms'] - prev.get('posegraph_cpu_ms', 0.0)) / n:.2f} + "
                  f"{(end['posegraph_states_cpu_ms'] - prev.get('posegraph_states_cpu_ms', 0.0)) / n:.2f}")
        prev = end
        lines.append(f"| {i + 1} | {f(i * t_end / 10, '.0f')}-{f((i + 1) * t_end / 10, '.0f')} | {f(wall[i], '.2f')} | "
                     f"{f(cpu[i], '.2f')} | {f(end.get('rss_mb'))} | {end.get('keyframes', 'n/a')} | "
                     f"{end.get('place_db_keyframes', 'n/a')} | {end.get('landmarks_in_window', 'n/a')} | {pg} |")
    return "\n".join(lines)


def _pct(v: float | None) -> float | None:
    return None if v is None else 100.0 * v


def _yes(v: bool | None) -> str:
    return "n/a" if v is None else ("yes" if v else "no")


def _load(load: tuple[float, float, float] | list[float]) -> str:
    return " / ".join(f"{x:.1f}" for x in load)


if __name__ == "__main__":
    raise SystemExit(main())
