"""Map-then-localise benchmark pair (``vio bench map-synth-pair``, ``benchmarks/bench_map.py``).

Session A maps a room; session B flies through the same room and is localised in A's map
(``vio run B --map A``); B is also run alone. Sessions share one ground-truth world frame, so
"B in A" is evaluated with the alignment fitted on A (``vio eval B --align-from A``), fitting
nothing on B. Pairs (rendered once, cached in :func:`vio.sequences.cache_dir`):

* synthetic: two ``vio synth --scene-seed 2001`` flights (A ``--seed 0``, B ``--seed 1``: another path,
  other noise, starting elsewhere). Scene 2001 is not among the vocabulary's training rooms (1001-1004).
* semi-real: the real V1_01 ground truth and IMU rendered in room 2001 (enclosing the whole flight):
  A = seconds 0-S of V1_01, B = seconds S-2S (B starts in flight: moving initialisation).

Each run is a ``vio run`` in its own process (``--config`` passed on). This is a benchmark: it
measures and asserts nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vio.bench import last_stderr_line, markdown_table, vio_run

SCENE, OTHER_SCENE = 2001, 2002
PAIR_LABEL = "[map pair]"  # prefix of the printed commands


@dataclass(frozen=True)
class MapPair:
    """A named map-then-localise pair: ``semi_real`` or synthetic sessions of ``seconds`` [s] each."""

    name: str
    semi_real: bool = False
    seconds: float = 60.0


PAIRS: dict[str, MapPair] = {p.name: p for p in (MapPair("map-synth-pair"), MapPair("map-semireal-pair", True))}


def session(seconds: float, seed: int, scene_seed: int, semi_start_s: float | None = None,
            shared: Path | None = None) -> Path:
    """A cached session folder: synthetic (``seed``) or semi-real V1_01 from ``semi_start_s`` [s]."""
    from vio.datasets.synthetic import GENERATOR_VERSION, SynthConfig, generate
    from vio.sequences import cache_dir, find_shared, v101_paths

    if semi_start_s is None:
        name = f"mapbench-synth-{seconds:g}s-seed{seed}-scene{scene_seed}-gen{GENERATOR_VERSION}"
        cfg = SynthConfig(seconds=seconds, seed=seed, scene_seed=scene_seed)
    else:
        gt, imu = v101_paths(find_shared(shared))
        name = f"mapbench-semireal-{seconds:g}s-start{semi_start_s:g}-scene{scene_seed}-gen{GENERATOR_VERSION}"
        cfg = SynthConfig(seconds=seconds, seed=seed, scene_seed=scene_seed, start_s=semi_start_s,
                          trajectory_tum=str(gt), imu_csv=str(imu))
    folder = cache_dir() / name
    if not (folder / "mav0" / "cam0" / "data.csv").is_file():
        print(f"[map pair] rendering {name}", flush=True)
        generate(folder, cfg)
    return folder


def sessions(pair: MapPair, shared: Path | None = None) -> tuple[Path, Path]:
    """(session A, session B) folders of ``pair``."""
    s = pair.seconds
    if pair.semi_real:
        return session(s, 0, SCENE, 0.0, shared), session(s, 0, SCENE, s, shared)
    return session(s, 0, SCENE), session(s, 1, SCENE)


def _ate_config():
    from vio.eval.config import Alignment, EvalConfig

    return EvalConfig(align=Alignment.SE3, rpe=(), segments_m=())


def ate(gt: Any, run_dir: Path, alignment: Any = None, file: str = "trajectory.txt") -> float:
    """ATE RMSE [m] of ``run_dir/file`` against the ground truth ``gt`` (a Trajectory) after SE(3) alignment
    (fitted, or ``alignment`` as-is)."""
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.evaluate import evaluate

    res = evaluate(gt, read_tum(run_dir / file), _ate_config(), alignment=alignment)
    return float(res.ate_stats()["rmse"])


def a_alignment(a_gt: Any, a_run: Path) -> Any:
    """The SE(3) alignment of the mapping run ``a_run`` to its ground truth ``a_gt`` (what ``--align-from`` uses)."""
    from vio.datasets.trajectory_io import read_tum
    from vio.eval.evaluate import alignment_of

    return alignment_of(a_gt, read_tum(a_run / "trajectory.txt"), _ate_config())


def run_pair(pair: MapPair, out: Path, shared: Path | None = None, config: Path | None = None) -> dict[str, Any]:
    """Run A, B in A's map and B alone into ``out/{A,B_in_A,B_alone}``; evaluate; one row (JSON-able).

    A failed run gives ``{"name", "failed": its last stderr line}``.
    """
    from vio.datasets.groundtruth import read_ground_truth

    a_ds, b_ds = sessions(pair, shared)
    a_run, b_run, b_alone = out / "A", out / "B_in_A", out / "B_alone"
    for ds, run_dir, extra in ((a_ds, a_run, ()), (b_ds, b_run, ("--map", str(a_run))), (b_ds, b_alone, ())):
        proc = vio_run(ds, run_dir, *extra, config=config, label=PAIR_LABEL)
        if proc.returncode != 0:
            return {"name": pair.name, "failed": last_stderr_line(proc)}
    a_gt, b_gt = read_ground_truth(a_ds), read_ground_truth(b_ds)
    al = a_alignment(a_gt, a_run)
    st = json.loads((b_run / "stats.json").read_text())
    m = st.get("map") or {}
    reuse = (st.get("loop") or {}).get("reuse") or {}
    return {
        "name": pair.name, "semi_real": pair.semi_real, "seconds": pair.seconds, "A": str(a_ds), "B": str(b_ds),
        "ate_A_m": ate(a_gt, a_run),
        "ate_B_alone_m": ate(b_gt, b_alone),
        "ate_B_in_A_with_A_alignment_m": ate(b_gt, b_run, al),
        "ate_B_in_A_own_fit_m": ate(b_gt, b_run),
        "ate_B_odometry_with_A_alignment_m": ate(b_gt, b_run, al, "trajectory_odom.txt"),
        "B_relocalised": m.get("relocalised"),
        "B_relocalisation": m.get("relocalisation"),
        "B_start_in_map": m.get("start_in_map"),
        "B_map_matches": m.get("matches_accepted"),
        "B_map_keyframes_used": m.get("map_keyframes_used"),
        "B_map_keyframes": m.get("map_keyframes"),
        "B_reuse_map_anchors": reuse.get("map_anchors"),
        "B_loop_ms_cpu_per_kf": (st.get("loop") or {}).get("ms_total_cpu"),
    }


def run_later_start(pair: MapPair, out: Path, start_s: float, seconds: float, shared: Path | None = None,
                    config: Path | None = None) -> dict[str, Any]:
    """B from ``start_s`` [s] for ``seconds`` (another moving start in the same room) in the map of ``out/A``
    (made by :func:`run_pair`) and alone, into ``out/B_from_S{,_alone}``; one row (JSON-able)."""
    from vio.datasets.groundtruth import read_ground_truth

    a_ds, b_ds = sessions(pair, shared)
    a_run, span = out / "A", ("--start", f"{start_s:g}", "--seconds", f"{seconds:g}")
    b_run, b_alone = out / f"B_from_{start_s:g}", out / f"B_from_{start_s:g}_alone"
    for run_dir, extra in ((b_run, ("--map", str(a_run))), (b_alone, ())):
        proc = vio_run(b_ds, run_dir, *span, *extra, config=config, label=PAIR_LABEL)
        if proc.returncode != 0:
            return {"start_s": start_s, "failed": last_stderr_line(proc)}
    al, b_gt = a_alignment(read_ground_truth(a_ds), a_run), read_ground_truth(b_ds)
    m = json.loads((b_run / "stats.json").read_text()).get("map") or {}
    rel = m.get("relocalisation") or {}
    return {"start_s": start_s, "seconds": seconds, "ate_B_in_A_with_A_alignment_m": ate(b_gt, b_run, al),
            "ate_B_alone_m": ate(b_gt, b_alone), "relocalised_after_start_s": rel.get("after_start_s"),
            "relocalised_how": rel.get("how"), "start_in_map": m.get("start_in_map")}


def format_pairs(rows: list[dict[str, Any]]) -> str:
    """Markdown table of map-pair rows (ATE [cm]; relocalisation time after the first frame and the first keyframe)."""
    head = ("| pair | B in A, A's alignment [cm] | A alone [cm] | B alone [cm] | B in A, own fit [cm] | "
            "B odometry, A's alignment [cm] | relocalised after first frame / first keyframe [s] | "
            "map matches / projection anchors |")
    return markdown_table(head, rows, _pair_row)


def _pair_row(r: dict[str, Any]) -> str:
    rel = r.get("B_relocalisation") or {}
    when = ("not relocalised" if not r.get("B_relocalised") else
            f"{_f(rel.get('after_start_s'), '.2f')} / {_f(rel.get('after_first_keyframe_s'), '.2f')}")
    cm = [_f(None if r[k] is None else 100 * r[k], ".2f") for k in (
        "ate_B_in_A_with_A_alignment_m", "ate_A_m", "ate_B_alone_m", "ate_B_in_A_own_fit_m",
        "ate_B_odometry_with_A_alignment_m")]
    return (f"| {r['name']} | " + " | ".join(cm) + f" | {when} | {r.get('B_map_matches')} / "
            f"{r.get('B_reuse_map_anchors')} |")


def _f(v: float | None, fmt: str) -> str:
    return "n/a" if v is None else format(v, fmt)
