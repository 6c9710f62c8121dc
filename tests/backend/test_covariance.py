"""Marginal covariances of keyframe poses from the iSAM2 window, against gtsam.Marginals of the same graph
and against numerical derivatives of gtsam's Pose3."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_service.backend.covariance import (
    CovarianceError,
    joint_marginal,
    keyframe_marginal,
    position_sigma,
    relative_pose_covariance,
)
from slam_service.backend.smoother import VisualBackend
from slam_service.config import BackendConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp
from tests.backend.test_smoother import simulate


def _active_graph(smoother: gtsam.ISAM2) -> gtsam.NonlinearFactorGraph:
    """The smoother's factors without the slots of removed ones."""
    g = gtsam.NonlinearFactorGraph()
    factors = smoother.getFactorsUnsafe()
    for i in range(factors.size()):
        if factors.exists(i):
            g.push_back(factors.at(i))
    return g


def _oracle(smoother: gtsam.ISAM2) -> gtsam.Marginals:
    """gtsam.Marginals (batch Cholesky, its own ordering) of the active graph at the linearisation point."""
    return gtsam.Marginals(_active_graph(smoother), smoother.getLinearizationPoint())


def test_pose_chain_marginal_equals_batch_marginals() -> None:
    """A hand-built chain: prior on X(0), odometry between poses; iSAM2's marginal equals Marginals'."""
    rng = np.random.default_rng(3)
    graph = gtsam.NonlinearFactorGraph()
    values = gtsam.Values()
    prior = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3, 1e-2, 1e-2, 1e-2]))
    odo = gtsam.noiseModel.Diagonal.Sigmas(np.array([0.01, 0.02, 0.01, 0.05, 0.03, 0.04]))
    T = np.eye(4)
    graph.add(gtsam.PriorFactorPose3(X(0), pose_to_gtsam(T), prior))
    values.insert(X(0), pose_to_gtsam(T))
    for k in range(1, 6):
        step = se3_exp(np.array([0.05, -0.02, 0.1, 0.5, 0.1, 0.0]))
        graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), pose_to_gtsam(step), odo))
        T = T @ step @ se3_exp(rng.normal(0.0, 0.01, 6))
        values.insert(X(k), pose_to_gtsam(T))
    smoother = gtsam.ISAM2()
    smoother.update(graph, values)
    lin = smoother.getLinearizationPoint()
    oracle = gtsam.Marginals(graph, lin)
    for k in range(6):
        np.testing.assert_allclose(keyframe_marginal(smoother, k), oracle.marginalCovariance(X(k)), rtol=1e-8)
    J = joint_marginal(smoother, [1, 4])
    np.testing.assert_allclose(J[:6, 6:], oracle.jointMarginalCovariance([X(1), X(4)]).at(X(1), X(4)))
    with pytest.raises(CovarianceError, match="keyframe 9 is not in the smoother's window"):
        keyframe_marginal(smoother, 9)


@pytest.mark.parametrize("n_kf", [8, 16])
def test_window_marginals_equal_batch_marginals(n_kf: int) -> None:
    """The stereo backend on a synthetic scene: window fits (8) or has slid and anchored (16, lag 10)."""
    scene = simulate("stereo", n_kf=n_kf, max_obs=60, seed=1, n_outliers=0)
    backend = VisualBackend(scene.rig, BackendConfig())
    for msg in scene.msgs:
        backend.add_keyframe(msg)
    covs = backend.keyframe_covariances()
    window = list(backend.window.keyframes)
    assert list(covs) == window
    oracle = _oracle(backend.isam.smoother)
    for k in window:
        C = covs[k]
        np.testing.assert_allclose(C, oracle.marginalCovariance(X(k)), rtol=1e-6, atol=1e-14)
        np.linalg.cholesky(C)  # positive definite
    # the gauge: the first keyframe while in the window, else the anchored oldest one
    ref = backend.reference_keyframe()
    assert ref == (scene.msgs[0].kf_id if n_kf <= 10 else window[0])
    assert position_sigma(covs[ref]) < 1e-3 < position_sigma(covs[window[-1]])
    latest = backend.keyframe_covariances(latest_only=True)
    assert list(latest) == [window[-1]]


def test_left_keyframes_keep_their_last_covariance() -> None:
    scene = simulate("stereo", n_kf=14, max_obs=60, seed=2, n_outliers=0)
    backend = VisualBackend(scene.rig, BackendConfig())
    for msg in scene.msgs[:10]:
        backend.add_keyframe(msg)
    before = backend.keyframe_covariances()
    for msg in scene.msgs[10:]:
        backend.add_keyframe(msg)
    left = [k for k in before if k not in backend.window.keyframes]
    assert left
    known = backend.covariances.known()
    for k in left:
        np.testing.assert_array_equal(known[k], before[k])
    with pytest.raises(CovarianceError):
        keyframe_marginal(backend.isam.smoother, left[0])


def test_relative_pose_covariance_matches_numerical_jacobian() -> None:
    """Oracle: the Jacobian of gtsam's Pose3 between + localCoordinates by central differences."""
    rng = np.random.default_rng(5)
    T_a = se3_exp(np.array([0.3, -0.2, 0.5, 1.0, -2.0, 0.5]))
    T_b = se3_exp(np.array([-0.1, 0.4, 0.2, 3.0, 1.0, -1.0]))
    A = rng.normal(size=(12, 12))
    C = A @ A.T * 1e-3
    a, b = pose_to_gtsam(T_a), pose_to_gtsam(T_b)
    rel = a.between(b)
    J = np.zeros((6, 12))
    h = 1e-6
    for i in range(12):
        d = np.zeros(12)
        d[i] = h
        plus = a.retract(d[:6]).between(b.retract(d[6:]))
        minus = a.retract(-d[:6]).between(b.retract(-d[6:]))
        J[:, i] = (rel.localCoordinates(plus) - rel.localCoordinates(minus)) / (2 * h)
    np.testing.assert_allclose(relative_pose_covariance(T_a, T_b, C), J @ C @ J.T, rtol=1e-6, atol=1e-10)
    with pytest.raises(CovarianceError, match=r"\(12, 12\)"):
        relative_pose_covariance(T_a, T_b, np.eye(6))


@pytest.mark.parametrize("sigma_px", [0.35, 0.7])
def test_image_variance_factor_measures_the_actual_pixel_noise(sigma_px: float) -> None:
    """Pixels with noise sigma_px under pixel_sigma 1: the factor is sigma_px^2 (the scene's own noise)."""
    scene = simulate("stereo", n_kf=10, max_obs=80, seed=4, sigma_px=sigma_px, n_outliers=0)
    backend = VisualBackend(scene.rig, BackendConfig(pixel_sigma=1.0))
    for msg in scene.msgs:
        backend.add_keyframe(msg)
    vf, r = backend.image_variance_factor()
    assert r > 1000
    # chi-square over r: relative sd sqrt(2 / r) < 0.045
    assert vf == pytest.approx(sigma_px**2, rel=0.1)
