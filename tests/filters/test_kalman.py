"""Kalman filter (notes 4, errata 11) against closed forms: the product of Gaussians in information form,
the batch least-squares posterior of a whole linear Gaussian trajectory, and the Joseph form's
positive definiteness where the short form P - K H P breaks down."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.filters.kalman import KalmanError, KalmanFilter, kalman_predict, kalman_update
from slam_service.filters.models import gps_commanded_motion


def _random_spd(rng: np.random.Generator, n: int, scale: float = 1.0) -> np.ndarray:
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T + n * np.eye(n))


def test_update_equals_the_information_form_posterior() -> None:
    rng = np.random.default_rng(0)
    n, m = 4, 2
    x, P = rng.normal(size=n), _random_spd(rng, n)
    H, R, z = rng.normal(size=(m, n)), _random_spd(rng, m, 0.1), rng.normal(size=m)
    res = kalman_update(x, P, z, H, R)
    info = np.linalg.inv(P) + H.T @ np.linalg.inv(R) @ H
    P_post = np.linalg.inv(info)
    x_post = P_post @ (np.linalg.solve(P, x) + H.T @ np.linalg.solve(R, z))
    np.testing.assert_allclose(res.P, P_post, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(res.x, x_post, rtol=1e-10, atol=1e-12)
    nu = z - H @ x
    S = H @ P @ H.T + R
    np.testing.assert_allclose(res.innovation, nu, rtol=1e-14)
    np.testing.assert_allclose(res.S, S, rtol=1e-14)
    assert float(res.nis) == pytest.approx(float(nu @ np.linalg.inv(S) @ nu), rel=1e-12)
    np.testing.assert_allclose(res.K, P @ H.T @ np.linalg.inv(S), rtol=1e-10)


def test_filter_equals_the_batch_least_squares_posterior() -> None:
    """The filtered x_K, P_K are the marginal of the joint Gaussian posterior over x_0..x_K (batch LS)."""
    rng = np.random.default_rng(1)
    model = gps_commanded_motion(dt=0.2, sigma_accel=0.7, sigma_gps=0.5, dim=2)
    n, K = model.n_x, 12
    Q = model.Q + 1e-3 * np.eye(n)  # full rank so the batch cost has a proper process term
    m0, P0 = rng.normal(size=n), _random_spd(rng, n, 0.5)
    u = rng.normal(size=(K, 2))
    z = rng.normal(size=(K, model.n_z)) * 3.0

    kf = KalmanFilter(m0, P0)
    for k in range(K):
        kf.predict(model.F, Q, model.G, u[k])
        kf.update(z[k], model.H, model.R)

    # Normal equations of ||x0 - m0||^2_P0 + sum ||x_k - F x_{k-1} - G u_k||^2_Q + sum ||z_k - H x_k||^2_R.
    N = n * (K + 1)
    A = np.zeros((N, N))
    b = np.zeros(N)
    P0i, Qi, Ri = np.linalg.inv(P0), np.linalg.inv(Q), np.linalg.inv(model.R)
    A[:n, :n] += P0i
    b[:n] += P0i @ m0
    for k in range(1, K + 1):
        i, j = slice(n * (k - 1), n * k), slice(n * k, n * (k + 1))
        J = np.zeros((n, N))  # residual x_k - F x_{k-1}
        J[:, j], J[:, i] = np.eye(n), -model.F
        A += J.T @ Qi @ J
        b += J.T @ Qi @ (model.G @ u[k - 1])
        A[j, j] += model.H.T @ Ri @ model.H
        b[j] += model.H.T @ Ri @ z[k - 1]
    mean = np.linalg.solve(A, b)
    cov = np.linalg.inv(A)
    np.testing.assert_allclose(kf.x, mean[-n:], rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(kf.P, cov[-n:, -n:], rtol=1e-8, atol=1e-11)


def test_predict_is_the_notes_formula_and_broadcasts() -> None:
    rng = np.random.default_rng(2)
    model = gps_commanded_motion(dt=0.1, sigma_accel=0.3, sigma_gps=1.0)
    x, P = rng.normal(size=(5, 2)), np.stack([_random_spd(rng, 2) for _ in range(5)])
    u = rng.normal(size=(5, 1))
    xn, Pn = kalman_predict(x, P, model.F, model.Q, model.G, u)
    for r in range(5):
        np.testing.assert_allclose(xn[r], model.F @ x[r] + model.G @ u[r], rtol=1e-14)
        np.testing.assert_allclose(Pn[r], model.F @ P[r] @ model.F.T + model.Q, rtol=1e-14)
    res = kalman_update(xn, Pn, rng.normal(size=(5, 1)), model.H, model.R)
    single = kalman_update(xn[3], Pn[3], res.innovation[3] + model.H @ xn[3], model.H, model.R)
    np.testing.assert_allclose(res.x[3], single.x, rtol=1e-14)
    assert res.nis.shape == (5,)


def test_joseph_form_stays_positive_definite_where_the_short_form_does_not() -> None:
    """A huge, strongly correlated prior and a very precise measurement (errata 11)."""
    s, r = 1e6, 1e-8
    P0 = np.array([[s * s, 0.9 * s * s], [0.9 * s * s, s * s]]) + np.eye(2)
    H, R = np.array([[1.0, 0.0]]), np.array([[r]])
    K = P0 @ H.T / (H @ P0 @ H.T + R)
    P_short = P0 - K @ H @ P0
    assert np.linalg.eigvalsh(0.5 * (P_short + P_short.T)).min() <= 0.0  # the notes' form breaks down
    res = kalman_update(np.zeros(2), P0, np.zeros(1), H, R)
    np.testing.assert_array_equal(res.P, res.P.T)
    np.linalg.cholesky(res.P)  # positive definite
    exact = np.linalg.inv(np.linalg.inv(P0) + H.T @ H / r)
    assert res.P[0, 0] == pytest.approx(exact[0, 0], rel=1e-6)


def test_repeated_updates_stay_symmetric_positive_definite() -> None:
    rng = np.random.default_rng(3)
    n = 5
    P = _random_spd(rng, n, 1e4)
    x = np.zeros(n)
    for _ in range(200):
        H = rng.normal(size=(2, n))
        res = kalman_update(x, P, rng.normal(size=2), H, np.eye(2) * 10 ** rng.uniform(-6, 0))
        x, P = res.x, res.P
        assert np.array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(1, 6), m=st.integers(1, 4), log_r=st.floats(-8, 2))
def test_update_is_spd_and_never_increases_the_covariance(seed: int, n: int, m: int, log_r: float) -> None:
    """Property: P' is symmetric positive definite and P - P' is positive semi-definite."""
    rng = np.random.default_rng(seed)
    P = _random_spd(rng, n, 10 ** rng.uniform(-3, 3))
    H = rng.normal(size=(m, n))
    res = kalman_update(rng.normal(size=n), P, rng.normal(size=m), H, np.eye(m) * 10**log_r)
    assert np.array_equal(res.P, res.P.T)
    assert np.linalg.eigvalsh(res.P).min() > 0
    assert np.linalg.eigvalsh(P - res.P).min() > -1e-9 * np.abs(P).max()
    assert float(res.nis) >= 0


def test_bad_input_raises() -> None:
    with pytest.raises(KalmanError, match="P must be"):
        kalman_update(np.zeros(2), np.eye(3), np.zeros(1), np.ones((1, 2)), np.eye(1))
    with pytest.raises(KalmanError, match="H must be"):
        kalman_update(np.zeros(2), np.eye(2), np.zeros(1), np.ones((1, 3)), np.eye(1))
    with pytest.raises(KalmanError, match="not positive definite"):
        kalman_update(np.zeros(2), np.eye(2), np.zeros(1), np.ones((1, 2)), -5 * np.eye(1))
    with pytest.raises(KalmanError, match="both G and u"):
        kalman_predict(np.zeros(2), np.eye(2), np.eye(2), np.eye(2), G=np.ones((2, 1)))
    with pytest.raises(KalmanError, match="NaN"):
        kalman_predict(np.array([np.nan, 0.0]), np.eye(2), np.eye(2), np.eye(2))
    with pytest.raises(KalmanError, match="P0"):
        KalmanFilter(np.zeros(2), -np.eye(2))
