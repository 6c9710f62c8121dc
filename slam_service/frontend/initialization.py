"""Monocular two-view initialisation with ORB-SLAM's model selection (notes 7.2.1 RANSAC with errata
13, 7.3 triangulation, 6.2 refinement); its parameters are ``config.TwoViewConfig``.

Both an essential matrix (``geometry.essential.estimate_essential``) and a homography
(``cv2.findHomography``, RANSAC) are fitted to the matches; each is scored with ORB-SLAM's symmetric
transfer-error score (Mur-Artal et al. 2015, IV.A): for every match and each image the squared error
over sigma^2, chi2, adds ``T_H - chi2`` when chi2 <= T (T_H = 5.991, chi-square 95 % with 2 dof, for
both; T_F = 3.841, 1 dof, is the epipolar-distance inlier bound). With R_H = S_H / (S_H + S_F) over ``rh_threshold``
the homography explains the scene (planar or low parallax) and is decomposed
(``cv2.decomposeHomographyMat``, the solution keeping the most points, refused when the runner-up is
close: the twofold planar ambiguity); otherwise (R, t) comes from the essential matrix (cheirality in
the estimator: pycolmap's relative pose or OpenCV's recoverPose). The model's inliers are triangulated (DLT then Levenberg-Marquardt,
``geometry.triangulation.triangulate``); a two-view bundle adjustment (``refine_two_view``) refines the
pose and points, and the points are kept when they are in front of both cameras, see the pair with at
least ``min_parallax_deg`` and reproject within ``max_reprojection_px``.

Scale: a monocular map has no metric scale; it is fixed so that the median depth (z in frame 0) of the
kept points is 1, as ORB-SLAM's CreateInitialMapMonocular does. ``T_c1_c0`` maps frame-0 coordinates
to frame 1 (p_c1 = T_c1_c0 p_c0); the points are in frame 0.

All errors are measured on the camera's distortion-free pinhole image: pixels are undistorted with our
camera model first, so the thresholds stay in pixels and H / F are plain 3x3 matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.config import TwoViewConfig
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.essential import estimate_essential
from slam_service.geometry.lie import make_se3, so3_exp
from slam_service.geometry.triangulation import TriangulationStatus, triangulate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

CHI2_2DOF_95 = 5.991  # homography transfer error (2 dof) and the score offset of both models
CHI2_1DOF_95 = 3.841  # epipolar distance (1 dof)
MIN_MATCHES = 8


class InitializationError(ValueError):
    """Bad inputs of the two-view initialisation (the message names the field)."""


class InitStatus(Enum):
    """Outcome of :func:`initialize_two_view`; everything but OK is a failure with a ``reason``."""

    OK = "ok"
    TOO_FEW_MATCHES = "too_few_matches"
    MODEL_FAILED = "model_failed"  # neither RANSAC found a model / the selected one failed
    LOW_PARALLAX = "low_parallax"  # median parallax below the threshold (e.g. pure rotation)
    TOO_FEW_POINTS = "too_few_points"  # not enough triangulated points pass the checks
    AMBIGUOUS = "ambiguous"  # two homography decompositions explain the points about equally well


def essential_threshold(opt: TwoViewConfig) -> float:
    """The RANSAC inlier bound of E [px]: ``essential_threshold_px``, or the 95 % 1-dof bound."""
    t = opt.essential_threshold_px
    return opt.sigma_px * math.sqrt(CHI2_1DOF_95) if t is None else t


def homography_threshold(opt: TwoViewConfig) -> float:
    """The RANSAC inlier bound of H [px]: ``homography_threshold_px``, or the 95 % 2-dof bound."""
    t = opt.homography_threshold_px
    return opt.sigma_px * math.sqrt(CHI2_2DOF_95) if t is None else t


def reprojection_threshold(opt: TwoViewConfig) -> float:
    """The reprojection bound of a kept point [px]: ``max_reprojection_px``, or the 95 % 2-dof bound."""
    t = opt.max_reprojection_px
    return opt.sigma_px * math.sqrt(CHI2_2DOF_95) if t is None else t


@dataclass(frozen=True)
class InitResult:
    """A two-view map: T_c1_c0 (4, 4) with the scale of median depth 1, points (M, 3) in frame 0, the
    indices (M,) of the matches they come from, the selected model, R_H, and the median parallax [deg]
    of the model's inliers. On failure T_c1_c0 is None, points empty, and ``reason`` says why."""

    success: bool
    status: InitStatus
    reason: str
    T_c1_c0: FloatArray | None
    points: FloatArray
    indices: IntArray
    model: Literal["essential", "homography"] | None
    rh: float
    median_parallax_deg: float
    score_h: float
    score_f: float


# --- helpers -------------------------------------------------------------------------------------------


def _pixels(a: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InitializationError(f"{name} must have shape (n, 2), got {arr.shape}")
    return arr


def _pinhole_pixels(camera: CameraModel, uv: FloatArray) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Unit rays (n, 3), their pixels in the distortion-free pinhole image (n, 2), and validity."""
    rays, ok = camera.unproject(uv)
    with np.errstate(invalid="ignore", divide="ignore"):
        x = rays[:, :2] / rays[:, 2:]
    px = np.column_stack(
        [camera.fu * x[:, 0] + camera.skew * x[:, 1] + camera.cu, camera.fv * x[:, 1] + camera.cv]
    )
    ok = ok & np.all(np.isfinite(px), axis=1) & (rays[:, 2] > 0.0)
    return rays, px, np.asarray(ok, dtype=np.bool_)


def _h(x: FloatArray) -> FloatArray:
    return np.column_stack([x, np.ones(len(x))])


def homography_score(H: FloatArray, x0: FloatArray, x1: FloatArray, sigma: float) -> tuple[float, BoolArray]:
    """ORB-SLAM's CheckHomography: symmetric transfer errors of H (x1 ~ H x0) on pinhole pixels;
    score = sum over both images of (5.991 - chi2) where chi2 <= 5.991; inliers pass in both."""
    inv_s2 = 1.0 / sigma**2
    with np.errstate(divide="ignore", invalid="ignore"):
        p1 = _h(x0) @ H.T
        e1 = np.sum((x1 - p1[:, :2] / p1[:, 2:]) ** 2, axis=1) * inv_s2
        p0 = _h(x1) @ np.linalg.inv(H).T
        e0 = np.sum((x0 - p0[:, :2] / p0[:, 2:]) ** 2, axis=1) * inv_s2
    e0 = np.where(np.isfinite(e0), e0, np.inf)
    e1 = np.where(np.isfinite(e1), e1, np.inf)
    in0, in1 = e0 <= CHI2_2DOF_95, e1 <= CHI2_2DOF_95
    score = float(
        np.sum(np.where(in0, CHI2_2DOF_95 - e0, 0.0)) + np.sum(np.where(in1, CHI2_2DOF_95 - e1, 0.0))
    )
    return score, np.asarray(in0 & in1, dtype=np.bool_)


def fundamental_score(F: FloatArray, x0: FloatArray, x1: FloatArray, sigma: float) -> tuple[float, BoolArray]:
    """ORB-SLAM's CheckFundamental: squared distances to the epipolar lines of F (x1^T F x0 = 0) in
    both images; inlier bound 3.841 (1 dof), score offset 5.991 (so S_F and S_H compare)."""
    inv_s2 = 1.0 / sigma**2
    h0, h1 = _h(x0), _h(x1)
    l1 = h0 @ F.T  # epipolar lines in image 1
    l0 = h1 @ F  # ... and in image 0
    num = np.sum(h1 * l1, axis=1) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = num / (l1[:, 0] ** 2 + l1[:, 1] ** 2) * inv_s2
        e0 = num / (l0[:, 0] ** 2 + l0[:, 1] ** 2) * inv_s2
    e0 = np.where(np.isfinite(e0), e0, np.inf)
    e1 = np.where(np.isfinite(e1), e1, np.inf)
    in0, in1 = e0 <= CHI2_1DOF_95, e1 <= CHI2_1DOF_95
    score = float(
        np.sum(np.where(in0, CHI2_2DOF_95 - e0, 0.0)) + np.sum(np.where(in1, CHI2_2DOF_95 - e1, 0.0))
    )
    return score, np.asarray(in0 & in1, dtype=np.bool_)


def _skew(t: FloatArray) -> FloatArray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def median_ray_angle_deg(uv0: ArrayLike, uv1: ArrayLike, camera: CameraModel) -> float:
    """Median angle [deg] between the unit rays of matched pixels, without rotation compensation
    (a rotation alone also makes it grow: a cheap gate, not a parallax measurement)."""
    p0, p1 = _pixels(uv0, "uv0"), _pixels(uv1, "uv1")
    if p0.shape != p1.shape:
        raise InitializationError(f"uv0 {p0.shape} and uv1 {p1.shape} must have the same shape")
    r0, ok0 = camera.unproject(p0)
    r1, ok1 = camera.unproject(p1)
    ok = ok0 & ok1
    if not ok.any():
        return 0.0
    ang = np.arctan2(np.linalg.norm(np.cross(r0[ok], r1[ok]), axis=1), np.sum(r0[ok] * r1[ok], axis=1))
    return float(np.degrees(np.median(ang)))


def parallax_ok(
    uv0: ArrayLike,
    uv1: ArrayLike,
    camera: CameraModel,
    *,
    min_angle_deg: float = 1.0,
    min_displacement_px: float = 0.0,
    min_matches: int = 50,
) -> bool:
    """Pair selection for the tracker: at least ``min_matches`` matches whose median ray angle reaches
    ``min_angle_deg`` and median pixel displacement reaches ``min_displacement_px``."""
    p0, p1 = _pixels(uv0, "uv0"), _pixels(uv1, "uv1")
    if p0.shape != p1.shape:
        raise InitializationError(f"uv0 {p0.shape} and uv1 {p1.shape} must have the same shape")
    if p0.shape[0] < max(1, min_matches):
        return False
    displacement = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
    return displacement >= min_displacement_px and median_ray_angle_deg(p0, p1, camera) >= min_angle_deg


# --- reconstruction ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Reconstruction:
    R: FloatArray
    t: FloatArray
    points: FloatArray  # (k, 3) frame 0, for the candidates
    good: BoolArray  # (k,)
    status: NDArray[np.int8]  # (k,) TriangulationStatus codes
    parallax_deg: FloatArray  # (k,)
    candidates: IntArray  # indices into the matches


def _unit(t: FloatArray) -> FloatArray:
    """t / |t| (the homography's t is t / d, d the plane's distance); zero stays zero (pure rotation)."""
    n = float(np.linalg.norm(t))
    return t / n if n > 1e-12 else np.zeros(3)


def _reconstruct(
    camera: CameraModel,
    uv0: FloatArray,
    uv1: FloatArray,
    R: FloatArray,
    t: FloatArray,
    cand: IntArray,
    opt: TwoViewConfig,
) -> _Reconstruction:
    """Triangulate candidate matches with T_c0 = I, T_c1 = [R | t] and classify them."""
    views = np.stack([np.eye(4), make_se3(R, t, tol=1e-6)])
    pixels = np.stack([uv0[cand], uv1[cand]], axis=1)  # (k, 2 views, 2)
    with np.errstate(invalid="ignore", over="ignore"):  # inf costs of points behind a camera
        res = triangulate(
            camera,
            views,
            pixels,
            min_parallax_rad=math.radians(opt.min_parallax_deg),
            max_reprojection_error_px=reprojection_threshold(opt),
        )
    good = res.status == TriangulationStatus.OK
    return _Reconstruction(
        R, t, res.points, np.asarray(good, np.bool_), res.status, np.degrees(res.parallax), cand
    )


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
    z0, z1 = _pixels(uv0, "uv0"), _pixels(uv1, "uv1")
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


@dataclass(frozen=True)
class _Scores:
    rh: float = math.nan
    score_h: float = math.nan
    score_f: float = math.nan


def _fail(
    status: InitStatus,
    reason: str,
    scores: _Scores | None = None,
    model: Literal["essential", "homography"] | None = None,
    parallax: float = math.nan,
) -> InitResult:
    sc = scores or _Scores()
    return InitResult(
        success=False,
        status=status,
        reason=reason,
        T_c1_c0=None,
        points=np.zeros((0, 3)),
        indices=np.zeros(0, np.int64),
        model=model,
        rh=sc.rh,
        median_parallax_deg=parallax,
        score_h=sc.score_h,
        score_f=sc.score_f,
    )


def initialize_two_view(
    uv0: ArrayLike,
    uv1: ArrayLike,
    camera: CameraModel,
    options: TwoViewConfig | None = None,
    *,
    seed: int = 0,
) -> InitResult:
    """Two-view map from matched pixels uv0[i] <-> uv1[i] of one camera (module docstring): model
    selection H vs E by R_H, pose, triangulation and checks, scale fixed to median depth 1. ``seed``
    seeds both RANSACs."""
    opt = options or TwoViewConfig()
    p0, p1 = _pixels(uv0, "uv0"), _pixels(uv1, "uv1")
    if p0.shape != p1.shape:
        raise InitializationError(f"uv0 {p0.shape} and uv1 {p1.shape} must have the same shape")
    _r0, x0, ok0 = _pinhole_pixels(camera, p0)
    _r1, x1, ok1 = _pinhole_pixels(camera, p1)
    usable = np.flatnonzero(ok0 & ok1)
    if usable.size < max(MIN_MATCHES, opt.min_points):
        return _fail(
            InitStatus.TOO_FEW_MATCHES,
            f"{usable.size} usable matches; initialisation needs at least {max(MIN_MATCHES, opt.min_points)}",
        )
    K = camera.K
    # Essential matrix (5-point RANSAC, cheirality, refit on inliers) and its F on pinhole pixels.
    ess = estimate_essential(
        p0[usable],
        p1[usable],
        camera,
        method=opt.method,
        threshold_px=essential_threshold(opt),
        confidence=opt.confidence,
        max_iterations=opt.max_iterations,
        seed=seed,
    )
    score_f = 0.0
    F: FloatArray | None = None
    if ess.success and ess.E is not None:
        Kinv = np.linalg.inv(K)
        F = Kinv.T @ ess.E @ Kinv
        score_f, _in_f = fundamental_score(F, x0[usable], x1[usable], opt.sigma_px)
    # Homography (4-point RANSAC, OpenCV refines it on the inliers).
    cv2.setRNGSeed(seed)  # findHomography samples with OpenCV's global RNG
    H_cv, _mask = cv2.findHomography(
        x0[usable].reshape(-1, 1, 2),
        x1[usable].reshape(-1, 1, 2),
        cv2.RANSAC,
        homography_threshold(opt),
        maxIters=opt.max_iterations,
        confidence=opt.confidence,
    )
    score_h = 0.0
    in_h = np.zeros(usable.size, bool)
    H: FloatArray | None = None
    if H_cv is not None and np.all(np.isfinite(H_cv)) and abs(np.linalg.det(H_cv)) > 1e-12:
        H = np.asarray(H_cv, np.float64)
        score_h, in_h = homography_score(H, x0[usable], x1[usable], opt.sigma_px)
    if F is None and H is None:
        return _fail(
            InitStatus.MODEL_FAILED, f"neither the essential matrix ({ess.reason}) nor a homography was found"
        )
    total = score_h + score_f
    rh = score_h / total if total > 0.0 else (1.0 if F is None else 0.0)
    scores = _Scores(rh, score_h, score_f)
    if (rh > opt.rh_threshold and H is not None) or F is None:
        assert H is not None
        model: Literal["essential", "homography"] = "homography"
        cand = usable[in_h]
        if cand.size < opt.min_points:
            return _fail(
                InitStatus.TOO_FEW_POINTS,
                f"the homography has {cand.size} inliers < {opt.min_points}",
                scores,
                model,
            )
        n_sol, Rs, ts, _ns = cv2.decomposeHomographyMat(H, K)
        recs = [
            _reconstruct(
                camera,
                p0,
                p1,
                np.asarray(Rs[k], np.float64),
                _unit(np.asarray(ts[k], np.float64).reshape(3)),
                cand,
                opt,
            )
            for k in range(int(n_sol))
        ]
        order = sorted(range(len(recs)), key=lambda k: -int(np.count_nonzero(recs[k].good)))
        best = recs[order[0]]
        n_best = int(np.count_nonzero(best.good))
        n_second = int(np.count_nonzero(recs[order[1]].good)) if len(recs) > 1 else 0
        parallax = _median_parallax(best)
        if parallax < opt.min_median_parallax_deg:
            return _low_parallax(parallax, opt, model, scores)
        if n_best > 0 and n_second >= opt.ambiguity_ratio * n_best:
            return _fail(
                InitStatus.AMBIGUOUS,
                f"two homography decompositions keep {n_best} and {n_second} points "
                f"(runner-up >= {opt.ambiguity_ratio} x best)",
                scores,
                model,
                parallax,
            )
        rec = best
    else:
        model = "essential"
        assert ess.R is not None and ess.t is not None
        cand = usable[ess.inlier_mask]
        if cand.size < opt.min_points:
            return _fail(
                InitStatus.TOO_FEW_POINTS,
                f"the essential matrix has {cand.size} inliers < {opt.min_points}",
                scores,
                model,
            )
        rec = _reconstruct(camera, p0, p1, ess.R, ess.t, cand, opt)
        parallax = _median_parallax(rec)
        if parallax < opt.min_median_parallax_deg:
            return _low_parallax(parallax, opt, model, scores)
    if opt.refine and np.count_nonzero(rec.good) >= opt.min_points:
        # Two-view bundle adjustment of the pose and the good points, then re-triangulate and re-check
        # all candidates under the refined pose.
        sel = rec.candidates[rec.good]
        R_ba, t_ba = refine_two_view(camera, p0[sel], p1[sel], rec.R, rec.t, rec.points[rec.good], opt)
        rec = _reconstruct(camera, p0, p1, R_ba, t_ba, rec.candidates, opt)
        parallax = _median_parallax(rec)
    n_good = int(np.count_nonzero(rec.good))
    if n_good < opt.min_points:
        return _fail(
            InitStatus.TOO_FEW_POINTS,
            f"{n_good} triangulated points pass the parallax / cheirality / reprojection checks "
            f"< {opt.min_points}",
            scores,
            model,
            parallax,
        )
    points = rec.points[rec.good]
    # Scale: median depth in frame 0 becomes 1 (monocular scale is arbitrary; ORB-SLAM's convention).
    scale = 1.0 / float(np.median(points[:, 2]))
    T = make_se3(rec.R, rec.t * scale, tol=1e-6)
    return InitResult(
        success=True,
        status=InitStatus.OK,
        reason="",
        T_c1_c0=T,
        points=points * scale,
        indices=rec.candidates[rec.good].astype(np.int64),
        model=model,
        rh=rh,
        median_parallax_deg=parallax,
        score_h=score_h,
        score_f=score_f,
    )


def _median_parallax(rec: _Reconstruction) -> float:
    """Median parallax [deg] of the candidates that triangulate in front of both cameras, whatever their
    parallax or error (0 if none)."""
    usable = np.isfinite(rec.parallax_deg) & np.all(np.isfinite(rec.points), axis=1)
    front = usable & (rec.status != TriangulationStatus.ILL_CONDITIONED)
    front &= rec.status != TriangulationStatus.BEHIND_CAMERA
    if not front.any():
        return 0.0
    return float(np.median(rec.parallax_deg[front]))


def _low_parallax(
    parallax: float, opt: TwoViewConfig, model: Literal["essential", "homography"], scores: _Scores
) -> InitResult:
    return _fail(
        InitStatus.LOW_PARALLAX,
        f"median parallax {parallax:.3g} deg < {opt.min_median_parallax_deg} deg (too little translation "
        "for the depth of the scene, e.g. a pure rotation)",
        scores,
        model,
        parallax,
    )
