"""The odometry kind: a constant-speed arc against its closed form, the propagated covariance against
finite differences and Monte Carlo, and the factor at the simulator's ground-truth camera poses."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from slam_service.backend.factors.kind import FactorError
from slam_service.backend.factors.odometry import OdometryFactor, OdometryInterval, integrate_odometry
from slam_service.config import OdometryConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp, se3_inverse, se3_log
from slam_service.messages import OdometrySample
from slam_service.sim.sensors import simulate_odometry
from slam_service.sim.sequence import body_to_camera
from slam_service.sim.vehicle import fly_ground_robot

CONFIG = OdometryConfig()


def _samples(v: np.ndarray, w: np.ndarray, rate_hz: float = 50.0) -> list[OdometrySample]:
    step = int(1e9 / rate_hz)
    return [
        OdometrySample(t_ns=k * step, v=float(a), omega=float(b))
        for k, (a, b) in enumerate(zip(v, w, strict=True))
    ]


@pytest.mark.parametrize("omega", [0.4, -1.3, 0.0])
def test_a_constant_speed_arc_is_its_closed_form(omega: float) -> None:
    v = 0.8
    samples = _samples(np.full(80, v), np.full(80, omega))
    t_i, t_j = 3_000_000, 1_207_000_000  # both stamps between samples
    d = integrate_odometry(samples, t_i, t_j, CONFIG)
    T = (t_j - t_i) * 1e-9
    th = omega * T
    x, y = (v / omega * np.sin(th), v / omega * (1.0 - np.cos(th))) if omega else (v * T, 0.0)
    np.testing.assert_allclose(d.planar, [x, y, th], atol=1e-12)
    np.testing.assert_allclose(d.T_oi_oj[:3, 3], [x, y, 0.0], atol=1e-12)
    # the covariance grows with the interval and is symmetric positive definite
    assert np.all(np.linalg.eigvalsh(d.covariance) > 0.0)
    d_half = integrate_odometry(samples, t_i, (t_i + t_j) // 2, CONFIG)
    assert np.trace(d_half.planar_covariance) < np.trace(d.planar_covariance)


def _varying(n: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """Speed and yaw rate that both vary over the interval (50 Hz)."""
    t = np.arange(n) / 50.0
    return 0.5 + 0.3 * np.sin(2.0 * t), 0.6 * np.cos(1.5 * t) + 0.2


def test_the_jacobian_in_the_readings_against_finite_differences() -> None:
    v, w = _varying()
    t_i, t_j = 7_000_000, 1_113_000_000
    d = integrate_odometry(_samples(v, w), t_i, t_j, CONFIG)
    n = len(v)
    eps = 1e-6
    for col in range(2 * n):
        dv, dw = v.copy(), w.copy()
        (dv if col < n else dw)[col % n] += eps
        plus = integrate_odometry(_samples(dv, dw), t_i, t_j, CONFIG).planar
        (dv if col < n else dw)[col % n] -= 2 * eps
        minus = integrate_odometry(_samples(dv, dw), t_i, t_j, CONFIG).planar
        np.testing.assert_allclose(d.jacobian[:, col], (plus - minus) / (2 * eps), atol=1e-7)


def test_the_propagated_covariance_against_monte_carlo() -> None:
    rng = np.random.default_rng(7)
    v, w = _varying()
    t_i, t_j = 7_000_000, 1_113_000_000
    cfg = OdometryConfig(sigma_v=0.05, sigma_omega=0.05)
    d = integrate_odometry(_samples(v, w), t_i, t_j, cfg)
    T_inv = se3_inverse(d.T_oi_oj)
    planar, tangent = [], []
    for _ in range(1500):
        nv = v + cfg.sigma_v * rng.standard_normal(len(v))
        nw = w + cfg.sigma_omega * rng.standard_normal(len(w))
        e = integrate_odometry(_samples(nv, nw), t_i, t_j, cfg)
        planar.append(e.planar)
        tangent.append(se3_log(T_inv @ e.T_oi_oj))
    P_mc = np.cov(np.array(planar).T)
    np.testing.assert_allclose(np.diag(P_mc), np.diag(d.planar_covariance), rtol=0.1)
    # the 6x6 in gtsam's tangent: its in-plane block (rot z, trans x, trans y)
    idx = [2, 3, 4]
    C_mc = np.cov(np.array(tangent).T)[np.ix_(idx, idx)]
    C = d.covariance[np.ix_(idx, idx)]
    np.testing.assert_allclose(np.diag(C_mc), np.diag(C), rtol=0.1)
    corr = lambda S: S / np.sqrt(np.outer(np.diag(S), np.diag(S)))
    np.testing.assert_allclose(corr(C_mc), corr(C), atol=0.05)


def test_the_factor_at_the_simulators_ground_truth_camera_poses() -> None:
    robot = fly_ground_robot(np.array([[0.0, 0.0], [4.0, 0.0], [4.0, 3.0], [0.0, 3.0]]), seed=2)
    odo = simulate_odometry(robot, 50.0, 0.0, 0.0, np.random.default_rng(0))
    t = np.array([s.t_ns for s in odo])
    T_b_c = body_to_camera("ground", 0.0)
    kind = OdometryFactor(T_b_c)
    worst_p, worst_r = 0.0, 0.0
    for k in range(0, len(t) - 60, 25):
        t_i, t_j = int(t[k]) + 4_000_000, int(t[k]) + 1_004_000_000
        sel = [s for s in odo if t[max(np.searchsorted(t, t_i, side="right") - 1, 0)] <= s.t_ns <= t_j]
        m = OdometryInterval(0, 1, integrate_odometry(sel, t_i, t_j, CONFIG))
        T_w_c = robot.at([t_i, t_j]).T_w_b() @ T_b_c
        values = gtsam.Values()
        values.insert(X(0), pose_to_gtsam(T_w_c[0]))
        values.insert(X(1), pose_to_gtsam(T_w_c[1]))
        e = kind.factor(m).unwhitenedError(values)
        worst_r, worst_p = max(worst_r, np.linalg.norm(e[:3])), max(worst_p, np.linalg.norm(e[3:]))
    assert np.abs(robot.omega_b[:, 2]).max() > 0.3  # it turns
    assert worst_p < 1e-3 and worst_r < 1e-3


def test_an_odometry_frame_off_the_body() -> None:
    # consistent poses: T_w_c = T_w_o T_o_c with T_w_o_j = T_w_o_i dT give no error, whatever T_b_o
    T_b_c = se3_exp(np.array([0.1, -0.2, 0.3, 0.5, 0.1, -0.2]))
    T_b_o = se3_exp(np.array([0.0, 0.0, 0.4, -0.3, 0.2, 0.1]))
    kind = OdometryFactor(T_b_c, T_b_o)
    d = integrate_odometry(_samples(np.full(30, 0.7), np.full(30, 0.5)), 0, 500_000_000, CONFIG)
    T_w_o_i = se3_exp(np.array([0.0, 0.0, 1.0, 2.0, -1.0, 0.0]))
    T_o_c = se3_inverse(T_b_o) @ T_b_c
    values = gtsam.Values()
    values.insert(X(3), pose_to_gtsam(T_w_o_i @ T_o_c))
    values.insert(X(4), pose_to_gtsam(T_w_o_i @ d.T_oi_oj @ T_o_c))
    m = OdometryInterval(3, 4, d)
    assert kind.factor(m).error(values) == pytest.approx(0.0, abs=1e-18)
    assert kind.name(m) == ("odom", 3, 4) and kind.keys(m) == (X(3), X(4))
    with pytest.raises(FactorError, match="T_b_o"):
        OdometryFactor(T_b_c, np.eye(3))
