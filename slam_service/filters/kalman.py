"""Linear Kalman filter: prediction with F, G, Q and update with H, R in Joseph form (notes 4.2-4.3).

Vectorised over leading dimensions (e.g. Monte Carlo runs): ``x`` is ``(..., n)``, ``P`` ``(..., n, n)``;
matrices broadcast (a single ``(n, n)`` F serves every run).
- predict (notes 4.2): ``x = F x + G u``, ``P = F P F^T + Q``;
- update (notes 4.3, DESIGN errata 11): ``nu = z - H x``, ``S = H P H^T + R``, ``K = P H^T S^-1``,
  ``x' = x + K nu``, ``P' = (I - K H) P (I - K H)^T + K R K^T`` (Joseph form: symmetric positive
  definite for any gain, unlike ``P - K H P``), and the normalised innovation squared
  ``NIS = nu^T S^-1 nu``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


class KalmanError(ValueError):
    """Bad shapes, non-finite values or a covariance that is not positive definite."""


@dataclass(frozen=True)
class UpdateResult:
    """Posterior mean and covariance, innovation nu, its covariance S, the gain K and NIS."""

    x: FloatArray
    P: FloatArray
    innovation: FloatArray
    S: FloatArray
    K: FloatArray
    nis: FloatArray


def _mat(a: ArrayLike, name: str, rows: int | None = None, cols: int | None = None) -> FloatArray:
    m = np.asarray(a, dtype=np.float64)
    if m.ndim < 2:
        raise KalmanError(f"{name} must be a matrix (..., r, c), got shape {m.shape}")
    if (rows is not None and m.shape[-2] != rows) or (cols is not None and m.shape[-1] != cols):
        raise KalmanError(f"{name} must be (..., {rows}, {cols}), got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise KalmanError(f"{name} contains NaN or inf")
    return m


def _state(x: ArrayLike, P: ArrayLike) -> tuple[FloatArray, FloatArray]:
    xa = np.asarray(x, dtype=np.float64)
    if xa.ndim < 1:
        raise KalmanError(f"x must be a vector (..., n), got shape {xa.shape}")
    if not np.all(np.isfinite(xa)):
        raise KalmanError("x contains NaN or inf")
    n = xa.shape[-1]
    return xa, _mat(P, "P", n, n)


def _mv(M: FloatArray, v: FloatArray) -> FloatArray:
    return np.asarray((M @ v[..., None])[..., 0])


def symmetrise(P: FloatArray) -> FloatArray:
    """(P + P^T) / 2."""
    return np.asarray(0.5 * (P + np.swapaxes(P, -1, -2)))


def cholesky_checked(S: FloatArray, name: str) -> FloatArray:
    """Lower Cholesky factor of S, or a KalmanError naming the first matrix that is not PD."""
    try:
        return np.asarray(np.linalg.cholesky(S))
    except np.linalg.LinAlgError:
        eig_min = np.linalg.eigvalsh(symmetrise(S))[..., 0]
        bad = np.argwhere(np.atleast_1d(eig_min <= 0))
        where = f" at index {tuple(int(i) for i in bad[0])}" if bad.size and S.ndim > 2 else ""
        raise KalmanError(
            f"{name}{where} is not positive definite (min eigenvalue {eig_min.min():.3g})"
        ) from None


def kalman_predict(
    x: ArrayLike,
    P: ArrayLike,
    F: ArrayLike,
    Q: ArrayLike,
    G: ArrayLike | None = None,
    u: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """x = F x + G u, P = F P F^T + Q (notes 4.2); G and u together or not at all."""
    xa, Pa = _state(x, P)
    n = xa.shape[-1]
    Fa, Qa = _mat(F, "F", n, n), _mat(Q, "Q", n, n)
    xn = _mv(Fa, xa)
    if (G is None) != (u is None):
        raise KalmanError("kalman_predict: give both G and u, or neither")
    if G is not None and u is not None:
        Ga = _mat(G, "G", n)
        ua = np.asarray(u, dtype=np.float64)
        if ua.ndim < 1 or ua.shape[-1] != Ga.shape[-1]:
            raise KalmanError(f"u must be (..., {Ga.shape[-1]}) to match G, got shape {ua.shape}")
        xn = xn + _mv(Ga, ua)
    Pn = Fa @ Pa @ np.swapaxes(Fa, -1, -2) + Qa
    return xn, symmetrise(Pn)


def kalman_gain_update(
    x: FloatArray, P: FloatArray, innovation: FloatArray, H: FloatArray, R: FloatArray
) -> UpdateResult:
    """Update from an innovation nu with measurement Jacobian H (shared by the KF and the EKF)."""
    n, m = x.shape[-1], innovation.shape[-1]
    H = _mat(H, "H", m, n)
    R = _mat(R, "R", m, m)
    Ht = np.swapaxes(H, -1, -2)
    S = symmetrise(H @ P @ Ht + R)
    L = cholesky_checked(S, "S = H P H^T + R")
    # K = P H^T S^-1  <=>  S K^T = H P (S symmetric), solved with the Cholesky factor.
    HP = H @ P
    Kt = np.linalg.solve(np.swapaxes(L, -1, -2), np.linalg.solve(L, HP))
    K = np.swapaxes(Kt, -1, -2)
    xn = x + _mv(K, innovation)
    A = np.eye(n) - K @ H
    Pn = symmetrise(A @ P @ np.swapaxes(A, -1, -2) + K @ R @ Kt)  # Joseph form (errata 11)
    w = np.linalg.solve(L, innovation[..., None])[..., 0]
    nis = np.sum(w * w, axis=-1)
    return UpdateResult(x=xn, P=Pn, innovation=innovation, S=S, K=K, nis=np.asarray(nis))


def kalman_update(x: ArrayLike, P: ArrayLike, z: ArrayLike, H: ArrayLike, R: ArrayLike) -> UpdateResult:
    """Joseph-form Kalman update with measurement z = H x + v, v ~ N(0, R) (notes 4.3, errata 11)."""
    xa, Pa = _state(x, P)
    za = np.asarray(z, dtype=np.float64)
    if za.ndim < 1 or not np.all(np.isfinite(za)):
        raise KalmanError(f"z must be a finite vector (..., m), got shape {za.shape}")
    Ha = _mat(H, "H", za.shape[-1], xa.shape[-1])
    return kalman_gain_update(xa, Pa, za - _mv(Ha, xa), Ha, np.asarray(R, dtype=np.float64))


class KalmanFilter:
    """A Kalman filter holding its mean and covariance (notes 4); vectorised like the functions."""

    def __init__(self, x0: ArrayLike, P0: ArrayLike) -> None:
        self.x, self.P = _state(x0, P0)
        cholesky_checked(self.P, "P0")

    def predict(
        self, F: ArrayLike, Q: ArrayLike, G: ArrayLike | None = None, u: ArrayLike | None = None
    ) -> None:
        """Prediction step (notes 4.2)."""
        self.x, self.P = kalman_predict(self.x, self.P, F, Q, G, u)

    def update(self, z: ArrayLike, H: ArrayLike, R: ArrayLike) -> UpdateResult:
        """Joseph-form update (notes 4.3); returns innovation, S and NIS as well."""
        res = kalman_update(self.x, self.P, z, H, R)
        self.x, self.P = res.x, res.P
        return res
