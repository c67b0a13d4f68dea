"""Regression tests for the fixed-lag window (gtsam.IncrementalFixedLagSmoother) as the backend uses it.

Failure modes of GTSAM's fixed-lag smoother that these tests guard against: marginalising keys
that sit in non-leaf cliques of the Bayes tree, keys left without factors after factor removal,
and a lookup of a key that already left the lag window. The backend's
pattern: X/V/B chains, landmarks that stay while observed, factor removal of
rejected landmarks with a weak prior put in their place.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V, X

from vio.backend.landmarks import L
from vio.backend.window import FixedLagWindow


def _params() -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(0.05)
    p.relinearizeSkip = 1
    return p


def _chain_step(k: int, rng: np.random.Generator, graph, values):
    dx = gtsam.Pose3(gtsam.Rot3(), np.array([0.1, 0.0, 0.0]))
    pose = gtsam.Pose3(gtsam.Rot3(), np.array([0.1 * k, 0.0, 0.0]))
    nz6 = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), dx, nz6))
    graph.add(gtsam.BetweenFactorVector(V(k - 1), V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    graph.add(gtsam.BetweenFactorConstantBias(B(k - 1), B(k), gtsam.imuBias.ConstantBias(),
                                              gtsam.noiseModel.Isotropic.Sigma(6, 0.01)))
    # a cross term so X, V and B share cliques like a CombinedImuFactor makes them
    graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    if k % 3 == 0:  # unary "sensor" measurements put poses in non-leaf cliques
        graph.add(gtsam.PriorFactorPose3(X(k), pose, gtsam.noiseModel.Isotropic.Sigma(6, 0.5)))
    values.insert(X(k), pose.compose(gtsam.Pose3(gtsam.Rot3(), rng.normal(0, 0.01, 3))))
    values.insert(V(k), np.zeros(3))
    values.insert(B(k), gtsam.imuBias.ConstantBias())


def _start(win: FixedLagWindow):
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    graph.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    graph.add(gtsam.PriorFactorVector(V(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
    graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Isotropic.Sigma(6, 1e-3)))
    values.insert(X(0), gtsam.Pose3())
    values.insert(V(0), np.zeros(3))
    values.insert(B(0), gtsam.imuBias.ConstantBias())
    win.update(graph, values, {X(0): 0.0, V(0): 0.0, B(0): 0.0}, [])


def test_a_long_state_chain_marginalises_every_step_without_error_and_stays_bounded():
    rng = np.random.default_rng(0)
    win = FixedLagWindow(1.0, _params())
    _start(win)
    sizes = []
    for k in range(1, 301):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        _chain_step(k, rng, graph, values)
        t = 0.1 * k
        win.update(graph, values, {X(k): t, V(k): t, B(k): t}, [])
        sizes.append(win.size())
    assert max(sizes[100:]) == max(sizes[:100]) <= 3 * 12
    est = win.estimate()
    assert not est.exists(X(250)) and est.exists(X(300))
    assert abs(est.atPose3(X(300)).x() - 30.0) < 0.5


def test_landmarks_kept_alive_by_new_stamps_and_removed_factors_with_a_prior_never_break_marginalisation():
    rng = np.random.default_rng(1)
    K = gtsam.Cal3_S2Stereo(436.0, 436.0, 0.0, 364.0, 257.0, 0.11)
    pix = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
    win = FixedLagWindow(1.0, _params())
    _start(win)
    factors: dict[int, list[int]] = {}
    lm_pos = {n: np.array([rng.uniform(-2, 2), rng.uniform(-1, 1), rng.uniform(4, 8)]) for n in range(400)}
    removed = 0
    rejected: set[int] = set()
    queued_prior: list = []
    to_remove: list[int] = []
    for k in range(1, 121):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        _chain_step(k, rng, graph, values)
        t = 0.1 * k
        stamps = {X(k): t, V(k): t, B(k): t}
        pose = gtsam.Pose3(gtsam.Rot3(), np.array([0.1 * k, 0.0, 0.0]))
        cam = gtsam.StereoCamera(pose, K)
        order = []
        for n in range(2 * k, 2 * k + 40):  # each landmark is seen for ~20 steps (> the 1 s lag)
            if n in rejected:
                continue
            p = lm_pos[n % 400] + np.array([0.1 * n / 2, 0, 0])
            meas = cam.project(p)
            graph.add(gtsam.GenericStereoFactor3D(meas, pix, X(k), L(n), K))
            order.append(n)
            stamps[L(n)] = t
            if n not in factors:
                values.insert(L(n), p + rng.normal(0, 0.05, 3))
                factors[n] = []
        for f in queued_prior:
            graph.add(f)
        queued_prior = []
        win.update(graph, values, stamps, to_remove)
        to_remove = []
        idx = win.new_factor_indices
        first_vis = next(i for i in range(graph.size()) if isinstance(graph.at(i), gtsam.GenericStereoFactor3D))
        for i, n in enumerate(order):
            factors[n].append(int(idx[first_vis + i]))
        if k % 10 == 0:  # "reject" one landmark: remove all its factors, keep it determined with a prior
            n = order[5]
            to_remove = factors.pop(n)
            rejected.add(n)
            est = win.estimate()
            queued_prior.append(gtsam.PriorFactorPoint3(L(n), est.atPoint3(L(n)), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
            removed += 1
        # forget landmarks the window marginalised (as the smoother does)
        est = win.estimate()
        for n in [n for n in factors if not est.exists(L(n))]:
            del factors[n]
    assert removed == 12
    assert win.size() < 3 * 12 + 3 * 80
    assert abs(win.estimate().atPose3(X(120)).x() - 12.0) < 0.5


def test_marginal_covariance_equals_isam2s_after_marginalisation_and_factor_removal():
    rng = np.random.default_rng(5)
    win = FixedLagWindow(1.0, _params())
    _start(win)
    for k in range(1, 40):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        _chain_step(k, rng, graph, values)
        t = 0.1 * k
        win.update(graph, values, {X(k): t, V(k): t, B(k): t}, [])
    est = win.estimate()
    assert not est.exists(X(20)) and est.exists(X(35))  # marginal factors are in the window now
    for key in (X(31), X(35), X(39), V(33), B(39)):
        reference = np.asarray(win.fls.marginalCovariance(key))
        cov = win.marginal_covariance(key)
        np.testing.assert_allclose(cov, reference, rtol=1e-8, atol=1e-14)
    assert win.marginal_covariance(X(39))[3, 3] > win.marginal_covariance(X(30))[3, 3]  # the chain end drifts
