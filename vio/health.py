"""The health record of a run: one row per frame (``frames.csv``), timed warnings, and a verdict.

A user who wonders why a trajectory looks wrong opens ``frames.csv`` and sees, frame
by frame, whether tracking held, how many tracks and stereo matches there were,
whether the IMU was there, whether the frame got a pose, and where the smoother was
reset or the run relocalised. The verdict turns that record into one of three words:

* ``ok``: nothing to report;
* ``degraded``: the trajectory is usable but something went wrong somewhere (the
  reasons name what and when); the run exits 0 and says so on stderr;
* ``untrusted``: the output cannot be trusted at all (most frames without a pose,
  or the smoother reset again and again); the run exits non-zero with the reasons.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vio.configtools import require

FRAMES_CSV_COLUMNS = ("index", "t_ns", "tracking", "tracks", "stereo_matches", "keyframe", "imu", "posed",
                      "reset", "loop_closure", "relocalised")


@dataclass(frozen=True)
class HealthLimits:
    """When a run counts as degraded or untrusted.

    Attributes:
        min_posed_fraction: below this fraction of frames with a pose the run is degraded [0..1].
        untrusted_posed_fraction: below this fraction it is untrusted [0..1].
        untrusted_resets: this many smoother resets or more make it untrusted.
        untrusted_lost_fraction: above this fraction of frames with tracking lost, the poses are
            mostly IMU dead reckoning and the run is untrusted [0..1].
    """

    min_posed_fraction: float = 0.99
    untrusted_posed_fraction: float = 0.5
    untrusted_resets: int = 10
    untrusted_lost_fraction: float = 0.5

    def __post_init__(self) -> None:
        require("health", self, ("min_posed_fraction", "untrusted_posed_fraction", "untrusted_lost_fraction"), lambda v: 0.0 <= v <= 1.0,
                "in [0, 1]")
        require("health", self, ("untrusted_resets",), lambda v: v >= 1, ">= 1")


@dataclass
class HealthLog:
    """Per-frame columns collected while the pipeline runs (appended once per frame)."""

    index: list[int] = field(default_factory=list)
    t_ns: list[int] = field(default_factory=list)
    tracking: list[str] = field(default_factory=list)
    tracks: list[int] = field(default_factory=list)
    stereo: list[int] = field(default_factory=list)
    keyframe: list[bool] = field(default_factory=list)
    imu: list[str] = field(default_factory=list)
    posed: list[bool] = field(default_factory=list)
    resets: list[int] = field(default_factory=list)

    def add(self, index: int, t_ns: int, tracking: str, tracks: int, stereo: int, keyframe: bool, imu: str,
            resets_so_far: int) -> None:
        """One frame; whether it got a pose is known only at the end (:meth:`mark_posed`)."""
        self.index.append(int(index))
        self.t_ns.append(int(t_ns))
        self.tracking.append(tracking)
        self.tracks.append(int(tracks))
        self.stereo.append(int(stereo))
        self.keyframe.append(bool(keyframe))
        self.imu.append(imu)
        self.posed.append(False)
        self.resets.append(int(resets_so_far))

    def mark_posed(self, posed_t_ns: np.ndarray) -> None:
        """Mark the frames whose stamps are in ``posed_t_ns`` (the final trajectory's) as posed."""
        self.posed = np.isin(np.asarray(self.t_ns, np.int64), np.asarray(posed_t_ns, np.int64)).tolist()

    def __len__(self) -> int:
        return len(self.t_ns)


def _flags_at(t_ns: np.ndarray, events_ns: list[int]) -> np.ndarray:
    """(N,) bool: True at the frame whose stamp is the nearest at or before each event time."""
    flags = np.zeros(len(t_ns), bool)
    if len(t_ns) == 0:
        return flags
    for t in events_ns:
        i = int(np.searchsorted(t_ns, int(t), side="right")) - 1
        flags[max(i, 0)] = True
    return flags


def frames_table(log: HealthLog, loop_t_ns: list[int], relocalised_t_ns: list[int]) -> str:
    """``frames.csv`` text: a ``#`` header naming the columns, one row per frame."""
    t = np.asarray(log.t_ns, np.int64)
    loops = _flags_at(t, loop_t_ns)
    reloc = _flags_at(t, relocalised_t_ns)
    prev = np.concatenate([[0], np.asarray(log.resets[:-1], np.int64)]) if len(log) else np.zeros(0, np.int64)
    reset = np.asarray(log.resets, np.int64) > prev
    lines = ["# " + ",".join(FRAMES_CSV_COLUMNS)]
    for i in range(len(log)):
        lines.append(f"{log.index[i]},{log.t_ns[i]},{log.tracking[i]},{log.tracks[i]},{log.stereo[i]},"
                     f"{int(log.keyframe[i])},{log.imu[i]},{int(log.posed[i])},{int(reset[i])},{int(loops[i])},"
                     f"{int(reloc[i])}")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Verdict:
    """``status`` in {ok, degraded, untrusted} and the reasons, each one line with its time."""

    status: str
    reasons: tuple[str, ...]


def verdict(log: HealthLog, warnings: list[dict], limits: HealthLimits | None = None) -> Verdict:
    """Judge a run from its per-frame record and the warnings raised while it ran."""
    limits = limits or HealthLimits()
    n = len(log)
    posed = int(np.count_nonzero(log.posed)) if n else 0
    frac = posed / n if n else 0.0
    resets = log.resets[-1] if n else 0
    untrusted, degraded = [], []
    if n and frac < limits.untrusted_posed_fraction:
        untrusted.append(f"only {posed} of {n} frames have a pose ({100 * frac:.0f} %)")
    elif n and frac < limits.min_posed_fraction:
        t0 = log.t_ns[0]
        missing = [t for t, p in zip(log.t_ns, log.posed) if not p]
        degraded.append(f"{n - posed} of {n} frames have no pose ({100 * (1 - frac):.1f} %), "
                        f"first at {(missing[0] - t0) * 1e-9:.2f} s")
    if resets >= limits.untrusted_resets:
        untrusted.append(f"the smoother was reset {resets} times")
    elif resets:
        degraded.append(f"the smoother was reset {resets} time(s)")
    lost = [t for t, s in zip(log.t_ns, log.tracking) if s == "lost"]
    if n and len(lost) > limits.untrusted_lost_fraction * n:
        untrusted.append(f"tracking lost in {len(lost)} of {n} frames: their poses are IMU dead reckoning")
    elif lost:
        degraded.append(f"tracking lost in {len(lost)} frame(s), first at {(lost[0] - log.t_ns[0]) * 1e-9:.2f} s")
    if warnings:
        degraded.append(f"{len(warnings)} warning(s) during the run (see stats.json 'warnings' and run.log)")
    if untrusted:
        return Verdict("untrusted", tuple(untrusted + degraded))
    return Verdict("degraded" if degraded else "ok", tuple(degraded))


class WarningCollector(logging.Handler):
    """Collects the ``vio`` logger's warnings of one run, with the data time they refer to when given.

    Library code passes the time as ``extra={"t_ns": ...}`` (see :func:`vio.warnings.warn`).
    """

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.records: list[dict] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append({"level": record.levelname.lower(), "t_ns": getattr(record, "t_ns", None),
                             "source": record.name, "message": record.getMessage()})


def write_frames_csv(path: Path, log: HealthLog, loop_t_ns: list[int], relocalised_t_ns: list[int]) -> None:
    """Write ``frames.csv`` (columns :data:`FRAMES_CSV_COLUMNS`)."""
    Path(path).write_text(frames_table(log, loop_t_ns, relocalised_t_ns), encoding="utf-8")


def read_events(frames_csv: Path) -> list[dict]:
    """Spans and instants worth marking on a plot, from a run's ``frames.csv``.

    Returns dicts ``{"kind", "t0_ns", "t1_ns"}`` (t1 == t0 for an instant): ``imu_gap`` (frames whose IMU
    was bridged by vision), ``imu_none`` (frames without IMU), ``lost`` (tracking lost), ``reset``
    (smoother rebuilt) and ``relocalised``. An absent file gives no events.
    """
    path = Path(frames_csv)
    if not path.is_file():
        return []
    rows = [ln.split(",") for ln in path.read_text(encoding="utf-8").splitlines() if ln and not ln.startswith("#")]
    col = {name: i for i, name in enumerate(FRAMES_CSV_COLUMNS)}
    if not rows or any(len(r) != len(FRAMES_CSV_COLUMNS) for r in rows):
        return []
    t = [int(r[col["t_ns"]]) for r in rows]
    events: list[dict] = []

    def spans(kind: str, flags: list[bool]) -> None:
        start = None
        for i, f in enumerate(flags + [False]):
            if f and start is None:
                start = i
            elif not f and start is not None:
                # the first frame never has IMU before it: not worth a mark
                if not (kind == "imu_none" and start == 0 and i == 1):
                    events.append({"kind": kind, "t0_ns": t[start], "t1_ns": t[i - 1]})
                start = None

    spans("imu_gap", [r[col["imu"]] == "gap" for r in rows])
    spans("imu_none", [r[col["imu"]] == "none" for r in rows])
    spans("lost", [r[col["tracking"]] == "lost" for r in rows])
    for kind in ("reset", "relocalised"):
        events += [{"kind": kind, "t0_ns": t[i], "t1_ns": t[i]} for i, r in enumerate(rows) if r[col[kind]] == "1"]
    return events
