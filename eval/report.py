"""Reports of one evaluation: ``report.json``, ``per_pose_errors.csv``, ``report.md``, ``report.html``.

Everything needed to reproduce a number is recorded: alignment and its
parameters, association settings, matched/total poses, both time ranges,
tool and dependency versions, the full effective config.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import platform
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from vio import __version__
from vio.configtools import to_mapping
from vio.eval.config import Alignment
from vio.eval.csvtext import csv_rows, python_rows
from vio.eval.evaluate import EvalResult
from vio.eval.metrics import STAT_KEYS, stats
from vio.fsutil import atomic_output_dir

SCHEMA_VERSION = 1

ALIGN_STATEMENT = {
    Alignment.POSYAW: "4-DoF position + yaw alignment (Zhang & Scaramuzza 2018, as rpg_trajectory_evaluation and "
    "OpenVINS): gravity is observable for VIO, so roll and pitch errors are kept",
    Alignment.SE3: "SE(3) Umeyama alignment (rotation + translation), as evo -a",
    Alignment.SIM3: "Sim(3) Umeyama alignment (rotation + translation + scale), as evo -as",
    Alignment.NONE: "no alignment: the estimate is compared in its own world frame",
}


#: Plot names in report order with their section titles (:func:`vio.eval.plots.render_all` draws them).
PLOT_TITLES = {
    "trajectory": "Top and side view",
    "error_map": "Trajectory coloured by error",
    "ate": "Absolute error over time",
    "xyz": "Position over time",
    "rpy": "Orientation over time",
    "segments": "Relative error per sub-trajectory length",
    "rpe": "Relative pose error",
    "occupancy": "Occupancy grid of the dense map (top down, with the trajectory)",
}


def _version(name: str) -> str:
    """A library's version without importing it (matplotlib alone costs more than a plot-less report)."""
    module = sys.modules.get(name)
    if module is not None:
        return str(module.__version__)
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(name)
    except PackageNotFoundError:
        return "not installed"


def versions() -> dict[str, str]:
    """Versions of the tool and of the libraries that change the numbers or plots."""
    return {
        "vio": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": _version("scipy"),
        "matplotlib": _version("matplotlib"),
    }


def _range_s(r: tuple[int, int]) -> list[float]:
    return [r[0] * 1e-9, r[1] * 1e-9]


def alignment_statement(res: EvalResult) -> str:
    a = res.alignment
    text = ALIGN_STATEMENT[a.method]
    if a.method is not Alignment.NONE:
        first = res.config.align_first_s
        text += f"; computed on {a.n_used} of {res.association.pairs} matched poses"
        if first is not None:
            text += f" (the first {first:g} s)"
    return text


def report_dict(res: EvalResult, inputs: dict[str, Any] | None = None, extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The content of ``report.json`` (metrics, alignment, association, plus reproducibility keys: tool and dependency versions)."""
    a, s = res.alignment, res.association
    cfg = res.config
    rpe = []
    for r in res.rpe:
        rpe.append({
            "delta": float(r.spec.delta),
            "unit": r.spec.unit.value,
            "all_pairs": bool(r.spec.all_pairs),
            "pairs": int(len(r.i)),
            "pairs_from": "reference" if cfg.pairs_from_reference else "estimate",
            "trans": stats(r.trans_m),
            "rot_deg": stats(r.rot_deg),
        })
    segs = []
    for g in res.segments:
        segs.append({
            "length_m": float(g.length_m),
            "pairs": int(len(g.i)),
            "trans_m": stats(g.trans_m),
            "trans_pct": stats(g.trans_pct),
            "rot_deg_per_m": stats(g.rot_deg_per_m),
        })
    gt_len = res.gt.path_length_m()
    out: dict[str, Any] = {
        "schema_version": SCHEMA_VERSION,
        "align": a.method.value,
        "pairs": s.pairs,
        "ate": res.ate_stats(),
        "ate_rot_deg": res.ate_rot_stats(),
        "rpe": rpe,
        "segments": segs,
        "alignment": {
            "method": a.method.value,
            "statement": alignment_statement(res),
            "rotation": a.rotation.tolist(),
            "translation_m": a.translation.tolist(),
            "scale": a.scale,
            "yaw_deg": a.yaw_deg(),
            "n_used": a.n_used,
            "from_orientations": a.from_orientations,
            "align_first_s": cfg.align_first_s,
            "scale_error_pct": 100.0 * (a.scale - 1.0) if a.method is Alignment.SIM3 else None,
        },
        "association": {
            "method": "nearest timestamp (evo associate_trajectories)",
            "t_max_diff_s": s.max_diff_s,
            "t_offset_s": s.offset_s,
            "matched": s.pairs,
            "gt_total": s.n_gt,
            "est_total": s.n_est,
            "gt_matched_pct": 100.0 * s.pairs / s.n_gt,
            "est_matched_pct": 100.0 * s.pairs / s.n_est,
            "gt_time_range_s": _range_s(s.gt_range_ns),
            "est_time_range_s": _range_s(s.est_range_ns),
            "matched_time_range_s": _range_s((int(res.gt.t_ns[0]), int(res.gt.t_ns[-1]))),
        },
        "path_length_m": {"gt": gt_len, "est_aligned": res.est_aligned.path_length_m()},
        "duration_s": res.gt.duration_s,
        "rpe_settings": {"rel_delta_tol": cfg.rel_delta_tol, "pairs_from_reference": cfg.pairs_from_reference},
        "segment_settings": {
            "lengths_m": [g.length_m for g in res.segments],
            "from_percent": list(cfg.segments_pct) if cfg.segments_pct is not None else None,
            "tolerance": cfg.segment_tol,
            "start_alignment": "6-DoF per segment start (rpg relative error); global alignment enters via its scale",
            "distance_on": "ground truth",
        },
        "warnings": list(res.warnings),
        "inputs": inputs or {},
        "config": to_mapping(cfg),
        "config_sha256": hashlib.sha256(json.dumps(to_mapping(cfg), sort_keys=True).encode()).hexdigest(),
        "versions": versions(),
    }
    if extra:
        out.update(extra)
    return out


def per_pose_csv(res: EvalResult) -> str:
    """``per_pose_errors.csv``: stamps, errors and both positions (aligned estimate) in W_gt.

    Stamps as int ns and as seconds with 9 decimals; every other value ``%.9f`` (nm, 1e-9 deg).
    """
    cols = [res.gt.t_ns, res.gt.t_ns, res.ate_trans_m, res.ate_rot_deg, *res.ate_dp_m.T, *res.gt.p_W_X.T,
            *res.est_aligned.p_W_X.T, res.est.t_ns]
    kinds = "ds" + "f" * 11 + "d"
    head = ("t_ns,t_s,trans_err_m,rot_err_deg,err_x_m,err_y_m,err_z_m,"
            "gt_x_m,gt_y_m,gt_z_m,est_x_m,est_y_m,est_z_m,est_t_ns\n")
    body = csv_rows(cols, kinds)
    return head + (body if body is not None else python_rows(cols, kinds))


def _f(v: float | None, nd: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def _rows(res: EvalResult, rep: dict[str, Any]) -> list[tuple[str, dict[str, float] | None, str, int]]:
    """(metric name, stats or None, unit, number of errors) for every table row."""
    n = rep["pairs"]
    rows = [("ATE translation", rep["ate"], "m", n), ("ATE rotation", rep["ate_rot_deg"], "deg", n)]
    for r, spec in zip(rep["rpe"], res.rpe):
        rows.append((f"RPE {spec.spec.label} translation", r["trans"], "m", r["pairs"]))
        rows.append((f"RPE {spec.spec.label} rotation", r["rot_deg"], "deg", r["pairs"]))
    for g in rep["segments"]:
        rows.append((f"segment {g['length_m']:g} m translation", g["trans_m"], "m", g["pairs"]))
        rows.append((f"segment {g['length_m']:g} m translation", g["trans_pct"], "%", g["pairs"]))
        rows.append((f"segment {g['length_m']:g} m rotation", g["rot_deg_per_m"], "deg/m", g["pairs"]))
    return rows


def summary_table(res: EvalResult, rep: dict[str, Any] | None = None) -> str:
    """Short plain-text table for stdout."""
    rep = rep or report_dict(res)
    s = rep["association"]
    lines = [
        f"alignment: {rep['align']} ({rep['alignment']['n_used']} poses), scale {rep['alignment']['scale']:.6f}",
        f"matched {s['matched']} poses (gt {s['gt_total']}, est {s['est_total']}), "
        f"t_max_diff {s['t_max_diff_s']:g} s, t_offset {s['t_offset_s']:g} s",
        f"{'metric':<38} {'unit':>5} {'n':>6} {'rmse':>9} {'mean':>9} {'median':>9} {'max':>9}",
    ]
    for name, st, unit, n in _rows(res, rep):
        if name.startswith("segment") and unit == "m":
            continue
        if st is None:
            lines.append(f"{name:<38} {unit:>5} {n:6d} {'n/a':>9}")
        else:
            lines.append(f"{name:<38} {unit:>5} {n:6d} {st['rmse']:9.4f} {st['mean']:9.4f} {st['median']:9.4f} "
                         f"{st['max']:9.4f}")
    return "\n".join(lines)


def _md_table(res: EvalResult, rep: dict[str, Any]) -> str:
    out = ["| metric | unit | n | " + " | ".join(STAT_KEYS) + " |", "|---|---|---:|" + "---:|" * len(STAT_KEYS)]
    for name, st, unit, n in _rows(res, rep):
        vals = ["n/a"] * len(STAT_KEYS) if st is None else [_f(st[k]) for k in STAT_KEYS]
        out.append(f"| {name} | {unit} | {n} | " + " | ".join(vals) + " |")
    return "\n".join(out)


def _settings_lines(rep: dict[str, Any]) -> list[tuple[str, str]]:
    a, s = rep["alignment"], rep["association"]
    R = np.array(a["rotation"])
    return [
        ("alignment", a["statement"]),
        ("rotation R", "; ".join(" ".join(f"{v:+.6f}" for v in row) for row in R)),
        ("translation t [m]", " ".join(f"{v:+.6f}" for v in a["translation_m"])),
        ("scale s", f"{a['scale']:.9f}"),
        ("yaw of R [deg]", f"{a['yaw_deg']:.4f}"),
        ("association", f"nearest stamp within {s['t_max_diff_s']:g} s, estimate offset {s['t_offset_s']:g} s"),
        ("matched poses", f"{s['matched']} (gt {s['gt_total']}: {s['gt_matched_pct']:.1f} %, "
                          f"est {s['est_total']}: {s['est_matched_pct']:.1f} %)"),
        ("gt time range [s]", "{:.6f} .. {:.6f}".format(*s["gt_time_range_s"])),
        ("est time range [s]", "{:.6f} .. {:.6f}".format(*s["est_time_range_s"])),
        ("path length [m]", f"gt {rep['path_length_m']['gt']:.3f}, estimate {rep['path_length_m']['est_aligned']:.3f}"),
        ("RPE pairs chosen on", rep["rpe"][0]["pairs_from"] if rep["rpe"] else "n/a"),
        ("segments", rep["segment_settings"]["start_alignment"]),
        ("versions", ", ".join(f"{k} {v}" for k, v in rep["versions"].items())),
    ]


def report_markdown(res: EvalResult, rep: dict[str, Any], plot_names: Sequence[str]) -> str:
    lines = ["# Trajectory evaluation", ""]
    for w in rep["warnings"]:
        lines.append(f"> **Warning:** {w}")
    if rep["warnings"]:
        lines.append("")
    lines += ["## Settings", "", "| | |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in _settings_lines(rep)]
    inputs = rep.get("inputs") or {}
    lines += [f"| {k} | `{v}` |" for k, v in inputs.items()]
    lines += ["", "## Results", "", _md_table(res, rep), ""]
    if plot_names:
        lines += ["## Plots", ""]
        for name in plot_names:
            lines += [f"### {PLOT_TITLES.get(name, name)}", "", f"![{name}](plots/{name}.png)", ""]
    return "\n".join(lines)


_CSS = """
body{font-family:-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1100px;margin:2em auto;color:#222;padding:0 1em}
h1{font-size:1.6em}h2{border-bottom:1px solid #ddd;padding-bottom:.2em;margin-top:1.6em}
table{border-collapse:collapse;margin:.6em 0;font-size:.92em}
td,th{border:1px solid #ccc;padding:.25em .6em}th{background:#f3f3f3}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.warn{background:#fff3cd;border:1px solid #e0c36a;padding:.5em .8em;margin:.4em 0;border-radius:4px}
img{max-width:100%;border:1px solid #eee;margin:.4em 0}
code{background:#f6f6f6;padding:0 .2em}
"""


def report_html(res: EvalResult, rep: dict[str, Any], plots: dict[str, bytes]) -> str:
    """Self-contained HTML (plots embedded as base64 PNG)."""
    e = html.escape
    parts = ["<!DOCTYPE html><html><head><meta charset='utf-8'><title>vio trajectory evaluation</title>",
             f"<style>{_CSS}</style></head><body><h1>Trajectory evaluation</h1>"]
    for w in rep["warnings"]:
        parts.append(f"<div class='warn'><b>Warning:</b> {e(w)}</div>")
    a = rep["ate"]
    parts.append(f"<p><b>ATE rmse {a['rmse']:.4f} m</b> ({e(rep['align'])} alignment, {rep['pairs']} matched poses)</p>")
    parts.append("<h2>Settings</h2><table>")
    for k, v in _settings_lines(rep):
        parts.append(f"<tr><th>{e(k)}</th><td>{e(v)}</td></tr>")
    for k, v in (rep.get("inputs") or {}).items():
        parts.append(f"<tr><th>{e(str(k))}</th><td><code>{e(str(v))}</code></td></tr>")
    parts.append("</table><h2>Results</h2><table><tr><th>metric</th><th>unit</th><th>n</th>")
    parts += [f"<th>{k}</th>" for k in STAT_KEYS]
    parts.append("</tr>")
    for name, st, unit, n in _rows(res, rep):
        vals = ["n/a"] * len(STAT_KEYS) if st is None else [_f(st[k]) for k in STAT_KEYS]
        parts.append(f"<tr><td>{e(name)}</td><td>{e(unit)}</td><td class='num'>{n}</td>" + "".join(f"<td class='num'>{v}</td>" for v in vals) + "</tr>")
    parts.append("</table>")
    if plots:
        parts.append("<h2>Plots</h2>")
        for name, png in plots.items():
            b64 = base64.b64encode(png).decode("ascii")
            parts.append(f"<h3>{e(PLOT_TITLES.get(name, name))}</h3><img alt='{e(name)}' src='data:image/png;base64,{b64}'>")
    parts.append("</body></html>")
    return "\n".join(parts)


def readable(folder: Path) -> None:
    """Give a (mkdtemp, 0700) output folder the usual permissions (0777 minus the umask)."""
    import os

    mask = os.umask(0)
    os.umask(mask)
    os.chmod(folder, 0o777 & ~mask)
    for sub in folder.iterdir():
        if sub.is_dir():
            os.chmod(sub, 0o777 & ~mask)


def write_report(
    res: EvalResult,
    out_dir: str | Path,
    *,
    inputs: dict[str, Any] | None = None,
    loops: Sequence[dict] | None = None,
    plots: bool = True,
    extra: dict[str, Any] | None = None,
    events: Sequence[dict] | None = None,
    images: dict[str, bytes] | None = None,
) -> dict[str, Any]:
    """Write the whole report folder atomically; returns the ``report.json`` content. ``events``: the
    run's gaps, losses, resets and relocalisations (counted in the report, marked on the plots); ``images``:
    further PNG pictures by name (the dense map's occupancy grid), added after the plots."""
    rep = report_dict(res, inputs, extra)
    if loops:
        rep["loop_closures"] = len(loops)
    if events:
        kinds = sorted({e["kind"] for e in events})
        rep["run_events"] = {k: sum(1 for e in events if e["kind"] == k) for k in kinds}
    pngs: dict[str, bytes] = {}
    if plots:
        from vio.eval.plots import render_all

        pngs = render_all(res, loops, events)
        pngs.update(images or {})
    with atomic_output_dir(out_dir) as tmp:
        (tmp / "report.json").write_text(json.dumps(rep, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        (tmp / "per_pose_errors.csv").write_text(per_pose_csv(res), encoding="utf-8")
        if pngs:
            (tmp / "plots").mkdir()
            for name, png in pngs.items():
                (tmp / "plots" / f"{name}.png").write_bytes(png)
        (tmp / "report.md").write_text(report_markdown(res, rep, list(pngs)), encoding="utf-8")
        (tmp / "report.html").write_text(report_html(res, rep, pngs), encoding="utf-8")
        readable(tmp)
    return rep
