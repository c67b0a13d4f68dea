"""Rebuilding the fixed-lag window after a failed update: priors on the last good keyframe plus the new factors."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.errors import EstimatorError

from .config import PriorConfig
from .framelog import KeyframeNav
from .window import FixedLagWindow, offending_key, prior_graph


def rebuild_window(fls: FixedLagWindow, k: int, prev: KeyframeNav, nav_pred: gtsam.NavState, link: list,
                   t_prev: float, t_rel: float, prior: PriorConfig) -> gtsam.Values:
    """The estimate of a fresh window ``fls``: keyframe ``k - 1`` held by priors (``prev``, its state, inflated by
    ``prior.reset_inflation``), keyframe ``k`` joined to it by the IMU (or visual ``link``) factors and
    started at ``nav_pred``; ``t_prev``, ``t_rel``: their window times [s]. No landmarks."""
    graph, values = prior_graph(k - 1, prev.nav, prev.bias, prior, prior.reset_inflation)
    for f in link:
        graph.add(f)
    values.insert(X(k), nav_pred.pose())
    values.insert(V(k), np.asarray(nav_pred.velocity()))
    values.insert(B(k), prev.bias)
    stamps = {X(k - 1): t_prev, V(k - 1): t_prev, B(k - 1): t_prev, X(k): t_rel, V(k): t_rel, B(k): t_rel}
    try:
        fls.update(graph, values, stamps, [])
        return fls.estimate()
    except (RuntimeError, IndexError, ValueError) as err:
        raise EstimatorError(f"backend: rebuilding the smoother failed near {offending_key(err)}") from err
