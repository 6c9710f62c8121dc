"""Stereo rectification (frontend/rectification.py) against the scene geometry and our camera model:
correspondences on one row, the remap tables against our projection, bad pairs refused."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from slam_service.frontend.rectification import RectifiedStereo, StereoError, stereo_rectify
from slam_service.geometry.camera import CameraModel, Equidistant
from slam_service.geometry.lie import make_se3, se3_inverse, so3_exp, transform_points
from tests.frontend.scenes import euroc_pair


@pytest.fixture(scope="module")
def euroc(shared_data: Path) -> tuple[CameraModel, np.ndarray, CameraModel, np.ndarray, RectifiedStereo]:
    return euroc_pair(shared_data)


def _bilinear(table: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample a remap table at (sub-pixel) rectified pixels with cv2.remap (an independent lookup)."""
    mx = uv[:, 0].astype(np.float32).reshape(1, -1)
    my = uv[:, 1].astype(np.float32).reshape(1, -1)
    return cv2.remap(table, mx, my, cv2.INTER_LINEAR).reshape(-1).astype(np.float64)


def _scene_points(rng: np.random.Generator, n: int) -> np.ndarray:
    """Points in cam0 coordinates, 1-10 m in front, inside the field of view."""
    z = rng.uniform(1.0, 10.0, n)
    return np.column_stack([rng.uniform(-0.6, 0.6, n) * z, rng.uniform(-0.4, 0.4, n) * z, z])


@pytest.mark.shared_data
def test_euroc_rectification_puts_correspondences_on_one_row(euroc) -> None:  # type: ignore[no-untyped-def]
    cam0, T_b_c0, cam1, T_b_c1, rs = euroc
    T_c1_c0 = se3_inverse(T_b_c1) @ T_b_c0
    # Rectification only rotates the cameras about their centres: the baseline is the centre distance.
    assert rs.baseline == pytest.approx(np.linalg.norm(T_c1_c0[:3, 3]), rel=1e-9)
    assert rs.baseline == pytest.approx(0.110, abs=0.001)
    assert rs.camera.distortion is None and rs.camera.width == 752 and rs.camera.height == 480
    rng = np.random.default_rng(3)
    p_c0 = _scene_points(rng, 2000)
    raw0, ok0 = cam0.project(p_c0)
    raw1, ok1 = cam1.project(transform_points(T_c1_c0, p_c0))
    ok = ok0 & ok1
    left, vl = rs.rectify_points(raw0[ok], 0)
    right, vr = rs.rectify_points(raw1[ok], 1)
    inside = vl & vr & rs.camera.in_image(left) & rs.camera.in_image(right)
    assert inside.sum() > 500
    left, right = left[inside], right[inside]
    np.testing.assert_array_less(np.abs(left[:, 1] - right[:, 1]), 0.1)
    # The rectified left frame is R_rect_c0 p_c0; depth from disparity is its z.
    p_rect = p_c0[ok][inside] @ rs.R_rect_c0.T
    z = rs.bf / (left[:, 0] - right[:, 0])
    np.testing.assert_allclose(z, p_rect[:, 2], rtol=1e-6)
    # The right rectified camera is the left one moved by +baseline along x.
    proj_r, _ = rs.camera.project(p_rect - np.array([rs.baseline, 0.0, 0.0]))
    np.testing.assert_allclose(proj_r, right, atol=1e-6)
    # T_w_c0 = T_w_rect @ [R_rect_c0 | 0].
    T_w_rect = make_se3(so3_exp(np.array([0.1, -0.2, 0.3])), np.array([1.0, 2.0, 3.0]))
    T_w_c0 = T_w_rect @ rs.T_rect_c0
    np.testing.assert_allclose(
        transform_points(T_w_c0, p_c0[:5]), transform_points(T_w_rect, p_c0[:5] @ rs.R_rect_c0.T)
    )
    # OpenCV's remap tables (its own distortion code) send rectified pixels to our model's raw pixels.
    for table_x, table_y, rect, raw in (
        (rs.map0_x, rs.map0_y, left, raw0[ok][inside]),
        (rs.map1_x, rs.map1_y, right, raw1[ok][inside]),
    ):
        got = np.column_stack([_bilinear(table_x, rect), _bilinear(table_y, rect)])
        np.testing.assert_array_less(np.linalg.norm(got - raw, axis=1), 0.05)


def test_fisheye_pair_rectifies_to_rows() -> None:
    cam0 = CameraModel(640, 480, 280.0, 280.0, 320.0, 240.0, distortion=Equidistant(0.01, -0.005, 0.001, 0.0))
    cam1 = CameraModel(640, 480, 282.0, 281.0, 318.0, 243.0, distortion=Equidistant(0.012, -0.004, 0.0, 0.0))
    T_c1_c0 = make_se3(so3_exp(np.array([0.01, -0.02, 0.005])), np.array([-0.12, 0.003, 0.002]))
    rs = stereo_rectify(cam0, cam1, T_c1_c0)
    assert rs.baseline == pytest.approx(np.linalg.norm(T_c1_c0[:3, 3]), rel=1e-6)
    p_c0 = _scene_points(np.random.default_rng(4), 1000)
    raw0, ok0 = cam0.project(p_c0)
    raw1, ok1 = cam1.project(transform_points(T_c1_c0, p_c0))
    left, vl = rs.rectify_points(raw0[ok0 & ok1], 0)
    right, vr = rs.rectify_points(raw1[ok0 & ok1], 1)
    sel = vl & vr
    assert sel.sum() > 500
    np.testing.assert_array_less(np.abs(left[sel, 1] - right[sel, 1]), 1e-6)


def test_rectification_rejects_bad_pairs() -> None:
    cam = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)
    right_of = make_se3(np.eye(3), np.array([-0.1, 0.0, 0.0]))  # cam1 at +x of cam0
    assert stereo_rectify(cam, cam, right_of).baseline == pytest.approx(0.1)
    with pytest.raises(StereoError, match="left of cam0"):
        stereo_rectify(cam, cam, se3_inverse(right_of))
    with pytest.raises(StereoError, match="vertically"):
        stereo_rectify(cam, cam, make_se3(np.eye(3), np.array([0.0, -0.1, 0.0])))
    with pytest.raises(StereoError, match="zero translation"):
        stereo_rectify(cam, cam, np.eye(4))
    with pytest.raises(StereoError, match="image size"):
        stereo_rectify(cam, CameraModel(320, 240, 250.0, 250.0, 160.0, 120.0), right_of)
    with pytest.raises(StereoError, match="4x4"):
        stereo_rectify(cam, cam, np.eye(3))
    rs = stereo_rectify(cam, cam, right_of)
    with pytest.raises(StereoError, match="480x640"):
        rs.rectify(np.zeros((10, 10), np.uint8), np.zeros((480, 640), np.uint8))
    rig = rs.to_stereo_rig()
    assert rig.kind == "stereo" and rig.baseline == rs.baseline and rig.camera == rs.camera
