"""Generic RANSAC (notes 7.2.1, errata 13): line fitting against the closed-form least-squares line of
the true inliers, the adaptive iteration count, determinism and failure results."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.geometry.ransac import RansacError, RansacResult, ransac, ransac_iterations

Line = tuple[float, float, float]  # a x + b y = c with a^2 + b^2 = 1


def fit_line(points: np.ndarray) -> Line | None:
    """Total least squares line through points (k, 2); None when they are (nearly) coincident."""
    centre = points.mean(axis=0)
    _u, sv, vt = np.linalg.svd(points - centre)
    if sv[0] < 1e-12:
        return None
    normal = vt[-1]
    return float(normal[0]), float(normal[1]), float(normal @ centre)


def line_residuals(line: Line, points: np.ndarray) -> np.ndarray:
    a, b, c = line
    return np.abs(points @ np.array([a, b]) - c)


def closed_form_line(points: np.ndarray) -> Line:
    """The same line from the closed-form 2x2 scatter-matrix eigenvector (smallest eigenvalue)."""
    centre = points.mean(axis=0)
    q = points - centre
    sxx, syy, sxy = q[:, 0] @ q[:, 0], q[:, 1] @ q[:, 1], q[:, 0] @ q[:, 1]
    # Angle of the line direction: tan(2 phi) = 2 sxy / (sxx - syy); the normal is perpendicular.
    phi = 0.5 * math.atan2(2 * sxy, sxx - syy)
    a, b = -math.sin(phi), math.cos(phi)
    return a, b, a * centre[0] + b * centre[1]


def same_line(l1: Line, l2: Line, tol: float) -> bool:
    s = 1.0 if l1[0] * l2[0] + l1[1] * l2[1] > 0 else -1.0
    return bool(np.allclose(np.array(l1), s * np.array(l2), atol=tol))


def line_data(
    rng: np.random.Generator, n: int, outlier_ratio: float, noise: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Points near the line y = 0.5 x + 1 and outliers at least 0.5 away from it; returns (points, is_inlier)."""
    x = rng.uniform(-5, 5, n)
    y = 0.5 * x + 1 + rng.uniform(-noise, noise, n)
    is_in = rng.uniform(size=n) >= outlier_ratio
    offset = rng.choice([-1.0, 1.0], n) * rng.uniform(0.5, 5.0, n) * math.hypot(1, 0.5)
    y = np.where(is_in, y, y + offset)
    return np.column_stack([x, y]), is_in


def run(points: np.ndarray, seed: int | np.random.Generator = 0, **kwargs: object) -> RansacResult[Line]:
    params: dict[str, object] = {"sample_size": 2, "threshold": 0.1, "min_consensus": 10, "rng": seed}
    params.update(kwargs)
    return ransac(points, fit_line, line_residuals, **params)  # type: ignore[arg-type]


def test_line_with_outliers_matches_closed_form() -> None:
    rng = np.random.default_rng(0)
    points, is_in = line_data(rng, 300, 0.4)
    res = run(points)
    assert res.success and res.reason == ""
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    assert res.model is not None
    # The final model is the refit on all inliers (errata 13): the closed-form line of the true inliers.
    assert same_line(res.model, closed_form_line(points[is_in]), 1e-12)
    assert same_line(
        res.model, (-0.5 / math.hypot(1, 0.5), 1 / math.hypot(1, 0.5), 1 / math.hypot(1, 0.5)), 0.01
    )
    assert res.num_inliers == is_in.sum() and res.inlier_ratio == pytest.approx(is_in.mean())
    r = line_residuals(res.model, points)
    assert res.cost == pytest.approx(np.sum(np.minimum(r**2, 0.01)), rel=1e-12)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), outliers=st.floats(0.0, 0.6))
def test_line_recovered_for_any_seed(seed: int, outliers: float) -> None:
    rng = np.random.default_rng(seed)
    points, is_in = line_data(rng, 120, outliers)
    if is_in.sum() < 20:
        return
    res = run(points, seed=seed, confidence=0.999)
    assert res.success
    np.testing.assert_array_equal(res.inlier_mask, is_in)


def test_iteration_formula_closed_form() -> None:
    # log(0.01) / log(1 - 0.25) = 16.008 -> 17
    assert ransac_iterations(0.5, 2, 0.99) == 17
    assert ransac_iterations(0.5, 4, 0.99) == math.ceil(math.log(0.01) / math.log(1 - 0.5**4))
    assert ransac_iterations(0.8, 3, 0.95) == math.ceil(math.log(0.05) / math.log(1 - 0.512))
    assert ransac_iterations(1.0, 5, 0.99) == 0
    assert ransac_iterations(0.0, 2, 0.99) == math.inf
    assert ransac_iterations(1e-200, 2, 0.99) == math.inf  # w^s underflows
    # More outliers or a larger sample need more iterations.
    assert ransac_iterations(0.3, 2, 0.99) > ransac_iterations(0.6, 2, 0.99)
    assert ransac_iterations(0.6, 5, 0.99) > ransac_iterations(0.6, 2, 0.99)
    assert ransac_iterations(0.6, 2, 0.999) > ransac_iterations(0.6, 2, 0.99)
    with pytest.raises(RansacError, match="confidence"):
        ransac_iterations(0.5, 2, 1.0)
    with pytest.raises(RansacError, match="inlier_ratio"):
        ransac_iterations(1.5, 2, 0.5)


class CountingFit:
    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, points: np.ndarray) -> Line | None:
        self.calls += 1
        return fit_line(points)


def test_adaptive_iterations() -> None:
    rng = np.random.default_rng(1)
    points, is_in = line_data(rng, 400, 0.5)
    fit = CountingFit()
    res = ransac(
        points,
        fit,
        line_residuals,
        sample_size=2,
        threshold=0.1,
        min_consensus=10,
        rng=3,
        max_iterations=10_000,
    )
    assert res.success
    # Stops at the N of the final inlier ratio (the best model's ratio can only have grown), far below
    # the cap; each iteration draws one sample (and fits it), plus the refits.
    assert res.num_iterations <= ransac_iterations(is_in.mean(), 2, 0.99)
    assert res.num_iterations < 10_000
    assert res.num_iterations <= fit.calls <= res.num_iterations + 10
    # No outliers: the first sample has every point, N = 0, one iteration.
    clean = points[is_in]
    res = run(clean, seed=5)
    assert res.num_iterations == 1 and res.inlier_mask.all()
    # The cap holds.
    res = run(points, seed=5, max_iterations=3)
    assert res.num_iterations <= 3


def test_deterministic_under_a_seed() -> None:
    rng = np.random.default_rng(2)
    points, _ = line_data(rng, 200, 0.5)
    a = run(points, seed=42)
    b = run(points, seed=42)
    assert a.model == b.model and a.num_iterations == b.num_iterations
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)
    c = run(points, seed=np.random.default_rng(42))
    assert c.model == a.model
    # Another seed draws other samples and reaches the same consensus.
    first_samples = set()
    for seed in range(10):
        drawn: list[bytes] = []

        def recording_fit(sample: np.ndarray, drawn: list[bytes] = drawn) -> Line | None:
            drawn.append(sample.tobytes())
            return fit_line(sample)

        r = ransac(
            points, recording_fit, line_residuals, sample_size=2, threshold=0.1, min_consensus=10, rng=seed
        )
        first_samples.add(drawn[0])
        np.testing.assert_array_equal(r.inlier_mask, a.inlier_mask)
    assert len(first_samples) == 10


def test_failure_is_a_result() -> None:
    rng = np.random.default_rng(3)
    noise = rng.uniform(-10, 10, (100, 2))
    res = run(noise, seed=0, min_consensus=50, max_iterations=200)
    assert not res.success and res.model is None
    assert not res.inlier_mask.any() and res.inlier_mask.shape == (100,)
    assert res.num_iterations == 200 and res.cost == math.inf
    assert "consensus of 50" in res.reason
    res = run(noise[:1], seed=0)
    assert not res.success and res.num_iterations == 0 and "sample size" in res.reason


def test_degenerate_samples_are_skipped() -> None:
    """Many duplicated points: samples of two equal points give no model and still count."""
    rng = np.random.default_rng(4)
    points, _ = line_data(rng, 60, 0.0)
    dup = np.vstack([np.repeat(points[:1], 200, axis=0), points[1:]])
    res = run(dup, seed=1, min_consensus=50)
    assert res.success and res.inlier_mask.all()


def test_invalid_parameters_raise() -> None:
    points = np.zeros((10, 2))
    for kwargs, match in (
        ({"sample_size": 0}, "sample_size"),
        ({"threshold": -1.0}, "threshold"),
        ({"threshold": math.nan}, "threshold"),
        ({"min_consensus": 0}, "min_consensus"),
        ({"confidence": 0.0}, "confidence"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"rng": None}, "rng"),
    ):
        with pytest.raises(RansacError, match=match):
            run(points, **kwargs)
    with pytest.raises(RansacError, match="one residual per datum"):
        ransac(
            np.arange(20.0).reshape(10, 2),
            fit_line,
            lambda m, d: np.zeros(3),
            sample_size=2,
            threshold=0.1,
            min_consensus=2,
            rng=0,
        )
