"""Dynamics (notes 3.1-3.1.2): analytic F, G, L against central finite differences; Euler / RK4
convergence orders against scipy's solve_ivp and the matrix exponential; exact discretisation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad_vec, solve_ivp
from scipy.linalg import expm

from slam_service.sim.dynamics import (
    ContinuousSystem,
    DynamicsError,
    GroundRobot,
    LinearSystem,
    NotesExample,
    Quadrotor,
    discretise_linear,
    euler_step,
    integrate,
    rk4_step,
)


def _central_diff(fun, a: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d fun / d a by central differences, for a batch a (B, n) -> (B, m, n)."""
    cols = []
    for j in range(a.shape[-1]):
        d = np.zeros_like(a)
        d[..., j] = eps
        cols.append((fun(a + d) - fun(a - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def _random_point(sys: ContinuousSystem, rng: np.random.Generator, batch: int = 20):
    x = rng.normal(size=(batch, sys.n_x))
    u = rng.normal(size=(batch, sys.n_u))
    w = rng.normal(size=(batch, sys.n_w)) * 0.1
    return x, u, w


MODELS = [
    NotesExample(k1=-0.7),
    LinearSystem(A=[[0.0, 1.0], [-2.0, -0.3]], B=[[0.0], [1.0]], E=[[0.1], [1.0]]),
    GroundRobot(),
    Quadrotor(),
]


@pytest.mark.parametrize("sys", MODELS, ids=lambda s: type(s).__name__)
def test_jacobians_match_central_differences(sys: ContinuousSystem) -> None:
    x, u, w = _random_point(sys, np.random.default_rng(1))
    lin = sys.linearise(x, u, w)
    assert lin.F.shape == (20, sys.n_x, sys.n_x)
    assert lin.G.shape == (20, sys.n_x, sys.n_u)
    assert lin.L.shape == (20, sys.n_x, sys.n_w)
    np.testing.assert_allclose(lin.F, _central_diff(lambda a: sys.f(a, u, w), x), atol=1e-7, rtol=1e-7)
    np.testing.assert_allclose(lin.G, _central_diff(lambda a: sys.f(x, a, w), u), atol=1e-7, rtol=1e-7)
    np.testing.assert_allclose(lin.L, _central_diff(lambda a: sys.f(x, u, a), w), atol=1e-7, rtol=1e-7)
    # The same Jacobians through the single-matrix entry points, one point at a time.
    np.testing.assert_allclose(sys.F(x[3], u[3], w[3]), lin.F[3], rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(sys.G(x[3], u[3], w[3]), lin.G[3], rtol=1e-14, atol=1e-14)


def test_quadrotor_single_state_path_equals_the_batched_form() -> None:
    sys = Quadrotor()
    x, u, w = _random_point(sys, np.random.default_rng(2), batch=10)
    batched = sys.f(x, u, w)
    for i in range(10):
        np.testing.assert_allclose(sys.f(x[i], u[i], w[i]), batched[i], rtol=1e-14, atol=1e-14)


def test_notes_example_linearisation_closed_form() -> None:
    """Notes 3.1.1 with errata 8: F = [[0, 1], [0, k1 cos x2]], G = [0, 1]^T."""
    sys = NotesExample(k1=0.8)
    x = np.array([0.3, -1.1])
    np.testing.assert_array_equal(sys.F(x, [0.2]), [[0.0, 1.0], [0.0, 0.8 * np.cos(-1.1)]])
    np.testing.assert_array_equal(sys.G(x, [0.2]), [[0.0], [1.0]])
    np.testing.assert_allclose(sys.f(x, [0.2]), [-1.1, 0.8 * np.sin(-1.1) + 0.2])


def test_quadrotor_hover_is_an_equilibrium() -> None:
    sys = Quadrotor()
    x = np.zeros(17)
    x[6] = 1.0  # identity attitude
    x[13] = sys.p.gravity
    u = np.array([sys.p.gravity, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(sys.f(x, u), np.zeros(17), atol=1e-15)


def _errors_vs_reference(sys: ContinuousSystem, x0, u, T: float, ref: np.ndarray, dts) -> dict[str, list]:
    out: dict[str, list] = {"euler": [], "rk4": []}
    for dt in dts:
        K = round(T / dt)
        for method in out:
            xs = integrate(sys, x0, np.tile(u, (K, 1)), dt, method=method)  # type: ignore[arg-type]
            out[method].append(float(np.linalg.norm(xs[-1] - ref)))
    return out


def _assert_orders(errs: dict[str, list]) -> None:
    e, r = np.array(errs["euler"]), np.array(errs["rk4"])
    ratio_e, ratio_r = e[:-1] / e[1:], r[:-1] / r[1:]
    assert np.all((ratio_e > 1.8) & (ratio_e < 2.2)), ratio_e  # first order: halving dt halves the error
    assert np.all((ratio_r > 14.0) & (ratio_r < 18.0)), ratio_r  # fourth order: 2^4 = 16
    assert r[-1] < 1e-3 * e[-1]


def test_convergence_orders_on_the_notes_example() -> None:
    sys = NotesExample(k1=-0.5)
    x0, u, T = np.array([0.0, 1.0]), np.array([0.3]), 2.0
    sol = solve_ivp(lambda t, x: sys.f(x, u), (0.0, T), x0, method="DOP853", rtol=1e-13, atol=1e-13)
    _assert_orders(_errors_vs_reference(sys, x0, u, T, sol.y[:, -1], [0.1, 0.05, 0.025, 0.0125]))


def test_convergence_orders_on_a_linear_system_vs_matrix_exponential() -> None:
    A = np.array([[0.0, 1.0], [-4.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    sys = LinearSystem(A, B)
    x0, u, T = np.array([1.0, 0.0]), np.array([0.7]), 3.0
    # x(T) = e^{AT} x0 + A^-1 (e^{AT} - I) B u for constant u (A invertible).
    eAT = expm(A * T)
    ref = eAT @ x0 + np.linalg.solve(A, (eAT - np.eye(2)) @ B @ u)
    _assert_orders(_errors_vs_reference(sys, x0, u, T, ref, [0.05, 0.025, 0.0125]))


def test_discretise_linear_matches_closed_forms() -> None:
    A = np.array([[0.0, 1.0], [-4.0, -0.5]])
    B = np.array([[0.0], [1.0]])
    L = np.array([[0.0], [1.0]])
    Qc = np.array([[0.3]])
    dt = 0.2
    Phi, Gamma, Qd = discretise_linear(A, B, dt, L, Qc)
    np.testing.assert_allclose(Phi, expm(A * dt), rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(
        Gamma, np.linalg.solve(A, (expm(A * dt) - np.eye(2)) @ B), rtol=1e-12, atol=1e-14
    )
    quad, _ = quad_vec(lambda s: expm(A * s) @ L @ Qc @ L.T @ expm(A * s).T, 0.0, dt, epsabs=1e-15)
    np.testing.assert_allclose(Qd, quad, rtol=1e-10, atol=1e-15)
    # One exact step of the linear system equals one step of Phi, Gamma for any dt.
    x0, u = np.array([0.4, -0.2]), np.array([1.5])
    fine = integrate(LinearSystem(A, B), x0, np.tile(u, (400, 1)), dt / 400)[-1]
    np.testing.assert_allclose(Phi @ x0 + Gamma @ u, fine, rtol=1e-12, atol=1e-13)


def test_steps_are_vectorised_over_leading_dimensions() -> None:
    sys = GroundRobot()
    rng = np.random.default_rng(4)
    x = rng.normal(size=(3, 5, 7))
    u = rng.normal(size=(3, 5, 2))
    batched = rk4_step(sys, x, u, 0.01)
    assert batched.shape == (3, 5, 7)
    np.testing.assert_allclose(batched[2, 4], rk4_step(sys, x[2, 4], u[2, 4], 0.01), rtol=1e-15)
    np.testing.assert_allclose(euler_step(sys, x, u, 0.01), x + 0.01 * sys.f(x, u), rtol=1e-15)


def test_bad_inputs_raise() -> None:
    sys = NotesExample()
    with pytest.raises(DynamicsError, match="x must be"):
        sys.f(np.zeros(3), [0.0])
    with pytest.raises(DynamicsError, match="u: last axis"):
        sys.f(np.zeros(2), [0.0, 1.0])
    with pytest.raises(DynamicsError, match="dt must be"):
        rk4_step(sys, np.zeros(2), [0.0], 0.0)
    with pytest.raises(DynamicsError, match="method"):
        integrate(sys, np.zeros(2), np.zeros((3, 1)), 0.1, method="rk45")  # type: ignore[arg-type]
    with pytest.raises(DynamicsError, match="LinearSystem"):
        LinearSystem(np.zeros((2, 3)), np.zeros((2, 1)))
