"""Extended Kalman filter with user models f, h and their Jacobians (notes 3.1.1, 4; DESIGN errata 11).

The motion model is discrete, ``x_k = f(x_{k-1}, u_k, dt)``, with ``F = df/dx`` and a process
covariance ``Q(x, u, dt)`` (for noise on the input, ``Q = L Sigma_u L^T`` with ``L = df/du``); the
measurement model is ``z = h(x) + v``, ``v ~ N(0, R)``, with ``H = dh/dx``. Both are linearised at the
current estimate; the update is the Joseph form of ``kalman.py``. Vectorised over leading dimensions
when the models are.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.filters.kalman import (
    KalmanError,
    UpdateResult,
    _state,
    cholesky_checked,
    kalman_gain_update,
    symmetrise,
)

FloatArray = NDArray[np.float64]


class EkfError(KalmanError):
    """A model returned arrays of the wrong shape or non-finite values."""


class MotionModel(Protocol):
    """x_k = f(x_{k-1}, u, dt), its Jacobian F = df/dx and process covariance Q."""

    def f(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray: ...

    def F(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray: ...

    def Q(self, x: FloatArray, u: FloatArray, dt: float) -> FloatArray: ...


class MeasurementModel(Protocol):
    """z = h(x) + v with H = dh/dx, v ~ N(0, R); ``residual(z, z_hat)`` is z - z_hat (angles wrapped)."""

    def h(self, x: FloatArray) -> FloatArray: ...

    def H(self, x: FloatArray) -> FloatArray: ...

    def R(self, x: FloatArray) -> FloatArray: ...

    def residual(self, z: FloatArray, z_hat: FloatArray) -> FloatArray: ...


def _checked(a: ArrayLike, shape: tuple[int, ...], name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.shape[arr.ndim - len(shape) :] != shape or arr.ndim < len(shape):
        raise EkfError(f"{name} must end in shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise EkfError(f"{name} contains NaN or inf")
    return arr


def ekf_predict(
    x: ArrayLike,
    P: ArrayLike,
    f: Callable[[FloatArray], FloatArray],
    F: ArrayLike,
    Q: ArrayLike,
) -> tuple[FloatArray, FloatArray]:
    """x = f(x), P = F P F^T + Q with F = df/dx at the prior mean (notes 3.1.1, 4.2)."""
    xa, Pa = _state(x, P)
    n = xa.shape[-1]
    xn = _checked(f(xa), (n,), "f(x)")
    Fa, Qa = _checked(F, (n, n), "F"), _checked(Q, (n, n), "Q")
    return xn, symmetrise(Fa @ Pa @ np.swapaxes(Fa, -1, -2) + Qa)


def ekf_update(
    x: ArrayLike,
    P: ArrayLike,
    z: ArrayLike,
    h: Callable[[FloatArray], FloatArray],
    H: ArrayLike,
    R: ArrayLike,
    residual: Callable[[FloatArray, FloatArray], FloatArray] | None = None,
) -> UpdateResult:
    """Joseph-form update with innovation z - h(x) (or ``residual(z, h(x))``) and H = dh/dx at x."""
    xa, Pa = _state(x, P)
    za = np.asarray(z, dtype=np.float64)
    m = za.shape[-1]
    z_hat = _checked(h(xa), (m,), "h(x)")
    nu = za - z_hat if residual is None else _checked(residual(za, z_hat), (m,), "residual")
    return kalman_gain_update(xa, Pa, nu, _checked(H, (m, xa.shape[-1]), "H"), _checked(R, (m, m), "R"))


class ExtendedKalmanFilter:
    """An EKF holding its mean and covariance, driven by a motion and measurement models (notes 4).

    ``normalise`` (e.g. wrapping a heading to (-pi, pi]) is applied to the mean after every step.
    """

    def __init__(
        self,
        motion: MotionModel,
        x0: ArrayLike,
        P0: ArrayLike,
        normalise: Callable[[FloatArray], FloatArray] | None = None,
    ) -> None:
        self.motion = motion
        self.x, self.P = _state(x0, P0)
        cholesky_checked(self.P, "P0")
        self.normalise = normalise

    def _norm(self, x: FloatArray) -> FloatArray:
        return x if self.normalise is None else self.normalise(x)

    def predict(self, u: ArrayLike, dt: float) -> None:
        """Propagate through f with input u over dt (linearised at the current mean)."""
        ua = np.asarray(u, dtype=np.float64)
        m = self.motion
        F, Q = m.F(self.x, ua, dt), m.Q(self.x, ua, dt)
        x, self.P = ekf_predict(self.x, self.P, lambda x: m.f(x, ua, dt), F, Q)
        self.x = self._norm(x)

    def update(self, z: ArrayLike, model: MeasurementModel) -> UpdateResult:
        """Fuse a measurement z of ``model``; returns innovation, S, K and NIS."""
        res = ekf_update(self.x, self.P, z, model.h, model.H(self.x), model.R(self.x), model.residual)
        self.x, self.P = self._norm(res.x), res.P
        return res
