"""Filter models: the notes' example 4.1 as a linear Kalman model and a planar unicycle EKF model.

- ``gps_commanded_motion`` (notes 4.1-4.3): state (p, v) per axis; the commanded acceleration u drives
  the prediction, ``F = [[1, dt], [0, 1]]``, ``G = [dt^2 / 2, dt]^T``; the process noise is an
  unknown acceleration held over each step (wheel slip, bumps), ``Q = G G^T sigma_a^2``; GPS measures
  the position, ``H = [1, 0]``, ``R = sigma_gps^2``.
- ``UnicycleOdometry`` + ``GpsPosition``: state (x, y, yaw), wheel odometry (v, omega) as the input of
  the Euler-discretised unicycle (notes 3.1.2), ``x_k = x + dt (v cos yaw, v sin yaw, omega)``, with the
  odometry noise propagated through ``L = df/du`` (``Q = L diag(sigma_v^2, sigma_omega^2) L^T``) and
  GPS (x, y) as the measurement.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class ModelError(ValueError):
    """Bad model parameters or inputs."""


def _positive(value: float, name: str, allow_zero: bool = False) -> None:
    if not np.isfinite(value) or value < 0 or (value == 0 and not allow_zero):
        raise ModelError(f"{name} must be {'>= 0' if allow_zero else '> 0'} and finite, got {value}")


@dataclass(frozen=True)
class LinearGaussianModel:
    """x_k = F x_{k-1} + G u_k + w, w ~ N(0, Q); z_k = H x_k + v, v ~ N(0, R) (notes 4.2, 4.3)."""

    F: FloatArray
    G: FloatArray
    Q: FloatArray
    H: FloatArray
    R: FloatArray

    def __post_init__(self) -> None:
        n = self.F.shape[0]
        m = self.H.shape[0]
        if self.F.shape != (n, n) or self.G.shape[0] != n or self.Q.shape != (n, n):
            raise ModelError(
                f"F (n, n), G (n, k), Q (n, n) expected, got {self.F.shape}, {self.G.shape}, {self.Q.shape}"
            )
        if self.H.shape != (m, n) or self.R.shape != (m, m):
            raise ModelError(f"H ({m}, {n}) and R ({m}, {m}) expected, got {self.H.shape}, {self.R.shape}")

    @property
    def n_x(self) -> int:
        return int(self.F.shape[0])

    @property
    def n_z(self) -> int:
        return int(self.H.shape[0])

    def simulate(
        self, x0: ArrayLike, u: ArrayLike, rng: np.random.Generator, runs: int = 1
    ) -> tuple[FloatArray, FloatArray]:
        """Ground truth (runs, K + 1, n) from x0 (n,) or (runs, n) under inputs u (K, k) and its
        measurements (runs, K, m) of steps 1..K, with process and measurement noise drawn from rng."""
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim != 2 or ua.shape[1] != self.G.shape[1]:
            raise ModelError(f"u must be (K, {self.G.shape[1]}), got shape {ua.shape}")
        K, n, m = ua.shape[0], self.n_x, self.n_z
        x = np.broadcast_to(np.asarray(x0, dtype=np.float64), (runs, n)).copy()
        Lq = _psd_factor(self.Q)
        Lr = _psd_factor(self.R)
        X = np.empty((runs, K + 1, n))
        Z = np.empty((runs, K, m))
        X[:, 0] = x
        for k in range(K):
            x = x @ self.F.T + ua[k] @ self.G.T + rng.standard_normal((runs, Lq.shape[1])) @ Lq.T
            X[:, k + 1] = x
            Z[:, k] = x @ self.H.T + rng.standard_normal((runs, m)) @ Lr.T
        return X, Z


def _psd_factor(C: FloatArray) -> FloatArray:
    """A factor L with L L^T = C for a symmetric positive semi-definite C (eigen-decomposition)."""
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    if w.min() < -1e-12 * max(1.0, float(np.abs(w).max())):
        raise ModelError(f"covariance is not positive semi-definite (min eigenvalue {w.min():.3g})")
    return np.asarray(V * np.sqrt(np.clip(w, 0.0, None)))


def gps_commanded_motion(
    dt: float, sigma_accel: float, sigma_gps: float, dim: int = 1
) -> LinearGaussianModel:
    """The notes' example 4.1 in ``dim`` axes: state (p_1..p_d, v_1..v_d), commanded acceleration u (d,),
    acceleration noise sigma_accel [m/s^2] held over each step, GPS position noise sigma_gps [m]."""
    _positive(dt, "dt")
    _positive(sigma_accel, "sigma_accel", allow_zero=True)
    _positive(sigma_gps, "sigma_gps")
    if dim < 1:
        raise ModelError(f"dim must be >= 1, got {dim}")
    I = np.eye(dim)
    F1 = np.array([[1.0, dt], [0.0, 1.0]])
    G1 = np.array([[0.5 * dt * dt], [dt]])
    F = np.kron(F1, I)
    G = np.kron(G1, I)
    return LinearGaussianModel(
        F=F, G=G, Q=G @ G.T * sigma_accel**2, H=np.kron(np.array([[1.0, 0.0]]), I), R=I * sigma_gps**2
    )


def wrap_heading(x: FloatArray) -> FloatArray:
    """The state with its yaw (index 2) wrapped to (-pi, pi]."""
    out = np.array(x, dtype=np.float64)
    out[..., 2] = np.pi - np.mod(np.pi - out[..., 2], 2.0 * np.pi)
    return out


@dataclass(frozen=True)
class UnicycleOdometry:
    """Planar unicycle driven by wheel odometry u = (v, omega) (a ``MotionModel`` for the EKF).

    ``q_extra`` [(m^2, m^2, rad^2) per second] adds diagonal process noise for unmodelled motion.
    """

    sigma_v: float
    sigma_omega: float
    q_extra: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        _positive(self.sigma_v, "sigma_v", allow_zero=True)
        _positive(self.sigma_omega, "sigma_omega", allow_zero=True)
        for q in self.q_extra:
            _positive(q, "q_extra", allow_zero=True)

    def _check(self, x: FloatArray, u: FloatArray) -> None:
        if x.shape[-1] != 3 or u.shape[-1] != 2:
            raise ModelError(f"UnicycleOdometry: x must be (..., 3) and u (..., 2), got {x.shape}, {u.shape}")

    def f(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """x + dt (v cos yaw, v sin yaw, omega), yaw wrapped (notes 3.1.2)."""
        x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
        self._check(x, u)
        yaw, v, om = x[..., 2], u[..., 0], u[..., 1]
        step = np.stack(np.broadcast_arrays(v * np.cos(yaw), v * np.sin(yaw), om), axis=-1) * dt
        return wrap_heading(x + step)

    def F(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """df/dx."""
        x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
        self._check(x, u)
        yaw, v = np.broadcast_arrays(x[..., 2], u[..., 0])
        J = np.zeros((*yaw.shape, 3, 3))
        J[..., 0, 0] = J[..., 1, 1] = J[..., 2, 2] = 1.0
        J[..., 0, 2] = -v * np.sin(yaw) * dt
        J[..., 1, 2] = v * np.cos(yaw) * dt
        return J

    def L(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """df/du (the odometry noise enters through the input)."""
        x, u = np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
        self._check(x, u)
        yaw = np.broadcast_to(x[..., 2], np.broadcast_shapes(x.shape[:-1], u.shape[:-1]))
        J = np.zeros((*yaw.shape, 3, 2))
        J[..., 0, 0] = np.cos(yaw) * dt
        J[..., 1, 0] = np.sin(yaw) * dt
        J[..., 2, 1] = dt
        return J

    def Q(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray:
        """L diag(sigma_v^2, sigma_omega^2) L^T + diag(q_extra) dt."""
        L = self.L(x, u, dt)
        S = np.diag([self.sigma_v**2, self.sigma_omega**2])
        return np.asarray(L @ S @ np.swapaxes(L, -1, -2) + np.diag(self.q_extra) * dt)


@dataclass(frozen=True)
class GpsPosition:
    """GPS (x, y) of a planar state (x, y, yaw) (a ``MeasurementModel`` for the EKF)."""

    sigma: float

    def __post_init__(self) -> None:
        _positive(self.sigma, "sigma")

    def h(self, x: FloatArray) -> FloatArray:
        return np.asarray(np.asarray(x, dtype=np.float64)[..., :2])

    def H(self, x: FloatArray) -> FloatArray:
        J = np.zeros((*np.shape(x)[:-1], 2, 3))
        J[..., 0, 0] = J[..., 1, 1] = 1.0
        return J

    def R(self, x: FloatArray) -> FloatArray:
        return np.eye(2) * self.sigma**2

    def residual(self, z: FloatArray, z_hat: FloatArray) -> FloatArray:
        return np.asarray(z - z_hat)
