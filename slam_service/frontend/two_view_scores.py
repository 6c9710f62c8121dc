"""What the two-view initialisation (``frontend/initialization.py``) measures of a matched pair (notes
7.2.1 RANSAC, 7.3): the inlier thresholds of ``config.TwoViewConfig``, ORB-SLAM's model scores of a
homography and a fundamental matrix (Mur-Artal et al. 2015, IV.A: for every match and each image the
squared error over sigma^2, chi2, adds ``T_H - chi2`` when chi2 <= T), and the parallax gates the
tracker uses before it attempts an initialisation.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from slam_service.config import TwoViewConfig
from slam_service.geometry.camera import CameraModel

FloatArray = NDArray[np.float64]
BoolArray = NDArray[np.bool_]

CHI2_2DOF_95 = 5.991  # homography transfer error (2 dof) and the score offset of both models
CHI2_1DOF_95 = 3.841  # epipolar distance (1 dof)


class InitializationError(ValueError):
    """Bad inputs of the two-view initialisation (the message names the field)."""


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


def as_pixels(a: ArrayLike, name: str) -> FloatArray:
    """``a`` as an (n, 2) float array of pixels, or InitializationError naming it."""
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise InitializationError(f"{name} must have shape (n, 2), got {arr.shape}")
    return arr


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


def median_ray_angle_deg(uv0: ArrayLike, uv1: ArrayLike, camera: CameraModel) -> float:
    """Median angle [deg] between the unit rays of matched pixels, without rotation compensation
    (a rotation alone also makes it grow: a cheap gate, not a parallax measurement)."""
    p0, p1 = as_pixels(uv0, "uv0"), as_pixels(uv1, "uv1")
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
    p0, p1 = as_pixels(uv0, "uv0"), as_pixels(uv1, "uv1")
    if p0.shape != p1.shape:
        raise InitializationError(f"uv0 {p0.shape} and uv1 {p1.shape} must have the same shape")
    if p0.shape[0] < max(1, min_matches):
        return False
    displacement = float(np.median(np.linalg.norm(p1 - p0, axis=1)))
    return displacement >= min_displacement_px and median_ray_angle_deg(p0, p1, camera) >= min_angle_deg
