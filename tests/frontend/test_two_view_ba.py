"""Two-view bundle adjustment (frontend/two_view_ba.py) against scipy's least_squares on the plain
reprojection cost, and back to the truth on noise-free data."""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from slam_service.config import TwoViewConfig
from slam_service.frontend.two_view_ba import refine_two_view
from slam_service.geometry.lie import so3_exp, so3_log
from tests.frontend.scenes import TWO_VIEW_CAM as CAM
from tests.frontend.scenes import two_view_matches


def test_two_view_bundle_adjustment_matches_scipy() -> None:
    """Same minimum as scipy's least_squares on the plain (non-robust) reprojection cost."""
    uv0, uv1, T, X, _bad = two_view_matches(10, planar=False, noise=1.0, outliers=0.0, n=30)
    s = float(np.linalg.norm(T[:3, 3]))
    R0 = so3_exp(np.array([0.01, -0.01, 0.005])) @ T[:3, :3]
    t0 = T[:3, 3] / s + np.array([0.05, 0.02, -0.03])
    X0 = X / s * 1.03
    opt = TwoViewConfig(refine_iterations=100, huber_px=1e9)
    R, t = refine_two_view(CAM, uv0, uv1, R0, t0, X0, opt)

    def residuals(p: np.ndarray) -> np.ndarray:
        Rp = so3_exp(p[:3]) @ T[:3, :3]
        tp = p[3:6] / np.linalg.norm(p[3:6])
        P = p[6:].reshape(-1, 3)
        a, _ = CAM.project(P)
        b, _ = CAM.project(P @ Rp.T + tp)
        return np.concatenate([(a - uv0).ravel(), (b - uv1).ravel()])

    p0 = np.concatenate([so3_log(R0 @ T[:3, :3].T), t0, X0.ravel()])
    ref = least_squares(residuals, p0, method="lm", xtol=1e-14, ftol=1e-14, gtol=1e-14)
    R_ref = so3_exp(ref.x[:3]) @ T[:3, :3]
    t_ref = ref.x[3:6] / np.linalg.norm(ref.x[3:6])
    assert np.linalg.norm(so3_log(R @ R_ref.T)) < 1e-6
    np.testing.assert_allclose(t, t_ref, atol=1e-6)
    # And from the noise-free truth's neighbourhood on noise-free data it returns the truth.
    uv0, uv1, T, X, _bad = two_view_matches(11, planar=False, noise=0.0, outliers=0.0, n=30)
    s = float(np.linalg.norm(T[:3, 3]))
    R, t = refine_two_view(CAM, uv0, uv1, R0, t0, X / s * 1.03, opt)
    assert np.linalg.norm(so3_log(R @ T[:3, :3].T)) < 1e-9
    np.testing.assert_allclose(t, T[:3, 3] / s, atol=1e-9)
