"""Relative pose from 2D-2D correspondences (notes 7.2.1 RANSAC with errata 13; the two-view
initialisation of ``frontend/initialization.py`` uses it): typed, seeded wrappers of OpenCV's 5-point
RANSAC and pycolmap's relative-pose estimator, Sampson distances, and our Levenberg-Marquardt
refinement of (R, t / |t|) on the inliers (notes 6.2, errata 10).

Both methods report the same things, recomputed here with our camera model: an inlier has a Sampson
distance below ``threshold_px`` (normalised distance times the mean focal length) and its midpoint
triangulation in front of both cameras.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from slam_service.geometry.camera import CameraModel
from slam_service.geometry.estimator_common import (
    EstimatorError,
    Method,
    check_ransac_options,
    observations_as_pixels,
    to_colmap_pixels,
    to_pycolmap_camera,
)
from slam_service.geometry.lie import so3_exp
from slam_service.geometry.triangulation import triangulate_midpoint

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

MIN_ESSENTIAL_POINTS = 5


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
    check_ransac_options(threshold_px, confidence, max_iterations, method)
    cam2_in = camera1 if camera2 is None else camera2
    px1, cam1 = observations_as_pixels(points1, camera1, normalised, "points1")
    px2, cam2 = observations_as_pixels(points2, cam2_in, normalised, "points2")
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
    q1, q2 = to_colmap_pixels(px1), to_colmap_pixels(px2)
    result = pycolmap.estimate_relative_pose(c1, q1, c2, q2, options)
    if result is None:
        return None
    refined = pycolmap.refine_relative_pose(
        result["cam2_from_cam1"], c1, q1, c2, q2, np.asarray(result["inlier_mask"], dtype=bool)
    )
    pose = result["cam2_from_cam1"] if refined is None else refined["cam2_from_cam1"]
    M = np.asarray(pose.matrix(), dtype=np.float64)
    return M[:, :3], M[:, 3]
