"""Side-by-side comparison of several evaluations (``vio compare``).

Each input is a report folder of ``vio eval`` (``report.json`` +
``per_pose_errors.csv``) or a run folder holding one in ``eval/``. Inputs with
the same label are repeated runs of one configuration: their numbers are shown
as mean ± std. Failed or missing runs are listed, never averaged.
"""

from __future__ import annotations

import csv
import io
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vio.eval.report import readable
from vio.fsutil import atomic_output_dir


@dataclass(frozen=True)
class RunEntry:
    """One input of a comparison: its report, or why it has none."""

    label: str
    path: Path
    report: dict[str, Any] | None = None
    per_pose: dict[str, np.ndarray] | None = None
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.report is not None


@dataclass(frozen=True)
class Metric:
    """One table column: a name, a unit and how to read it from a report."""

    name: str
    unit: str
    path: tuple[Any, ...]


@dataclass
class Comparison:
    """Grouped numbers: ``values[label][metric name]`` lists one value per successful run."""

    metrics: list[Metric]
    labels: list[str]
    values: dict[str, dict[str, list[float]]] = field(default_factory=dict)
    runs: dict[str, int] = field(default_factory=dict)
    align: dict[str, str] = field(default_factory=dict)
    failed: list[RunEntry] = field(default_factory=list)


def report_folder(path: Path) -> Path:
    """The folder holding ``report.json`` for a report folder or a run folder."""
    if (path / "report.json").is_file():
        return path
    return path / "eval"


def _read_per_pose(path: Path) -> dict[str, np.ndarray] | None:
    f = path / "per_pose_errors.csv"
    if not f.is_file():
        return None
    try:
        data = np.genfromtxt(f, delimiter=",", names=True, dtype=np.float64)
    except ValueError:
        return None
    if data.size == 0 or data.dtype.names is None:
        return None
    data = np.atleast_1d(data)
    return {name: np.asarray(data[name]) for name in data.dtype.names}


def load_entry(path: str | Path, label: str | None = None) -> RunEntry:
    """Read one input; a missing or unreadable report gives an entry with ``error`` set."""
    path = Path(path)
    label = label or path.name
    if not path.exists():
        return RunEntry(label, path, error="not found")
    folder = report_folder(path)
    f = folder / "report.json"
    if not f.is_file():
        return RunEntry(label, path, error=f"no report.json (run `vio eval {path}` first, or the run failed)")
    try:
        rep = json.loads(f.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        return RunEntry(label, path, error=f"unreadable report.json: {err}")
    if not isinstance(rep, dict) or not isinstance(rep.get("ate"), dict):
        return RunEntry(label, path, error="report.json has no ATE (not a vio eval report)")
    return RunEntry(label, path, rep, _read_per_pose(folder))


def _get(rep: dict[str, Any], path: tuple[Any, ...]) -> float | None:
    cur: Any = rep
    for key in path:
        if isinstance(key, tuple):  # match a list element by fields
            if not isinstance(cur, list):
                return None
            fields = dict(key)
            cur = next((x for x in cur if all(x.get(k) == v for k, v in fields.items())), None)
        elif isinstance(cur, dict):
            cur = cur.get(key)
        else:
            return None
        if cur is None:
            return None
    return float(cur) if isinstance(cur, (int, float)) else None


def metrics_of(rep: dict[str, Any]) -> list[Metric]:
    """Table columns for the reports' content (ATE, each RPE, each segment length)."""
    out = [Metric("ATE rmse", "m", ("ate", "rmse")), Metric("ATE rot rmse", "deg", ("ate_rot_deg", "rmse"))]
    for r in rep.get("rpe", []):
        unit = {"f": "frames", "m": "m", "s": "s"}.get(r["unit"], r["unit"])
        tag = f"RPE {r['delta']:g} {unit}" + (" all" if r.get("all_pairs") else "")
        key = (("delta", r["delta"]), ("unit", r["unit"]), ("all_pairs", r.get("all_pairs", False)))
        out.append(Metric(f"{tag} rmse", "m", ("rpe", key, "trans", "rmse")))
        out.append(Metric(f"{tag} rot rmse", "deg", ("rpe", key, "rot_deg", "rmse")))
    for g in rep.get("segments", []):
        key = (("length_m", g["length_m"]),)
        out.append(Metric(f"seg {g['length_m']:g} m drift", "%", ("segments", key, "trans_pct", "mean")))
    if rep.get("align") == "sim3":
        out.append(Metric("scale error", "%", ("alignment", "scale_error_pct")))
    return out


def compare(entries: list[RunEntry]) -> Comparison:
    """Group the successful entries by label and collect each metric."""
    ok = [e for e in entries if e.ok]
    labels: list[str] = []
    for e in entries:
        if e.label not in labels:
            labels.append(e.label)
    mets = metrics_of(ok[0].report) if ok else []
    comp = Comparison(mets, labels, failed=[e for e in entries if not e.ok])
    for lab in labels:
        runs = [e for e in ok if e.label == lab]
        comp.runs[lab] = len(runs)
        comp.align[lab] = "/".join(sorted({str(e.report.get("align")) for e in runs})) or "n/a"
        comp.values[lab] = {}
        for m in mets:
            vals = [_get(e.report, m.path) for e in runs]
            comp.values[lab][m.name] = [v for v in vals if v is not None and math.isfinite(v)]
    return comp


def _cell(vals: list[float], latex: bool = False) -> str:
    if not vals:
        return "n/a"
    if len(vals) == 1:
        return f"{vals[0]:.4f}"
    pm = r" $\pm$ " if latex else " ± "
    return f"{np.mean(vals):.4f}{pm}{np.std(vals, ddof=1):.4f}"


def to_markdown(comp: Comparison) -> str:
    head = ["label", "runs", "align"] + [f"{m.name} [{m.unit}]" for m in comp.metrics]
    lines = ["| " + " | ".join(head) + " |", "|---|---:|---|" + "---:|" * len(comp.metrics)]
    for lab in comp.labels:
        cells = [lab, str(comp.runs[lab]), comp.align[lab]] + [_cell(comp.values[lab][m.name]) for m in comp.metrics]
        lines.append("| " + " | ".join(cells) + " |")
    text = "\n".join(lines)
    text += "\n\nRepeated runs of one label: mean ± sample std.\n"
    if comp.failed:
        text += "\n## Failed or missing runs (not averaged)\n\n"
        text += "\n".join(f"- {e.label}: `{e.path}`: {e.error}" for e in comp.failed) + "\n"
    return text


def to_csv(comp: Comparison) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["label", "runs", "align", "metric", "unit", "mean", "std", "min", "max", "status"])
    for lab in comp.labels:
        for m in comp.metrics:
            v = comp.values[lab][m.name]
            if v:
                sd = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
                w.writerow([lab, comp.runs[lab], comp.align[lab], m.name, m.unit, f"{np.mean(v):.9g}", f"{sd:.9g}",
                            f"{min(v):.9g}", f"{max(v):.9g}", "ok"])
    for e in comp.failed:
        w.writerow([e.label, 0, "", "", "", "", "", "", "", f"failed: {e.error} ({e.path})"])
    return buf.getvalue()


def _tex(s: str) -> str:
    for a, b in [("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("_", r"\_"), ("#", r"\#")]:
        s = s.replace(a, b)
    return s


def to_latex(comp: Comparison) -> str:
    cols = "l r l " + "r " * len(comp.metrics)
    lines = [r"\begin{tabular}{" + cols.strip() + "}", r"\hline"]
    head = ["label", "runs", "align"] + [f"{_tex(m.name)} [{_tex(m.unit)}]" for m in comp.metrics]
    lines.append(" & ".join(head) + r" \\ \hline")
    for lab in comp.labels:
        cells = [_tex(lab), str(comp.runs[lab]), _tex(comp.align[lab])] + [_cell(comp.values[lab][m.name], latex=True) for m in comp.metrics]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\hline", r"\end{tabular}", ""]
    return "\n".join(lines)


def _colors(labels: list[str]) -> dict[str, Any]:
    from matplotlib import colormaps

    cmap = colormaps["tab10"]
    return {lab: cmap(k % 10) for k, lab in enumerate(labels)}


def plot_trajectories(entries: list[RunEntry], labels: list[str]) -> bytes | None:
    """Top view of every run's aligned estimate over the first run's ground truth."""
    from vio.eval.plots import GT_COLOR, _figure, to_png

    ok = [e for e in entries if e.ok and e.per_pose is not None]
    if not ok:
        return None
    col = _colors(labels)
    fig = _figure(8, 6.5)
    ax = fig.subplots()
    gt = ok[0].per_pose
    ax.plot(gt["gt_x_m"], gt["gt_y_m"], color=GT_COLOR, ls="--", lw=1.4, label="ground truth")
    seen = set()
    for e in ok:
        ax.plot(e.per_pose["est_x_m"], e.per_pose["est_y_m"], color=col[e.label], lw=1.0, alpha=0.85,
                label=None if e.label in seen else e.label)
        seen.add(e.label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("Aligned estimates, top view (x-y)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return to_png(fig)


def plot_errors(entries: list[RunEntry], labels: list[str]) -> bytes | None:
    """ATE translation over time of every run."""
    from vio.eval.plots import _figure, to_png

    ok = [e for e in entries if e.ok and e.per_pose is not None]
    if not ok:
        return None
    col = _colors(labels)
    fig = _figure(10, 4.5)
    ax = fig.subplots()
    seen = set()
    for e in ok:
        t = e.per_pose["t_s"] - e.per_pose["t_s"][0]
        ax.plot(t, e.per_pose["trans_err_m"], color=col[e.label], lw=1.0, alpha=0.85,
                label=None if e.label in seen else e.label)
        seen.add(e.label)
    ax.set_xlabel("time since first matched pose [s]")
    ax.set_ylabel("ATE translation [m]")
    ax.set_title("Absolute translation error over time")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return to_png(fig)


def write_comparison(entries: list[RunEntry], out_dir: str | Path) -> Comparison:
    """Write ``summary.md``, ``summary.csv``, ``summary.tex``, ``trajectories.png``, ``errors.png``."""
    comp = compare(entries)
    traj_png = plot_trajectories(entries, comp.labels)
    err_png = plot_errors(entries, comp.labels)
    with atomic_output_dir(out_dir) as tmp:
        md = "# Comparison\n\n" + to_markdown(comp)
        if traj_png:
            (tmp / "trajectories.png").write_bytes(traj_png)
            md += "\n![trajectories](trajectories.png)\n"
        if err_png:
            (tmp / "errors.png").write_bytes(err_png)
            md += "\n![errors](errors.png)\n"
        (tmp / "summary.md").write_text(md, encoding="utf-8")
        (tmp / "summary.csv").write_text(to_csv(comp), encoding="utf-8")
        (tmp / "summary.tex").write_text(to_latex(comp), encoding="utf-8")
        readable(tmp)
    return comp
