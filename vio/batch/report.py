"""The multi-run report of a batch folder: ``DIR/report/`` from the plan's runs and their records.

Writes ``summary.md`` (table, best variant per sequence, paired comparison,
failed runs, box plots), ``summary.csv``, ``summary.tex``, ``summary.json`` and
``plots/<metric>.png``; the statistics are :mod:`vio.eval.multirun`'s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from vio.batch.plan import Plan, RunSpec


def outcomes(specs: list[RunSpec], records: dict[str, dict[str, Any]], runs_rel: str = "runs") -> list:
    """One :class:`vio.eval.multirun.RunOutcome` per run of the plan that has a record (pending ones are left out)."""
    from vio.eval.multirun import RunOutcome

    out = []
    for s in specs:
        rec = records.get(s.run_id)
        if rec is None:
            continue
        err = None if rec.get("status") == "ok" else (rec.get("error") or "failed")
        out.append(RunOutcome(s.sequence, s.variant, s.seed, s.repetition, dict(rec.get("metrics") or {}), err,
                              f"{runs_rel}/{s.run_id}"))
    return out


def write_batch_report(plan: Plan, specs: list[RunSpec], records: dict[str, dict[str, Any]], out_dir: Path,
                       compare: tuple[str, str] | None = None) -> dict[str, Any]:
    """Write the report folder atomically; returns its JSON content (as a dict)."""
    import json

    from vio.eval.multirun import MetricInfo, best_variants, compare_variants, metrics_in, summarize_groups
    from vio.eval.multirun_plots import render_boxes
    from vio.eval.multirun_tables import to_csv, to_json, to_latex, to_markdown
    from vio.eval.report import readable
    from vio.fsutil import atomic_output_dir

    outs = outcomes(specs, records, runs_rel="../runs")
    metrics = metrics_in(outs)
    best_metric = next((m for m in metrics if m.key == plan.best_metric), MetricInfo(plan.best_metric, plan.best_metric, ""))
    groups = summarize_groups(outs, metrics)
    best = best_variants(groups, best_metric)
    pair = compare or plan.compare
    comps = [compare_variants(outs, pair[0], pair[1], best_metric)] if pair else []
    variants = list(plan.variants)
    pngs = render_boxes(outs, metrics, variants)
    md = [f"# Batch report: {Path(plan.path).name}", "",
          f"{len(outs)} runs with a record ({sum(o.ok for o in outs)} ok, {sum(not o.ok for o in outs)} failed) of "
          f"{len(specs)} in the plan: {len(plan.sequences)} sequences x {len(plan.variants)} variants x "
          f"{len(plan.seeds)} seeds x {plan.repetitions} repetitions.", "",
          to_markdown(groups, metrics, best, best_metric, comps)]
    if pngs:
        md += ["## Box plots", ""] + [f"![{k}](plots/{k}.png)" for k in pngs] + [""]
    text = to_json(groups, metrics, best, comps)
    with atomic_output_dir(out_dir) as tmp:
        (tmp / "summary.md").write_text("\n".join(md), encoding="utf-8")
        (tmp / "summary.csv").write_text(to_csv(groups, metrics), encoding="utf-8")
        (tmp / "summary.tex").write_text(to_latex(groups, metrics, best), encoding="utf-8")
        (tmp / "summary.json").write_text(text, encoding="utf-8")
        if pngs:
            (tmp / "plots").mkdir()
            for k, png in pngs.items():
                (tmp / "plots" / f"{k}.png").write_bytes(png)
        readable(tmp)
    return json.loads(text)
