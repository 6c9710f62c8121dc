"""The estimators' shared conventions (geometry/estimator_common.py): COLMAP's pixel convention against
pycolmap's own projection, the camera conversion, camera-from-world poses."""

from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from slam_service.geometry.camera import CameraModel
from slam_service.geometry.estimator_common import EstimatorError, cam_from_world_to_T_w_c, to_pycolmap_camera
from slam_service.geometry.pnp import estimate_pnp
from tests.support.estimator_scenes import CAMERAS, pnp_scene, random_T_w_c, rotation_error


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
