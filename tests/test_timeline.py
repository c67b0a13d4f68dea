"""The run timeline (``stats["timeline"]``, :mod:`vio.timeline`): when samples are taken, what they hold,
and the soak verdicts drawn from them."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from vio.timeline import Timeline, current_rss_mb, soak_summary, tenths


class _FakeBackend:
    def __init__(self) -> None:
        self.calls = 0

    def stats(self) -> dict:
        self.calls += 1
        return {"keyframes": self.calls, "landmarks_in_window": 10 * self.calls, "landmarks_total": 100}


def _feed(timeline: Timeline, backend: _FakeBackend, t_s: list[float]) -> None:
    for done, t in enumerate(t_s, start=1):
        timeline.on_frame(int(round(1e9 * (1000.0 + t))), done, backend)


def test_samples_every_second_of_data_from_the_first_frame() -> None:
    tl, backend = Timeline(1.0), _FakeBackend()
    _feed(tl, backend, [0.05 * i for i in range(101)])  # 20 Hz for 5 s
    s = tl.samples()
    assert [x["t_s"] for x in s] == pytest.approx([1.0, 2.0, 3.0, 4.0, 5.0])
    assert [x["frame"] for x in s] == [21, 41, 61, 81, 101]
    assert backend.calls == 5  # the backend is read only at sample times
    assert all(x["rss_mb"] > 0 and x["cpu_ms_per_frame"] >= 0 and x["ms_per_frame"] >= 0 for x in s)
    assert [x["keyframes"] for x in s] == [1, 2, 3, 4, 5]


def test_a_gap_longer_than_the_period_gives_one_sample_and_zero_disables() -> None:
    tl = Timeline(1.0)
    _feed(tl, _FakeBackend(), [0.0, 0.5, 3.7, 4.2])
    assert [x["t_s"] for x in tl.samples()] == pytest.approx([3.7, 4.2])  # due at 1 (taken at 3.7), then at 4
    off = Timeline(0.0)
    _feed(off, _FakeBackend(), [0.05 * i for i in range(50)])
    assert off.samples() == []


def test_current_rss_is_positive_and_below_the_peak() -> None:
    from vio.pipeline import peak_rss_mb

    rss = current_rss_mb()
    assert rss is not None and 0 < rss <= peak_rss_mb() + 1e-6


def _samples(rss: list[float], cpu: list[float]) -> list[dict]:
    return [{"t_s": 10.0 * (i + 1), "frame": 200 * (i + 1), "rss_mb": r, "ms_per_frame": c, "cpu_ms_per_frame": c}
            for i, (r, c) in enumerate(zip(rss, cpu))]


def test_soak_verdicts_flat_and_growing() -> None:
    flat = soak_summary(_samples([500.0] * 10, [20.0] * 10))
    assert flat["rss_flat"] is True and flat["time_grows"] is False
    assert (flat["rss_mb_10"], flat["rss_mb_50"], flat["rss_mb_100"]) == (500.0, 500.0, 500.0)
    leak = soak_summary(_samples([500.0 + 20.0 * i for i in range(10)], [20.0 + 2.0 * i for i in range(10)]))
    assert leak["rss_mb_50"] == 580.0 and leak["rss_mb_100"] == 680.0  # samples 5 and 10 of 10
    assert leak["rss_flat"] is False and leak["rss_growth_50_100"] == pytest.approx(680.0 / 580.0 - 1.0)
    assert leak["time_grows"] is True and leak["cpu_growth_2nd_to_last10"] == pytest.approx(38.0 / 22.0 - 1.0)
    assert tenths(_samples([1.0] * 20, [float(i) for i in range(20)]))[0] == pytest.approx(0.5)  # frame-weighted
    coarse = tenths(_samples([1.0] * 3, [5.0, 6.0, 7.0]))  # windows ending at 1/3, 2/3 and 3/3 of the run
    assert coarse == [5.0, 5.0, 5.0, 5.0, 6.0, 6.0, 6.0, 7.0, 7.0, 7.0]


def test_pipeline_run_records_the_timeline(synth_short: Path) -> None:
    from vio.config import VioConfig
    from vio.datasets.euroc import open_euroc
    from vio.pipeline import Pipeline

    every = 0.5
    cfg = VioConfig(timeline_every_s=every, threads=1)
    cfg = replace(cfg, loop=replace(cfg.loop, enabled=False))
    seq = open_euroc(synth_short)
    result = Pipeline(cfg).run(seq)
    tl = result.stats["timeline"]
    duration = result.stats["sequence_duration_s"]
    assert duration > 3.0
    assert len(tl) == math.floor(duration / every + 1e-9)
    assert all(b["t_s"] > a["t_s"] and b["frame"] > a["frame"] for a, b in zip(tl, tl[1:]))
    assert [x["t_s"] for x in tl] == pytest.approx([every * (i + 1) for i in range(len(tl))], abs=0.051)
    assert all(x["rss_mb"] > 0 and x["cpu_ms_per_frame"] > 0 for x in tl)
    assert tl[-1]["keyframes"] >= 1 and tl[-1]["frame"] <= result.stats["frames"]
