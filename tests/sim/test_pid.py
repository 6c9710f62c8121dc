"""PID (notes 5.1, errata 12) on plants with closed-form responses: steady-state error of P, PI removing
it, anti-windup under saturation, no derivative kick, damping by D, dt-awareness."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from slam_service.sim.pid import AntiWindup, Pid, PidError, PidGains, wrap_angle

# First-order plant T y' = -y + Kp u, discretised exactly with u held over each step.
PLANT_K, PLANT_T = 2.0, 0.5


def _first_order_response(gains: PidGains, setpoints: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    pid = Pid(gains)
    a = np.exp(-dt / PLANT_T)
    y, ys, integrals = 0.0, [], []
    for r in setpoints:
        u = float(pid.update(r, y, dt))
        y = a * y + (1.0 - a) * PLANT_K * u
        ys.append(y)
        integrals.append(float(pid.integral))
    return np.array(ys), np.array(integrals)


def _settle_index(y: np.ndarray, target: float, tol: float) -> int:
    """First index after which y stays within tol of target."""
    out = np.abs(y - target) > tol
    return int(np.nonzero(out)[0].max()) + 1 if out.any() else 0


def test_p_alone_leaves_the_closed_form_steady_state_error() -> None:
    kp, r = 3.0, 1.0
    y, _ = _first_order_response(PidGains(kp=kp), np.full(4000, r), dt=0.005)
    # Closed loop steady state: y = K kp r / (1 + K kp), error r / (1 + K kp).
    assert y[-1] == pytest.approx(PLANT_K * kp * r / (1 + PLANT_K * kp), rel=1e-9)
    assert r - y[-1] == pytest.approx(r / (1 + PLANT_K * kp), rel=1e-8)


def test_pi_removes_the_steady_state_error_and_larger_ki_is_faster_with_more_overshoot() -> None:
    r = np.full(4000, 1.0)
    y1, _ = _first_order_response(PidGains(kp=1.0, ki=1.0), r, dt=0.005)
    y2, _ = _first_order_response(PidGains(kp=1.0, ki=6.0), r, dt=0.005)
    assert abs(1.0 - y1[-1]) < 1e-6 and abs(1.0 - y2[-1]) < 1e-6
    # Errata 12: a larger k_i removes the error faster (settles into 1 % sooner), with more overshoot.
    assert _settle_index(y2, 1.0, 0.01) < _settle_index(y1, 1.0, 0.01)
    assert y2.max() > y1.max()


def test_anti_windup_bounds_the_integral_and_shortens_recovery() -> None:
    # The actuator saturates at |u| <= 1, so y <= 2; ask for 5 for 10 s, then for 1.
    dt = 0.01
    r = np.concatenate([np.full(1000, 5.0), np.full(2000, 1.0)])
    base = PidGains(kp=1.0, ki=2.0, output_min=-1.0, output_max=1.0)
    y_none, i_none = _first_order_response(replace(base, anti_windup=AntiWindup.NONE), r, dt)
    y_clamp, i_clamp = _first_order_response(
        replace(base, integral_min=-0.8, integral_max=0.8, anti_windup=AntiWindup.CLAMP), r, dt
    )
    y_cond, i_cond = _first_order_response(replace(base, anti_windup=AntiWindup.CONDITIONAL), r, dt)
    assert i_none[999] > 15.0  # wound up: about ki * (5 - 2) * 10 s
    assert np.abs(i_clamp).max() <= 0.8 + 1e-12
    assert np.abs(i_cond[:1000]).max() < 1.0  # stops integrating while saturated

    def recovery(y: np.ndarray) -> int:
        """Steps after the setpoint change until y stays within 2 % of 1."""
        return _settle_index(y[1000:], 1.0, 0.02)

    assert recovery(y_clamp) < recovery(y_none) / 3
    assert recovery(y_cond) < recovery(y_none) / 3
    assert abs(y_cond[-1] - 1.0) < 1e-3 and abs(y_clamp[-1] - 1.0) < 1e-3


def test_derivative_on_measurement_gives_no_kick_on_setpoint_steps() -> None:
    g = PidGains(kp=2.0, kd=0.5)
    pid = Pid(g)
    pid.update(0.0, 0.0, 0.01)
    out = float(pid.update(1.0, 0.0, 0.01))  # setpoint step, measurement unchanged
    assert out == pytest.approx(2.0)  # kp * 1, no kd * 1 / dt spike
    out = float(pid.update(1.0, 0.1, 0.01))  # the measurement moves by 0.1 in 0.01 s
    assert out == pytest.approx(2.0 * 0.9 - 0.5 * 0.1 / 0.01)
    # A measured rate (e.g. a gyro) is used directly.
    assert float(pid.update(1.0, 0.1, 0.01, measurement_rate=3.0)) == pytest.approx(2.0 * 0.9 - 0.5 * 3.0)


def _double_integrator_overshoot(gains: PidGains, dt: float = 0.005, T: float = 10.0) -> float:
    """Plant y'' = u (exact ZOH discretisation); returns the max of y for a unit step."""
    pid = Pid(gains)
    y, v, peak = 0.0, 0.0, 0.0
    for _ in range(round(T / dt)):
        u = float(pid.update(1.0, y, dt))
        y, v = y + v * dt + 0.5 * u * dt * dt, v + u * dt
        peak = max(peak, y)
    return peak


def test_derivative_term_damps_the_response() -> None:
    """Errata 12: D damps. P alone on a double integrator oscillates with 100 % overshoot."""
    p_only = _double_integrator_overshoot(PidGains(kp=4.0), T=2.0)  # first peak at pi / 2 s
    pd = _double_integrator_overshoot(PidGains(kp=4.0, kd=2.0))
    pd_more = _double_integrator_overshoot(PidGains(kp=4.0, kd=4.0))
    assert p_only == pytest.approx(2.0, abs=0.01)
    # zeta = kd / (2 sqrt(kp)) = 0.5: closed-form overshoot exp(-pi zeta / sqrt(1 - zeta^2)) = 16.3 %.
    assert pd - 1.0 == pytest.approx(np.exp(-np.pi * 0.5 / np.sqrt(0.75)), abs=0.01)
    assert pd_more < 1.001  # critically damped


def test_response_converges_as_dt_shrinks() -> None:
    """dt-aware: the same gains give the same continuous-time response at any control rate."""
    g = PidGains(kp=1.5, ki=2.0, kd=0.05)
    T = 4.0
    ys = []
    for dt in (0.01, 0.005, 0.0025):
        y, _ = _first_order_response(g, np.full(round(T / dt), 1.0), dt)
        ys.append(y[round(1.0 / dt) - 1])  # y at t = 1 s
    d1, d2 = abs(ys[0] - ys[1]), abs(ys[1] - ys[2])
    assert d2 < 0.7 * d1 and d1 < 0.02


def test_angular_errors_are_wrapped_and_channels_are_vectorised() -> None:
    pid = Pid(PidGains(kp=1.0, angular=True), shape=(2,))
    out = pid.update([np.pi - 0.1, 0.0], [-np.pi + 0.1, 0.5], 0.01)
    np.testing.assert_allclose(out, [-0.2, -0.5], atol=1e-12)
    np.testing.assert_allclose(wrap_angle([np.pi, -np.pi, 3 * np.pi + 0.1]), [np.pi, np.pi, -np.pi + 0.1])


def test_output_saturation_and_bad_input() -> None:
    pid = Pid(PidGains(kp=10.0, output_min=-1.0, output_max=2.0))
    assert float(pid.update(5.0, 0.0, 0.1)) == 2.0
    assert pid.last is not None and bool(pid.last.saturated)
    assert float(pid.update(-5.0, 0.0, 0.1)) == -1.0
    with pytest.raises(PidError, match="dt"):
        pid.update(0.0, 0.0, 0.0)
    with pytest.raises(PidError, match="kp"):
        PidGains(kp=-1.0)
    with pytest.raises(PidError, match="output_min"):
        PidGains(output_min=1.0, output_max=0.0)


def test_derivative_filter_is_a_first_order_low_pass() -> None:
    """With derivative_tau, a measurement ramp's rate estimate approaches the true rate as
    1 - (tau / (tau + dt))^k (backward-Euler first-order filter)."""
    tau, dt, slope = 0.05, 0.01, 2.0
    pid = Pid(PidGains(kp=0.0, kd=1.0, derivative_tau=tau))
    pid.update(0.0, 0.0, dt)
    outs = [float(pid.update(0.0, slope * dt * k, dt)) for k in range(1, 30)]
    beta = tau / (tau + dt)
    expected = [-slope * (1.0 - beta**k) for k in range(1, 30)]
    np.testing.assert_allclose(outs, expected, rtol=1e-12)
