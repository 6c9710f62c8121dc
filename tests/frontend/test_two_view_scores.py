"""What the two-view initialisation measures (frontend/two_view_scores.py): ORB-SLAM's scores in closed
form, the ray-angle gate against rays at known angles, the thresholds' chi-square defaults."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_service.config import TwoViewConfig
from slam_service.frontend.two_view_scores import (
    CHI2_1DOF_95,
    CHI2_2DOF_95,
    InitializationError,
    essential_threshold,
    fundamental_score,
    homography_score,
    homography_threshold,
    median_ray_angle_deg,
    reprojection_threshold,
)
from slam_service.geometry.camera import CameraModel


def test_scores_match_orb_slam_in_closed_form() -> None:
    rng = np.random.default_rng(9)
    x0 = rng.uniform(0, 640, (50, 2))
    # H = I with a horizontal offset e: both transfer errors are e^2 / sigma^2 per image.
    for e, sigma in ((1.0, 1.0), (2.0, 1.0), (3.0, 1.0), (1.5, 2.0)):
        chi2 = (e / sigma) ** 2
        score, inliers = homography_score(np.eye(3), x0, x0 + np.array([e, 0.0]), sigma)
        expected = 2 * 50 * (CHI2_2DOF_95 - chi2) if chi2 <= CHI2_2DOF_95 else 0.0
        assert score == pytest.approx(expected)
        assert inliers.all() == (chi2 <= CHI2_2DOF_95)
        # Pure x-translation, E = [t]x with t = x: epipolar lines are the rows, a vertical offset e is
        # the distance to the line in both images; inlier bound 3.841, score offset 5.991.
        F = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
        score_f, in_f = fundamental_score(F, x0, x0 + np.array([7.0, e]), sigma)
        expected_f = 2 * 50 * (CHI2_2DOF_95 - chi2) if chi2 <= CHI2_1DOF_95 else 0.0
        assert score_f == pytest.approx(expected_f)
        assert in_f.all() == (chi2 <= CHI2_1DOF_95)


def test_thresholds_default_to_the_chi2_bounds_at_sigma() -> None:
    opt = TwoViewConfig(sigma_px=2.0)
    assert essential_threshold(opt) == 2.0 * math.sqrt(CHI2_1DOF_95)
    assert homography_threshold(opt) == 2.0 * math.sqrt(CHI2_2DOF_95)
    assert reprojection_threshold(opt) == 2.0 * math.sqrt(CHI2_2DOF_95)
    opt = TwoViewConfig(essential_threshold_px=0.5, homography_threshold_px=0.7, max_reprojection_px=0.9)
    assert (essential_threshold(opt), homography_threshold(opt), reprojection_threshold(opt)) == (
        0.5,
        0.7,
        0.9,
    )


def test_median_ray_angle_of_rays_at_known_angles() -> None:
    cam = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)
    # pixels on the principal row: the ray of column u makes atan((u - cu) / f) with the optical axis
    angles = np.radians([1.0, 2.0, 3.0, 5.0, 8.0])
    uv0 = np.column_stack([np.full(5, 320.0), np.full(5, 240.0)])
    uv1 = np.column_stack([320.0 + 500.0 * np.tan(angles), np.full(5, 240.0)])
    assert median_ray_angle_deg(uv0, uv1, cam) == pytest.approx(3.0, abs=1e-9)
    with pytest.raises(InitializationError, match="same shape"):
        median_ray_angle_deg(uv0, uv1[:3], cam)
