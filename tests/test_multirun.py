"""Multi-run statistics on hand-made numbers: summaries, best variants, paired comparison, tables, plots."""

from __future__ import annotations

import json
import math

import pytest

from vio.eval.multirun import (
    BASE_METRICS,
    MetricInfo,
    RunOutcome,
    best_variants,
    compare_variants,
    describe,
    metrics_in,
    segment_key,
    summarize_groups,
)
from vio.eval.multirun_plots import render_boxes, variant_colors
from vio.eval.multirun_tables import to_csv, to_json, to_latex, to_markdown

ATE = BASE_METRICS[0]
RTF = next(m for m in BASE_METRICS if m.key == "real_time_factor")

# ATE [m] per (variant, sequence) over seeds 0, 1, 2
VALUES = {
    ("A", "s1"): [1.0, 2.0, 3.0],
    ("B", "s1"): [0.0, 0.5, 1.0],
    ("A", "s2"): [10.0, 11.0, 12.0],
    ("B", "s2"): [6.5, 8.0, 9.5],
}


def _outcomes(extra: list[RunOutcome] | None = None) -> list[RunOutcome]:
    out = []
    for (var, seq), vals in VALUES.items():
        for seed, v in enumerate(vals):
            rtf = 2.0 if var == "A" else 1.0
            out.append(RunOutcome(seq, var, seed, 0, {"ate_m": v, "real_time_factor": rtf, segment_key(7.0): None}))
    return out + (extra or [])


def test_describe_gives_the_exact_statistics() -> None:
    assert describe([3.0, 1.0, 2.0]) == {"n": 3, "median": 2.0, "mean": 2.0, "min": 1.0, "max": 3.0, "std": 1.0}
    assert describe([4.0])["std"] is None and describe([])["median"] is None


def test_groups_exclude_failed_runs_and_list_them() -> None:
    failed = RunOutcome("s1", "A", 3, 0, {}, error="s1: not found")
    groups = summarize_groups(_outcomes([failed]), [ATE])
    assert [(g.sequence, g.variant) for g in groups] == [("s1", "A"), ("s1", "B"), ("s2", "A"), ("s2", "B")]
    g = groups[0]
    assert (g.runs, g.ok, g.failed) == (4, 3, (failed,))
    assert g.stats["ate_m"] == {"n": 3, "median": 2.0, "mean": 2.0, "min": 1.0, "max": 3.0, "std": 1.0}
    assert groups[3].stats["ate_m"]["std"] == 1.5


def test_segment_metrics_appear_only_when_a_run_has_a_value() -> None:
    assert [m.key for m in metrics_in(_outcomes())] == [m.key for m in BASE_METRICS]
    with_seg = _outcomes([RunOutcome("s1", "A", 9, 0, {segment_key(14.0): 1.5, segment_key(7.0): 2.0})])
    assert [m.key for m in metrics_in(with_seg)][-2:] == ["seg_7m_pct", "seg_14m_pct"]


def test_the_best_variant_follows_the_metric_direction() -> None:
    groups = summarize_groups(_outcomes(), [ATE, RTF])
    assert best_variants(groups, ATE) == {"s1": "B", "s2": "B"}
    assert best_variants(groups, RTF) == {"s1": "A", "s2": "A"}  # higher real-time factor is better


def test_paired_comparison_exact_numbers() -> None:
    c = compare_variants(_outcomes(), "A", "B", ATE)
    assert c.diffs.tolist() == [-1.0, -1.5, -2.0, -3.5, -3.0, -2.5]
    assert c.median_diff == -2.25 and c.mean_diff == pytest.approx(-13.5 / 6)
    # all six differences negative with distinct magnitudes: W = 0, exact two-sided p = 2 / 2**6
    assert c.statistic == 0.0 and c.p_value == pytest.approx(2 / 64)
    # spreads: s1 sqrt((1 + 0.25) / 2), s2 sqrt((1 + 2.25) / 2), overall their RMS
    s1, s2 = c.per_sequence
    assert s1.spread == pytest.approx(math.sqrt(0.625)) and s2.spread == pytest.approx(math.sqrt(1.625))
    assert c.spread == pytest.approx(math.sqrt(1.125))
    assert (s1.median_diff, s2.median_diff) == (-1.5, -3.0) and s1.beyond_spread and s2.beyond_spread
    assert c.verdict == "lower" and c.better == "B"


def test_a_difference_inside_the_spread_is_not_called() -> None:
    # B differs from A by +-0.1 around a spread of 1: consistent sign would be needed and the size is too small
    outs = [RunOutcome("s1", "A", k, 0, {"ate_m": float(k)}) for k in range(8)]
    outs += [RunOutcome("s1", "B", k, 0, {"ate_m": k + (0.1 if k % 2 else -0.1)}) for k in range(8)]
    c = compare_variants(outs, "A", "B", ATE)
    assert c.p_value > 0.05 and c.verdict == "within spread" and c.better is None
    # identical variants: all differences zero
    same = compare_variants(outs + [RunOutcome("s1", "C", k, 0, {"ate_m": float(k)}) for k in range(8)], "A", "C", ATE)
    assert same.p_value == 1.0 and same.verdict == "within spread"


def test_a_consistent_but_tiny_difference_is_within_the_spread() -> None:
    outs = [RunOutcome("s1", "A", k, 0, {"ate_m": float(k)}) for k in range(8)]
    outs += [RunOutcome("s1", "B", k, 0, {"ate_m": k - 0.01 * (k + 1)}) for k in range(8)]
    c = compare_variants(outs, "A", "B", ATE)
    assert c.p_value < 0.05 and abs(c.median_diff) < c.spread and c.verdict == "within spread"


def test_failed_pairs_are_dropped_and_counted() -> None:
    outs = _outcomes()
    outs = [o if not (o.variant == "B" and o.sequence == "s1" and o.seed == 0)
            else RunOutcome("s1", "B", 0, 0, {}, error="diverged") for o in outs]
    c = compare_variants(outs, "A", "B", ATE)
    assert c.dropped == 1 and len(c.diffs) == 5 and ("s1", 0, 0) not in c.keys


def test_tables_and_plots() -> None:
    failed = RunOutcome("s2", "B", 7, 1, {}, error="s2: boom", run_dir="runs/x")
    outs = _outcomes([failed])
    metrics = [ATE, RTF, MetricInfo(segment_key(7.0), "seg 7 m drift", "%")]
    groups = summarize_groups(outs, metrics)
    best = best_variants(groups, ATE)
    comp = compare_variants(outs, "A", "B", ATE)
    md = to_markdown(groups, metrics, best, ATE, [comp])
    assert "| s1 | A | 3/3 | 2.0000 (2.0000) [1.0000, 3.0000] |" in md
    assert "| s1 | B **(best)** | 3/3 |" in md and "seg 7 m" not in md  # a metric without values is left out
    assert "s2 / B / seed 7 / repetition 1: s2: boom" in md and "Verdict: B is lower than A" in md
    rows = to_csv(groups, metrics).splitlines()
    assert rows[0] == "sequence,variant,runs,ok,failed,metric,unit,n,median,mean,min,max,std"
    assert "s2,B,4,3,1,ate_m,m,3,8,8,6.5,9.5,1.5" in rows
    tex = to_latex(groups, metrics, best)
    assert r"\textbf{B}" in tex and r"seg 7 m drift [\%]" not in tex and r"real-time factor [x]" in tex
    data = json.loads(to_json(groups, metrics, best, [comp]))
    assert data["best_variant"] == best and data["comparisons"][0]["verdict"] == "lower"
    assert data["groups"][3]["failed"] == [{"seed": 7, "repetition": 1, "error": "s2: boom", "run_dir": "runs/x"}]
    pngs = render_boxes(outs, metrics)
    assert set(pngs) == {"ate_m", "real_time_factor"} and all(p.startswith(b"\x89PNG") for p in pngs.values())
    colors = variant_colors(["A", "B"])
    assert colors["A"] != colors["B"] and variant_colors(["A", "B", "C"])["B"] == colors["B"]
