"""Multi-run summary tables (Markdown, CSV, LaTeX, JSON) from :mod:`vio.eval.multirun` summaries.

Cells of the Markdown and LaTeX tables read ``median (mean) [min, max]`` over
the successful runs of one sequence x variant; CSV and JSON carry every
statistic, one CSV row per sequence x variant x metric. Values keep the units
of the metric (SI; degrees, %, MiB where named).
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Sequence
from typing import Any

from vio.eval.multirun import GroupSummary, MetricInfo, PairedComparison

STATS = ("n", "median", "mean", "min", "max", "std")


def _num(v: float | int | None, nd: int = 4) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def _digits(m: MetricInfo) -> int:
    return 1 if m.unit in ("MiB",) else (2 if m.unit in ("x", "%", "deg") else 4)


def cell(st: dict[str, Any], m: MetricInfo) -> str:
    """``median (mean) [min, max]`` of one statistic dict, or n/a."""
    if not st or st.get("n", 0) == 0:
        return "n/a"
    nd = _digits(m)
    if st["n"] == 1:
        return _num(st["median"], nd)
    return f"{_num(st['median'], nd)} ({_num(st['mean'], nd)}) [{_num(st['min'], nd)}, {_num(st['max'], nd)}]"


def _shown(groups: Sequence[GroupSummary], metrics: Sequence[MetricInfo]) -> list[MetricInfo]:
    """Metrics with at least one value (segment lengths longer than every path are left out)."""
    return [m for m in metrics if any(g.stats.get(m.key, {}).get("n") for g in groups)]


def comparison_lines(c: PairedComparison) -> list[str]:
    """Markdown lines describing one paired comparison."""
    m = c.metric
    nd = _digits(m)
    head = f"**{c.b} vs {c.a}** on {m.label} [{m.unit}], {len(c.diffs)} pairs"
    if c.dropped:
        head += f" ({c.dropped} dropped: failed run or n/a)"
    if c.median_diff is None:
        return [head + ": no pairs."]
    sp = "unknown (one run per variant)" if c.spread is None else _num(c.spread, nd)
    lines = [head + f": median difference {c.b} - {c.a} = {_num(c.median_diff, nd)}, mean {_num(c.mean_diff, nd)}; "
             f"run-to-run spread {sp}; Wilcoxon signed-rank W = {c.statistic:g}, p = {c.p_value:.4g} "
             f"(alpha {c.alpha:g}).",
             ""]
    if c.verdict == "within spread":
        lines.append("Verdict: no difference beyond the run-to-run spread.")
    else:
        lines.append(f"Verdict: {c.b} is {c.verdict} than {c.a} (better: {c.better}).")
    lines += ["", "| sequence | pairs | median difference | spread | beyond spread |", "|---|---:|---:|---:|---|"]
    for s in c.per_sequence:
        beyond = "n/a" if s.beyond_spread is None else ("yes" if s.beyond_spread else "no")
        lines.append(f"| {s.sequence} | {s.pairs} | {_num(s.median_diff, nd)} | {_num(s.spread, nd)} | {beyond} |")
    return lines


def to_markdown(groups: Sequence[GroupSummary], metrics: Sequence[MetricInfo], best: dict[str, str | None],
                best_metric: MetricInfo, comparisons: Sequence[PairedComparison] = ()) -> str:
    """The whole Markdown report body: table, best variants, comparisons, failed runs."""
    shown = _shown(groups, metrics)
    head = ["sequence", "variant", "ok/runs"] + [f"{m.label} [{m.unit}]" for m in shown]
    lines = ["| " + " | ".join(head) + " |", "|---|---|---:|" + "---:|" * len(shown)]
    for g in groups:
        mark = " **(best)**" if best.get(g.sequence) == g.variant else ""
        cells = [g.sequence, g.variant + mark, f"{g.ok}/{g.runs}"] + [cell(g.stats.get(m.key, {}), m) for m in shown]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Cells: median (mean) [min, max] over the successful runs (seeds x repetitions); "
              "failed runs are listed below, never averaged.", ""]
    lines += [f"## Best variant per sequence (lowest median {best_metric.label})", ""]
    lines += [f"- {s}: {v or 'none (no successful run)'}" for s, v in best.items()]
    for c in comparisons:
        lines += ["", "## Paired comparison", ""] + comparison_lines(c)
    failed = [(g, f) for g in groups for f in g.failed]
    if failed:
        lines += ["", "## Failed runs (not averaged)", ""]
        lines += [f"- {f.sequence} / {f.variant} / seed {f.seed} / repetition {f.repetition}: {f.error}"
                  + (f" (`{f.run_dir}`)" if f.run_dir else "") for _, f in failed]
    return "\n".join(lines) + "\n"


def to_csv(groups: Sequence[GroupSummary], metrics: Sequence[MetricInfo]) -> str:
    """Long format: sequence, variant, runs, ok, failed, metric, unit, n, median, mean, min, max, std."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["sequence", "variant", "runs", "ok", "failed", "metric", "unit", *STATS])
    for g in groups:
        for m in metrics:
            st = g.stats.get(m.key, {})
            w.writerow([g.sequence, g.variant, g.runs, g.ok, len(g.failed), m.key, m.unit,
                        *("" if st.get(k) is None else f"{st[k]:.9g}" for k in STATS)])
    return buf.getvalue()


_TEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "_": r"\_", "#": r"\#", "$": r"\$", "{": r"\{",
        "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}"}


def _tex(s: str) -> str:
    return "".join(_TEX.get(ch, ch) for ch in s)


def to_latex(groups: Sequence[GroupSummary], metrics: Sequence[MetricInfo], best: dict[str, str | None]) -> str:
    """A ``tabular`` with the Markdown table's cells (the best variant per sequence in bold)."""
    shown = _shown(groups, metrics)
    lines = [r"\begin{tabular}{l l r " + "r " * len(shown) + "}", r"\hline"]
    lines.append(" & ".join(["sequence", "variant", "ok/runs"] + [f"{_tex(m.label)} [{_tex(m.unit)}]" for m in shown])
                 + r" \\ \hline")
    for g in groups:
        var = _tex(g.variant)
        if best.get(g.sequence) == g.variant:
            var = r"\textbf{" + var + "}"
        cells = [_tex(g.sequence), var, f"{g.ok}/{g.runs}"] + [_tex(cell(g.stats.get(m.key, {}), m)) for m in shown]
        lines.append(" & ".join(cells) + r" \\")
    lines += [r"\hline", r"\end{tabular}", ""]
    return "\n".join(lines)


def comparison_dict(c: PairedComparison) -> dict[str, Any]:
    return {
        "metric": c.metric.key, "a": c.a, "b": c.b, "pairs": len(c.diffs), "dropped": c.dropped,
        "median_diff": c.median_diff, "mean_diff": c.mean_diff, "wilcoxon_statistic": c.statistic,
        "p_value": c.p_value, "alpha": c.alpha, "spread": c.spread, "verdict": c.verdict, "better": c.better,
        "per_sequence": [{"sequence": s.sequence, "pairs": s.pairs, "median_diff": s.median_diff, "spread": s.spread,
                          "beyond_spread": s.beyond_spread} for s in c.per_sequence],
        "diffs": [{"sequence": k[0], "seed": k[1], "repetition": k[2], "diff": float(d)}
                  for k, d in zip(c.keys, c.diffs.tolist())],
    }


def to_json(groups: Sequence[GroupSummary], metrics: Sequence[MetricInfo], best: dict[str, str | None],
            comparisons: Sequence[PairedComparison] = ()) -> str:
    """Everything of the summary as JSON (no NaN: missing values are null)."""
    data = {
        "metrics": [{"key": m.key, "label": m.label, "unit": m.unit, "lower_is_better": m.lower_is_better}
                    for m in metrics],
        "groups": [{"sequence": g.sequence, "variant": g.variant, "runs": g.runs, "ok": g.ok,
                    "failed": [{"seed": f.seed, "repetition": f.repetition, "error": f.error, "run_dir": f.run_dir}
                               for f in g.failed],
                    "stats": g.stats} for g in groups],
        "best_variant": best,
        "comparisons": [comparison_dict(c) for c in comparisons],
    }
    return json.dumps(data, indent=2, allow_nan=False) + "\n"
