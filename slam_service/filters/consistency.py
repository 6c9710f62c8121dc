"""Filter consistency: NEES, NIS and their chi-square bounds (notes 4; Bar-Shalom, Li & Kirubarajan 5.4).

For a consistent filter the NEES ``e^T P^-1 e`` (e = x_true - x_est) of an n-dimensional state is
chi-square with n degrees of freedom, and the NIS ``nu^T S^-1 nu`` with m = dim(z). Averaged over M
independent Monte Carlo runs, ``M * mean`` is chi-square with ``M n`` degrees of freedom, so the
two-sided ``confidence`` bounds on the average are ``chi2.ppf((1 -+ confidence) / 2, M n) / M``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.stats import chi2

FloatArray = NDArray[np.float64]


class ConsistencyError(ValueError):
    """Bad shapes, degrees of freedom or confidence level."""


def _wrap(a: FloatArray) -> FloatArray:
    return np.asarray(np.pi - np.mod(np.pi - a, 2.0 * np.pi))


def _quadratic_form(e: FloatArray, P: FloatArray, name: str) -> FloatArray:
    n = e.shape[-1]
    if P.shape[-2:] != (n, n):
        raise ConsistencyError(
            f"{name}: covariance must be (..., {n}, {n}) to match the error, got {P.shape}"
        )
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise ConsistencyError(f"{name}: covariance is not positive definite") from None
    w = np.linalg.solve(L, e[..., None])[..., 0]
    return np.asarray(np.sum(w * w, axis=-1))


def nees(x_true: ArrayLike, x_est: ArrayLike, P: ArrayLike, angle_indices: Sequence[int] = ()) -> FloatArray:
    """Normalised estimation error squared e^T P^-1 e, e = x_true - x_est (angles wrapped), shape (...)."""
    e = np.asarray(x_true, dtype=np.float64) - np.asarray(x_est, dtype=np.float64)
    if e.ndim < 1:
        raise ConsistencyError(f"nees: states must be vectors (..., n), got shape {e.shape}")
    idx = list(angle_indices)
    if idx:
        e[..., idx] = _wrap(e[..., idx])
    return _quadratic_form(e, np.asarray(P, dtype=np.float64), "nees")


def nis(innovation: ArrayLike, S: ArrayLike) -> FloatArray:
    """Normalised innovation squared nu^T S^-1 nu, shape (...)."""
    nu = np.asarray(innovation, dtype=np.float64)
    if nu.ndim < 1:
        raise ConsistencyError(f"nis: innovation must be a vector (..., m), got shape {nu.shape}")
    return _quadratic_form(nu, np.asarray(S, dtype=np.float64), "nis")


def chi2_bounds(dof: int, runs: int = 1, confidence: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds on the average over ``runs`` runs of a chi-square(dof) statistic."""
    if dof < 1 or runs < 1:
        raise ConsistencyError(f"chi2_bounds: dof and runs must be >= 1, got dof={dof}, runs={runs}")
    if not 0.0 < confidence < 1.0:
        raise ConsistencyError(f"chi2_bounds: confidence must lie in (0, 1), got {confidence}")
    a = 0.5 * (1.0 - confidence)
    k = dof * runs
    return float(chi2.ppf(a, k) / runs), float(chi2.ppf(1.0 - a, k) / runs)


@dataclass(frozen=True)
class ConsistencyReport:
    """Per-step averages over the runs, the bounds, and the share of steps inside them."""

    average: FloatArray  # (K,) mean over runs at each step
    lower: float
    upper: float
    dof: int
    runs: int
    confidence: float
    fraction_inside: float  # share of steps with lower <= average <= upper
    fraction_above: float  # share above the upper bound (optimistic: covariance too small)
    fraction_below: float  # share below the lower bound (pessimistic: covariance too large)

    @property
    def mean(self) -> float:
        """The average over all steps and runs (about dof for a consistent filter)."""
        return float(self.average.mean())

    def is_consistent(self, min_fraction: float | None = None) -> bool:
        """True when at least ``min_fraction`` of the steps (default: ``confidence - 0.05``) lie inside."""
        need = self.confidence - 0.05 if min_fraction is None else min_fraction
        return self.fraction_inside >= need


def consistency_test(values: ArrayLike, dof: int, confidence: float = 0.95) -> ConsistencyReport:
    """Average NEES or NIS values (M runs, K steps) over the runs and compare with the chi-square bounds."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim == 1:
        v = v[:, None]
    if v.ndim != 2 or v.shape[0] < 1 or v.shape[1] < 1:
        raise ConsistencyError(f"consistency_test: values must be (runs, steps), got shape {v.shape}")
    if not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ConsistencyError("consistency_test: values must be finite and >= 0")
    runs = v.shape[0]
    lo, hi = chi2_bounds(dof, runs, confidence)
    avg = v.mean(axis=0)
    return ConsistencyReport(
        average=avg,
        lower=lo,
        upper=hi,
        dof=dof,
        runs=runs,
        confidence=confidence,
        fraction_inside=float(np.mean((avg >= lo) & (avg <= hi))),
        fraction_above=float(np.mean(avg > hi)),
        fraction_below=float(np.mean(avg < lo)),
    )
