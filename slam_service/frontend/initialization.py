"""Monocular two-view initialisation with ORB-SLAM's model selection (notes 7.2.1 RANSAC with errata
13, 7.3 triangulation, 6.2 refinement); its parameters are ``config.TwoViewConfig``, its scores and
thresholds are ``frontend/two_view_scores.py``, its bundle adjustment ``frontend/two_view_ba.py``.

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
from slam_service.frontend.two_view_ba import refine_two_view
from slam_service.frontend.two_view_scores import (
    InitializationError,
    as_pixels,
    essential_threshold,
    fundamental_score,
    homography_score,
    homography_threshold,
    reprojection_threshold,
)
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.essential import estimate_essential
from slam_service.geometry.lie import make_se3
from slam_service.geometry.triangulation import TriangulationStatus, triangulate

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
IntArray = NDArray[np.int64]

MIN_MATCHES = 8


class InitStatus(Enum):
    """Outcome of :func:`initialize_two_view`; everything but OK is a failure with a ``reason``."""

    OK = "ok"
    TOO_FEW_MATCHES = "too_few_matches"
    MODEL_FAILED = "model_failed"  # neither RANSAC found a model / the selected one failed
    LOW_PARALLAX = "low_parallax"  # median parallax below the threshold (e.g. pure rotation)
    TOO_FEW_POINTS = "too_few_points"  # not enough triangulated points pass the checks
    AMBIGUOUS = "ambiguous"  # two homography decompositions explain the points about equally well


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
    p0, p1 = as_pixels(uv0, "uv0"), as_pixels(uv1, "uv1")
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
