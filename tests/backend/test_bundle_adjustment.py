"""Global bundle adjustment against scipy's least_squares on the same problem, and its error handling."""

from __future__ import annotations

import functools
from dataclasses import replace

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.optimize import least_squares

from slam_service.backend.bundle_adjustment import (
    BundleAdjustmentError,
    MapProblem,
    build_graph,
    bundle_adjust,
)
from slam_service.backend.factors import FactorBuilder
from slam_service.config import BackendConfig, BundleAdjustmentConfig
from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.geometry.lie import se3_exp, se3_inverse, transform_points
from slam_service.messages import Rig

FloatArray = NDArray[np.float64]

MONO = Rig(
    "mono", CameraModel(640, 480, 450.0, 450.0, 319.5, 239.5, distortion=RadTan(-0.25, 0.07, 0.0008, -0.0005))
)
STEREO = Rig("stereo", CameraModel(640, 480, 450.0, 450.0, 319.5, 239.5), baseline=0.12)


def problem(
    rig: Rig, n_kf: int = 4, n_pts: int = 40, seed: int = 0, sigma: float = 0.7, outliers: int = 0
) -> tuple[MapProblem, FloatArray, FloatArray]:
    """A small BA problem (noisy initial values) with its truth (T_true, P_true)."""
    rng = np.random.default_rng(seed)
    T_true = np.array([se3_exp(np.array([0.0, 0.05 * k, 0.0, 0.3 * k, 0.0, 0.1 * k])) for k in range(n_kf)])
    z = rng.uniform(3.0, 7.0, n_pts)
    P_true = np.column_stack([rng.uniform(-0.4, 0.4, n_pts) * z + 0.4, rng.uniform(-0.3, 0.3, n_pts) * z, z])
    cam = rig.camera
    kf, lm, uv, ur = [], [], [], []
    for k in range(n_kf):
        p_c = transform_points(se3_inverse(T_true[k]), P_true)
        px, _ = cam.project(p_c)
        assert np.isfinite(px).all()  # in front (some fall a little outside the image: no matter here)
        kf += [k] * n_pts
        lm += list(range(n_pts))
        uv.append(px + rng.normal(0, sigma, px.shape))
        if rig.kind == "stereo":
            ur.append(px[:, 0] - rig.camera.fu * rig.baseline / p_c[:, 2] + rng.normal(0, sigma, n_pts))
        else:
            ur.append(np.full(n_pts, np.nan))
    uv_a, ur_a = np.concatenate(uv), np.concatenate(ur)
    bad = rng.choice(uv_a.shape[0], size=outliers, replace=False)
    uv_a[bad] += rng.choice([-1.0, 1.0], size=(outliers, 2)) * rng.uniform(15, 40, (outliers, 2))
    T0 = T_true.copy()
    for k in range(1, n_kf):
        T0[k] = T_true[k] @ se3_exp(rng.normal(0, [0.01] * 3 + [0.03] * 3))
    P0 = P_true + rng.normal(0, 0.1, P_true.shape)
    gauge = np.array([1e-4] * 6)
    mono = rig.kind == "mono"
    d01 = float(np.linalg.norm(T_true[1, :3, 3] - T_true[0, :3, 3]))
    p = MapProblem(
        kf_ids=np.arange(n_kf, dtype=np.int64) * 7,  # ids need not be 0..n-1
        T_w_c=T0,
        landmark_ids=np.arange(n_pts, dtype=np.int64) + 1000,
        landmark_p_w=P0,
        obs_kf_ids=np.array(kf, dtype=np.int64) * 7,
        obs_landmark_ids=np.array(lm, dtype=np.int64) + 1000,
        obs_uv=uv_a,
        obs_u_right=ur_a,
        prior_kf_ids=np.array([0], dtype=np.int64),
        prior_T_w_c=T_true[:1],
        prior_sigmas=gauge[None],
        range_kf_ids=np.array([[0, 7]] if mono else np.zeros((0, 2)), dtype=np.int64),
        range_m=np.array([d01] if mono else [], dtype=np.float64),
        range_sigma=np.array([1e-4] if mono else [], dtype=np.float64),
        landmark_prior_ids=np.zeros(0, dtype=np.int64),
        landmark_prior_p_w=np.zeros((0, 3)),
        landmark_prior_sigma=np.zeros(0),
    )
    return p, T_true, P_true


def scipy_ba(p: MapProblem, rig: Rig, sigma: float) -> tuple[float, FloatArray, FloatArray]:
    """The same least squares with scipy (first pose fixed at its prior, plain squares): cost, T, P."""
    cam = rig.camera
    K, n = p.kf_ids.size, p.landmark_ids.size
    ki = np.searchsorted(p.kf_ids, p.obs_kf_ids)
    li = np.searchsorted(p.landmark_ids, p.obs_landmark_ids)
    stereo = np.isfinite(p.obs_u_right)

    def unpack(x: FloatArray) -> tuple[FloatArray, FloatArray]:
        T = p.T_w_c.copy()
        T[0] = p.prior_T_w_c[0]
        for k in range(1, K):
            T[k] = p.T_w_c[k] @ se3_exp(x[6 * (k - 1) : 6 * k])
        return T, x[6 * (K - 1) :].reshape(n, 3)

    def residuals(x: FloatArray) -> FloatArray:
        T, P = unpack(x)
        R, t = T[ki, :3, :3], T[ki, :3, 3]
        p_c = np.einsum("nji,nj->ni", R, P[li] - t)
        px, _ = cam.project(p_c)
        r = [((px - p.obs_uv) / sigma).ravel()]
        if rig.kind == "stereo":
            ur_hat = px[:, 0] - rig.camera.fu * rig.baseline / p_c[:, 2]
            r.append(np.where(stereo, (ur_hat - np.nan_to_num(p.obs_u_right)) / sigma, 0.0))
        for (a, b), d, s in zip(p.range_kf_ids, p.range_m, p.range_sigma, strict=True):
            ia, ib = np.searchsorted(p.kf_ids, [a, b])
            r.append(np.array([(np.linalg.norm(T[ia, :3, 3] - T[ib, :3, 3]) - d) / s]))
        return np.concatenate(r)

    x0 = np.concatenate([np.zeros(6 * (K - 1)), p.landmark_p_w.ravel()])
    sol = least_squares(residuals, x0, method="trf", x_scale="jac", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    T, P = unpack(sol.x)
    return float(sol.cost), T, P


@functools.cache
def scipy_solution(rig: Rig) -> tuple[float, FloatArray, FloatArray]:
    return scipy_ba(problem(rig, n_kf=3, n_pts=15)[0], rig, 0.7)


@pytest.mark.parametrize("rig", [MONO, STEREO], ids=["mono-radtan", "stereo"])
@pytest.mark.parametrize("method", ["lm", "gn", "dogleg"])
def test_bundle_adjustment_reaches_scipys_optimum(rig: Rig, method: str) -> None:
    p, T_true, _ = problem(rig, n_kf=3, n_pts=15)
    cost, T, P = scipy_solution(rig)
    config = BackendConfig(
        robust_kernel="none",
        pixel_sigma=0.7,
        bundle_adjustment=BundleAdjustmentConfig(
            method=method, relative_error_tol=1e-10, absolute_error_tol=0.0
        ),
    )
    result = bundle_adjust(p, rig, config)
    assert result.status == "ok" and result.method == method and result.iterations > 0
    assert result.cost_before > 10 * result.cost_after
    # gtsam's error is scipy's cost (0.5 sum r^2); its gauge prior starts at its mean and stays there
    # (measured: costs agree to 1e-12, poses to 1e-7, points to 5e-6).
    assert result.cost_after == pytest.approx(cost, rel=1e-9)
    np.testing.assert_allclose(result.T_w_c, T, atol=1e-6)
    np.testing.assert_allclose(result.landmark_p_w, P, atol=2e-5)
    assert result.rms_px_after < result.rms_px_before
    assert result.rms_px_after == pytest.approx(
        np.sqrt(2 * cost / (p.obs_uv.size + np.isfinite(p.obs_u_right).sum())) * 0.7, rel=1e-3
    )
    np.testing.assert_allclose(result.T_w_c[:, :3, 3], T_true[:, :3, 3], atol=0.05)


def test_the_graph_has_every_factor_of_the_problem() -> None:
    p, _, _ = problem(MONO)
    p = replace(
        p,
        prior_kf_ids=np.array([0, 14]),
        prior_T_w_c=p.T_w_c[[0, 2]],
        prior_sigmas=np.array([[1e-4] * 6, [0.3, 0.3, 0.3, 1.0, 1.0, 1.0]]),
        landmark_prior_ids=np.array([1000, 1001]),
        landmark_prior_p_w=p.landmark_p_w[:2],
        landmark_prior_sigma=np.array([4.0, 5.0]),
    )
    graph, values = build_graph(p, FactorBuilder(MONO, BackendConfig()))
    assert graph.size() == 2 + 1 + 2 + p.obs_kf_ids.size
    assert values.size() == p.kf_ids.size + p.landmark_ids.size


def test_robust_kernels_resist_outliers() -> None:
    p, _, P_true = problem(STEREO, n_pts=60, outliers=12, seed=1)
    errs = {}
    for kernel in ("none", "huber", "cauchy"):
        r = bundle_adjust(p, STEREO, BackendConfig(robust_kernel=kernel, pixel_sigma=0.7))
        errs[kernel] = np.median(np.linalg.norm(r.landmark_p_w - P_true, axis=1))
    assert errs["huber"] < errs["none"] and errs["cauchy"] < errs["none"]


def test_gauss_newton_failure_falls_back_to_lm() -> None:
    # A mono landmark seen by one keyframe has a free depth: GN's normal equations are singular and gtsam
    # raises IndeterminantLinearSystem (a RuntimeError); LM's damping solves the rest.
    p, _, _ = problem(MONO)
    keep = ~((p.obs_landmark_ids == 1000) & (p.obs_kf_ids != 0))
    p1 = replace(
        p,
        obs_kf_ids=p.obs_kf_ids[keep],
        obs_landmark_ids=p.obs_landmark_ids[keep],
        obs_uv=p.obs_uv[keep],
        obs_u_right=p.obs_u_right[keep],
    )
    r = bundle_adjust(p1, MONO, BackendConfig(bundle_adjustment=BundleAdjustmentConfig(method="gn")))
    assert r.status.startswith("gn raised") and r.status.endswith("fell back to lm")
    assert r.method == "lm" and r.cost_after < r.cost_before
    assert np.all(np.isfinite(r.T_w_c))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (lambda p: replace(p, T_w_c=p.T_w_c[:-1]), "T_w_c must have shape"),
        (lambda p: replace(p, obs_uv=p.obs_uv[:, :1]), "obs_uv must have shape"),
        (lambda p: replace(p, obs_kf_ids=p.obs_kf_ids + 1), "obs_kf_ids refers to unknown"),
        (lambda p: replace(p, obs_landmark_ids=p.obs_landmark_ids - 1), "obs_landmark_ids refers to unknown"),
        (lambda p: replace(p, kf_ids=np.zeros_like(p.kf_ids)), "kf_ids has duplicates"),
        (lambda p: replace(p, landmark_p_w=p.landmark_p_w * np.nan), "landmark_p_w has non-finite"),
        (lambda p: replace(p, prior_sigmas=-p.prior_sigmas), "prior_sigmas must be > 0"),
        (lambda p: replace(p, obs_u_right=np.full_like(p.obs_u_right, np.inf)), "finite or NaN"),
    ],
)
def test_malformed_problems_are_rejected(change: object, match: str) -> None:
    p, _, _ = problem(MONO, n_kf=3, n_pts=10)
    with pytest.raises(BundleAdjustmentError, match=match):
        bundle_adjust(change(p), MONO, BackendConfig())  # type: ignore[operator]
    assert issubclass(BundleAdjustmentError, ValueError)
