"""PnP (geometry/pnp.py) on synthetic scenes with outliers: poses against the truth, inlier masks
against the known outliers, the refinement against OpenCV's, the covariance against gtsam's marginal,
seeds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraError, CameraModel
from slam_service.geometry.estimator_common import EstimatorError, Method
from slam_service.geometry.lie import se3_inverse, se3_log
from slam_service.geometry.pnp import estimate_pnp, pose_covariance, refine_pnp
from tests.support.cameras import EUROC_CAM0
from tests.support.estimator_scenes import CAMERAS, pnp_scene, rotation_error


@pytest.mark.parametrize("method", ["pycolmap", "opencv"])
@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_pnp_recovers_pose_and_inliers(method: Method, name: str) -> None:
    cam = CAMERAS[name]
    rng = np.random.default_rng(2)
    T_w_c, points_w, pixels, is_in = pnp_scene(cam, rng)
    res = estimate_pnp(points_w, pixels, cam, method=method, threshold_px=2.0, seed=7)
    assert res.success and res.reason == ""
    assert res.T_w_c is not None and res.T_c_w is not None
    assert rotation_error(res.T_w_c[:3, :3], T_w_c[:3, :3]) < 1e-7
    np.testing.assert_allclose(res.T_w_c[:3, 3], T_w_c[:3, 3], atol=1e-6)
    np.testing.assert_allclose(res.T_w_c @ res.T_c_w, np.eye(4), atol=1e-12)
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    assert res.num_inliers == is_in.sum()
    assert res.reprojection_errors[is_in].max() < 1e-6 and res.reprojection_errors[~is_in].min() > 2.0


@pytest.mark.parametrize("method", ["pycolmap", "opencv"])
def test_pnp_with_noise_and_normalised_input(method: Method) -> None:
    cam = EUROC_CAM0
    rng = np.random.default_rng(3)
    T_w_c, points_w, pixels, is_in = pnp_scene(cam, rng, n=400)
    noisy = pixels + rng.normal(scale=0.3, size=pixels.shape)
    res = estimate_pnp(points_w, noisy, cam, method=method, threshold_px=3.0, seed=1)
    assert res.success and res.T_w_c is not None
    assert rotation_error(res.T_w_c[:3, :3], T_w_c[:3, :3]) < 2e-3
    np.testing.assert_allclose(res.T_w_c[:3, 3], T_w_c[:3, 3], atol=1e-2)
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    # The same correspondences as normalised (undistorted) coordinates give the same pose.
    rays, ok = cam.unproject(pixels)
    assert ok.all()
    xy = rays[:, :2] / rays[:, 2:]
    res_n = estimate_pnp(points_w, xy, cam, normalised=True, method=method, seed=1)
    assert res_n.success and res_n.T_w_c is not None
    assert rotation_error(res_n.T_w_c[:3, :3], T_w_c[:3, :3]) < 1e-9
    np.testing.assert_array_equal(res_n.inlier_mask, is_in)


@pytest.mark.parametrize("name", ["pinhole", "euroc", "fisheye"])
def test_refine_pnp_from_a_nearby_pose(name: str) -> None:
    cam = CAMERAS[name]
    rng = np.random.default_rng(4)
    T_w_c, points_w, pixels, is_in = pnp_scene(cam, rng, n=300)
    # 0.2 degrees and 5 mm off: on exact pixels the refinement lands on the true pose.
    T0 = T_w_c.copy()
    T0[:3, :3] = T0[:3, :3] @ Rotation.from_rotvec([0.0, 0.0035, 0.0]).as_matrix()
    T0[:3, 3] += [0.005, 0.0, 0.0]
    res = refine_pnp(points_w, pixels, cam, T0, threshold_px=3.0)
    assert res.success and res.T_w_c is not None
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    assert rotation_error(res.T_w_c[:3, :3], T_w_c[:3, :3]) < 1e-8
    np.testing.assert_allclose(res.T_w_c[:3, 3], T_w_c[:3, 3], atol=1e-8)
    # With 0.3 px of noise its error is what the pose covariance allows: Mahalanobis distance under the
    # chi2(6) 99.9 % bound (the covariance itself is checked against gtsam below).
    noisy = pixels + rng.normal(scale=0.3, size=pixels.shape)
    res = refine_pnp(points_w, noisy, cam, T0, threshold_px=3.0)
    assert res.success and res.T_w_c is not None
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    xi = se3_log(se3_inverse(T_w_c) @ res.T_w_c)
    C = pose_covariance(points_w[is_in], noisy[is_in], cam, T_w_c, sigma_px=0.3)
    assert float(xi @ np.linalg.solve(C, xi)) < 22.46
    # Far from the pose nothing is within the threshold: a failure result, not an exception.
    far = T_w_c.copy()
    far[:3, 3] += [0.5, 0.5, 0.0]
    bad = refine_pnp(points_w, noisy, cam, far, threshold_px=1.0)
    assert not bad.success and bad.T_w_c is None and "within" in bad.reason
    with pytest.raises(EstimatorError, match="T_w_c"):
        refine_pnp(points_w, noisy, cam, np.eye(3))


@pytest.mark.parametrize("name", ["pinhole", "euroc"])
def test_refine_pnp_without_huber_is_opencvs_least_squares(name: str) -> None:
    """With the Huber threshold above every residual, our Gauss-Newton minimises the plain sum of squared
    reprojection errors: the optimum of cv2.solvePnPRefineLM (the oracle) from the same start."""
    import cv2

    cam = CAMERAS[name]
    rng = np.random.default_rng(9)
    T_w_c, points_w, pixels, _ = pnp_scene(cam, rng, n=200, outlier_ratio=0.0)
    noisy = pixels + rng.normal(scale=0.5, size=pixels.shape)
    T0 = T_w_c.copy()
    T0[:3, 3] += [0.003, -0.002, 0.001]
    res = refine_pnp(points_w, noisy, cam, T0, threshold_px=10.0, huber_px=100.0)
    assert res.success and res.T_w_c is not None and res.num_inliers == 200
    T_c_w0 = se3_inverse(T0)
    rvec, _ = cv2.Rodrigues(T_c_w0[:3, :3])
    K, dist = cam.to_opencv()
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, float(np.finfo(np.float64).eps))
    rvec, tvec = cv2.solvePnPRefineLM(
        points_w, noisy, K, dist, rvec, T_c_w0[:3, 3].reshape(3, 1).copy(), criteria
    )
    T_cv = np.eye(4)
    T_cv[:3, :3] = cv2.Rodrigues(rvec)[0]
    T_cv[:3, 3] = tvec.ravel()
    assert res.T_c_w is not None
    np.testing.assert_allclose(res.T_c_w, T_cv, atol=1e-7)  # both stop within 0.1 um of the optimum


def test_pose_covariance_equals_gtsams_marginal() -> None:
    import gtsam
    from gtsam.symbol_shorthand import L, X

    cam = CAMERAS["pinhole"]
    rng = np.random.default_rng(5)
    T_w_c, points_w, pixels, _ = pnp_scene(cam, rng, n=80, outlier_ratio=0.0)
    sigma = 0.7
    C = pose_covariance(points_w, pixels, cam, T_w_c, sigma_px=sigma)
    # The oracle: gtsam's marginal of the pose with the points held by very tight priors.
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    K = gtsam.Cal3_S2(cam.fu, cam.fv, 0.0, cam.cu, cam.cv)
    pix_noise = gtsam.noiseModel.Isotropic.Sigma(2, sigma)
    pt_noise = gtsam.noiseModel.Isotropic.Sigma(3, 1e-9)
    for j, (p, uv) in enumerate(zip(points_w, pixels, strict=True)):
        graph.add(gtsam.GenericProjectionFactorCal3_S2(uv, pix_noise, X(0), L(j), K))
        graph.add(gtsam.PriorFactorPoint3(L(j), p, pt_noise))
        values.insert(L(j), p)
    values.insert(X(0), gtsam.Pose3(T_w_c))
    C_gtsam = gtsam.Marginals(graph, values).marginalCovariance(X(0))
    np.testing.assert_allclose(C, C_gtsam, rtol=1e-5, atol=1e-14)
    # Symmetric positive definite; sigma from the residuals on noisy data is close to the true sigma.
    assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    noisy = pixels + rng.normal(scale=sigma, size=pixels.shape)
    C_est = pose_covariance(points_w, noisy, cam, T_w_c)
    ratio = np.trace(C_est) / np.trace(C)
    assert 0.6 < ratio < 1.5, ratio


def test_pose_covariance_of_degenerate_points_raises() -> None:
    cam = CAMERAS["pinhole"]
    T = np.eye(4)
    one_point = np.tile([[0.1, 0.2, 3.0]], (6, 1))
    uv, _ = cam.project(one_point)
    with pytest.raises(EstimatorError, match="rank"):
        pose_covariance(one_point, uv, cam, T, sigma_px=1.0)
    with pytest.raises(EstimatorError, match="4 matching points"):
        pose_covariance(one_point[:3], uv[:3], cam, T)


@pytest.mark.parametrize("method", ["pycolmap", "opencv"])
def test_pnp_deterministic_under_seed(method: Method) -> None:
    rng = np.random.default_rng(5)
    _T, points_w, pixels, _ = pnp_scene(EUROC_CAM0, rng, outlier_ratio=0.5)
    noisy = pixels + rng.normal(scale=0.5, size=pixels.shape)
    a = estimate_pnp(points_w, noisy, EUROC_CAM0, method=method, seed=11)
    b = estimate_pnp(points_w, noisy, EUROC_CAM0, method=method, seed=11)
    assert a.T_w_c is not None and b.T_w_c is not None
    np.testing.assert_array_equal(a.T_w_c, b.T_w_c)
    np.testing.assert_array_equal(a.inlier_mask, b.inlier_mask)


@pytest.mark.parametrize("method", ["pycolmap", "opencv"])
def test_pnp_failures_are_results(method: Method) -> None:
    rng = np.random.default_rng(6)
    _T, points_w, pixels, _ = pnp_scene(EUROC_CAM0, rng, n=30, outlier_ratio=0.0)
    res = estimate_pnp(points_w[:3], pixels[:3], EUROC_CAM0, method=method)
    assert not res.success and res.T_w_c is None and "needs 4" in res.reason
    assert res.inlier_mask.shape == (3,) and not res.inlier_mask.any()
    # Non-finite correspondences are left out, not fed to the solver.
    bad = pixels.copy()
    bad[:5] = np.nan
    res = estimate_pnp(points_w, bad, EUROC_CAM0, method=method)
    assert res.success and not res.inlier_mask[:5].any() and res.inlier_mask[5:].all()
    assert np.isinf(res.reprojection_errors[:5]).all()


def test_pnp_invalid_inputs_raise() -> None:
    pts, px = np.zeros((10, 3)), np.zeros((10, 2))
    with pytest.raises(EstimatorError, match="threshold_px"):
        estimate_pnp(pts, px, EUROC_CAM0, threshold_px=0.0)
    with pytest.raises(EstimatorError, match="confidence"):
        estimate_pnp(pts, px, EUROC_CAM0, confidence=1.0)
    with pytest.raises(EstimatorError, match="method"):
        estimate_pnp(pts, px, EUROC_CAM0, method="ransac")  # type: ignore[arg-type]
    with pytest.raises(EstimatorError, match="world points"):
        estimate_pnp(pts, px[:5], EUROC_CAM0)
    with pytest.raises(EstimatorError, match=r"\(n, 2\)"):
        estimate_pnp(pts, pts, EUROC_CAM0)
    with pytest.raises(CameraError, match="skew"):
        estimate_pnp(pts, px, CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, skew=2.0), method="opencv")
