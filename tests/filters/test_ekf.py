"""EKF (notes 3.1.1, 4): equals the KF on a linear model; the unicycle and GPS Jacobians against central
differences; consistency of the unicycle EKF (wheel odometry + GPS) over 500 Monte Carlo runs on a
simulated ground-robot drive."""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

from slam_service.filters.consistency import consistency_test, nees
from slam_service.filters.ekf import EkfError, ExtendedKalmanFilter, ekf_predict, ekf_update
from slam_service.filters.kalman import kalman_predict, kalman_update
from slam_service.filters.models import GpsPosition, UnicycleOdometry, gps_commanded_motion, wrap_heading
from slam_service.sim.sensors import simulate_odometry
from slam_service.sim.vehicle import fly_ground_robot


def _central_diff(fun, a: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    cols = []
    for j in range(a.shape[-1]):
        d = np.zeros_like(a)
        d[..., j] = eps
        cols.append((fun(a + d) - fun(a - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def test_ekf_on_a_linear_model_equals_the_kalman_filter() -> None:
    rng = np.random.default_rng(0)
    m = gps_commanded_motion(0.1, 0.4, 0.8, dim=2)
    x, P = rng.normal(size=4), np.diag([1.0, 2.0, 0.5, 0.3])
    u, z = rng.normal(size=2), rng.normal(size=2)
    xk, Pk = kalman_predict(x, P, m.F, m.Q, m.G, u)
    xe, Pe = ekf_predict(x, P, lambda s: s @ m.F.T + m.G @ u, m.F, m.Q)
    np.testing.assert_allclose(xe, xk, rtol=1e-14)
    np.testing.assert_allclose(Pe, Pk, rtol=1e-14)
    rk = kalman_update(xk, Pk, z, m.H, m.R)
    re = ekf_update(xe, Pe, z, lambda s: s @ m.H.T, m.H, m.R)
    np.testing.assert_allclose(re.x, rk.x, rtol=1e-13)
    np.testing.assert_allclose(re.P, rk.P, rtol=1e-13)
    assert float(re.nis) == pytest.approx(float(rk.nis), rel=1e-13)


def test_unicycle_and_gps_jacobians_match_central_differences() -> None:
    rng = np.random.default_rng(1)
    mot, gps = UnicycleOdometry(0.1, 0.05), GpsPosition(0.5)
    x = rng.normal(size=(30, 3)) * [5.0, 5.0, 1.0]  # yaw in about (-3, 3): no wrap inside the stencil
    u = rng.normal(size=(30, 2))
    dt = 0.05
    np.testing.assert_allclose(mot.F(x, u, dt), _central_diff(lambda a: mot.f(a, u, dt), x), atol=1e-9)
    np.testing.assert_allclose(mot.L(x, u, dt), _central_diff(lambda a: mot.f(x, a, dt), u), atol=1e-9)
    np.testing.assert_allclose(gps.H(x), _central_diff(gps.h, x), atol=1e-9)
    L = mot.L(x, u, dt)
    np.testing.assert_allclose(
        mot.Q(x, u, dt), L @ np.diag([0.01, 0.0025]) @ np.swapaxes(L, 1, 2), rtol=1e-14
    )


RUNS = 500
SIGMA_V, SIGMA_OMEGA, SIGMA_GPS = 0.05, 0.02, 0.5
ODO_HZ, GPS_EVERY = 100.0, 10  # odometry at 100 Hz, a GPS fix every 10th step (10 Hz)


@pytest.fixture(scope="module")
def drive() -> tuple[np.ndarray, np.ndarray]:
    """Ground truth (x, y, yaw) at the odometry times and the true (v, omega) there."""
    wp = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 4.0], [0.0, 4.0], [0.0, 1.0]])
    traj = fly_ground_robot(wp, rate_hz=200.0, seed=0)
    odo = simulate_odometry(traj, ODO_HZ, 0.0, 0.0, np.random.default_rng(0))
    t = np.array([o.t_ns for o in odo])
    s = traj.at(t)
    truth = np.stack([s.p_w[:, 0], s.p_w[:, 1], np.arctan2(s.R_w_b[:, 1, 0], s.R_w_b[:, 0, 0])], axis=1)
    return truth, np.array([[o.v, o.omega] for o in odo])


def _ekf_monte_carlo(
    truth: np.ndarray, u_true: np.ndarray, seed: int, gps_scale: float = 1.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """NEES and NIS (runs, fixes) of the unicycle EKF, whose GPS sigma is gps_scale x the truth."""
    rng = np.random.default_rng(seed)
    dt = 1.0 / ODO_HZ
    mot, gps = UnicycleOdometry(SIGMA_V, SIGMA_OMEGA), GpsPosition(SIGMA_GPS * gps_scale)
    P0 = np.diag([0.25, 0.25, 0.01])
    x = wrap_heading(truth[0] + rng.standard_normal((RUNS, 3)) @ np.sqrt(P0))
    P = np.broadcast_to(P0, (RUNS, 3, 3)).copy()
    u_meas = u_true[:, None, :] + rng.standard_normal((len(u_true), RUNS, 2)) * [SIGMA_V, SIGMA_OMEGA]
    ne, ni, x_run0 = [], [], [x[0].copy()]
    for k in range(len(truth) - 1):
        u = u_meas[k]
        F, Q = mot.F(x, u, dt), mot.Q(x, u, dt)
        x, P = ekf_predict(x, P, partial(mot.f, u=u, dt=dt), F, Q)
        if (k + 1) % GPS_EVERY == 0:
            z = truth[k + 1, :2] + SIGMA_GPS * rng.standard_normal((RUNS, 2))
            res = ekf_update(x, P, z, gps.h, gps.H(x), gps.R(x), gps.residual)
            x, P = wrap_heading(res.x), res.P
            ne.append(nees(truth[k + 1], x, P, angle_indices=(2,)))
            ni.append(res.nis)
        x_run0.append(x[0].copy())
    return np.array(ne).T, np.array(ni).T, np.array(x_run0)


def test_unicycle_ekf_with_odometry_and_gps_is_consistent(drive: tuple[np.ndarray, np.ndarray]) -> None:
    """Looser than the linear case (documented): the EKF linearises the heading, the truth comes from
    the continuous dynamic robot (not the Euler model the filter uses), and consecutive fixes are
    strongly correlated. Expected ~95 % of the fixes inside; over seeds 0-7 the NEES share was 0.83-1.0
    (mean NEES 2.96-3.11) and the NIS share 0.939-0.974, hence the floors 0.75 and 0.85."""
    truth, u_true = drive
    ne, ni, _ = _ekf_monte_carlo(truth, u_true, seed=0)
    rep, rep_nis = consistency_test(ne, dof=3), consistency_test(ni, dof=2)
    assert ne.shape == (RUNS, (len(truth) - 1) // GPS_EVERY)
    assert rep.fraction_inside >= 0.75, rep
    assert rep.mean == pytest.approx(3.0, rel=0.06)
    assert rep_nis.fraction_inside >= 0.85 and rep_nis.mean == pytest.approx(2.0, rel=0.03)


def test_unicycle_ekf_that_trusts_gps_too_much_is_detected(drive: tuple[np.ndarray, np.ndarray]) -> None:
    """GPS dominates this filter (10 Hz fixes, precise odometry), so that is where a mis-tuning shows:
    a GPS sigma understated 3x."""
    truth, u_true = drive
    ne, ni, _ = _ekf_monte_carlo(truth, u_true, seed=0, gps_scale=1.0 / 3.0)
    rep = consistency_test(ne, dof=3)
    assert not rep.is_consistent() and rep.fraction_above > 0.8
    assert consistency_test(ni, dof=2).fraction_above > 0.8


def test_filter_object_follows_the_functions(drive: tuple[np.ndarray, np.ndarray]) -> None:
    """ExtendedKalmanFilter for one run reproduces run 0 of the vectorised Monte Carlo."""
    truth, u_true = drive
    n = 201
    _, _, x_run0 = _ekf_monte_carlo(truth[:n], u_true[:n], seed=3)
    rng = np.random.default_rng(3)  # the same draws as the vectorised run 0
    P0 = np.diag([0.25, 0.25, 0.01])
    x0 = wrap_heading(truth[0] + rng.standard_normal((RUNS, 3)) @ np.sqrt(P0))[0]
    u_meas = u_true[:n, None, :] + rng.standard_normal((n, RUNS, 2)) * [SIGMA_V, SIGMA_OMEGA]
    ekf = ExtendedKalmanFilter(UnicycleOdometry(SIGMA_V, SIGMA_OMEGA), x0, P0, normalise=wrap_heading)
    gps = GpsPosition(SIGMA_GPS)
    for k in range(n - 1):
        ekf.predict(u_meas[k, 0], 1.0 / ODO_HZ)
        if (k + 1) % GPS_EVERY == 0:
            z = truth[k + 1, :2] + SIGMA_GPS * rng.standard_normal((RUNS, 2))
            ekf.update(z[0], gps)
        np.testing.assert_allclose(ekf.x, x_run0[k + 1], rtol=1e-12, atol=1e-12)


def test_bad_models_raise() -> None:
    with pytest.raises(EkfError, match=r"f\(x\)"):
        ekf_predict(np.zeros(3), np.eye(3), lambda s: s[:2], np.eye(3), np.eye(3))
    with pytest.raises(EkfError, match="NaN"):
        ekf_update(np.zeros(3), np.eye(3), np.zeros(2), lambda s: s[:2] * np.nan, np.eye(2, 3), np.eye(2))
