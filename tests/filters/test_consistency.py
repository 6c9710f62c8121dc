"""NEES / NIS consistency (notes 4): the notes' GPS + commanded-motion example over 500 seeded Monte
Carlo runs (vectorised over runs) stays inside the 95 % chi-square bounds, and a filter whose Q is 100x
too small is detected as inconsistent."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from slam_service.filters.consistency import ConsistencyError, chi2_bounds, consistency_test, nees, nis
from slam_service.filters.kalman import kalman_predict, kalman_update
from slam_service.filters.models import gps_commanded_motion

RUNS, STEPS, DT = 500, 400, 0.1


def _monte_carlo(q_scale: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """NEES (runs, steps) and NIS (runs, steps) of a KF whose Q is q_scale times the true one."""
    rng = np.random.default_rng(seed)
    model = gps_commanded_motion(DT, sigma_accel=0.5, sigma_gps=1.0, dim=2)
    t = np.arange(STEPS) * DT
    u = np.stack([np.sin(0.7 * t), 0.5 * np.cos(0.3 * t)], axis=1)  # commanded accelerations
    x0, P0 = np.zeros(4), np.diag([4.0, 4.0, 1.0, 1.0])
    truth0 = x0 + rng.standard_normal((RUNS, 4)) @ np.linalg.cholesky(P0).T
    X, Z = model.simulate(truth0, u, rng, runs=RUNS)
    x = np.broadcast_to(x0, (RUNS, 4)).copy()
    P = np.broadcast_to(P0, (RUNS, 4, 4)).copy()
    ne, ni = np.empty((RUNS, STEPS)), np.empty((RUNS, STEPS))
    for k in range(STEPS):
        x, P = kalman_predict(x, P, model.F, q_scale * model.Q, model.G, u[k])
        res = kalman_update(x, P, Z[:, k], model.H, model.R)
        x, P = res.x, res.P
        ne[:, k] = nees(X[:, k + 1], x, P)
        ni[:, k] = res.nis
    return ne, ni


@pytest.fixture(scope="module")
def tuned() -> tuple[np.ndarray, np.ndarray]:
    return _monte_carlo(1.0, seed=0)


def test_average_nees_and_nis_lie_inside_the_95_percent_bounds(tuned: tuple[np.ndarray, np.ndarray]) -> None:
    ne, ni = tuned
    rep = consistency_test(ne, dof=4)
    assert (rep.lower, rep.upper) == chi2_bounds(4, RUNS, 0.95)
    # About 95 % of the steps are expected inside, but neighbouring steps are strongly correlated (the
    # same runs' errors persist), so the share fluctuates from seed to seed: over seeds 0-15 it ranged
    # 0.885-0.995 (mean 0.952) for the NEES and 0.93-0.965 for the NIS. Hence the 0.85 / 0.90 floors;
    # the mis-tuned filters below score < 0.2.
    assert rep.fraction_inside >= 0.85, rep
    assert rep.is_consistent()
    assert rep.mean == pytest.approx(4.0, rel=0.03)
    rep_nis = consistency_test(ni, dof=2)
    assert rep_nis.fraction_inside >= 0.90 and rep_nis.mean == pytest.approx(2.0, rel=0.03)


def test_a_filter_with_q_too_small_by_100x_is_inconsistent() -> None:
    ne, ni = _monte_carlo(0.01, seed=0)
    rep = consistency_test(ne, dof=4)
    assert not rep.is_consistent()
    assert rep.fraction_above > 0.8 and rep.mean > 10 * rep.upper
    assert consistency_test(ni, dof=2).fraction_above > 0.2  # the innovations see it too


def test_a_filter_with_q_too_large_is_pessimistic() -> None:
    ne, _ = _monte_carlo(100.0, seed=0)
    rep = consistency_test(ne, dof=4)
    assert not rep.is_consistent() and rep.fraction_below > 0.8


def test_chi2_bounds_are_the_scipy_quantiles_and_cover_95_percent() -> None:
    lo, hi = chi2_bounds(3, runs=50)
    assert lo == pytest.approx(chi2.ppf(0.025, 150) / 50, rel=1e-14)
    assert hi == pytest.approx(chi2.ppf(0.975, 150) / 50, rel=1e-14)
    # Empirical coverage of the average of 50 chi-square(3) draws.
    avg = np.random.default_rng(5).chisquare(3, size=(20000, 50)).mean(axis=1)
    assert np.mean((avg >= lo) & (avg <= hi)) == pytest.approx(0.95, abs=0.006)


def test_nees_and_nis_closed_forms_and_angle_wrapping() -> None:
    rng = np.random.default_rng(6)
    A = rng.normal(size=(3, 3))
    P = A @ A.T + np.eye(3)
    e = rng.normal(size=3)
    assert float(nees(e, np.zeros(3), P)) == pytest.approx(e @ np.linalg.inv(P) @ e, rel=1e-12)
    assert float(nis(e, P)) == pytest.approx(e @ np.linalg.inv(P) @ e, rel=1e-12)
    # A heading error of 2 pi - 0.1 is 0.1 once wrapped.
    x_true, x_est = np.array([0.0, 0.0, np.pi - 0.05]), np.array([0.0, 0.0, -np.pi + 0.05])
    assert float(nees(x_true, x_est, np.eye(3), angle_indices=(2,))) == pytest.approx(0.01, rel=1e-9)


def test_bad_input_raises() -> None:
    with pytest.raises(ConsistencyError, match="not positive definite"):
        nees(np.ones(2), np.zeros(2), -np.eye(2))
    with pytest.raises(ConsistencyError, match="dof"):
        chi2_bounds(0)
    with pytest.raises(ConsistencyError, match="confidence"):
        chi2_bounds(2, confidence=1.5)
    with pytest.raises(ConsistencyError, match=">= 0"):
        consistency_test(-np.ones((3, 4)), dof=2)
