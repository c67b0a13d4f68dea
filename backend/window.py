"""The bounded smoothing window: ``gtsam.IncrementalFixedLagSmoother`` behind a small interface.

Variables carry a timestamp [s]; those older than ``lag_s`` behind the newest
are marginalised after each update. Landmarks are stamped with their *last*
observation, so a long track keeps one landmark (and the map anchors the
window); the price is that marginalising a keyframe couples the landmarks it
saw densely, which is why the smoother caps stereo factors per keyframe.

Measured alternatives (synthetic 15 s, 200 tracks per keyframe): an own
window on ``ISAM2`` (three-group constrained ordering, ``marginalizeLeaves``)
was no faster and hit "Requested to eliminate a key that is not in the
factors" after marginalisation, so it was dropped; stamping landmarks with
their first observation keeps the marginal sparse (2x faster) but forgets
long tracks and tripled the drift.
"""

from __future__ import annotations

import gtsam


class FixedLagWindow:
    """``IncrementalFixedLagSmoother`` with the factor indices of the latest update.

    Args:
        lag_s: horizon [s].
        params: iSAM2 parameters.
    """

    def __init__(self, lag_s: float, params: gtsam.ISAM2Params) -> None:
        self.fls = gtsam.IncrementalFixedLagSmoother(float(lag_s), params)
        self.new_factor_indices: list[int] = []

    def update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values,
               stamps: dict[int, float], remove: list[int]) -> None:
        """Add factors and values with key timestamps [s], remove factor indices, marginalise old keys."""
        self.fls.update(graph, values, stamps, [int(i) for i in remove])
        self.new_factor_indices = list(self.fls.getISAM2Result().getNewFactorsIndices())

    def iterate(self) -> None:
        """One more iSAM2 step without new factors."""
        self.fls.update()

    def estimate(self) -> gtsam.Values:
        return self.fls.calculateEstimate()

    def size(self) -> int:
        """Number of variables in the window."""
        return int(self.fls.getLinearizationPoint().size())
