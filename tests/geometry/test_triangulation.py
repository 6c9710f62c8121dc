"""Triangulation against closed forms on exact data, cv2.triangulatePoints, gtsam.triangulatePoint3 and
finite differences of the reprojection cost."""

from __future__ import annotations

import math

import cv2
import gtsam
import numpy as np
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.geometry.gtsam_interop import pose_to_gtsam, to_gtsam_cal
from slam_service.geometry.triangulation import (
    TriangulationError,
    TriangulationResult,
    TriangulationStatus,
    refine_point,
    triangulate,
    triangulate_dlt,
    triangulate_midpoint,
)
from tests.support.cameras import EUROC_CAM0

S = TriangulationStatus


def looking_at(centre: np.ndarray, target: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """T_c_w of a camera at ``centre`` whose z axis points at ``target`` (random roll)."""
    z = target - centre
    z /= np.linalg.norm(z)
    x = np.cross(rng.normal(size=3), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_w_c = np.column_stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R_w_c.T
    T[:3, 3] = -R_w_c.T @ centre
    return T


def scene(
    rng: np.random.Generator, n_views: int, n_points: int, baseline: float = 1.0
) -> tuple[np.ndarray, np.ndarray]:
    """Cameras around the origin looking at it, points near the origin: T_c_w (n, 4, 4), points (m, 3)."""
    centres = np.column_stack(
        [rng.uniform(-baseline, baseline, n_views), rng.uniform(-0.3, 0.3, n_views), np.full(n_views, -5.0)]
    )
    T = np.stack([looking_at(c, np.zeros(3), rng) for c in centres])
    return T, rng.uniform(-1.0, 1.0, (n_points, 3))


def to_normalised(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(m, n, 2) normalised coordinates of points X (m, 3) in views T (n, 4, 4)."""
    p_c = np.einsum("nij,mj->mni", T[:, :3, :3], X) + T[:, :3, 3]
    return p_c[..., :2] / p_c[..., 2:]


# --- midpoint ---------------------------------------------------------------------------------------


def test_midpoint_exact_intersection_vectorised() -> None:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(1000, 3)) * 3 + np.array([0.0, 0.0, 10.0])
    o1 = rng.normal(size=(1000, 3))
    o2 = rng.normal(size=(1000, 3)) + np.array([2.0, 0.0, 0.0])
    res = triangulate_midpoint(o1, (X - o1) * rng.uniform(0.1, 5, (1000, 1)), o2, X - o2)
    assert res.points.shape == (1000, 3) and res.status.shape == (1000,) and res.errors.shape == (1000, 2)
    ok = res.parallax >= math.radians(1.0)
    np.testing.assert_allclose(res.points, X, atol=1e-9 * np.abs(X).max())
    np.testing.assert_array_equal(res.ok, ok)
    assert ok.mean() > 0.9
    assert np.abs(res.errors).max() < 1e-9


def test_midpoint_skew_rays_against_least_squares() -> None:
    """Closest points from numpy's least squares on [d1, -d2] [s, t] = o2 - o1 (an independent solve)."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        o1, d1, o2, d2 = rng.normal(size=(4, 3))
        d1[2], d2[2] = abs(d1[2]) + 1, abs(d2[2]) + 1
        (s, t), *_ = np.linalg.lstsq(np.column_stack([d1, -d2]), o2 - o1)
        expected = 0.5 * (o1 + s * d1 + o2 + t * d2)
        res = triangulate_midpoint(o1, d1, o2, d2)
        np.testing.assert_allclose(res.points, expected, atol=1e-12)
        assert res.points.shape == (3,)
        assert res.status_at() == (S.BEHIND_CAMERA if min(s, t) <= 0 else S.OK)
        cos = d1 @ d2 / np.linalg.norm(d1) / np.linalg.norm(d2)
        assert res.parallax == pytest.approx(math.acos(cos), abs=1e-12)


def test_midpoint_failure_codes() -> None:
    o1, o2 = np.zeros(3), np.array([1.0, 0.0, 0.0])
    # Behind: the rays meet at z = -5 (negative ray parameters).
    res = triangulate_midpoint(o1, [-0.1, 0, 1.0], o2, [0.1, 0, 1.0])
    assert res.status_at() == S.BEHIND_CAMERA
    np.testing.assert_allclose(res.points, [0.5, 0, -5.0])
    # Parallel rays: no closest point, NaN.
    res = triangulate_midpoint(o1, [0, 0, 1.0], o2, [0, 0, 2.0])
    assert res.status_at() == S.LOW_PARALLAX and np.isnan(res.points).all()
    # Half a degree of parallax.
    a = math.radians(0.5)
    res = triangulate_midpoint(o1, [0, 0, 1.0], o2, [-math.sin(a), 0, math.cos(a)])
    assert res.status_at() == S.LOW_PARALLAX and np.isfinite(res.points).all()
    assert triangulate_midpoint(
        o1, [0, 0, 1.0], o2, [-math.sin(a), 0, math.cos(a)], min_parallax_rad=0.001
    ).ok
    res = triangulate_midpoint(o1, [0, 0, 0.0], o2, [0, 0, 1.0])
    assert res.status_at() == S.ILL_CONDITIONED
    # Angle errors above a threshold: skew rays 0.2 apart at 5 m.
    res = triangulate_midpoint(o1, [0.1, 0, 1.0], [1.0, 0.2, 0.0], [-0.1, 0, 1.0], max_angle_error_rad=0.01)
    assert res.status_at() == S.HIGH_REPROJECTION_ERROR
    with pytest.raises(TriangulationError, match="d1"):
        triangulate_midpoint(o1, [0, 1.0], o2, [0, 0, 1.0])


# --- DLT --------------------------------------------------------------------------------------------


def test_dlt_exact_n_views() -> None:
    rng = np.random.default_rng(2)
    for n in (2, 3, 7):
        T, X = scene(rng, n, 200)
        res = triangulate_dlt(T, to_normalised(T, X))
        np.testing.assert_allclose(res.points, X, atol=1e-10)
        assert res.ok.all()
        assert res.errors.shape == (200, n) and res.errors.max() < 1e-12


def test_dlt_with_pixel_projection_matrices() -> None:
    rng = np.random.default_rng(3)
    T, X = scene(rng, 4, 100)
    K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]])
    P = K @ T[:, :3, :]
    xy = to_normalised(T, X)
    px = xy @ K[:2, :2].T + K[:2, 2]
    res = triangulate_dlt(P, px, max_error=1e-6)
    np.testing.assert_allclose(res.points, X, atol=1e-9)
    assert res.ok.all()


def test_dlt_matches_opencv_on_noisy_data() -> None:
    rng = np.random.default_rng(4)
    T, X = scene(rng, 2, 300)
    xy = to_normalised(T, X) + rng.normal(scale=1e-3, size=(300, 2, 2))
    res = triangulate_dlt(T, xy)
    Xh = cv2.triangulatePoints(T[0, :3], T[1, :3], xy[:, 0].T.copy(), xy[:, 1].T.copy())
    theirs = (Xh[:3] / Xh[3]).T
    np.testing.assert_allclose(res.points, theirs, atol=1e-9)
    assert np.abs(res.points - X).max() > 1e-4  # the noise did move the points


def test_dlt_failure_codes() -> None:
    rng = np.random.default_rng(5)
    T, X = scene(rng, 2, 1)
    # Both views at one centre: any point on the ray fits, the null space is two-dimensional.
    T_same = T.copy()
    T_same[1] = looking_at(-T[0, :3, :3].T @ T[0, :3, 3], np.array([0.2, 0.0, 0.0]), rng)
    res = triangulate_dlt(T_same, to_normalised(T_same, X))
    assert res.status_at(0) == S.ILL_CONDITIONED and np.isnan(res.points).all()
    # A point behind both cameras projects to the same normalised coordinates as its mirror image.
    behind = 2 * (-T[0, :3, :3].T @ T[0, :3, 3]) - X  # reflected through camera 0's centre
    res = triangulate_dlt(T, to_normalised(T, behind))
    assert res.status_at(0) == S.BEHIND_CAMERA
    # A far point: small parallax.
    far = np.array([[0.0, 0.0, 500.0]])
    res = triangulate_dlt(T, to_normalised(T, far))
    assert res.status_at(0) == S.LOW_PARALLAX
    np.testing.assert_allclose(res.points, far, atol=1e-6 * 500)
    # Inconsistent observations.
    xy = to_normalised(T, X)
    xy[0, 1, 0] += 0.05
    res = triangulate_dlt(T, xy, max_error=1e-3)
    assert res.status_at(0) == S.HIGH_REPROJECTION_ERROR
    with pytest.raises(TriangulationError, match="views"):
        triangulate_dlt(T, xy[:, :1])
    with pytest.raises(TriangulationError, match="views"):
        triangulate_dlt(T[:, :2], xy)
    xy[0, 0, 0] = np.nan
    assert triangulate_dlt(T, xy).status_at(0) == S.ILL_CONDITIONED


# --- nonlinear refinement ------------------------------------------------------------------------------


def noisy_pixels(
    camera: CameraModel, T: np.ndarray, X: np.ndarray, sigma: float, rng: np.random.Generator
) -> np.ndarray:
    p_c = np.einsum("nij,mj->mni", T[:, :3, :3], X) + T[:, :3, 3]
    px, valid = camera.project(p_c)
    assert valid.all()
    return px + rng.normal(scale=sigma, size=px.shape)


def gtsam_refined(cam: CameraModel, T: np.ndarray, px: np.ndarray, start: np.ndarray) -> np.ndarray:
    """gtsam's own least squares on TriangulationFactorCal3DS2, run to tight tolerances (the defaults
    of gtsam.triangulatePoint3(optimize=True) stop at a relative decrease of 1e-5)."""
    cal = to_gtsam_cal(cam)
    assert isinstance(cal, gtsam.Cal3DS2)
    unit = gtsam.noiseModel.Isotropic.Sigma(2, 1.0)
    graph = gtsam.NonlinearFactorGraph()
    for Ti, z in zip(T, px, strict=True):
        camera = gtsam.PinholeCameraCal3DS2(pose_to_gtsam(np.linalg.inv(Ti)), cal)
        graph.add(gtsam.TriangulationFactorCal3DS2(camera, z, unit, 0))
    values = gtsam.Values()
    values.insert(0, start)
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-15)
    params.setAbsoluteErrorTol(1e-15)
    params.setMaxIterations(200)
    return np.asarray(gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize().atPoint3(0))


def test_refine_matches_gtsam() -> None:
    rng = np.random.default_rng(6)
    cam = EUROC_CAM0
    T, X = scene(rng, 4, 30)
    px = noisy_pixels(cam, T, X, 1.0, rng)
    lin = triangulate(cam, T, px, max_iterations=1)
    res = triangulate(cam, T, px)
    poses = [pose_to_gtsam(np.linalg.inv(Ti)) for Ti in T]
    cal = to_gtsam_cal(cam)
    assert isinstance(cal, gtsam.Cal3DS2)
    for i in range(len(X)):
        np.testing.assert_allclose(res.points[i], gtsam_refined(cam, T, px[i], X[i]), atol=1e-9)
        # gtsam's triangulatePoint3 (DLT + a loosely converged refinement) lands close by.
        rough = gtsam.triangulatePoint3(poses, cal, list(px[i]), rank_tol=1e-9, optimize=True)
        np.testing.assert_allclose(res.points[i], rough, atol=1e-2)
    # With 1 px noise a few points have a residual over the default 2 px threshold, and only those fail.
    high = res.errors.max(axis=-1) > 2.0
    assert 0 < high.sum() < 10
    np.testing.assert_array_equal(res.status, np.where(high, S.HIGH_REPROJECTION_ERROR, S.OK))
    assert (np.sum(res.errors**2, -1) <= np.sum(lin.errors**2, -1) + 1e-12).all()


def test_refine_reaches_a_stationary_point_of_the_cost() -> None:
    """Central finite differences of the reprojection cost vanish at the refined point."""
    rng = np.random.default_rng(7)
    T, X = scene(rng, 3, 5)
    px = noisy_pixels(EUROC_CAM0, T, X, 2.0, rng)
    res = refine_point(EUROC_CAM0, T, px, X + rng.normal(scale=0.05, size=X.shape))

    def cost(P: np.ndarray) -> np.ndarray:
        p_c = np.einsum("nij,mj->mni", T[:, :3, :3], P) + T[:, :3, 3]
        proj, _ = EUROC_CAM0.project(p_c)
        return np.sum((proj - px) ** 2, axis=(-1, -2))

    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        grad = (cost(res.points + e) - cost(res.points - e)) / (2 * h)
        assert np.abs(grad).max() < 1e-2  # cost ~ 10 px^2, its gradient in px^2/m at a 1e-6 m step
    np.testing.assert_allclose(np.sum(res.errors**2, -1), cost(res.points), rtol=1e-12)


def test_refine_exact_data_and_batch_shapes() -> None:
    rng = np.random.default_rng(8)
    T, X = scene(rng, 3, 12)
    px = noisy_pixels(EUROC_CAM0, T, X, 0.0, rng)
    start = X + rng.normal(scale=0.1, size=X.shape)
    res = refine_point(EUROC_CAM0, T, px.reshape(3, 4, 3, 2), start.reshape(3, 4, 3))
    assert res.points.shape == (3, 4, 3) and res.status.shape == (3, 4) and res.errors.shape == (3, 4, 3)
    np.testing.assert_allclose(res.points.reshape(-1, 3), X, atol=1e-9)
    assert res.ok.all()
    single = refine_point(EUROC_CAM0, T, px[0], start[0])
    assert single.points.shape == (3,) and single.status_at() == S.OK
    np.testing.assert_allclose(single.points, X[0], atol=1e-9)


def test_triangulate_end_to_end_with_distortion() -> None:
    rng = np.random.default_rng(9)
    T, X = scene(rng, 5, 100)
    res = triangulate(EUROC_CAM0, T, noisy_pixels(EUROC_CAM0, T, X, 0.0, rng))
    np.testing.assert_allclose(res.points, X, atol=1e-9)
    assert res.ok.all() and res.errors.max() < 1e-6


def test_refine_failure_codes() -> None:
    rng = np.random.default_rng(10)
    T, X = scene(rng, 3, 1)
    px = noisy_pixels(EUROC_CAM0, T, X, 0.0, rng)
    bad = px.copy()
    bad[0, 2] += 25.0  # one observation 25 px off
    res = triangulate(EUROC_CAM0, T, bad)
    assert res.status_at(0) == S.HIGH_REPROJECTION_ERROR and res.errors.max() > 2.0
    # Starting behind the cameras: no pixel there, reported as behind.
    centre = -T[0, :3, :3].T @ T[0, :3, 3]
    res = refine_point(EUROC_CAM0, T, px, 2 * centre - X)
    assert res.status_at(0) == S.BEHIND_CAMERA
    # A pixel that does not unproject (NaN) cannot start the refinement.
    nan = px.copy()
    nan[0, 1] = np.nan
    res = triangulate(EUROC_CAM0, T, nan)
    assert res.status_at(0) == S.ILL_CONDITIONED and np.isnan(res.points).all()
    with pytest.raises(TriangulationError, match="shapes"):
        refine_point(EUROC_CAM0, T, px[:, :2], X)
    with pytest.raises(TriangulationError, match="T_c_w"):
        refine_point(EUROC_CAM0, T[0], px, X)


def test_low_parallax_refined() -> None:
    rng = np.random.default_rng(11)
    T, _ = scene(rng, 2, 1, baseline=0.01)
    far = np.array([[0.0, 0.5, 30.0]])
    res = triangulate(EUROC_CAM0, T, noisy_pixels(EUROC_CAM0, T, far, 0.0, rng))
    assert res.status_at(0) == S.LOW_PARALLAX
    assert isinstance(res, TriangulationResult) and res.parallax[0] < math.radians(1.0)
