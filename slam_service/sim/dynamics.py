"""Continuous-time dynamics x' = f(x, u, w), their discretisation and linearisation (notes 3.1-3.1.2).

Every model exposes ``f`` and its analytic Jacobians ``F = df/dx``, ``G = df/du`` and ``L = df/dw``
(notes 3.1.1, with DESIGN errata 8: ``G = [0, 1]^T`` for the notes' example). Arrays are vectorised over
leading dimensions: ``x`` is ``(..., n_x)``, ``u`` is ``(..., n_u)``, ``w`` is ``(..., n_w)`` (``None``
means zero noise). Discretisation (notes 3.1.2) holds ``u`` and ``w`` constant over a step (zero-order
hold): ``euler_step`` is the notes' ``x_k = x_{k-1} + dt f(x_{k-1}, u_{k-1})``, ``rk4_step`` the classic
fourth-order Runge-Kutta step.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm

FloatArray = NDArray[np.float64]
Method = Literal["euler", "rk4"]


class DynamicsError(ValueError):
    """Bad input to a dynamics model (wrong shape, non-positive parameter or step)."""


def _vec(a: ArrayLike | None, n: int, name: str, like: FloatArray) -> FloatArray:
    """``a`` as a float array whose last axis has length ``n`` (zeros shaped like ``like`` when None)."""
    if a is None:
        return np.zeros((*like.shape[:-1], n))
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != n:
        raise DynamicsError(f"{name}: last axis must have length {n}, got shape {arr.shape}")
    return arr


@dataclass(frozen=True)
class Linearisation:
    """The Jacobians of f at an operating point (notes 3.1.1): x' ~ F x + G u + L w."""

    F: FloatArray
    G: FloatArray
    L: FloatArray


class ContinuousSystem(ABC):
    """A continuous-time system x' = f(x, u, w) with analytic Jacobians (notes 3.1, 3.1.1)."""

    n_x: int
    n_u: int
    n_w: int

    def _check(
        self, x: ArrayLike, u: ArrayLike | None, w: ArrayLike | None
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        xa = np.asarray(x, dtype=np.float64)
        if xa.ndim == 0 or xa.shape[-1] != self.n_x:
            raise DynamicsError(f"{type(self).__name__}: x must be (..., {self.n_x}), got shape {xa.shape}")
        ua = _vec(u, self.n_u, f"{type(self).__name__}: u", xa)
        wa = _vec(w, self.n_w, f"{type(self).__name__}: w", xa)
        return xa, ua, wa

    def f(self, x: ArrayLike, u: ArrayLike | None = None, w: ArrayLike | None = None) -> FloatArray:
        """x' = f(x, u, w), shape (..., n_x)."""
        return self._f(*self._check(x, u, w))

    def F(self, x: ArrayLike, u: ArrayLike | None = None, w: ArrayLike | None = None) -> FloatArray:
        """F = df/dx, shape (..., n_x, n_x)."""
        return self._F(*self._check(x, u, w))

    def G(self, x: ArrayLike, u: ArrayLike | None = None, w: ArrayLike | None = None) -> FloatArray:
        """G = df/du, shape (..., n_x, n_u)."""
        return self._G(*self._check(x, u, w))

    def L(self, x: ArrayLike, u: ArrayLike | None = None, w: ArrayLike | None = None) -> FloatArray:
        """L = df/dw, shape (..., n_x, n_w)."""
        return self._L(*self._check(x, u, w))

    def linearise(
        self, x: ArrayLike, u: ArrayLike | None = None, w: ArrayLike | None = None
    ) -> Linearisation:
        """F, G, L at the operating point (x, u, w) (notes 3.1.1)."""
        xa, ua, wa = self._check(x, u, w)
        return Linearisation(self._F(xa, ua, wa), self._G(xa, ua, wa), self._L(xa, ua, wa))

    @abstractmethod
    def _f(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray: ...

    @abstractmethod
    def _F(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray: ...

    @abstractmethod
    def _G(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray: ...

    @abstractmethod
    def _L(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray: ...


def _zeros_jac(x: FloatArray, rows: int, cols: int) -> FloatArray:
    return np.zeros((*x.shape[:-1], rows, cols))


class NotesExample(ContinuousSystem):
    """The notes' example (3.1): x1' = x2, x2' = k1 sin(x2) + u1 (+ w1); G = [0, 1]^T (errata 8)."""

    n_x, n_u, n_w = 2, 1, 1

    def __init__(self, k1: float = -0.5) -> None:
        self.k1 = float(k1)

    def _f(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return np.stack([x[..., 1], self.k1 * np.sin(x[..., 1]) + u[..., 0] + w[..., 0]], axis=-1)

    def _F(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        J = _zeros_jac(x, 2, 2)
        J[..., 0, 1] = 1.0
        J[..., 1, 1] = self.k1 * np.cos(x[..., 1])
        return J

    def _G(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        J = _zeros_jac(x, 2, 1)
        J[..., 1, 0] = 1.0
        return J

    def _L(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return self._G(x, u, w)


class LinearSystem(ContinuousSystem):
    """The linear time-invariant system x' = A x + B u + E w (notes 3.1.1)."""

    def __init__(self, A: ArrayLike, B: ArrayLike, E: ArrayLike | None = None) -> None:
        self.A = np.asarray(A, dtype=np.float64)
        self.B = np.asarray(B, dtype=np.float64)
        self.E = np.eye(self.A.shape[0]) if E is None else np.asarray(E, dtype=np.float64)
        n = self.A.shape[0]
        if self.A.shape != (n, n) or self.B.ndim != 2 or self.B.shape[0] != n:
            raise DynamicsError(
                f"LinearSystem: A must be (n, n) and B (n, m), got {self.A.shape}, {self.B.shape}"
            )
        if self.E.ndim != 2 or self.E.shape[0] != n:
            raise DynamicsError(f"LinearSystem: E must be ({n}, k), got {self.E.shape}")
        self.n_x, self.n_u, self.n_w = n, self.B.shape[1], self.E.shape[1]

    def _f(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return np.asarray(x @ self.A.T + u @ self.B.T + w @ self.E.T)

    def _F(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return np.broadcast_to(self.A, (*x.shape[:-1], *self.A.shape)).copy()

    def _G(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return np.broadcast_to(self.B, (*x.shape[:-1], *self.B.shape)).copy()

    def _L(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return np.broadcast_to(self.E, (*x.shape[:-1], *self.E.shape)).copy()


@dataclass(frozen=True)
class GroundRobotParams:
    """Dynamic unicycle: specific force/torque actuators with a first-order lag and linear drag."""

    drag_v: float = 0.2  # [1/s] linear damping of the forward speed
    drag_omega: float = 0.5  # [1/s] linear damping of the yaw rate
    actuator_tau: float = 0.08  # [s] motor time constant (keeps the acceleration continuous)


class GroundRobot(ContinuousSystem):
    """Planar dynamic unicycle (notes 3.1), the state of the ground robot of ``vehicle.py``.

    x = (px, py, yaw, v, omega, f, tau): position, heading, forward speed, yaw rate, and the actuator
    outputs f (specific forward force [m/s^2]) and tau (specific yaw torque [rad/s^2]);
    u = (f_cmd, tau_cmd); w = additive disturbance on the commands (wheel slip, bumps).
    px' = v cos(yaw), py' = v sin(yaw), yaw' = omega, v' = f - c_v v, omega' = tau - c_w omega,
    f' = (f_cmd + w_f - f) / T, tau' = (tau_cmd + w_tau - tau) / T.
    Acceleration and angular acceleration are functions of the state (``forward_accel``, ``yaw_accel``),
    so the dense trajectory's derivatives are exact and continuous.
    """

    n_x, n_u, n_w = 7, 2, 2

    def __init__(self, params: GroundRobotParams | None = None) -> None:
        self.p = params or GroundRobotParams()
        if self.p.actuator_tau <= 0 or self.p.drag_v < 0 or self.p.drag_omega < 0:
            raise DynamicsError(f"GroundRobot: actuator_tau must be > 0 and drags >= 0, got {self.p}")

    def forward_accel(self, x: FloatArray) -> FloatArray:
        """dv/dt along body x."""
        return np.asarray(x[..., 5] - self.p.drag_v * x[..., 3])

    def yaw_accel(self, x: FloatArray) -> FloatArray:
        """d omega / dt."""
        return np.asarray(x[..., 6] - self.p.drag_omega * x[..., 4])

    def _f(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        yaw, v = x[..., 2], x[..., 3]
        T = self.p.actuator_tau
        return np.stack(
            [
                v * np.cos(yaw),
                v * np.sin(yaw),
                x[..., 4],
                self.forward_accel(x),
                self.yaw_accel(x),
                (u[..., 0] + w[..., 0] - x[..., 5]) / T,
                (u[..., 1] + w[..., 1] - x[..., 6]) / T,
            ],
            axis=-1,
        )

    def _F(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        yaw, v = x[..., 2], x[..., 3]
        T = self.p.actuator_tau
        J = _zeros_jac(x, 7, 7)
        J[..., 0, 2] = -v * np.sin(yaw)
        J[..., 0, 3] = np.cos(yaw)
        J[..., 1, 2] = v * np.cos(yaw)
        J[..., 1, 3] = np.sin(yaw)
        J[..., 2, 4] = 1.0
        J[..., 3, 3] = -self.p.drag_v
        J[..., 3, 5] = 1.0
        J[..., 4, 4] = -self.p.drag_omega
        J[..., 4, 6] = 1.0
        J[..., 5, 5] = -1.0 / T
        J[..., 6, 6] = -1.0 / T
        return J

    def _G(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        J = _zeros_jac(x, 7, 2)
        J[..., 5, 0] = 1.0 / self.p.actuator_tau
        J[..., 6, 1] = 1.0 / self.p.actuator_tau
        return J

    def _L(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return self._G(x, u, w)


@dataclass(frozen=True)
class QuadrotorParams:
    """Point mass + rigid-body attitude; thrust and torque actuators with a first-order lag."""

    gravity: float = 9.81
    drag: float = 0.1  # [1/s] linear aerodynamic drag on the velocity
    inertia: tuple[float, float, float] = (0.01, 0.01, 0.018)  # [kg m^2] principal moments J
    mass: float = 1.0  # [kg] (torques are in N m; thrust is specific, m/s^2)
    motor_tau: float = 0.03  # [s]


def quat_rate_matrices(q: FloatArray, omega: FloatArray) -> tuple[FloatArray, FloatArray]:
    """d/dq and d/domega of q' = 1/2 q (x) [0, omega] (Hamilton, w first; omega in the body frame)."""
    O = np.zeros((*omega.shape[:-1], 4, 4))
    O[..., 0, 1:] = -omega
    O[..., 1:, 0] = omega
    O[..., 1:, 1:] = -_hat(omega)
    X = np.zeros((*q.shape[:-1], 4, 3))
    X[..., 0, :] = -q[..., 1:]
    X[..., 1:, :] = q[..., :1, None] * np.eye(3) + _hat(q[..., 1:])
    return 0.5 * O, 0.5 * X


def _hat(v: FloatArray) -> FloatArray:
    H = np.zeros((*v.shape[:-1], 3, 3))
    H[..., 0, 1], H[..., 0, 2] = -v[..., 2], v[..., 1]
    H[..., 1, 0], H[..., 1, 2] = v[..., 2], -v[..., 0]
    H[..., 2, 0], H[..., 2, 1] = -v[..., 1], v[..., 0]
    return H


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    """a x b over the last axis (np.cross is slow for small arrays)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _quat_z(q: FloatArray) -> FloatArray:
    """R(q) e3 in the homogeneous form (valid for unit q; the form whose Jacobian is used in F)."""
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), qw**2 - qx**2 - qy**2 + qz**2], axis=-1
    )


def _quat_z_axis(q: FloatArray) -> tuple[FloatArray, FloatArray]:
    """R(q) e3 (homogeneous form, valid for unit q) and its Jacobian d(R e3)/dq, (..., 3), (..., 3, 4)."""
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    z = np.stack([2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), qw**2 - qx**2 - qy**2 + qz**2], axis=-1)
    J = np.stack(
        [
            np.stack([2 * qy, 2 * qz, 2 * qw, 2 * qx], axis=-1),
            np.stack([-2 * qx, -2 * qw, 2 * qz, 2 * qy], axis=-1),
            np.stack([2 * qw, -2 * qx, -2 * qy, 2 * qz], axis=-1),
        ],
        axis=-2,
    )
    return z, J


class Quadrotor(ContinuousSystem):
    """Quadrotor: point mass driven by body-z thrust, rigid-body attitude (notes 3.1).

    x = (p(3), v(3), q(4, Hamilton w first, R_w_b), omega_b(3), T, tau(3)) with n_x = 17;
    u = (T_cmd, tau_cmd(3)); w = additive disturbance on the commands (gusts, motor noise).
    p' = v, v' = R e3 T - g e3 - c v, q' = 1/2 q (x) [0, omega], omega' = J^-1 (tau - omega x J omega),
    T' = (T_cmd + w_T - T) / T_m, tau' = (tau_cmd + w_tau - tau) / T_m.
    Thrust T is specific (m/s^2); torques are in N m. Acceleration and angular acceleration are
    functions of the state (``accel_w``, ``alpha_b``).
    """

    n_x, n_u, n_w = 17, 4, 4

    def __init__(self, params: QuadrotorParams | None = None) -> None:
        self.p = params or QuadrotorParams()
        self.J = np.asarray(self.p.inertia, dtype=np.float64)
        if self.J.shape != (3,) or np.any(self.J <= 0) or self.p.motor_tau <= 0 or self.p.drag < 0:
            raise DynamicsError(f"Quadrotor: inertia must be 3 positive moments, motor_tau > 0, got {self.p}")

    def accel_w(self, x: FloatArray) -> FloatArray:
        """dv/dt in W, (..., 3)."""
        z = _quat_z(x[..., 6:10])
        g = np.array([0.0, 0.0, self.p.gravity])
        return np.asarray(z * x[..., 13:14] - g - self.p.drag * x[..., 3:6])

    def alpha_b(self, x: FloatArray) -> FloatArray:
        """d omega_b / dt (Euler's equation), (..., 3)."""
        om = x[..., 10:13]
        return np.asarray((x[..., 14:17] - _cross(om, om * self.J)) / self.J)

    def _f_single(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        """``_f`` for one state with Python floats: the closed loop calls f ~1e5 times per minute of
        flight, where numpy's per-call overhead dominates. Tests check it equals the batched form."""
        _, _, _, vx, vy, vz, qw, qx, qy, qz, ox, oy, oz, T, t1, t2, t3 = x.tolist()
        uT, u1, u2, u3 = (u + w).tolist()
        Jx, Jy, Jz = self.J.tolist()
        c, g, Tm = self.p.drag, self.p.gravity, self.p.motor_tau
        zx, zy, zz = 2 * (qx * qz + qw * qy), 2 * (qy * qz - qw * qx), qw * qw - qx * qx - qy * qy + qz * qz
        hx, hy, hz = Jx * ox, Jy * oy, Jz * oz  # angular momentum J omega
        return np.array(
            [
                vx,
                vy,
                vz,
                zx * T - c * vx,
                zy * T - c * vy,
                zz * T - g - c * vz,
                0.5 * (-qx * ox - qy * oy - qz * oz),
                0.5 * (qw * ox + qy * oz - qz * oy),
                0.5 * (qw * oy + qz * ox - qx * oz),
                0.5 * (qw * oz + qx * oy - qy * ox),
                (t1 - (oy * hz - oz * hy)) / Jx,
                (t2 - (oz * hx - ox * hz)) / Jy,
                (t3 - (ox * hy - oy * hx)) / Jz,
                (uT - T) / Tm,
                (u1 - t1) / Tm,
                (u2 - t2) / Tm,
                (u3 - t3) / Tm,
            ]
        )

    def _f(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        if x.ndim == 1 and u.ndim == 1 and w.ndim == 1:
            return self._f_single(x, u, w)
        q, om = x[..., 6:10], x[..., 10:13]
        # q' = 1/2 q (x) [0, omega] = 1/2 [-q_v . omega, q_w omega + q_v x omega]
        qdot = 0.5 * np.concatenate(
            [-np.sum(q[..., 1:] * om, axis=-1, keepdims=True), q[..., :1] * om + _cross(q[..., 1:], om)],
            axis=-1,
        )
        Tm = self.p.motor_tau
        return np.concatenate(
            [
                x[..., 3:6],
                self.accel_w(x),
                qdot,
                self.alpha_b(x),
                (u[..., :1] + w[..., :1] - x[..., 13:14]) / Tm,
                (u[..., 1:4] + w[..., 1:4] - x[..., 14:17]) / Tm,
            ],
            axis=-1,
        )

    def _F(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        q, om, T = x[..., 6:10], x[..., 10:13], x[..., 13]
        z, dz = _quat_z_axis(q)
        Oq, Xq = quat_rate_matrices(q, om)
        Jd = np.diag(self.J)
        Jinv = np.diag(1.0 / self.J)
        J = _zeros_jac(x, 17, 17)
        J[..., 0:3, 3:6] = np.eye(3)
        J[..., 3:6, 3:6] = -self.p.drag * np.eye(3)
        J[..., 3:6, 6:10] = dz * T[..., None, None]
        J[..., 3:6, 13] = z
        J[..., 6:10, 6:10] = Oq
        J[..., 6:10, 10:13] = Xq
        # d/domega of -J^-1 (omega x J omega) = J^-1 ([J omega]x - [omega]x J)
        J[..., 10:13, 10:13] = Jinv @ (_hat(om * self.J) - _hat(om) @ Jd)
        J[..., 10:13, 14:17] = Jinv
        J[..., 13:17, 13:17] = -np.eye(4) / self.p.motor_tau
        return J

    def _G(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        J = _zeros_jac(x, 17, 4)
        J[..., 13:17, 0:4] = np.eye(4) / self.p.motor_tau
        return J

    def _L(self, x: FloatArray, u: FloatArray, w: FloatArray) -> FloatArray:
        return self._G(x, u, w)


def _check_dt(dt: float) -> float:
    if not np.isfinite(dt) or dt <= 0:
        raise DynamicsError(f"dt must be a positive finite step in seconds, got {dt}")
    return float(dt)


def euler_step(
    system: ContinuousSystem, x: ArrayLike, u: ArrayLike | None, dt: float, w: ArrayLike | None = None
) -> FloatArray:
    """x_k = x_{k-1} + dt f(x_{k-1}, u_{k-1}) (notes 3.1.2), vectorised over leading dimensions."""
    dt = _check_dt(dt)
    xa = np.asarray(x, dtype=np.float64)
    return np.asarray(xa + dt * system.f(xa, u, w))


def rk4_step(
    system: ContinuousSystem, x: ArrayLike, u: ArrayLike | None, dt: float, w: ArrayLike | None = None
) -> FloatArray:
    """Classic fourth-order Runge-Kutta step with u and w held over the step (zero-order hold)."""
    dt = _check_dt(dt)
    xa = np.asarray(x, dtype=np.float64)
    k1 = system.f(xa, u, w)
    k2 = system.f(xa + 0.5 * dt * k1, u, w)
    k3 = system.f(xa + 0.5 * dt * k2, u, w)
    k4 = system.f(xa + dt * k3, u, w)
    return np.asarray(xa + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4))


STEPPERS: dict[str, Callable[..., FloatArray]] = {"euler": euler_step, "rk4": rk4_step}


def integrate(
    system: ContinuousSystem,
    x0: ArrayLike,
    u: ArrayLike,
    dt: float,
    method: Method = "rk4",
    w: ArrayLike | None = None,
) -> FloatArray:
    """Integrate K steps of length dt from x0 with inputs u (K, ..., n_u); returns (K + 1, ..., n_x)."""
    if method not in STEPPERS:
        raise DynamicsError(f"method must be one of {sorted(STEPPERS)}, got {method!r}")
    step = STEPPERS[method]
    ua = np.asarray(u, dtype=np.float64)
    if ua.ndim < 2 or ua.shape[-1] != system.n_u:
        raise DynamicsError(f"u must be (K, ..., {system.n_u}), got shape {ua.shape}")
    wa = None if w is None else np.asarray(w, dtype=np.float64)
    if wa is not None and wa.shape[0] != ua.shape[0]:
        raise DynamicsError(f"w must have K = {ua.shape[0]} rows like u, got shape {wa.shape}")
    xs = [np.asarray(x0, dtype=np.float64)]
    for k in range(ua.shape[0]):
        xs.append(step(system, xs[-1], ua[k], dt, None if wa is None else wa[k]))
    return np.stack(xs)


def discretise_linear(
    F: ArrayLike, G: ArrayLike, dt: float, L: ArrayLike | None = None, Qc: ArrayLike | None = None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Exact zero-order-hold discretisation of x' = F x + G u + L w, w ~ white(Qc) (notes 3.1.2).

    Returns (Phi, Gamma, Qd): Phi = expm(F dt), Gamma = int_0^dt expm(F s) ds G, and the discrete
    process covariance Qd = int_0^dt expm(F s) L Qc L^T expm(F s)^T ds by Van Loan's method
    (zeros when Qc is None).
    """
    dt = _check_dt(dt)
    Fa, Ga = np.asarray(F, dtype=np.float64), np.asarray(G, dtype=np.float64)
    n, m = Fa.shape[0], Ga.shape[1]
    if Fa.shape != (n, n) or Ga.shape != (n, m):
        raise DynamicsError(f"discretise_linear: F must be (n, n) and G (n, m), got {Fa.shape}, {Ga.shape}")
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = Fa, Ga
    E = expm(M * dt)
    Phi, Gamma = E[:n, :n], E[:n, n:]
    if Qc is None:
        return Phi, Gamma, np.zeros((n, n))
    La = np.eye(n) if L is None else np.asarray(L, dtype=np.float64)
    Qa = np.asarray(Qc, dtype=np.float64)
    if La.shape[0] != n or Qa.shape != (La.shape[1], La.shape[1]):
        raise DynamicsError(f"discretise_linear: L must be (n, k) and Qc (k, k), got {La.shape}, {Qa.shape}")
    V = np.zeros((2 * n, 2 * n))
    V[:n, :n], V[:n, n:], V[n:, n:] = -Fa, La @ Qa @ La.T, Fa.T
    EV = expm(V * dt)
    Qd = EV[n:, n:].T @ EV[:n, n:]
    return Phi, Gamma, 0.5 * (Qd + Qd.T)
