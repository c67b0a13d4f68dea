"""The bounded smoothing window: ``gtsam.IncrementalFixedLagSmoother`` behind a small interface.

Variables carry a timestamp [s]; those older than ``lag_s`` behind the newest
are marginalised after each update. Landmarks are stamped with their *last*
observation, so a long track keeps one landmark (and the map anchors the
window); the price is that marginalising a keyframe couples the landmarks it
saw densely, which is why the smoother caps stereo factors per keyframe, and
why a landmark whose track ended leaves together with its first keyframe (the
landmark table stamps it with that keyframe's time) rather than joining that
dense prior for a lag.

Measured alternatives (synthetic 15 s, 200 tracks per keyframe): an own
window on ``ISAM2`` (three-group constrained ordering, ``marginalizeLeaves``)
was no faster and hit "Requested to eliminate a key that is not in the
factors" after marginalisation, so it was dropped; stamping landmarks with
their first observation keeps the marginal sparse (2x faster) but forgets
long tracks and tripled the drift.
"""

from __future__ import annotations

import re

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from .config import PriorConfig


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

    def marginal_covariance(self, key: int) -> np.ndarray:
        """(d, d) marginal covariance of ``key`` in the current window (tangent order of its type;
        ``Pose3``: rotation then translation, body frame), at the linearisation point.

        The window's factors are linearised and eliminated once with ``key`` ordered last (COLAMD for the
        rest), so the last conditional's ``R`` gives it directly: ``(R^T R)^-1``. The same matrix as
        ``marginalCovariance`` of iSAM2 (measured: 1e-10 relative), about 4x cheaper: the Bayes tree's
        marginal walks from the key's clique to the root through dense separator marginals.
        """
        isam = self.fls.getISAM2()
        linear = isam.getFactorsUnsafe().linearize(isam.getLinearizationPoint())
        conditional = linear.marginalMultifrontalBayesNet(gtsam.Ordering([key])).at(0)
        R = np.array(conditional.R())  # a copy: R() views the conditional's memory
        model = conditional.get_model()
        if model is not None:  # Cholesky gives unit sigmas; whiten anything else
            R /= np.asarray(model.sigmas())[:, None]
        return np.linalg.inv(R.T @ R)

    def estimate(self) -> gtsam.Values:
        return self.fls.calculateEstimate()

    def size(self) -> int:
        """Number of variables in the window."""
        return int(self.fls.getLinearizationPoint().size())


class Diverged(RuntimeError):
    """The update succeeded but the new state is implausible (treated like a solver failure)."""


def describe_key(key: int) -> str:
    """Human-readable GTSAM key (``x12``, ``l305``) or the raw integer."""
    try:
        return str(gtsam.Symbol(key).string())
    except Exception:  # noqa: BLE001 - a key that is not a Symbol
        return str(key)


def offending_key(err: Exception) -> str | None:
    """The variable a GTSAM exception message names (decoded), if any."""
    msg = str(err)
    m = re.search(r"Symbol:\s*([A-Za-z]\d+)", msg) or re.search(r"variable\s+'?([A-Za-z]\d+)'?", msg)
    if m:
        return m.group(1)
    m = re.search(r"(\d{6,})", msg)
    if m:
        return describe_key(int(m.group(1)))
    return None


def prior_graph(k: int, nav: gtsam.NavState, bias: gtsam.imuBias.ConstantBias, pc: PriorConfig,
                inflation: float) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values]:
    """Priors (``pc`` sigmas times ``inflation``) and values for the state of keyframe ``k`` (a window's anchor)."""
    graph = gtsam.NonlinearFactorGraph()
    pose_sig = np.r_[np.full(3, pc.rot_sigma_rad), np.full(3, pc.pos_sigma_m)] * inflation
    graph.add(gtsam.PriorFactorPose3(X(k), nav.pose(), gtsam.noiseModel.Diagonal.Sigmas(pose_sig)))
    graph.add(gtsam.PriorFactorVector(V(k), np.asarray(nav.velocity()),
                                      gtsam.noiseModel.Isotropic.Sigma(3, pc.vel_sigma_m_s * inflation)))
    bias_sig = np.r_[np.full(3, pc.bias_acc_sigma_m_s2), np.full(3, pc.bias_gyro_sigma_rad_s)]
    graph.add(gtsam.PriorFactorConstantBias(B(k), bias, gtsam.noiseModel.Diagonal.Sigmas(bias_sig)))
    values = gtsam.Values()
    values.insert(X(k), nav.pose())
    values.insert(V(k), np.asarray(nav.velocity()))
    values.insert(B(k), bias)
    return graph, values
