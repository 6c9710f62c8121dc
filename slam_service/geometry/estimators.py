"""Typed, seeded wrappers of pycolmap's and OpenCV's PnP and essential-matrix estimators (notes 7.2;
DESIGN.md "Conventions": OpenCV and pycolmap return T_c_w, inverted only in ``cam_from_world_to_T_w_c``).

Pixel conventions: ours (and OpenCV's) put (0, 0) at the centre of the top-left pixel; COLMAP puts
(0.5, 0.5) there, so pixels and principal points gain +0.5 on the way into pycolmap
(``to_pycolmap_camera``, ``_to_colmap_pixels``).

Both methods report the same things, recomputed here with our camera model: a PnP inlier has a
reprojection error below ``threshold_px`` under the returned pose; an essential-matrix inlier has a
Sampson distance below ``threshold_px`` (normalised distance times the mean focal length) and its
midpoint triangulation in front of both cameras.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

import cv2
import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import se3_exp, se3_inverse, so3_exp
from slam_service.geometry.triangulation import triangulate_midpoint

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
Method = Literal["pycolmap", "opencv"]

MIN_PNP_POINTS = 4
# refine_pnp stops when a Gauss-Newton step is below this (rad and m): far under any pixel's effect.
_GN_STEP_TOL = 1e-10
# RANSAC PnP trials at least (pycolmap's default floor).
_PNP_MIN_TRIALS = 100
MIN_ESSENTIAL_POINTS = 5
# OpenCV's Levenberg-Marquardt PnP refinement, run to convergence: with epsilon 1e-12 it stops with
# ~1e-6 px left on exact data; at machine epsilon it reaches ~1e-13 px in well under a millisecond.
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, float(np.finfo(np.float64).eps))


class EstimatorError(ValueError):
    """Invalid inputs or options of a PnP / essential-matrix estimator."""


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


@dataclass(frozen=True)
class EssentialResult:
    """Relative pose from 2D-2D correspondences: p_c2 = R p_c1 + t with |t| = 1, E = [t]x R, so that
    x2^T E x1 = 0 for normalised points; arrays are None when ``success`` is False."""

    E: FloatArray | None
    R: FloatArray | None
    t: FloatArray | None
    inlier_mask: BoolArray
    num_inliers: int
    success: bool
    reason: str = ""


def cam_from_world_to_T_w_c(cam_from_world: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """(T_w_c, T_c_w) of a camera-from-world pose (3x4 or 4x4 T_c_w, as pycolmap's
    ``Rigid3d.matrix()`` or OpenCV's [R(rvec) | tvec]). The one place where T_c_w is inverted."""
    M = np.asarray(cam_from_world, dtype=np.float64)
    if M.shape not in ((3, 4), (4, 4)):
        raise EstimatorError(f"cam_from_world must be 3x4 or 4x4, got shape {M.shape}")
    T_c_w = np.eye(4)
    T_c_w[:3, :] = M[:3, :]
    return se3_inverse(T_c_w), T_c_w


# --- cameras and points ---------------------------------------------------------------------------------


def to_pycolmap_camera(camera: CameraModel) -> pycolmap.Camera:
    """pycolmap.Camera of our model: PINHOLE, OPENCV (k1, k2, p1, p2), FULL_OPENCV (with k3) or
    OPENCV_FISHEYE; the principal point gains +0.5 (COLMAP's pixel convention). No skew in COLMAP."""
    if camera.skew != 0.0:
        raise EstimatorError(f"COLMAP camera models have no skew: cannot convert skew={camera.skew}")
    c = camera
    base = [c.fu, c.fv, c.cu + 0.5, c.cv + 0.5]
    d = c.distortion
    if d is None:
        model, params = "PINHOLE", base
    elif isinstance(d, RadTan):
        if d.k3 == 0.0:
            model, params = "OPENCV", [*base, d.k1, d.k2, d.p1, d.p2]
        else:
            model, params = "FULL_OPENCV", [*base, d.k1, d.k2, d.p1, d.p2, d.k3, 0.0, 0.0, 0.0]
    else:
        model, params = "OPENCV_FISHEYE", [*base, d.k1, d.k2, d.k3, d.k4]
    return pycolmap.Camera(model=model, width=c.width, height=c.height, params=params)


def _to_colmap_pixels(pixels: FloatArray) -> FloatArray:
    return np.ascontiguousarray(pixels + 0.5)


def _pinhole(camera: CameraModel) -> CameraModel:
    return replace(camera, distortion=None)


def _check_common(threshold_px: float, confidence: float, max_iterations: int, method: str) -> None:
    if not (math.isfinite(threshold_px) and threshold_px > 0.0):
        raise EstimatorError(f"threshold_px must be finite and > 0, got {threshold_px}")
    if not 0.0 < confidence < 1.0:
        raise EstimatorError(f"confidence must be in (0, 1), got {confidence}")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int) or max_iterations < 1:
        raise EstimatorError(f"max_iterations must be an int >= 1, got {max_iterations!r}")
    if method not in ("pycolmap", "opencv"):
        raise EstimatorError(f"method must be 'pycolmap' or 'opencv', got {method!r}")


def _points(a: ArrayLike, dim: int, name: str) -> FloatArray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise EstimatorError(f"{name} must have shape (n, {dim}), got {arr.shape}")
    return arr


def _observations(
    points2d: ArrayLike, camera: CameraModel, normalised: bool, name: str
) -> tuple[FloatArray, CameraModel]:
    """Pixels and the camera they belong to: normalised (undistorted) coordinates become pixels of the
    camera's pinhole part, so thresholds stay in pixels."""
    x = _points(points2d, 2, name)
    if not normalised:
        return x, camera
    pin = _pinhole(camera)
    pixels = np.column_stack([pin.fu * x[:, 0] + pin.skew * x[:, 1] + pin.cu, pin.fv * x[:, 1] + pin.cv])
    return pixels, pin


def _reprojection_errors(
    camera: CameraModel, T_c_w: FloatArray, points_w: FloatArray, pixels: FloatArray
) -> FloatArray:
    p_c = points_w @ T_c_w[:3, :3].T + T_c_w[:3, 3]
    proj, _valid = camera.project(p_c)
    err = np.linalg.norm(proj - pixels, axis=-1)
    return np.where(np.isfinite(err), err, np.inf)


# --- PnP --------------------------------------------------------------------------------------------------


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
    _check_common(threshold_px, confidence, max_iterations, method)
    X = _points(points_w, 3, "points_w")
    pixels, cam = _observations(points2d, camera, normalised, "points2d")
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
    X = _points(points_w, 3, "points_w")
    pixels, cam = _observations(points2d, camera, normalised, "points2d")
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
    X = _points(points_w, 3, "points_w")
    px = _points(points2d, 2, "points2d")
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
        _to_colmap_pixels(pixels), np.ascontiguousarray(X), to_pycolmap_camera(camera), options, refinement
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
        pin = _pinhole(camera)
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


# --- essential matrix -----------------------------------------------------------------------------------


def _skew(t: FloatArray) -> FloatArray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def _signed_sampson(E: FloatArray, h1: FloatArray, h2: FloatArray) -> FloatArray:
    """Signed Sampson distance of homogeneous normalised correspondences (n, 3) to x2^T E x1 = 0
    (NaN where both epipolar lines vanish)."""
    l2 = h1 @ E.T  # E x1
    l1 = h2 @ E  # E^T x2
    e = np.sum(h2 * l2, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = e / np.sqrt(l2[:, 0] ** 2 + l2[:, 1] ** 2 + l1[:, 0] ** 2 + l1[:, 1] ** 2)
    return np.asarray(d, dtype=np.float64)


def _homogeneous(x: FloatArray) -> FloatArray:
    return np.column_stack([x, np.ones(len(x))])


def _sampson(E: FloatArray, x1: FloatArray, x2: FloatArray) -> FloatArray:
    """Sampson distance of normalised correspondences (n, 2); inf where it is undefined."""
    d = np.abs(_signed_sampson(E, _homogeneous(x1), _homogeneous(x2)))
    return np.where(np.isfinite(d), d, np.inf)


def estimate_essential(
    points1: ArrayLike,
    points2: ArrayLike,
    camera1: CameraModel,
    camera2: CameraModel | None = None,
    *,
    normalised: bool = False,
    method: Method = "opencv",
    threshold_px: float = 1.0,
    confidence: float = 0.999,
    max_iterations: int = 10_000,
    seed: int = 0,
) -> EssentialResult:
    """Relative pose of camera 2 w.r.t. camera 1 from correspondences (n, 2) in each image (pixels, or
    normalised coordinates with ``normalised=True``); ``camera2`` defaults to ``camera1``.

    opencv: our undistortion to normalised coordinates, ``findEssentialMat`` (5-point RANSAC, the
    threshold divided by the mean focal length) and ``recoverPose`` (cheirality). pycolmap:
    ``estimate_relative_pose`` with an explicit seeded ``RANSACOptions`` (DESIGN "Measured"), then
    ``refine_relative_pose`` on its inliers (the estimate itself is not refined).
    """
    _check_common(threshold_px, confidence, max_iterations, method)
    cam2_in = camera1 if camera2 is None else camera2
    px1, cam1 = _observations(points1, camera1, normalised, "points1")
    px2, cam2 = _observations(points2, cam2_in, normalised, "points2")
    n = px1.shape[0]
    if px2.shape[0] != n:
        raise EstimatorError(f"{n} points in image 1 but {px2.shape[0]} in image 2")
    rays1, ok1 = cam1.unproject(px1)
    rays2, ok2 = cam2.unproject(px2)
    usable = ok1 & ok2
    focal = 0.25 * (cam1.fu + cam1.fv + cam2.fu + cam2.fv)

    def failure(reason: str) -> EssentialResult:
        return EssentialResult(None, None, None, np.zeros(n, np.bool_), 0, False, reason)

    if np.count_nonzero(usable) < MIN_ESSENTIAL_POINTS:
        return failure(f"{np.count_nonzero(usable)} usable correspondences, the 5-point method needs 5")
    idx = np.flatnonzero(usable)
    with np.errstate(divide="ignore", invalid="ignore"):
        x1 = rays1[:, :2] / rays1[:, 2:]
        x2 = rays2[:, :2] / rays2[:, 2:]
    if method == "opencv":
        pose = _essential_opencv(x1[idx], x2[idx], threshold_px / focal, confidence, max_iterations, seed)
    else:
        pose = _essential_pycolmap(
            px1[idx], px2[idx], cam1, cam2, threshold_px, confidence, max_iterations, seed
        )
    if pose is None:
        return failure(f"{method} found no essential matrix with the threshold {threshold_px} px")
    R, t = pose
    t = t / np.linalg.norm(t)
    E = _skew(t) @ R
    # Inliers: Sampson distance under the threshold and the point in front of both cameras.
    mask = np.zeros(n, np.bool_)
    sampson = _sampson(E, x1[idx], x2[idx]) * focal
    # Camera 1 at the origin looking along +z; camera 2's centre is -R^T t, its rays R^T d2.
    mid = triangulate_midpoint(
        np.zeros(3), rays1[idx], -R.T @ t, rays2[idx] @ R, min_parallax_rad=0.0, max_angle_error_rad=math.inf
    )
    p1 = mid.points
    p2 = p1 @ R.T + t
    in_front = (p1[:, 2] > 0.0) & (p2[:, 2] > 0.0)
    mask[idx] = (sampson < threshold_px) & in_front
    if np.count_nonzero(mask) < MIN_ESSENTIAL_POINTS:
        return failure(f"the {method} pose has {np.count_nonzero(mask)} inliers in front of both cameras")
    return EssentialResult(E, R, t, mask, int(np.count_nonzero(mask)), True)


def _essential_opencv(
    x1: FloatArray, x2: FloatArray, threshold: float, confidence: float, iterations: int, seed: int
) -> tuple[FloatArray, FloatArray] | None:
    cv2.setRNGSeed(seed)
    E, mask = cv2.findEssentialMat(
        x1.reshape(-1, 1, 2), x2.reshape(-1, 1, 2), np.eye(3), cv2.RANSAC, confidence, threshold, iterations
    )
    if E is None or mask is None or E.shape[0] < 3:
        return None
    E = np.asarray(E[:3], dtype=np.float64)  # several solutions may be stacked; RANSAC's best is first
    _n, R_cv, t_cv, pose_mask = cv2.recoverPose(
        E, x1.reshape(-1, 1, 2), x2.reshape(-1, 1, 2), np.eye(3), mask=mask.copy()
    )
    inliers = np.asarray(pose_mask, dtype=np.uint8).reshape(-1) > 0
    R: FloatArray = np.asarray(R_cv, dtype=np.float64)
    t: FloatArray = np.asarray(t_cv, dtype=np.float64).reshape(3)
    if np.count_nonzero(inliers) < MIN_ESSENTIAL_POINTS:
        return None
    # findEssentialMat returns the best minimal-sample model; refit it on all its inliers (errata 13).
    return _refine_relative_pose(R, t, x1[inliers], x2[inliers])


def _refine_relative_pose(
    R: FloatArray, t: FloatArray, x1: FloatArray, x2: FloatArray, iterations: int = 30
) -> tuple[FloatArray, FloatArray]:
    """Levenberg-Marquardt (notes 6.2, errata 10) on the Sampson distances of normalised inliers over
    the 5 degrees of freedom of (R, t / |t|): R <- exp(w) R, t <- normalise(t + a b1 + b b2), with a
    central-difference Jacobian (5 columns, so it is cheap)."""
    h1, h2 = _homogeneous(x1), _homogeneous(x2)

    def residuals(R0: FloatArray, t0: FloatArray) -> FloatArray:
        return _signed_sampson(_skew(t0) @ R0, h1, h2)

    def apply(R0: FloatArray, t0: FloatArray, delta: FloatArray) -> tuple[FloatArray, FloatArray]:
        _u, _s, vt = np.linalg.svd(t0[None, :])
        b1, b2 = vt[1], vt[2]  # orthonormal basis of the tangent plane of the sphere at t0
        t1 = t0 + delta[3] * b1 + delta[4] * b2
        return so3_exp(delta[:3]) @ R0, t1 / np.linalg.norm(t1)

    r = residuals(R, t)
    cost = float(r @ r)
    mu = 1e-3
    h = 1e-7
    for _ in range(iterations):
        J = np.empty((len(r), 5))
        for k in range(5):
            step = np.zeros(5)
            step[k] = h
            Rp, tp = apply(R, t, step)
            Rm, tm = apply(R, t, -step)
            J[:, k] = (residuals(Rp, tp) - residuals(Rm, tm)) / (2 * h)
        H = J.T @ J
        g = J.T @ r
        delta = np.asarray(-np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-12), g), dtype=np.float64)
        R_new, t_new = apply(R, t, delta)
        r_new = residuals(R_new, t_new)
        cost_new = float(r_new @ r_new)
        if cost_new < cost:
            converged = cost - cost_new <= 1e-12 * cost or float(np.linalg.norm(delta)) < 1e-12
            R, t, r, cost = R_new, t_new, r_new, cost_new
            mu /= 3.0  # errata 10: a step that lowers the cost shrinks mu
            if converged:
                break
        else:
            mu *= 2.0  # ... and one that does not grows it
            if mu > 1e10:
                break
    return R, t


def _essential_pycolmap(
    px1: FloatArray,
    px2: FloatArray,
    cam1: CameraModel,
    cam2: CameraModel,
    threshold: float,
    confidence: float,
    trials: int,
    seed: int,
) -> tuple[FloatArray, FloatArray] | None:
    options = pycolmap.RANSACOptions()
    options.max_error = threshold
    options.confidence = confidence
    options.max_num_trials = trials
    options.min_num_trials = min(options.min_num_trials, trials)
    options.random_seed = seed
    c1, c2 = to_pycolmap_camera(cam1), to_pycolmap_camera(cam2)
    q1, q2 = _to_colmap_pixels(px1), _to_colmap_pixels(px2)
    result = pycolmap.estimate_relative_pose(c1, q1, c2, q2, options)
    if result is None:
        return None
    refined = pycolmap.refine_relative_pose(
        result["cam2_from_cam1"], c1, q1, c2, q2, np.asarray(result["inlier_mask"], dtype=bool)
    )
    pose = result["cam2_from_cam1"] if refined is None else refined["cam2_from_cam1"]
    M = np.asarray(pose.matrix(), dtype=np.float64)
    return M[:, :3], M[:, 3]
