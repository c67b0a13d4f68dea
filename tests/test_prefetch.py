"""Decoding ahead in a worker thread: same items, same order, errors surface, memory bounded, same trajectory."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from vio.cli import main
from vio.prefetch import prefetch


def test_items_come_out_in_order_and_the_worker_stays_at_most_depth_ahead() -> None:
    made: list[int] = []
    gate = threading.Event()

    def slow():
        for i in range(50):
            made.append(i)
            yield i

    it = prefetch(slow(), depth=3)
    first = next(it)
    gate.wait(0.3)
    assert first == 0 and len(made) <= 1 + 3 + 1  # one handed out, three queued, one waiting to be queued
    assert [first] + list(it) == list(range(50))


def test_an_error_of_the_iterator_is_raised_at_its_item() -> None:
    def bad():
        yield 1
        yield 2
        raise ValueError("frame 3 is corrupt")

    it = prefetch(bad())
    assert next(it) == 1 and next(it) == 2
    with pytest.raises(ValueError, match="frame 3"):
        next(it)


def test_closing_early_stops_the_worker() -> None:
    it = prefetch(iter(range(10_000)), depth=2)
    assert next(it) == 0
    it.close()
    assert not any(t.name == "vio-decode" and t.is_alive() for t in threading.enumerate())


def test_one_or_two_threads_give_the_same_trajectory(synth_short: Path, tmp_path: Path) -> None:
    outs = []
    for n in (1, 2):
        out = tmp_path / f"t{n}"
        assert main(["-q", "run", str(synth_short), "--out", str(out), "--seconds", "3", "--threads", str(n)]) == 0
        outs.append((out / "trajectory.txt").read_bytes())
    assert outs[0] == outs[1] and len(outs[0]) > 1000
