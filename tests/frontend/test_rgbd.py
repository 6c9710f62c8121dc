"""RGB-D depth lookup and back-projection against analytic planes (closed form), OpenCV's projection
and undistortion, and the 7-Scenes camera.yaml / depth images."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from pydantic import ValidationError

from slam_service.config import RgbdConfig
from slam_service.frontend.rgbd import (
    DepthOptions,
    RgbdError,
    backproject,
    lookup_depth,
    rgbd_measurements,
    valid_depth_mask,
    virtual_u_right,
)
from slam_service.geometry.camera import CameraModel, RadTan

# 7-Scenes (../shared/data/tum_7scenes_a/camera.yaml): 640x480, f = 585, c = (320, 240).
CAM = CameraModel(640, 480, 585.0, 585.0, 320.0, 240.0)
N = np.array([0.2, -0.3, -1.0]) / np.linalg.norm([0.2, -0.3, -1.0])
C = float(N @ np.array([0.0, 0.0, 2.5]))  # plane n . p = c through (0, 0, 2.5)


def _plane_depth(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """z of the plane n . p = c along the pinhole ray of pixel (u, v): p = z (x, y, 1)."""
    x, y = (u - CAM.cu) / CAM.fu, (v - CAM.cv) / CAM.fv
    return C / (N[0] * x + N[1] * y + N[2])


def _depth_image(scale: float) -> np.ndarray:
    vv, uu = np.mgrid[0:480, 0:640].astype(np.float64)
    return np.rint(_plane_depth(uu, vv) * scale).astype(np.uint16)


def test_plane_depth_is_recovered() -> None:
    img = _depth_image(1000.0)
    rng = np.random.default_rng(0)
    uv = np.column_stack([rng.uniform(2, 637, 500), rng.uniform(2, 477, 500)])
    z = lookup_depth(img, uv, DepthOptions(depth_scale=1000.0))
    assert np.all(np.isfinite(z))
    # The median of 3x3 quantised depths at the nearest pixel: within 1 mm quantisation plus the slope
    # of the plane over half a pixel.
    z_true = _plane_depth(uv[:, 0], uv[:, 1])
    np.testing.assert_allclose(z, z_true, atol=2e-3)
    # Shapes broadcast over leading dimensions.
    assert lookup_depth(img, uv.reshape(5, 100, 2)).shape == (5, 100)


def test_invalid_values_holes_and_borders() -> None:
    opt = DepthOptions(depth_scale=5000.0, depth_invalid=(0.0, 65535.0))
    img = _depth_image(5000.0)
    uv = np.array([[100.0, 100.0], [200.0, 300.0], [400.0, 50.0]])
    # Up to 4 invalid pixels of 9 are tolerated (min_valid = 5); the median of the rest is used.
    for k, (u, v) in enumerate(uv.astype(int)):
        img[v - 1 : v + 1, u - 1 : u + 1] = (0, 65535, 0)[k]
    z = lookup_depth(img, uv, opt)
    np.testing.assert_allclose(z, _plane_depth(uv[:, 0], uv[:, 1]), atol=2e-3)
    img[99:102, 99:102] = 0  # a full hole
    assert np.isnan(lookup_depth(img, uv[:1], opt))[0]
    # 65535 counts as a measurement when camera.yaml does not list it as invalid.
    img2 = np.full((10, 10), 65535, np.uint16)
    assert np.isnan(lookup_depth(img2, [[5.0, 5.0]], opt))[0]
    assert lookup_depth(
        img2, [[5.0, 5.0]], DepthOptions(depth_scale=5000.0, depth_invalid=(0.0,), max_depth=20.0)
    )[0] == pytest.approx(65535 / 5000.0)
    # At a corner only 4 of 9 window pixels exist: not enough with min_valid = 5, enough with 4.
    corner = [[0.2, -0.3]]
    assert np.isnan(lookup_depth(img, corner, opt))[0]
    assert np.isfinite(
        lookup_depth(img, corner, DepthOptions(depth_scale=5000.0, reading=RgbdConfig(min_valid=4)))
    )[0]
    # Outside the image (pixel-centre convention: the image spans [-0.5, W - 0.5)) and NaN keypoints.
    out = lookup_depth(img, [[-0.6, 10.0], [639.5, 10.0], [10.0, 479.6], [np.nan, 3.0]], opt)
    assert np.all(np.isnan(out))
    mask = valid_depth_mask(np.array([0, 1, 65535, 70]), opt)
    np.testing.assert_array_equal(mask, [False, True, False, True])


def test_discontinuities_and_range_are_rejected() -> None:
    img = _depth_image(1000.0)
    img[:, 300:] = 1200  # an occluding board at 1.2 m in front of the plane (right half)
    opt = DepthOptions(depth_scale=1000.0)
    uv = np.array([[299.4, 200.0], [300.0, 200.0], [290.0, 200.0], [320.0, 200.0]])
    z = lookup_depth(img, uv, opt)
    # At the edge the window straddles 1.2 m and ~2.5 m: rejected; off the edge: the right surface.
    assert np.isnan(z[0]) and np.isnan(z[1])
    assert z[2] == pytest.approx(_plane_depth(np.array([290.0]), np.array([200.0]))[0], abs=2e-3)
    assert z[3] == pytest.approx(1.2)
    # A gentle slope passes, a steep one (more than 5 % over the window) does not.
    ramp = np.tile(np.arange(640, dtype=np.float64), (480, 1))
    gentle = (2000.0 + 2.0 * ramp).astype(np.uint16)  # at u = 100: spread 4 mm / 2.2 m = 0.2 %
    steep = (1000.0 + 40.0 * ramp).astype(np.uint16)  # at u = 10: spread 80 mm / 1.4 m = 5.7 %
    assert lookup_depth(gentle, [[100.0, 100.0]], opt)[0] == pytest.approx(2.2)
    assert np.isnan(lookup_depth(steep, [[10.0, 100.0]], opt))[0]
    assert lookup_depth(
        steep, [[10.0, 100.0]], DepthOptions(depth_scale=1000.0, reading=RgbdConfig(max_relative_spread=0.06))
    )[0] == pytest.approx(1.4)
    # Range limits.
    assert np.isnan(lookup_depth(img, [[320.0, 200.0]], DepthOptions(depth_scale=1000.0, min_depth=1.5)))[0]
    assert np.isnan(lookup_depth(img, [[100.0, 200.0]], DepthOptions(depth_scale=1000.0, max_depth=2.0)))[0]


def test_float_depth_in_metres() -> None:
    vv, uu = np.mgrid[0:480, 0:640].astype(np.float64)
    depth = _plane_depth(uu, vv)
    depth[10:20, 10:20] = np.nan
    opt = DepthOptions(depth_scale=1.0, depth_invalid=())
    z = lookup_depth(depth.astype(np.float32), [[15.0, 15.0], [300.0, 300.0]], opt)
    assert np.isnan(z[0])
    assert z[1] == pytest.approx(_plane_depth(np.array([300.0]), np.array([300.0]))[0], rel=1e-6)


def test_backprojection_lies_on_the_plane_and_reprojects_with_opencv() -> None:
    cam = CameraModel(640, 480, 585.0, 583.0, 318.0, 242.0, distortion=RadTan(-0.2, 0.05, 1e-3, -5e-4, 0.01))
    rng = np.random.default_rng(1)
    uv = np.column_stack([rng.uniform(0, 639, 300), rng.uniform(0, 479, 300)])
    z = rng.uniform(0.5, 5.0, 300)
    pts, ok = backproject(cam, uv, z)
    assert ok.all()
    np.testing.assert_allclose(pts[:, 2], z, rtol=1e-12)
    K, dist = cam.to_opencv()
    proj, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(proj.reshape(-1, 2), uv, atol=1e-6)
    # Missing depth gives NaN and invalid.
    pts2, ok2 = backproject(cam, uv[:3], np.array([np.nan, -1.0, 2.0]))
    np.testing.assert_array_equal(ok2, [False, False, True])
    assert np.all(np.isnan(pts2[:2]))
    with pytest.raises(RgbdError, match="does not match"):
        backproject(cam, uv, z[:10])


def test_measurements_of_a_plane_and_the_virtual_right_camera() -> None:
    img = _depth_image(1000.0)
    rng = np.random.default_rng(2)
    uv = np.column_stack([rng.uniform(5, 635, 200), rng.uniform(5, 475, 200)])
    m = rgbd_measurements(img, uv, CAM, DepthOptions(depth_scale=1000.0, virtual_baseline=0.08))
    assert m.valid.all()
    # Back-projected points lie on the plane n . p = c (up to quantisation and the half-pixel slope).
    np.testing.assert_allclose(m.points_c @ N, C, atol=3e-3)
    # The virtual right camera at +b along x (a pinhole projection of p - (b, 0, 0)) sees u_right.
    shifted = m.points_c - np.array([0.08, 0.0, 0.0])
    u_r = CAM.fu * shifted[:, 0] / shifted[:, 2] + CAM.cu
    np.testing.assert_allclose(m.u_right, u_r, atol=1e-9)
    np.testing.assert_allclose(virtual_u_right(uv, m.depth, CAM.fu, 0.08), uv[:, 0] - CAM.fu * 0.08 / m.depth)
    assert np.isnan(virtual_u_right([[1.0, 2.0]], [0.0], 500.0)[0])
    with pytest.raises(RgbdError, match="depth image is"):
        rgbd_measurements(img[:100], uv, CAM)


def test_distorted_camera_uses_the_undistorted_pixel() -> None:
    cam = CameraModel(640, 480, 585.0, 585.0, 320.0, 240.0, distortion=RadTan(-0.25, 0.07))
    img = np.full((480, 640), 2000, np.uint16)
    uv = np.array([[30.0, 40.0], [600.0, 450.0], [320.0, 240.0]])
    m = rgbd_measurements(img, uv, cam, DepthOptions(depth_scale=1000.0))
    K, dist = cam.to_opencv()
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-14)
    und = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, R=None, P=K, criteria=criteria).reshape(-1, 2)
    np.testing.assert_allclose(m.uv_pinhole, und, atol=1e-4)
    np.testing.assert_allclose(m.u_right, und[:, 0] - 585.0 * 0.08 / 2.0, atol=1e-4)


def test_options_are_validated() -> None:
    with pytest.raises(ValidationError, match="window must be odd"):
        RgbdConfig(window=4)
    with pytest.raises(ValidationError, match="min_valid"):
        RgbdConfig(window=3, min_valid=10)
    with pytest.raises(RgbdError, match="depth_scale"):
        DepthOptions(depth_scale=0.0)
    with pytest.raises(RgbdError, match="max_depth"):
        DepthOptions(min_depth=5.0, max_depth=1.0)
    with pytest.raises(RgbdError, match="2-D"):
        lookup_depth(np.zeros((4, 4, 3), np.uint16), [[1.0, 1.0]])
    with pytest.raises(RgbdError, match="uv"):
        lookup_depth(np.zeros((4, 4), np.uint16), [1.0, 1.0, 1.0])


@pytest.mark.shared_data
def test_seven_scenes_depth_with_its_camera_yaml(shared_data: Path) -> None:
    root = shared_data / "tum_7scenes_a"
    y = yaml.safe_load((root / "camera.yaml").read_text())
    opt = DepthOptions(depth_scale=float(y["depth_scale"]), depth_invalid=tuple(y["depth_invalid"]))
    cam = CameraModel(y["width"], y["height"], y["fu"], y["fv"], y["cu"], y["cv"])
    raw = cv2.imread(str(sorted((root / "depth").glob("*.png"))[0]), cv2.IMREAD_UNCHANGED)
    assert raw is not None
    assert raw.dtype == np.uint16 and raw.shape == (cam.height, cam.width)
    vv, uu = np.mgrid[8:472:8, 8:632:8]
    uv = np.column_stack([uu.ravel(), vv.ravel()]).astype(np.float64)
    z = lookup_depth(raw, uv, opt)
    ok = np.isfinite(z)
    assert ok.mean() > 0.5
    # Where all 9 raw values are valid and equal the centre, the lookup is exactly centre / depth_scale.
    win = np.stack([raw[vv.ravel() + dv, uu.ravel() + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], axis=1)
    flat = np.all(win == win[:, 4:5], axis=1) & (win[:, 4] > 0) & (win[:, 4] < 65535)
    assert flat.any()
    np.testing.assert_allclose(z[flat], win[flat, 4] / opt.depth_scale)
    # Pixels whose window holds no valid value never get a depth.
    assert np.all(np.isnan(z[np.all(~valid_depth_mask(win, opt), axis=1)]))
    assert np.nanmin(z) >= opt.min_depth and np.nanmax(z) <= opt.max_depth
