"""A run's timeline: memory and per-frame cost sampled every few seconds of data (``stats["timeline"]``).

Long runs must keep memory flat and time per frame constant; one sample per ``every_s`` of data
shows both. Between samples a frame costs one integer comparison; ``/proc`` and the backend's
counters are read only when a sample is taken.
"""

from __future__ import annotations

import time
from typing import Any, Protocol


class _Counted(Protocol):
    """What a sample reads of the backend (``vio.backend.smoother.Smoother`` is one)."""

    def stats(self) -> dict: ...


class _Sized(Protocol):
    """What a sample reads of loop closure (``vio.loopclosure.LoopClosure`` is one)."""

    def sizes(self) -> dict: ...


def current_rss_mb() -> float | None:
    """Current resident set size of this process [MiB] (``VmRSS``, not the peak); None off Linux."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return None


class Timeline:
    """Samples at data times ``every_s``, ``2 every_s``, ... after the first frame (``every_s`` 0: none).

    Each sample: ``t_s`` (data time since the first frame [s]), ``frame`` (frames processed),
    ``rss_mb`` (current RSS [MiB]), ``ms_per_frame`` / ``cpu_ms_per_frame`` (wall / process CPU
    time per frame since the previous sample [ms]; CPU includes the decode and loop-closure
    threads), ``keyframes``, ``landmarks_in_window``, ``landmarks_total`` and, with loop closure,
    ``place_db_keyframes`` (keyframes in its place database) and ``loop_constraints``.
    Create it right before the frame loop: the first window then includes the first frame.
    """

    def __init__(self, every_s: float) -> None:
        self.every_ns = int(round(every_s * 1e9))
        self._t0_ns: int | None = None
        self._next_ns = 0
        self._last = (0, time.perf_counter(), time.process_time())  # (frames, wall s, CPU s)
        self._samples: list[dict[str, Any]] = []

    def on_frame(self, t_ns: int, done: int, backend: _Counted, loop: _Sized | None = None) -> None:
        """Called after each frame: ``t_ns`` its timestamp [ns], ``done`` frames processed so far."""
        if self._t0_ns is None:
            self._t0_ns = int(t_ns)
            self._next_ns = self._t0_ns + self.every_ns
        if self.every_ns <= 0 or t_ns < self._next_ns:
            return
        while self._next_ns <= t_ns:  # a gap in the data longer than every_s gives one sample, not several
            self._next_ns += self.every_ns
        self._sample(int(t_ns), done, backend, loop)

    def _sample(self, t_ns: int, done: int, backend: _Counted, loop: _Sized | None) -> None:
        wall, cpu = time.perf_counter(), time.process_time()
        n0, wall0, cpu0 = self._last
        n = max(done - n0, 1)
        b = backend.stats()
        rss = current_rss_mb()
        self._samples.append({
            "t_s": (t_ns - (self._t0_ns or t_ns)) * 1e-9,
            "frame": done,
            "rss_mb": None if rss is None else round(rss, 2),
            "ms_per_frame": round((wall - wall0) * 1e3 / n, 3),
            "cpu_ms_per_frame": round((cpu - cpu0) * 1e3 / n, 3),
            "keyframes": b.get("keyframes"),
            "landmarks_in_window": b.get("landmarks_in_window"),
            "landmarks_total": b.get("landmarks_total"),
        } | ({} if loop is None else loop.sizes()))
        # The next window starts after this sample, so reading the counters is not charged to it.
        self._last = (done, time.perf_counter(), time.process_time())

    def samples(self) -> list[dict[str, Any]]:
        """The samples so far, in time order (JSON-serialisable)."""
        return list(self._samples)


def at_fraction(samples: list[dict[str, Any]], fraction: float) -> dict[str, Any] | None:
    """The first sample at or after ``fraction`` (0..1) of the timeline's data time (None: no samples)."""
    if not samples:
        return None
    t_end = samples[-1]["t_s"]
    return next(s for s in samples if s["t_s"] >= fraction * t_end - 1e-9)


def tenths(samples: list[dict[str, Any]], key: str = "cpu_ms_per_frame") -> list[float | None]:
    """Mean ``key`` per frame over each tenth of the run's data time, frame-weighted by the sample windows that
    end in it; a tenth in which no window ends (sampling coarser than a tenth) takes the window covering it."""
    if not samples:
        return [None] * 10
    t_end = samples[-1]["t_s"]
    sums, frames = [0.0] * 10, [0] * 10
    prev = 0
    for s in samples:
        i = min(int(10 * s["t_s"] / t_end - 1e-9), 9) if t_end > 0 else 9
        n = s["frame"] - prev
        prev = s["frame"]
        sums[i] += s[key] * n
        frames[i] += n
    out: list[float | None] = [sums[i] / frames[i] if frames[i] else None for i in range(10)]
    for i in range(8, -1, -1):  # the covering window is the next one that ends later
        if out[i] is None:
            out[i] = out[i + 1]
    return out


def soak_summary(samples: list[dict[str, Any]]) -> dict[str, Any]:
    """RSS at 10/50/100 % of the run [MiB], ms per frame (wall and CPU) in the first and last tenth, and the
    verdicts: RSS flat (growth from 50 % to 100 % under 5 %), time per frame grown (CPU, last tenth over
    the second by more than 10 %)."""
    out: dict[str, Any] = {"samples": len(samples)}
    if not samples:
        return out
    for pct in (10, 50, 100):
        s = at_fraction(samples, pct / 100.0)
        out[f"rss_mb_{pct}"] = None if s is None else s["rss_mb"]
    wall, cpu = tenths(samples, "ms_per_frame"), tenths(samples, "cpu_ms_per_frame")
    out |= {"ms_per_frame_first10": wall[0], "ms_per_frame_last10": wall[-1],
            "cpu_ms_per_frame_first10": cpu[0], "cpu_ms_per_frame_last10": cpu[-1],
            "cpu_ms_per_frame_tenths": cpu, "ms_per_frame_tenths": wall}
    r50, r100 = out["rss_mb_50"], out["rss_mb_100"]
    out["rss_growth_50_100"] = None if not r50 or r100 is None else r100 / r50 - 1.0
    out["rss_flat"] = None if out["rss_growth_50_100"] is None else out["rss_growth_50_100"] < 0.05
    c2, c10 = cpu[1], cpu[-1]
    out["cpu_growth_2nd_to_last10"] = None if not c2 or c10 is None else c10 / c2 - 1.0
    out["time_grows"] = None if out["cpu_growth_2nd_to_last10"] is None else out["cpu_growth_2nd_to_last10"] > 0.10
    return out
