"""Tracking loss and recovery: long losses and smoother resets cut the run into pieces; loops across a
cut bring the pieces after it back into the frame of the run's start; pieces never brought back are
separate, marked segments.

Short losses are carried by the IMU (the smoother's dead reckoning) and are not events. A loss of
at least ``RecoveryConfig.min_loss_s`` (consecutive frames whose tracking is ``lost``: lens covered,
a featureless wall) or a smoother reset is an *event*:

* the loop closer is told (:meth:`vio.loopclosure.LoopClosure.add_break`): from the next keyframe
  on, every keyframe from before the loss is a loop candidate at once (the recent-keyframe gap
  ``loop.min_gap_s`` lifted for them; the same recognition, two-way PnP verification and
  temporal-consistency checks), and the pose-graph odometry edges across the loss get the loose
  ``loss_edge_sigma_*`` (dead reckoning is not trusted), so an accepted loop across it places the
  keyframes after it in the frame of those before it;
* at the end (:meth:`Recovery.finish`) the pieces between events that accepted loops (pose-graph
  inliers) connect to the first piece are in the main frame (segment 0, ``trajectory.txt``); every
  other connected group of pieces is segment 1, 2, ... (``trajectory_segment_N.txt``, written by
  :mod:`vio.runio` with :func:`split_segments`), with a warning: a jump is never hidden inside one
  trajectory.

A piece starts at the frame where tracking came back (``lost_to_t_ns``, the frame of a reset); the
dead-reckoned frames of a loss belong to the piece before it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vio.configtools import require
from vio.datasets.trajectory_io import write_tum
from vio.types import KeyframeState, LoopConstraint, TrackingStatus, Trajectory
from vio.warnings import warn


@dataclass(frozen=True)
class RecoveryConfig:
    """Tracking-loss recovery (``vio.recovery``).

    Attributes:
        enabled: detect long losses and resets, relocalise and split segments (false: one trajectory,
            as if nothing happened).
        min_loss_s: a run of frames with tracking lost at least this long [s] is a long loss
            (shorter ones are carried by the IMU).
        relocalise: after an event, query the next keyframes against every keyframe from before it
            (false: only ordinary loops, older than ``loop.min_gap_s``, can bring a piece back).
        loss_edge_sigma_m, loss_edge_sigma_rad: std of the pose-graph odometry edges across an
            event, translation [m] and rotation [rad].
    """

    enabled: bool = True
    min_loss_s: float = 2.0
    relocalise: bool = True
    loss_edge_sigma_m: float = 1.0
    loss_edge_sigma_rad: float = 0.1

    def __post_init__(self) -> None:
        require("recovery", self, ("min_loss_s", "loss_edge_sigma_m", "loss_edge_sigma_rad"),
                lambda v: v > 0, "> 0")

    def edge_sigmas(self) -> np.ndarray:
        """(6,) std of an edge across an event (GTSAM tangent order: rotation [rad], translation [m])."""
        return np.r_[np.full(3, self.loss_edge_sigma_rad), np.full(3, self.loss_edge_sigma_m)]


@dataclass
class LossEvent:
    """One long loss or reset: frames in [lost_from_t_ns, lost_to_t_ns) were not tracked [ns]."""

    kind: str  # "tracking lost" or "reset"
    lost_from_t_ns: int
    lost_to_t_ns: int
    relocalised_t_ns: int | None = None
    correction_m: float | None = None
    segment: int = 0

    def record(self) -> dict:
        return {"kind": self.kind, "lost_from_t_ns": self.lost_from_t_ns, "lost_to_t_ns": self.lost_to_t_ns,
                "lost_s": (self.lost_to_t_ns - self.lost_from_t_ns) * 1e-9,
                "relocalised_t_ns": self.relocalised_t_ns, "correction_m": self.correction_m,
                "segment": self.segment}


class Recovery:
    """Finds the events frame by frame and tells the loop closer; assigns segments at the end.

    Args:
        cfg: parameters.
        loop: the run's loop closer (None: loop closure off, no relocalisation possible).
    """

    def __init__(self, cfg: RecoveryConfig | None = None, loop: object | None = None) -> None:
        self.cfg = cfg or RecoveryConfig()
        self.loop = loop
        self.events: list[LossEvent] = []
        self._lost_from: int | None = None
        self._resets = 0
        self._prev_t: int | None = None

    def on_frame(self, t_ns: int, status: TrackingStatus, resets: int, posed: bool) -> None:
        """One frame: its tracking status, the smoother's reset count so far, whether it got a pose."""
        t = int(t_ns)
        if not self.cfg.enabled or not posed:  # nothing to relocalise to before the first pose
            self._lost_from, self._resets, self._prev_t = None, resets, t
            return
        if status is TrackingStatus.LOST:
            if self._lost_from is None:
                self._lost_from = t
        elif self._lost_from is not None:
            if t - self._lost_from >= int(self.cfg.min_loss_s * 1e9):
                self._open("tracking lost", self._lost_from, t)
            self._lost_from = None
        if resets > self._resets and self._prev_t is not None:
            self._open("reset", self._prev_t, t)
        self._resets, self._prev_t = resets, t

    def _open(self, kind: str, lost_from: int, lost_to: int) -> None:
        if self.events and self.events[-1].lost_to_t_ns == lost_to:  # a reset as tracking came back: one event
            ev = self.events[-1]
            ev.kind, ev.lost_from_t_ns = f"{ev.kind}, {kind}", min(ev.lost_from_t_ns, lost_from)
            return
        self.events.append(LossEvent(kind, lost_from, lost_to))
        how = ("querying every earlier keyframe" if self.loop is not None and self.cfg.relocalise
               else "no relocalisation (loop closure or recovery.relocalise off)")
        warn(f"recovery: {kind} for {(lost_to - lost_from) * 1e-9:.2f} s; {how}", t_ns=lost_to)
        if self.loop is not None:
            self.loop.add_break(lost_from, lost_to, self.cfg.edge_sigmas(), lift_gap=self.cfg.relocalise)

    def boundaries(self) -> np.ndarray:
        """(E,) start times of the pieces after each event [ns] (piece i+1 starts at boundary i)."""
        return np.array([e.lost_to_t_ns for e in self.events], np.int64)

    def finish(self, keyframes_odom: list[KeyframeState], keyframes_final: list[KeyframeState],
               loops: list[tuple[LoopConstraint, bool]]) -> dict:
        """Segments and relocalisations from the final pose graph -> ``stats["recovery"]``.

        Args:
            keyframes_odom, keyframes_final: keyframe states before / after the pose graph (index order).
            loops: every loop of the final pose graph and whether it was kept (inlier).
        """
        b = self.boundaries()
        t_kf = np.array([k.t_ns for k in keyframes_odom], np.int64)
        piece_of = np.searchsorted(b, t_kf, side="right")  # per keyframe
        parent = list(range(len(b) + 1))

        def root(i: int) -> int:
            while parent[i] != i:
                parent[i] = parent[parent[i]]
                i = parent[i]
            return i

        kept = [(lc, int(piece_of[lc.match_kf]), int(piece_of[lc.query_kf])) for lc, ok in loops
                if ok and lc.query_kf < len(t_kf) and lc.match_kf < len(t_kf)]
        links = [(pm, pq) for _, pm, pq in kept]
        links += [(i - 1, i) for i in range(1, len(b) + 1) if not np.any(piece_of == i)]  # no keyframe: no frame
        for pm, pq in links:
            parent[max(root(pm), root(pq))] = min(root(pm), root(pq))
        roots = [root(i) for i in range(len(b) + 1)]
        label = {r: s for s, r in enumerate(dict.fromkeys(roots))}  # segment numbers in time order
        piece_segment = [label[r] for r in roots]
        for i, ev in enumerate(self.events):
            ev.segment = piece_segment[i + 1]
            if roots[i + 1] == i + 1:  # not connected to any piece before the event
                continue
            span = [lc for lc, pm, pq in kept if pm <= i < pq and roots[pm] == roots[i + 1]]
            if not span:  # a piece without keyframes, joined to the one before it
                continue
            first = min(span, key=lambda lc: t_kf[lc.query_kf])
            ev.relocalised_t_ns = int(t_kf[first.query_kf])
            before = np.flatnonzero(t_kf < ev.lost_from_t_ns)
            if len(before) and keyframes_final:
                a, q = int(before[-1]), first.query_kf
                rel = [np.linalg.inv(ks[a].T_W_B) @ ks[q].T_W_B for ks in (keyframes_odom, keyframes_final)]
                ev.correction_m = float(np.linalg.norm(rel[1][:3, 3] - rel[0][:3, 3]))
        for ev in self.events:
            if ev.segment:
                warn(f"recovery: not relocalised after the {ev.kind} at {ev.lost_from_t_ns} ns; the poses from "
                     f"{ev.lost_to_t_ns} ns are segment {ev.segment} (trajectory_segment_{ev.segment}.txt), "
                     "in a frame of their own", t_ns=ev.lost_to_t_ns)
        return {"events": [e.record() for e in self.events], "segments": max(piece_segment) + 1,
                "boundaries_t_ns": b.tolist(), "piece_segment": piece_segment,
                "min_loss_s": self.cfg.min_loss_s, "enabled": self.cfg.enabled}


def split_segments(traj: Trajectory, recovery_stats: dict | None) -> dict[int, Trajectory]:
    """Segment number -> its poses of ``traj`` (``stats["recovery"]`` of :meth:`Recovery.finish`);
    {0: traj} when the run had a single segment."""
    rec = recovery_stats or {}
    if int(rec.get("segments") or 1) <= 1 or len(traj) == 0:
        return {0: traj}
    piece = np.searchsorted(np.asarray(rec["boundaries_t_ns"], np.int64), np.asarray(traj.t_ns, np.int64),
                            side="right")
    seg = np.asarray(rec["piece_segment"], np.int64)[piece]
    return {int(s): traj.subset(np.flatnonzero(seg == s)) for s in np.unique(seg)}


def write_segments(run_dir: Path, traj: Trajectory, header: str, recovery_stats: dict | None) -> None:
    """``trajectory.txt`` (segment 0, the frame of the run's start) and one ``trajectory_segment_N.txt``
    per other segment, each with a ``#`` header saying which part of the run it holds (TUM readers
    such as evo skip ``#`` lines)."""
    segments = split_segments(traj, recovery_stats)
    if len(segments) == 1:
        write_tum(run_dir / "trajectory.txt", traj, header=header)
        return
    others = ", ".join(f"trajectory_segment_{n}.txt" for n in sorted(segments) if n)
    write_tum(run_dir / "trajectory.txt", segments.get(0, Trajectory.empty()),
              header=f"{header}\nsegment 0 of {len(segments)}: tracking was lost and not relocalised; "
                     f"the poses after the loss are in {others}, each in a frame of its own")
    for n, seg in sorted(segments.items()):
        if n:
            write_tum(run_dir / f"trajectory_segment_{n}.txt", seg,
                      header=f"{header}\nsegment {n} of {len(segments)}: after a tracking loss not relocalised; "
                             "its frame is NOT the frame of trajectory.txt (align it on its own)")
