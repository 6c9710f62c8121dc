"""Essential-matrix estimation (geometry/essential.py) on synthetic two-view scenes with outliers: the
relative pose against the truth, inlier masks against the known outliers, E = [t]x R, seeds."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam_service.geometry.camera import CameraModel
from slam_service.geometry.essential import estimate_essential
from slam_service.geometry.estimator_common import EstimatorError, Method
from tests.support.cameras import EUROC_CAM0
from tests.support.estimator_scenes import CAMERAS, rotation_error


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
