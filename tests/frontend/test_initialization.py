"""Two-view initialisation (frontend/initialization.py) on synthetic scenes with known truth (general
and planar, noise, outliers) and its failure reasons; its scores are tests/frontend/test_two_view_scores.py,
its bundle adjustment tests/frontend/test_two_view_ba.py."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from slam_service.config import TwoViewConfig
from slam_service.frontend.initialization import InitResult, InitStatus, initialize_two_view
from slam_service.frontend.two_view_scores import InitializationError, median_ray_angle_deg, parallax_ok
from slam_service.geometry.lie import so3_log
from tests.frontend.scenes import TWO_VIEW_CAM, two_view_matches

CAM = TWO_VIEW_CAM
# The paper's model selection, R_H > 0.45. On an exact plane both models explain every point and R_H is
# 0.5, which the pipeline's default rule (R_H > 0.5, TwoViewConfig) does not take for a plane.
PAPER_RULE = TwoViewConfig(rh_threshold=0.45)


def _errors_deg(T_est: np.ndarray | None, T_true: np.ndarray) -> tuple[float, float]:
    assert T_est is not None
    dR = math.degrees(float(np.linalg.norm(so3_log(T_est[:3, :3] @ T_true[:3, :3].T))))
    a, b = T_est[:3, 3], T_true[:3, 3]
    dt = math.degrees(math.acos(float(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))
    return dR, dt


def _check_map(result: InitResult, T: np.ndarray, X: np.ndarray, bad: np.ndarray, noise: float) -> None:
    """Scale convention, index bookkeeping and structure of a successful result."""
    assert result.T_c1_c0 is not None
    assert result.success and result.status is InitStatus.OK and result.reason == ""
    assert result.points.shape == (result.indices.size, 3) and result.indices.size >= 50
    # Median depth in frame 0 is 1, and the translation carries the same scale as the points.
    assert float(np.median(result.points[:, 2])) == pytest.approx(1.0, abs=1e-12)
    scale = float(np.linalg.norm(result.T_c1_c0[:3, 3]) / np.linalg.norm(T[:3, 3]))
    # Nearly no outlier is used, and the points are the true ones at the map's scale.
    assert np.isin(result.indices, bad).mean() < 0.02
    good = ~np.isin(result.indices, bad)
    rel = np.linalg.norm(result.points[good] - scale * X[result.indices[good]], axis=1) / np.linalg.norm(
        scale * X[result.indices[good]], axis=1
    )
    # Depth error of a point ~ noise / (f parallax): about 2 % at 1 px and 3-7 deg parallax.
    assert np.median(rel) < 0.03 * noise


@pytest.mark.parametrize(("noise", "sigma"), [(0.5, 1.0), (1.0, 2.0)])
def test_general_scene_selects_the_essential_matrix(noise: float, sigma: float) -> None:
    for seed in range(3):
        uv0, uv1, T, X, bad = two_view_matches(seed, planar=False, noise=noise)
        r = initialize_two_view(uv0, uv1, CAM, TwoViewConfig(sigma_px=sigma))
        assert r.model == "essential" and r.rh < 0.3
        dR, dt = _errors_deg(r.T_c1_c0, T)
        assert dR < 0.5 and dt < 1.0, (seed, dR, dt)
        assert r.median_parallax_deg > 3.0
        _check_map(r, T, X, bad, noise)


@pytest.mark.parametrize(("noise", "sigma"), [(0.5, 1.0), (1.0, 2.0)])
def test_planar_scene_selects_the_homography(noise: float, sigma: float) -> None:
    # Translation direction from a plane is less certain than from a general scene (the ML estimate
    # spreads to ~1.3 deg at 1 px, 0.9 m baseline, 500 points): a larger baseline and more points here.
    for seed in range(3):
        uv0, uv1, T, X, bad = two_view_matches(seed, planar=True, noise=noise, n=800, t=(1.2, 0.15, 0.2))
        r = initialize_two_view(uv0, uv1, CAM, PAPER_RULE.model_copy(update={"sigma_px": sigma}))
        assert r.model == "homography" and r.rh > 0.45
        dR, dt = _errors_deg(r.T_c1_c0, T)
        assert dR < 0.5 and dt < 1.0, (seed, dR, dt)
        _check_map(r, T, X, bad, noise)


def test_an_exact_plane_sits_on_the_default_rule_and_falls_to_the_essential_matrix() -> None:
    uv0, uv1, T, _X, _bad = two_view_matches(4, planar=True, noise=0.0, outliers=0.0, n=200)
    r = initialize_two_view(uv0, uv1, CAM)
    assert r.rh == pytest.approx(0.5, abs=1e-9) and r.model == "essential"
    dR, dt = _errors_deg(r.T_c1_c0, T)
    assert dR < 1e-5 and dt < 1e-5


def test_noise_free_data_are_reconstructed_exactly() -> None:
    for planar in (False, True):
        uv0, uv1, T, X, _bad = two_view_matches(4, planar=planar, noise=0.0, outliers=0.0, n=200)
        r = initialize_two_view(uv0, uv1, CAM, PAPER_RULE)
        assert r.model == ("homography" if planar else "essential")
        dR, dt = _errors_deg(r.T_c1_c0, T)
        assert dR < 1e-5 and dt < 1e-5
        assert r.T_c1_c0 is not None
        scale = float(np.linalg.norm(r.T_c1_c0[:3, 3]) / np.linalg.norm(T[:3, 3]))
        np.testing.assert_allclose(r.points, scale * X[r.indices], rtol=1e-6, atol=1e-9)
        assert r.indices.size == 200


def test_pure_rotation_fails_with_low_parallax() -> None:
    uv0, uv1, _T, _X, _bad = two_view_matches(
        5, planar=False, noise=0.5, t=(0.0, 0.0, 0.0), rot=np.array([0.05, 0.1, 0.0])
    )
    r = initialize_two_view(uv0, uv1, CAM)
    assert not r.success and r.status is InitStatus.LOW_PARALLAX
    assert "parallax" in r.reason and r.median_parallax_deg < 1.0
    assert r.T_c1_c0 is None and r.points.shape == (0, 3) and r.indices.size == 0
    # The cheap pair gate does not compensate rotation: a 6 deg rotation looks like parallax to it.
    assert median_ray_angle_deg(uv0, uv1, CAM) > 4.0


def test_too_little_translation_fails_with_low_parallax() -> None:
    uv0, uv1, _T, _X, _bad = two_view_matches(6, planar=False, noise=0.5, t=(0.03, 0.0, 0.0), rot=np.zeros(3))
    r = initialize_two_view(uv0, uv1, CAM)
    assert r.status is InitStatus.LOW_PARALLAX and r.median_parallax_deg < 1.0
    assert not parallax_ok(uv0, uv1, CAM)
    uv0, uv1, _T, _X, _bad = two_view_matches(6, planar=False, noise=0.5)
    assert parallax_ok(uv0, uv1, CAM, min_displacement_px=5.0)
    assert not parallax_ok(uv0[:20], uv1[:20], CAM)  # too few matches
    assert not parallax_ok(uv0, uv1, CAM, min_displacement_px=1000.0)


def test_too_few_matches_and_bad_input() -> None:
    uv0, uv1, _T, _X, _bad = two_view_matches(7, planar=False, noise=0.5, n=40)
    r = initialize_two_view(uv0, uv1, CAM)
    assert r.status is InitStatus.TOO_FEW_MATCHES and "40 usable matches" in r.reason
    with pytest.raises(InitializationError, match="same shape"):
        initialize_two_view(uv0, uv1[:10], CAM)
    with pytest.raises(InitializationError, match=r"\(n, 2\)"):
        initialize_two_view(uv0[:, :1], uv1[:, :1], CAM)
    with pytest.raises(ValidationError, match="rh_threshold"):
        TwoViewConfig(rh_threshold=1.5)
    with pytest.raises(ValidationError, match="sigma_px"):
        TwoViewConfig(sigma_px=0.0)


def test_twofold_homography_ambiguity_is_reported() -> None:
    """A steep plane where both physical decompositions of H keep (nearly) every point in front of both
    cameras: two views cannot tell them apart, so initialisation must refuse rather than guess."""
    normal = (0.5, -0.3, -1.0)
    uv0, uv1, T, X, _bad = two_view_matches(
        8, planar=True, noise=0.0, outliers=0.0, n=300, t=(0.9, 0.15, 0.2), normal=normal
    )
    r = initialize_two_view(uv0, uv1, CAM, PAPER_RULE)
    assert r.status is InitStatus.AMBIGUOUS and not r.success
    # Independent check with OpenCV: decompose the exact homography of the plane and count, per
    # solution, the points that triangulate in front of both cameras.
    K = CAM.K
    nrm = np.asarray(normal) / np.linalg.norm(normal)
    d = float(nrm @ X[0])
    H = K @ (T[:3, :3] + np.outer(T[:3, 3], nrm) / d) @ np.linalg.inv(K)
    rays0, _ = CAM.unproject(uv0)
    rays1, _ = CAM.unproject(uv1)
    x0 = (rays0[:, :2] / rays0[:, 2:]).T
    x1 = (rays1[:, :2] / rays1[:, 2:]).T
    _n, Rs, ts, _ns = cv2.decomposeHomographyMat(H, K)
    in_front = []
    for R, t in zip(Rs, ts, strict=True):
        P1 = np.hstack([R, t.reshape(3, 1)])
        Xh = cv2.triangulatePoints(np.hstack([np.eye(3), np.zeros((3, 1))]), P1, x0, x1)
        Xe = (Xh[:3] / Xh[3]).T
        in_front.append(int(np.sum((Xe[:, 2] > 0) & ((Xe @ R.T + t.reshape(3))[:, 2] > 0))))
    best, second = sorted(in_front)[-1], sorted(in_front)[-2]
    assert best == 300 and second >= 0.75 * best  # ORB-SLAM's rule: no clear winner
