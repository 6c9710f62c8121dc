"""PnP and essential-matrix wrappers on synthetic scenes with outliers: poses against the truth, inlier
masks against the known outliers, COLMAP's pixel convention, seeds."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan
from slam_service.geometry.estimators import (
    EstimatorError,
    Method,
    cam_from_world_to_T_w_c,
    estimate_essential,
    estimate_pnp,
    pose_covariance,
    refine_pnp,
    to_pycolmap_camera,
)
from slam_service.geometry.lie import se3_inverse, se3_log
from tests.support.cameras import EUROC_CAM0

CAMERAS = {
    "pinhole": CameraModel(640, 480, 500.0, 505.0, 319.5, 239.5),
    "euroc": EUROC_CAM0,
    "radtan-k3": CameraModel(640, 480, 500.0, 505.0, 320.0, 240.0, distortion=RadTan(-0.2, 0.05, 1e-3, -1e-3, 0.01)),
    "fisheye": CameraModel(
        512, 512, 190.97847715, 190.97330705, 254.93170606, 256.89744290,
        distortion=Equidistant(0.0034823894, 0.0007150348, -0.0020532361, 0.0002029367),
    ),
}  # fmt: skip


def rotation_error(R1: np.ndarray, R2: np.ndarray) -> float:
    return float(Rotation.from_matrix(R1.T @ R2).magnitude())


def random_T_w_c(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rng.normal(scale=0.3, size=3)).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


def pnp_scene(
    cam: CameraModel, rng: np.random.Generator, n: int = 300, outlier_ratio: float = 0.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(T_w_c, points_w, pixels, is_inlier): points seen inside the image, outliers >= 20 px off."""
    T_w_c = random_T_w_c(rng)
    rays, ok = cam.unproject(
        np.column_stack([rng.uniform(0, cam.width - 1, 3 * n), rng.uniform(0, cam.height - 1, 3 * n)])
    )
    rays = rays[ok][:n]
    p_c = rays * rng.uniform(2.0, 10.0, (n, 1))
    points_w = p_c @ T_w_c[:3, :3].T + T_w_c[:3, 3]
    pixels, valid = cam.project(p_c)
    assert valid.all()
    is_in = rng.uniform(size=n) >= outlier_ratio
    angle = rng.uniform(-np.pi, np.pi, n)
    offset = rng.uniform(20.0, 80.0, n)[:, None] * np.column_stack([np.cos(angle), np.sin(angle)])
    pixels = np.where(is_in[:, None], pixels, pixels + offset)
    return T_w_c, points_w, pixels, is_in


# --- conventions --------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_pycolmap_camera_matches_ours_with_half_pixel_shift(name: str) -> None:
    """COLMAP puts (0.5, 0.5) at the centre of the top-left pixel: its pixels are ours + 0.5."""
    cam = CAMERAS[name]
    colmap = to_pycolmap_camera(cam)
    assert colmap.model.name == {"pinhole": "PINHOLE", "euroc": "OPENCV", "radtan-k3": "FULL_OPENCV"}.get(
        name, "OPENCV_FISHEYE"
    )
    rng = np.random.default_rng(0)
    p_c = np.column_stack([rng.uniform(-0.8, 0.8, (200, 2)), np.ones(200)]) * rng.uniform(1, 5, (200, 1))
    ours, _ = cam.project(p_c)
    theirs = np.asarray(colmap.img_from_cam(p_c))
    np.testing.assert_allclose(theirs, ours + 0.5, atol=1e-9)
    back = np.asarray(colmap.cam_from_img(ours + 0.5))
    np.testing.assert_allclose(back, p_c[:, :2] / p_c[:, 2:], atol=1e-6)


def test_skew_is_rejected_by_pycolmap_conversion() -> None:
    with pytest.raises(EstimatorError, match="skew"):
        to_pycolmap_camera(CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, skew=1.0))


def test_cam_from_world_to_T_w_c() -> None:
    rng = np.random.default_rng(1)
    T_c_w = np.linalg.inv(random_T_w_c(rng))
    T_w_c, T_c_w_out = cam_from_world_to_T_w_c(T_c_w[:3])
    np.testing.assert_allclose(T_w_c, np.linalg.inv(T_c_w), atol=1e-12)
    np.testing.assert_allclose(T_c_w_out, T_c_w, atol=0)
    T_w_c4, _ = cam_from_world_to_T_w_c(T_c_w)
    np.testing.assert_allclose(T_w_c4, T_w_c, atol=0)
    # pycolmap's Rigid3d.matrix() is the same 3x4 cam_from_world.
    rigid = pycolmap.Rigid3d(T_c_w[:3])
    np.testing.assert_allclose(cam_from_world_to_T_w_c(rigid.matrix())[0], T_w_c, atol=1e-12)
    with pytest.raises(EstimatorError, match="3x4 or 4x4"):
        cam_from_world_to_T_w_c(np.eye(3))


# --- PnP ----------------------------------------------------------------------------------------------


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


def test_pycolmap_without_half_pixel_shift_would_be_biased() -> None:
    """Calling pycolmap with our pixels unshifted moves the pose: the +0.5 is not cosmetic."""
    cam = CAMERAS["pinhole"]
    rng = np.random.default_rng(4)
    T_w_c, points_w, pixels, _ = pnp_scene(cam, rng, outlier_ratio=0.0)
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.random_seed = 0
    raw = pycolmap.estimate_and_refine_absolute_pose(pixels, points_w, to_pycolmap_camera(cam), options)
    assert raw is not None
    T_w_c_raw, _ = cam_from_world_to_T_w_c(raw["cam_from_world"].matrix())
    assert rotation_error(T_w_c_raw[:3, :3], T_w_c[:3, :3]) > 1e-4
    ours = estimate_pnp(points_w, pixels, cam, seed=0)
    assert ours.T_w_c is not None and rotation_error(ours.T_w_c[:3, :3], T_w_c[:3, :3]) < 1e-9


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


# --- essential matrix ---------------------------------------------------------------------------------


def two_view_scene(
    cam1: CameraModel, cam2: CameraModel, rng: np.random.Generator, n: int = 300, outlier_ratio: float = 0.3
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(R, t_unit, px1, px2, is_inlier) with p_c2 = R p_c1 + t; outliers far from their epipolar lines."""
    R = Rotation.from_rotvec([0.05, -0.15, 0.03]).as_matrix()
    t = np.array([-1.0, 0.1, 0.2])
    rays, ok = cam1.unproject(
        np.column_stack([rng.uniform(0, cam1.width - 1, 4 * n), rng.uniform(0, cam1.height - 1, 4 * n)])
    )
    p1 = rays[ok] * rng.uniform(3.0, 12.0, (np.count_nonzero(ok), 1))
    p2 = p1 @ R.T + t
    px1, v1 = cam1.project(p1)
    px2, v2 = cam2.project(p2)
    keep = np.flatnonzero(v1 & v2)[:n]
    assert keep.size == n
    px1, px2 = px1[keep], px2[keep]
    is_in = rng.uniform(size=n) >= outlier_ratio
    # Outliers: a pixel elsewhere in image 2, kept only if it is > 10 px (Sampson) off the epipolar line.
    tn = t / np.linalg.norm(t)
    E = np.array([[0, -tn[2], tn[1]], [tn[2], 0, -tn[0]], [-tn[1], tn[0], 0]]) @ R
    r1, _ = cam1.unproject(px1)
    for i in np.flatnonzero(~is_in):
        while True:
            cand = np.array([rng.uniform(0, cam2.width - 1), rng.uniform(0, cam2.height - 1)])
            r2, ok2 = cam2.unproject(cand)
            if not ok2:
                continue
            x1 = r1[i] / r1[i, 2]
            x2 = r2 / r2[2]
            l2, l1 = E @ x1, E.T @ x2
            sampson = abs(x2 @ E @ x1) / np.sqrt(l2[0] ** 2 + l2[1] ** 2 + l1[0] ** 2 + l1[1] ** 2)
            if sampson * cam2.fu > 10.0:
                px2[i] = cand
                break
    return R, tn, px1, px2, is_in


@pytest.mark.parametrize("method", ["opencv", "pycolmap"])
@pytest.mark.parametrize("name", ["pinhole", "euroc", "fisheye"])
def test_essential_recovers_relative_pose(method: Method, name: str) -> None:
    cam = CAMERAS[name]
    rng = np.random.default_rng(8)
    R, t, px1, px2, is_in = two_view_scene(cam, cam, rng)
    res = estimate_essential(px1, px2, cam, method=method, threshold_px=1.0, seed=3)
    assert res.success and res.E is not None and res.R is not None and res.t is not None
    assert rotation_error(res.R, R) < 1e-7
    np.testing.assert_allclose(res.t, t, atol=1e-7)
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    # E = [t]x R and the epipolar constraint x2^T E x1 = 0 on the inliers.
    r1, _ = cam.unproject(px1[is_in])
    r2, _ = cam.unproject(px2[is_in])
    assert np.abs(np.einsum("ni,ij,nj->n", r2, res.E, r1)).max() < 1e-8
    np.testing.assert_allclose(np.linalg.svd(res.E, compute_uv=False), [1.0, 1.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("method", ["opencv", "pycolmap"])
def test_essential_two_cameras_normalised_and_seeded(method: Method) -> None:
    cam1, cam2 = EUROC_CAM0, CAMERAS["radtan-k3"]
    rng = np.random.default_rng(9)
    R, t, px1, px2, is_in = two_view_scene(cam1, cam2, rng)
    noisy2 = px2 + rng.normal(scale=0.2, size=px2.shape)
    res = estimate_essential(px1, noisy2, cam1, cam2, method=method, threshold_px=2.0, seed=5)
    assert res.success and res.R is not None and res.t is not None
    assert rotation_error(res.R, R) < 2e-3
    np.testing.assert_allclose(res.t, t, atol=1e-2)
    np.testing.assert_array_equal(res.inlier_mask, is_in)
    again = estimate_essential(px1, noisy2, cam1, cam2, method=method, threshold_px=2.0, seed=5)
    assert again.R is not None
    np.testing.assert_array_equal(again.R, res.R)
    # Normalised input: undistorted coordinates of each camera.
    r1, _ = cam1.unproject(px1)
    r2, _ = cam2.unproject(px2)
    res_n = estimate_essential(
        r1[:, :2] / r1[:, 2:],
        r2[:, :2] / r2[:, 2:],
        cam1,
        cam2,
        normalised=True,
        method=method,
        seed=5,
    )
    assert res_n.success and res_n.R is not None
    assert rotation_error(res_n.R, R) < 1e-7
    np.testing.assert_array_equal(res_n.inlier_mask, is_in)


def test_essential_failures() -> None:
    rng = np.random.default_rng(10)
    _R, _t, px1, px2, _ = two_view_scene(EUROC_CAM0, EUROC_CAM0, rng, n=20, outlier_ratio=0.0)
    res = estimate_essential(px1[:4], px2[:4], EUROC_CAM0)
    assert not res.success and res.E is None and "needs 5" in res.reason
    with pytest.raises(EstimatorError, match="but 5 in image 2"):
        estimate_essential(px1, px2[:5], EUROC_CAM0)
    with pytest.raises(EstimatorError, match="max_iterations"):
        estimate_essential(px1, px2, EUROC_CAM0, max_iterations=0)
