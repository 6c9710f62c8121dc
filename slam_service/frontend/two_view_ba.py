"""Two-view bundle adjustment of the monocular initialisation (notes 6.2 Levenberg-Marquardt with
errata 9 and 10): the pose and the points of two views refined on their pixel reprojection errors with a
Huber kernel, the points eliminated by the Schur complement. ``frontend/initialization.py`` runs it on
the selected model's points.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.config import TwoViewConfig
from slam_service.frontend.two_view_scores import InitializationError, as_pixels, reprojection_threshold
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import so3_exp

FloatArray = NDArray[np.float64]


def _pose_jacobian_basis(t: FloatArray) -> tuple[FloatArray, FloatArray]:
    """An orthonormal basis (b1, b2) of the tangent plane of the unit sphere at t."""
    _u, _s, vt = np.linalg.svd(t[None, :])
    return vt[1], vt[2]


def _ba_residuals(
    camera: CameraModel, z0: FloatArray, z1: FloatArray, R: FloatArray, t: FloatArray, X: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """r = z - h (n, 2, 2 views), dh/dp_c of both views (n, 2, 2, 3), X1 = R X + t, and costs."""
    h0, J0 = camera.project_jacobian(X)
    X1 = X @ R.T + t
    h1, J1 = camera.project_jacobian(X1)
    r = np.stack([z0 - h0, z1 - h1], axis=1)
    J = np.stack([J0, J1], axis=1)
    return r, J, X1, h0, h1


def _huber_weights(r: FloatArray, k: float) -> FloatArray:
    """Huber weights (n, 2) of the per-view residual norms (IRLS)."""
    norm = np.linalg.norm(r, axis=-1)
    return np.where(norm <= k, 1.0, k / np.maximum(norm, k))


def _robust_cost(r: FloatArray, k: float) -> float:
    """The Huber cost of the per-view residuals (inf when it overflows)."""
    norm = np.linalg.norm(r, axis=-1)
    rho = np.where(norm <= k, 0.5 * norm**2, k * norm - 0.5 * k * k)
    total = float(np.sum(rho))
    return total if math.isfinite(total) else math.inf


def refine_two_view(
    camera: CameraModel,
    uv0: ArrayLike,
    uv1: ArrayLike,
    R_c1_c0: ArrayLike,
    t_c1_c0: ArrayLike,
    points: ArrayLike,
    options: TwoViewConfig | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Two-view bundle adjustment (notes 6.2, Levenberg-Marquardt with errata 9 and 10) of the pose
    p_c1 = R p_c0 + t and the points (n, 3) in frame 0 on the pixel reprojection errors of both views
    (Huber kernel, IRLS). Gauge: frame 0 fixed and |t| = 1 (R <- exp(w) R, t <- normalise(t + a b1 +
    b b2): 5 pose dof). The points are eliminated by the Schur complement (3 x 3 blocks), so a step
    costs O(n). Returns the refined (R, t / |t|)."""
    opt = options or TwoViewConfig()
    z0, z1 = as_pixels(uv0, "uv0"), as_pixels(uv1, "uv1")
    X = np.asarray(points, dtype=np.float64).copy()
    R: FloatArray = np.asarray(R_c1_c0, dtype=np.float64).copy()
    t: FloatArray = np.asarray(t_c1_c0, dtype=np.float64).reshape(3).copy()
    if X.shape != (z0.shape[0], 3) or z1.shape != z0.shape:
        raise InitializationError(
            f"refine_two_view: uv0 {z0.shape}, uv1 {z1.shape}, points {X.shape} disagree"
        )
    t = t / np.linalg.norm(t)
    k = reprojection_threshold(opt) if opt.huber_px is None else opt.huber_px
    r, J, X1, _h0, _h1 = _ba_residuals(camera, z0, z1, R, t, X)
    cost = _robust_cost(r, k)
    if not math.isfinite(cost):
        return R, t
    mu = 1e-4  # Marquardt's scaling: the damping is mu diag(H), so mu is dimensionless
    eye3 = np.eye(3)
    for _ in range(opt.refine_iterations):
        w = _huber_weights(r, k)  # (n, 2)
        b1, b2 = _pose_jacobian_basis(t)
        # dh1/d(pose) = J1 [-[X1 - t]x, b1, b2] (left perturbation of R acts on R X = X1 - t).
        RX = X1 - t
        skew = np.zeros((len(X), 3, 3))
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -RX[:, 2], RX[:, 1], -RX[:, 0]
        skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = RX[:, 2], -RX[:, 1], RX[:, 0]
        dpose = np.concatenate([-skew, np.broadcast_to(np.stack([b1, b2], axis=1), (len(X), 3, 2))], axis=2)
        A = J[:, 1] @ dpose  # (n, 2, 5) view 1 only (view 0 does not depend on the pose)
        B0, B1 = J[:, 0], J[:, 1] @ R  # (n, 2, 3)
        w0, w1 = w[:, 0, None, None], w[:, 1, None, None]
        Hpp = np.einsum("nki,nkj->ij", w1 * A, A)
        HpX = np.einsum("nki,nkj->nij", w1 * A, B1)  # (n, 5, 3)
        HXX = np.einsum("nki,nkj->nij", w0 * B0, B0) + np.einsum("nki,nkj->nij", w1 * B1, B1)
        gp = np.einsum("nki,nk->i", w1 * A, r[:, 1])
        gX = np.einsum("nki,nk->ni", w0 * B0, r[:, 0]) + np.einsum("nki,nk->ni", w1 * B1, r[:, 1])
        improved = False
        for _attempt in range(10):
            Hpp_d = Hpp + mu * np.diag(np.diag(Hpp) + 1e-12)
            HXX_d = HXX + mu * (np.einsum("nii->ni", HXX)[:, :, None] * eye3 + 1e-12 * eye3)
            HXX_inv = np.linalg.inv(HXX_d)
            W = HpX @ HXX_inv  # (n, 5, 3)
            S = Hpp_d - np.einsum("nij,nkj->ik", W, HpX)
            b = gp - np.einsum("nij,nj->i", W, gX)
            try:
                dp = np.linalg.solve(S, b)
            except np.linalg.LinAlgError:
                mu *= 10.0
                continue
            dX = np.einsum("nij,nj->ni", HXX_inv, gX - np.einsum("nji,j->ni", HpX, dp))
            R_new = so3_exp(dp[:3]) @ R
            t_new = t + dp[3] * b1 + dp[4] * b2
            t_new = t_new / np.linalg.norm(t_new)
            X_new = X + dX
            r_new, J_new, X1_new, _a, _b = _ba_residuals(camera, z0, z1, R_new, t_new, X_new)
            cost_new = _robust_cost(r_new, k)
            if cost_new < cost:
                converged = cost - cost_new <= 1e-10 * cost
                R, t, X, r, J, X1, cost = R_new, t_new, X_new, r_new, J_new, X1_new, cost_new
                mu /= 3.0  # errata 10: a successful step shrinks mu ...
                improved = True
                break
            mu *= 2.0  # ... a failed one grows it
        if not improved or converged:
            break
    return R, t
