"""Camera pose from 3D-2D correspondences (notes 7.2 PnP, 7.2.1 RANSAC with errata 13): typed, seeded
wrappers of pycolmap's and OpenCV's RANSAC PnP, our Gauss-Newton refinement of a known pose (notes
6.1), and the pose's covariance from the normal equations.

Both RANSAC methods report the same things, recomputed here with our camera model: an inlier has a
reprojection error below ``threshold_px`` under the returned pose.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel, Equidistant
from slam_service.geometry.estimator_common import (
    EstimatorError,
    Method,
    as_points,
    cam_from_world_to_T_w_c,
    check_ransac_options,
    observations_as_pixels,
    pinhole_part,
    to_colmap_pixels,
    to_pycolmap_camera,
)
from slam_service.geometry.lie import se3_exp, se3_inverse, so3_exp

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MIN_PNP_POINTS = 4
# refine_pnp stops when a Gauss-Newton step is below this (rad and m): far under any pixel's effect.
_GN_STEP_TOL = 1e-10
# RANSAC PnP trials at least (pycolmap's default floor).
_PNP_MIN_TRIALS = 100
# OpenCV's Levenberg-Marquardt PnP refinement, run to convergence: with epsilon 1e-12 it stops with
# ~1e-6 px left on exact data; at machine epsilon it reaches ~1e-13 px in well under a millisecond.
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, float(np.finfo(np.float64).eps))


@dataclass(frozen=True)
class PnPResult:
    """Camera pose from 3D-2D correspondences; the poses are None when ``success`` is False."""

    T_w_c: FloatArray | None
    T_c_w: FloatArray | None
    num_inliers: int
    inlier_mask: BoolArray
    success: bool
    reprojection_errors: FloatArray  # (n,) px under the returned pose (inf where not computable)
    reason: str = ""


def _reprojection_errors(
    camera: CameraModel, T_c_w: FloatArray, points_w: FloatArray, pixels: FloatArray
) -> FloatArray:
    p_c = points_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    proj, _valid = camera.project(p_c)
    err = np.linalg.norm(proj - pixels, axis=-1)
    return np.where(np.isfinite(err), err, np.inf)


def estimate_pnp(
    points_w: ArrayLike,
    points2d: ArrayLike,
    camera: CameraModel,
    *,
    normalised: bool = False,
    method: Method = "pycolmap",
    threshold_px: float = 2.0,
    confidence: float = 0.9999,
    max_iterations: int = 10_000,
    seed: int = 0,
) -> PnPResult:
    """Camera pose from world points (n, 3) and their pixels (n, 2) (or normalised coordinates with
    ``normalised=True``) by RANSAC PnP plus nonlinear refinement on the inliers (notes 7.2, 7.2.1).

    pycolmap: ``estimate_and_refine_absolute_pose`` (LO-RANSAC P3P + refinement). opencv:
    ``solvePnPRansac`` (SQPnP) then ``solvePnPRefineLM`` on its inliers; a fisheye camera is first
    undistorted with our model onto its pinhole part (OpenCV's PnP has no fisheye model).
    """
    check_ransac_options(threshold_px, confidence, max_iterations, method)
    X = as_points(points_w, 3, "points_w")
    pixels, cam = observations_as_pixels(points2d, camera, normalised, "points2d")
    n = X.shape[0]
    if pixels.shape[0] != n:
        raise EstimatorError(f"{n} world points but {pixels.shape[0]} image points")
    usable = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(pixels), axis=1)

    def failure(reason: str) -> PnPResult:
        return PnPResult(None, None, 0, np.zeros(n, np.bool_), False, np.full(n, np.inf), reason)

    if np.count_nonzero(usable) < MIN_PNP_POINTS:
        return failure(f"{np.count_nonzero(usable)} usable correspondences, PnP needs {MIN_PNP_POINTS}")
    idx = np.flatnonzero(usable)
    if method == "pycolmap":
        M = _pnp_pycolmap(X[idx], pixels[idx], cam, threshold_px, confidence, max_iterations, seed)
    else:
        M = _pnp_opencv(X[idx], pixels[idx], cam, threshold_px, confidence, max_iterations, seed)
    if M is None:
        return failure(f"{method} found no pose with the threshold {threshold_px} px")
    T_w_c, T_c_w = cam_from_world_to_T_w_c(M)
    errors = np.full(n, np.inf)
    errors[idx] = _reprojection_errors(cam, T_c_w, X[idx], pixels[idx])
    mask = errors < threshold_px
    if np.count_nonzero(mask) < MIN_PNP_POINTS:
        return failure(f"the {method} pose has {np.count_nonzero(mask)} inliers under {threshold_px} px")
    return PnPResult(T_w_c, T_c_w, int(np.count_nonzero(mask)), mask, True, errors)


def refine_pnp(
    points_w: ArrayLike,
    points2d: ArrayLike,
    camera: CameraModel,
    T_w_c: ArrayLike,
    *,
    normalised: bool = False,
    threshold_px: float = 2.0,
    huber_px: float = 1.0,
    max_iterations: int = 20,
) -> PnPResult:
    """Nonlinear refinement of a known pose (no RANSAC): Gauss-Newton on the reprojection errors (notes
    6.1, ours; tested against OpenCV's ``solvePnPRefineLM``), iteratively reweighted with Huber weights at
    ``huber_px``, over the correspondences within ``threshold_px`` of the current pose (re-selected each
    iteration); inliers are those within ``threshold_px`` of the refined pose. The cheap pass once a pose
    is known: the motion model's prediction, or a RANSAC pose with more matches found around it."""
    if not (math.isfinite(threshold_px) and threshold_px > 0.0):
        raise EstimatorError(f"threshold_px must be finite and > 0, got {threshold_px}")
    if not (math.isfinite(huber_px) and huber_px > 0.0):
        raise EstimatorError(f"huber_px must be finite and > 0, got {huber_px}")
    X = as_points(points_w, 3, "points_w")
    pixels, cam = observations_as_pixels(points2d, camera, normalised, "points2d")
    n = X.shape[0]
    if pixels.shape[0] != n:
        raise EstimatorError(f"{n} world points but {pixels.shape[0]} image points")
    T = np.array(T_w_c, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise EstimatorError(f"T_w_c must be a finite 4x4 pose, got shape {T.shape}")
    # A pose composed from others (a motion model's prediction) drifts from SO(3) by rounding: take the
    # nearest rotation (polar decomposition); anything farther off is a caller's error.
    U, sv, Vt = np.linalg.svd(T[:3, :3])
    if np.abs(sv - 1.0).max() > 1e-3 or np.linalg.det(U @ Vt) < 0.0:
        raise EstimatorError(f"T_w_c: the rotation block is not a rotation (singular values {sv.tolist()})")
    T[:3, :3] = U @ Vt

    def failure(reason: str) -> PnPResult:
        return PnPResult(None, None, 0, np.zeros(n, np.bool_), False, np.full(n, np.inf), reason)

    usable = np.all(np.isfinite(X), axis=1) & np.all(np.isfinite(pixels), axis=1)
    idx = np.flatnonzero(usable)
    Xu, pu = X[idx], pixels[idx]
    for it in range(max_iterations + 1):
        T_c_w = se3_inverse(T, check=False)  # T's rotation was just made orthonormal (above, after each step)
        p_c = Xu @ T_c_w[:3, :3].T + T_c_w[:3, 3]
        proj, Jp = cam.project_jacobian(p_c)
        r = proj - pu
        e = np.linalg.norm(r, axis=1)
        sel = np.isfinite(e) & (e < threshold_px) & (p_c[:, 2] > 0.0)
        if np.count_nonzero(sel) < MIN_PNP_POINTS:
            return failure(f"{np.count_nonzero(sel)} correspondences within {threshold_px} px of the pose")
        if it == max_iterations:
            break
        w = np.where(e[sel] <= huber_px, 1.0, huber_px / np.maximum(e[sel], 1e-300))  # Huber IRLS weights
        sw = np.sqrt(w)[:, None, None]
        J = (sw * (Jp[sel] @ _pose_perturbation(p_c[sel]))).reshape(-1, 6)  # whitened (2m, 6)
        rw = (sw[:, :, 0] * r[sel]).reshape(-1)
        H, g = J.T @ J, J.T @ rw
        try:
            xi = -np.linalg.solve(H, g)
        except np.linalg.LinAlgError:
            return failure("the correspondences do not determine the pose (singular normal equations)")
        T = T @ se3_exp(xi)
        U, _sv, Vt = np.linalg.svd(T[:3, :3])
        T[:3, :3] = U @ Vt  # products of steps drift from SO(3) by rounding
        if float(np.linalg.norm(xi)) < _GN_STEP_TOL:
            break
    errors = np.full(n, np.inf)
    errors[idx] = np.where(p_c[:, 2] > 0.0, np.where(np.isfinite(e), e, np.inf), np.inf)
    mask = errors < threshold_px
    T_c_w = se3_inverse(T, tol=1e-6)
    return PnPResult(T, T_c_w, int(np.count_nonzero(mask)), mask, True, errors)


def _pose_perturbation(p_c: FloatArray) -> FloatArray:
    """d p_c / d xi (n, 3, 6) for T_w_c exp(xi), xi = (omega, v): p_c' = exp(-xi) p_c to first order, so
    [ [p_c]x | -I ]."""
    x, y, z = p_c[:, 0], p_c[:, 1], p_c[:, 2]
    J = np.zeros((p_c.shape[0], 3, 6))
    J[:, 0, 1], J[:, 0, 2] = -z, y
    J[:, 1, 0], J[:, 1, 2] = z, -x
    J[:, 2, 0], J[:, 2, 1] = -y, x
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = -1.0
    return J


def pose_covariance(
    points_w: ArrayLike,
    points2d: ArrayLike,
    camera: CameraModel,
    T_w_c: ArrayLike,
    *,
    sigma_px: float | None = None,
) -> FloatArray:
    """6x6 covariance of a PnP pose from its inliers (notes 6.1: the Gauss-Newton normal equations),
    Sigma = sigma^2 (J^T J)^-1 in the tangent order (rx, ry, rz, tx, ty, tz) of a right perturbation
    T_w_c exp(xi), as gtsam's Pose3. J stacks d pixel / d xi = J_proj(p_c) [ [p_c]x | -I ] (p_c' = exp(-xi)
    p_c to first order). sigma_px None estimates it from the residuals (sum r^2 / (2n - 6)). Raises
    EstimatorError when the points do not determine the pose (rank < 6)."""
    X = as_points(points_w, 3, "points_w")
    px = as_points(points2d, 2, "points2d")
    if X.shape[0] != px.shape[0] or X.shape[0] < 4:
        raise EstimatorError(
            f"pose_covariance needs >= 4 matching points, got {X.shape[0]} and {px.shape[0]}"
        )
    T = np.asarray(T_w_c, dtype=np.float64)
    T_c_w = se3_inverse(T, tol=1e-6)
    p_c = X @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    proj, Jp = camera.project_jacobian(p_c)
    ok = np.all(np.isfinite(proj), axis=1) & np.all(np.isfinite(Jp), axis=(1, 2)) & (p_c[:, 2] > 0)
    if np.count_nonzero(ok) < 4:
        raise EstimatorError(
            f"pose_covariance: {np.count_nonzero(ok)} points project into the camera, need 4"
        )
    p_c, proj, Jp, px = p_c[ok], proj[ok], Jp[ok], px[ok]
    J = (Jp @ _pose_perturbation(p_c)).reshape(-1, 6)
    r = (proj - px).reshape(-1)
    if sigma_px is None:
        s2 = float(r @ r) / max(r.size - 6, 1)
    else:
        if not (math.isfinite(sigma_px) and sigma_px > 0.0):
            raise EstimatorError(f"sigma_px must be finite and > 0, got {sigma_px}")
        s2 = sigma_px * sigma_px
    H = J.T @ J
    if np.linalg.matrix_rank(H) < 6:
        raise EstimatorError("pose_covariance: the points do not determine the pose (rank < 6)")
    C = s2 * np.linalg.inv(H)
    return np.asarray(0.5 * (C + C.T), dtype=np.float64)


def _pnp_pycolmap(
    X: FloatArray,
    pixels: FloatArray,
    camera: CameraModel,
    threshold: float,
    confidence: float,
    trials: int,
    seed: int,
) -> FloatArray | None:
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = threshold
    options.ransac.confidence = confidence
    options.ransac.max_num_trials = trials
    options.ransac.random_seed = seed
    # COLMAP's floor of 100 trials: 10 saved ~1 ms a frame but moved 7-Scenes mono from 0.022 to 0.045 m
    options.ransac.min_num_trials = min(_PNP_MIN_TRIALS, trials)
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    result = pycolmap.estimate_and_refine_absolute_pose(
        to_colmap_pixels(pixels), np.ascontiguousarray(X), to_pycolmap_camera(camera), options, refinement
    )
    if result is None:
        return None
    return np.asarray(result["cam_from_world"].matrix(), dtype=np.float64)


def _pnp_opencv(
    X: FloatArray,
    pixels: FloatArray,
    camera: CameraModel,
    threshold: float,
    confidence: float,
    trials: int,
    seed: int,
) -> FloatArray | None:
    if isinstance(camera.distortion, Equidistant):
        rays, ok = camera.unproject(pixels)
        pin = pinhole_part(camera)
        virtual, _ = pin.project(np.where(ok[:, None], rays, np.nan))
        X, pixels, camera = X[ok], virtual[ok], pin
        if X.shape[0] < MIN_PNP_POINTS:
            return None
    K, dist = camera.to_opencv()
    cv2.setRNGSeed(seed)  # OpenCV's RANSAC sampling uses its global RNG
    ok_ransac, rvec, tvec, inliers = cv2.solvePnPRansac(
        X.reshape(-1, 1, 3),
        pixels.reshape(-1, 1, 2),
        K,
        dist,
        iterationsCount=trials,
        reprojectionError=threshold,
        confidence=confidence,
        flags=cv2.SOLVEPNP_SQPNP,
    )
    if not ok_ransac or inliers is None or len(inliers) < MIN_PNP_POINTS:
        return None
    sel = np.asarray(inliers, dtype=np.intp).reshape(-1)
    rvec, tvec = cv2.solvePnPRefineLM(
        X[sel].reshape(-1, 1, 3), pixels[sel].reshape(-1, 1, 2), K, dist, rvec, tvec, _REFINE_CRITERIA
    )
    M = np.empty((3, 4))
    M[:, :3] = so3_exp(np.asarray(rvec, dtype=np.float64).reshape(3))
    M[:, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return M
