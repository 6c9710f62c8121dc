"""Generic seeded RANSAC (notes 7.2.1, DESIGN errata 13).

The notes' parameters: sample size s, iterations N, distance threshold d, consensus T. N adapts to the
best inlier ratio w seen so far as N = log(1 - p) / log(1 - w^s) for confidence p (errata 13), capped
by ``max_iterations``; the best model is refit on all its inliers. "Use the best fit, with the fitting
error as the criterion": candidates with at least T inliers are ranked by the truncated quadratic
fitting error sum_i min(r_i^2, d^2) over all the data (MSAC), which rewards both a tight fit and a
large consensus.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import numpy as np
from numpy.typing import NDArray

BoolArray = NDArray[np.bool_]
ModelT = TypeVar("ModelT")

_MAX_REFITS = 10


class RansacError(ValueError):
    """Invalid RANSAC parameters, or a fit / residual function that breaks its contract."""


@dataclass(frozen=True)
class RansacResult(Generic[ModelT]):
    """Outcome of ``ransac``; on failure ``model`` is None, the mask all False and ``reason`` says why."""

    model: ModelT | None
    inlier_mask: BoolArray
    num_iterations: int
    success: bool
    cost: float  # truncated quadratic fitting error of ``model`` (inf on failure)
    reason: str = ""

    @property
    def num_inliers(self) -> int:
        return int(np.count_nonzero(self.inlier_mask))

    @property
    def inlier_ratio(self) -> float:
        n = self.inlier_mask.size
        return self.num_inliers / n if n else 0.0


def ransac_iterations(inlier_ratio: float, sample_size: int, confidence: float) -> float:
    """N = log(1 - p) / log(1 - w^s) (errata 13), rounded up; inf when w^s underflows to 0, and 0 for
    w = 1 (one all-inlier sample suffices)."""
    if not 0.0 <= inlier_ratio <= 1.0:
        raise RansacError(f"inlier_ratio must be in [0, 1], got {inlier_ratio}")
    if not 0.0 < confidence < 1.0:
        raise RansacError(f"confidence must be in (0, 1), got {confidence}")
    good = inlier_ratio**sample_size
    if good >= 1.0:
        return 0.0
    if good <= 0.0:
        return math.inf
    return float(math.ceil(math.log1p(-confidence) / math.log1p(-good) - 1e-9))


def _as_generator(rng: np.random.Generator | int) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if isinstance(rng, int | np.integer) and not isinstance(rng, bool):
        return np.random.default_rng(int(rng))
    raise RansacError(f"rng must be a numpy Generator or an int seed, got {type(rng).__name__}")


def _residuals(
    residual_fn: Callable[[ModelT, Any], Any], model: ModelT, data: Any, n: int
) -> NDArray[np.float64]:
    r = np.abs(np.asarray(residual_fn(model, data), dtype=np.float64))
    if r.shape != (n,):
        raise RansacError(f"residual_fn must return one residual per datum, shape ({n},), got {r.shape}")
    return np.where(np.isnan(r), np.inf, r)


def ransac(
    data: NDArray[Any],
    fit_fn: Callable[[NDArray[Any]], ModelT | None],
    residual_fn: Callable[[ModelT, NDArray[Any]], Any],
    *,
    sample_size: int,
    threshold: float,
    min_consensus: int,
    rng: np.random.Generator | int,
    confidence: float = 0.99,
    max_iterations: int = 1000,
) -> RansacResult[ModelT]:
    """Robustly fit a model to ``data`` (n, ...) (notes 7.2.1).

    ``fit_fn(subset)`` returns a model (or None for a degenerate subset); ``residual_fn(model, data)``
    returns n distances. A datum is an inlier when its distance is below ``threshold`` (d); a model
    needs at least ``min_consensus`` (T) inliers. Not reaching consensus is a result (success False),
    not an exception; invalid parameters raise RansacError.
    """
    arr = np.asarray(data)
    if arr.ndim == 0:
        raise RansacError("data must be an array with one datum per row")
    n = arr.shape[0]
    if isinstance(sample_size, bool) or not isinstance(sample_size, int) or sample_size < 1:
        raise RansacError(f"sample_size must be an int >= 1, got {sample_size!r}")
    if not (math.isfinite(threshold) and threshold > 0.0):
        raise RansacError(f"threshold must be finite and > 0, got {threshold}")
    if isinstance(min_consensus, bool) or not isinstance(min_consensus, int) or min_consensus < 1:
        raise RansacError(f"min_consensus must be an int >= 1, got {min_consensus!r}")
    if not 0.0 < confidence < 1.0:
        raise RansacError(f"confidence must be in (0, 1), got {confidence}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise RansacError(f"max_iterations must be an int >= 1, got {max_iterations!r}")
    gen = _as_generator(rng)
    none_mask = np.zeros(n, dtype=np.bool_)
    if n < sample_size or n < min_consensus:
        reason = f"{n} data, fewer than the sample size {sample_size} or the consensus {min_consensus}"
        return RansacResult(None, none_mask, 0, False, math.inf, reason)

    d2 = threshold * threshold
    best_model: ModelT | None = None
    best_mask = none_mask
    best_cost = math.inf
    needed = float(max_iterations)
    iterations = 0
    while iterations < min(needed, max_iterations):
        iterations += 1
        sample = gen.choice(n, size=sample_size, replace=False)
        model = fit_fn(arr[sample])
        if model is None:  # degenerate sample (e.g. two equal points for a line)
            continue
        r = _residuals(residual_fn, model, arr, n)
        mask = r < threshold
        if np.count_nonzero(mask) < min_consensus:
            continue
        cost = float(np.sum(np.minimum(r * r, d2)))
        if cost < best_cost:
            best_model, best_mask, best_cost = model, mask, cost
            w = np.count_nonzero(mask) / n
            needed = ransac_iterations(w, sample_size, confidence)

    if best_model is None:
        reason = f"no model reached the consensus of {min_consensus} inliers in {iterations} iterations"
        return RansacResult(None, none_mask, iterations, False, math.inf, reason)

    # Errata 13: refit on all the inliers. The refit can change the inlier set, so repeat until the
    # set is stable (then the model is the fit of exactly its inliers); a refit is kept only while it
    # has consensus and does not raise the fitting error.
    fitted_on = none_mask
    for _ in range(_MAX_REFITS):
        if np.array_equal(fitted_on, best_mask):
            break
        fitted_on = best_mask
        refit = fit_fn(arr[best_mask])
        if refit is None:
            break
        r = _residuals(residual_fn, refit, arr, n)
        mask = r < threshold
        cost = float(np.sum(np.minimum(r * r, d2)))
        if np.count_nonzero(mask) < min_consensus or cost > best_cost:
            break
        best_model, best_mask, best_cost = refit, mask, cost
    return RansacResult(best_model, best_mask, iterations, True, best_cost)
