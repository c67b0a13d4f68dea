"""Statistics over many runs: per sequence x variant summaries, best variants, paired comparisons.

Pure (numpy + scipy, no I/O): callers pass :class:`RunOutcome` records, one per
run of a plan (``vio batch``). Failed runs are counted and listed, never
averaged. Table writers (Markdown, CSV, LaTeX, JSON) are in
:mod:`vio.eval.multirun_tables`, box plots in :mod:`vio.eval.multirun_plots`.

Paired comparison of variant B against variant A (the rule):

* Pairs are the runs of both variants on the same sequence with the same seed
  and repetition; a pair where either run failed or the metric is n/a is
  dropped (and counted). ``d = B - A`` for each pair.
* The run-to-run spread of a variant on a sequence is the sample standard
  deviation of the metric over its runs (seeds x repetitions). The spread of
  the pair of variants on a sequence is the RMS of the two (pooled), and the
  overall spread is the RMS of the per-sequence spreads.
* Per sequence, the difference counts as larger than the run-to-run spread
  when ``|median d| > spread`` of that sequence.
* Overall, B is called lower (or higher) than A only when both hold: the
  Wilcoxon signed-rank test over all pairs (two-sided, exact for small samples)
  gives ``p < alpha`` (the sign of the differences is consistent), and
  ``|median d|`` exceeds the overall spread (the difference is as large as the
  noise between runs). Otherwise: no difference beyond the run-to-run spread.
  With fewer than 6 pairs the exact two-sided test cannot reach p < 0.05.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class MetricInfo:
    """One metric column: key in :attr:`RunOutcome.metrics`, label, unit, and which direction is better."""

    key: str
    label: str
    unit: str
    lower_is_better: bool = True


BASE_METRICS: tuple[MetricInfo, ...] = (
    MetricInfo("ate_m", "ATE rmse", "m"),
    MetricInfo("ate_rot_deg", "ATE rot rmse", "deg"),
    MetricInfo("rpe_1m_m", "RPE 1 m rmse", "m"),
    MetricInfo("rpe_1s_m", "RPE 1 s rmse", "m"),
    MetricInfo("real_time_factor", "real-time factor", "x", lower_is_better=False),
    MetricInfo("peak_rss_mb", "peak RSS", "MiB"),
)
"""The metrics every run record carries (segment drifts are added per length, see :func:`metrics_in`)."""

SEGMENT_PREFIX = "seg_"


def segment_key(length_m: float) -> str:
    """Metric key of the mean translation drift [%] over sub-trajectories of ``length_m``."""
    return f"{SEGMENT_PREFIX}{length_m:g}m_pct"


@dataclass(frozen=True)
class RunOutcome:
    """One run of a plan.

    Attributes:
        sequence, variant: labels as in the plan.
        seed, repetition: the run's seed (config ``seed``) and repetition index.
        metrics: metric key -> value (None: n/a, e.g. no sub-trajectory of that length).
        error: why the run failed (None: it succeeded).
        run_dir: where its run folder is.
    """

    sequence: str
    variant: str
    seed: int
    repetition: int
    metrics: Mapping[str, float | None] = field(default_factory=dict)
    error: str | None = None
    run_dir: str = ""

    @property
    def ok(self) -> bool:
        return self.error is None

    def value(self, key: str) -> float | None:
        v = self.metrics.get(key)
        return None if v is None or not math.isfinite(float(v)) else float(v)


def metrics_in(outcomes: Sequence[RunOutcome]) -> list[MetricInfo]:
    """The base metrics plus every segment length that any run has a value for, in length order."""
    seg_keys = {k for o in outcomes if o.ok for k, v in o.metrics.items() if k.startswith(SEGMENT_PREFIX)
                and v is not None}
    segs = sorted(seg_keys, key=lambda k: float(k[len(SEGMENT_PREFIX):-len("m_pct")]))
    return list(BASE_METRICS) + [MetricInfo(k, f"seg {k[len(SEGMENT_PREFIX):-len('m_pct')]} m drift", "%")
                                 for k in segs]


def describe(values: Sequence[float]) -> dict[str, float | int | None]:
    """n, median, mean, min, max and sample std (None for n < 2) of ``values``; all None when empty."""
    a = np.asarray(values, dtype=np.float64)
    if a.size == 0:
        return {"n": 0, "median": None, "mean": None, "min": None, "max": None, "std": None}
    return {"n": int(a.size), "median": float(np.median(a)), "mean": float(np.mean(a)), "min": float(a.min()),
            "max": float(a.max()), "std": float(np.std(a, ddof=1)) if a.size > 1 else None}


@dataclass(frozen=True)
class GroupSummary:
    """All runs of one variant on one sequence.

    Attributes:
        runs: number of runs; ok: succeeded; failed: the failed runs (not in ``stats``).
        stats: metric key -> :func:`describe` of the successful runs' values.
    """

    sequence: str
    variant: str
    runs: int
    ok: int
    failed: tuple[RunOutcome, ...]
    stats: dict[str, dict[str, float | int | None]]


def _ordered(items: Sequence[str]) -> list[str]:
    out: list[str] = []
    for x in items:
        if x not in out:
            out.append(x)
    return out


def sequences_of(outcomes: Sequence[RunOutcome]) -> list[str]:
    """Sequence labels in first-seen order."""
    return _ordered([o.sequence for o in outcomes])


def variants_of(outcomes: Sequence[RunOutcome]) -> list[str]:
    """Variant labels in first-seen order (the order that fixes each variant's colour)."""
    return _ordered([o.variant for o in outcomes])


def summarize_groups(outcomes: Sequence[RunOutcome], metrics: Sequence[MetricInfo] | None = None) -> list[GroupSummary]:
    """One summary per (sequence, variant), sequences then variants in first-seen order."""
    metrics = list(metrics) if metrics is not None else metrics_in(outcomes)
    out = []
    for seq in sequences_of(outcomes):
        for var in variants_of(outcomes):
            runs = [o for o in outcomes if o.sequence == seq and o.variant == var]
            if not runs:
                continue
            good = [o for o in runs if o.ok]
            st = {m.key: describe([v for v in (o.value(m.key) for o in good) if v is not None]) for m in metrics}
            out.append(GroupSummary(seq, var, len(runs), len(good), tuple(o for o in runs if not o.ok), st))
    return out


def best_variants(groups: Sequence[GroupSummary], metric: MetricInfo = BASE_METRICS[0],
                  statistic: str = "median") -> dict[str, str | None]:
    """Per sequence, the variant with the best ``statistic`` of ``metric`` (None: no variant has a value).

    Ties keep the first variant in plan order.
    """
    best: dict[str, tuple[float, str] | None] = {}
    for g in groups:
        v = g.stats.get(metric.key, {}).get(statistic)
        best.setdefault(g.sequence, None)
        if v is None:
            continue
        score = float(v) if metric.lower_is_better else -float(v)
        cur = best[g.sequence]
        if cur is None or score < cur[0]:
            best[g.sequence] = (score, g.variant)
    return {s: (b[1] if b else None) for s, b in best.items()}


@dataclass(frozen=True)
class SequenceDifference:
    """Paired differences ``B - A`` on one sequence and the run-to-run spread there."""

    sequence: str
    pairs: int
    median_diff: float | None
    spread: float | None
    beyond_spread: bool | None


@dataclass(frozen=True)
class PairedComparison:
    """Variant ``b`` against variant ``a`` on ``metric`` over all sequences, seeds and repetitions.

    Attributes:
        diffs: (P,) paired differences ``b - a`` in the metric's unit.
        keys: (sequence, seed, repetition) of each pair.
        dropped: pairs lost to a failed run or an n/a value.
        statistic, p_value: Wilcoxon signed-rank statistic and two-sided p (None: no pairs).
        spread: overall run-to-run spread (None: fewer than two runs per variant everywhere).
        verdict: "lower", "higher" or "within spread" (b relative to a).
    """

    metric: MetricInfo
    a: str
    b: str
    diffs: np.ndarray
    keys: tuple[tuple[str, int, int], ...]
    dropped: int
    median_diff: float | None
    mean_diff: float | None
    statistic: float | None
    p_value: float | None
    spread: float | None
    alpha: float
    per_sequence: tuple[SequenceDifference, ...]
    verdict: str

    @property
    def better(self) -> str | None:
        """The variant this comparison finds better, or None."""
        if self.verdict == "within spread":
            return None
        b_lower = self.verdict == "lower"
        return self.b if b_lower == self.metric.lower_is_better else self.a


def wilcoxon(diffs: np.ndarray) -> tuple[float, float]:
    """Two-sided Wilcoxon signed-rank (statistic, p) of paired differences; all zero: (0, 1)."""
    from scipy.stats import wilcoxon as scipy_wilcoxon

    d = np.asarray(diffs, dtype=np.float64)
    if not np.any(d != 0):
        return 0.0, 1.0
    res = scipy_wilcoxon(d, alternative="two-sided")
    return float(res.statistic), float(res.pvalue)


def _spread(values: list[float]) -> float | None:
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def compare_variants(outcomes: Sequence[RunOutcome], a: str, b: str, metric: MetricInfo = BASE_METRICS[0],
                     alpha: float = 0.05) -> PairedComparison:
    """Paired comparison of variant ``b`` against ``a`` (the rule is in the module docstring)."""
    runs: dict[tuple[str, str, int, int], RunOutcome] = {
        (o.variant, o.sequence, o.seed, o.repetition): o for o in outcomes if o.variant in (a, b)}
    keys = sorted({k[1:] for k in runs}, key=lambda k: (sequences_of(outcomes).index(k[0]), k[1], k[2]))
    diffs, used, dropped = [], [], 0
    for k in keys:
        ra, rb = runs.get((a, *k)), runs.get((b, *k))
        if ra is None or rb is None:
            continue
        va = ra.value(metric.key) if ra.ok else None
        vb = rb.value(metric.key) if rb.ok else None
        if va is None or vb is None:
            dropped += 1
            continue
        diffs.append(vb - va)
        used.append(k)
    d = np.asarray(diffs, dtype=np.float64)
    per_seq, spreads2 = [], []
    for seq in sequences_of(outcomes):
        ds = [x for x, k in zip(diffs, used) if k[0] == seq]
        if not ds:
            continue
        sa = _spread([v for o in outcomes if o.sequence == seq and o.variant == a and o.ok
                      and (v := o.value(metric.key)) is not None])
        sb = _spread([v for o in outcomes if o.sequence == seq and o.variant == b and o.ok
                      and (v := o.value(metric.key)) is not None])
        sp = math.sqrt((sa**2 + sb**2) / 2) if sa is not None and sb is not None else None
        if sp is not None:
            spreads2.append(sp**2)
        med = float(np.median(ds))
        per_seq.append(SequenceDifference(seq, len(ds), med, sp, None if sp is None else abs(med) > sp))
    spread = math.sqrt(float(np.mean(spreads2))) if spreads2 else None
    if d.size == 0:
        return PairedComparison(metric, a, b, d, (), dropped, None, None, None, None, spread, alpha, tuple(per_seq),
                                "within spread")
    stat, p = wilcoxon(d)
    med = float(np.median(d))
    verdict = "within spread"
    if p < alpha and spread is not None and abs(med) > spread:
        verdict = "lower" if med < 0 else "higher"
    return PairedComparison(metric, a, b, d, tuple(used), dropped, med, float(np.mean(d)), stat, p, spread, alpha,
                            tuple(per_seq), verdict)
