"""Sparse stereo matching (frontend/stereo.py) against rendered and exactly shifted images (oracles: the
simulator's ray casting, cv2.warpAffine, analytic plane depth); rectification is test_rectification.py."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from pydantic import ValidationError

from slam_service.config import DetectorConfig, StereoKltConfig, StereoMatchConfig
from slam_service.frontend.features import FeatureDetector, Features
from slam_service.frontend.rectification import RectifiedStereo, StereoError
from slam_service.frontend.stereo import left_right_check, match_stereo, match_stereo_klt
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_inverse
from slam_service.sim.render import CameraRenderer
from slam_service.sim.world import surface_texture
from tests.frontend.scenes import euroc_pair, plane_world

# the detector's pyramid scale, which the descriptor matcher's octaves are in
SCALE = DetectorConfig().orb_scale_factor


@pytest.fixture(scope="module")
def euroc(shared_data: Path) -> tuple[CameraModel, np.ndarray, CameraModel, np.ndarray, RectifiedStereo]:
    return euroc_pair(shared_data)


def _detector(name: str = "harris") -> FeatureDetector:
    return FeatureDetector(DetectorConfig(name=name, max_features=1000))


def _textured(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    tex = surface_texture(shape, rng, 0.01)
    return np.asarray(cv2.GaussianBlur(np.rint(tex * 255).astype(np.uint8), (0, 0), 0.8))


@pytest.mark.parametrize("detector", ["harris", "orb", "sift"])
def test_subpixel_disparity_of_an_exact_shift(detector: str) -> None:
    """right(u, v) = left(u + d, v): every point has disparity d (cv2.warpAffine is the oracle); binary
    (Harris + ORB, ORB) and float (SIFT, L2) descriptors."""
    rng = np.random.default_rng(5)
    left = _textured(rng, (480, 640))
    for d in (7.3, 12.75):
        right = cv2.warpAffine(
            left, np.array([[1.0, 0.0, -d], [0.0, 1.0, 0.0]]), (640, 480), flags=cv2.INTER_CUBIC
        )
        fl, fr = _detector(detector).detect(left), _detector(detector).detect(right)
        m = match_stereo(left, right, fl, fr, fu=500.0, baseline=0.1, scale_factor=SCALE)
        ok = m.valid & (fl.uv[:, 0] > 40) & (fl.uv[:, 0] < 600)
        assert ok.sum() > 300
        err = m.disparity[ok] - d
        assert np.median(np.abs(err)) < 0.12
        assert np.mean(np.abs(err) > 1.0) < 0.02
        np.testing.assert_allclose(m.depth[ok], 500.0 * 0.1 / m.disparity[ok])
        np.testing.assert_allclose(m.u_right[ok], fl.uv[ok, 0] - m.disparity[ok])
        assert np.all(m.right_index[~m.valid] == -1) and np.all(np.isnan(m.depth[~m.valid]))


def test_rows_outside_the_tolerance_do_not_match() -> None:
    rng = np.random.default_rng(6)
    left = _textured(rng, (480, 640))
    right = cv2.warpAffine(
        left, np.array([[1.0, 0.0, -9.0], [0.0, 1.0, 4.5]]), (640, 480), flags=cv2.INTER_CUBIC
    )
    fl, fr = _detector().detect(left), _detector().detect(right)
    m = match_stereo(left, right, fl, fr, fu=500.0, baseline=0.1, scale_factor=SCALE)
    # Every match obeys |v_l - v_r| <= 2 px x 1.2^octave of the right keypoint ...
    ri = m.right_index[m.valid]
    dv = np.abs(fl.uv[m.valid, 1] - fr.uv[ri, 1])
    assert np.all(dv <= 2.0 * 1.2 ** fr.octave[ri] + 1e-9)
    level = cv2.warpAffine(
        left, np.array([[1.0, 0.0, -9.0], [0.0, 1.0, 0.0]]), (640, 480), flags=cv2.INTER_CUBIC
    )
    m_level = match_stereo(
        left, level, fl, _detector().detect(level), fu=500.0, baseline=0.1, scale_factor=SCALE
    )
    # ... so rows 4.5 px apart lose the fine octaves, which a level pair matches.
    assert np.count_nonzero(m_level.valid & (fl.octave == 0)) > 50
    assert np.count_nonzero(m.valid & (fl.octave == 0)) < 0.1 * np.count_nonzero(
        m_level.valid & (fl.octave == 0)
    )


def test_left_right_check_rejects_a_wrong_disparity() -> None:
    rng = np.random.default_rng(7)
    left = _textured(rng, (480, 640))
    d = 10.4
    right = cv2.warpAffine(
        left, np.array([[1.0, 0.0, -d], [0.0, 1.0, 0.0]]), (640, 480), flags=cv2.INTER_CUBIC
    )
    uv = np.column_stack([rng.uniform(60, 580, 200), rng.uniform(30, 450, 200)])
    octave = np.zeros(200, np.int64)
    good = left_right_check(left, right, uv, uv[:, 0] - d, octave, scale_factor=SCALE)
    bad = left_right_check(left, right, uv, uv[:, 0] - d - 3.0, octave, scale_factor=SCALE)
    assert good.mean() > 0.9
    assert bad.mean() < 0.1


@pytest.mark.shared_data
def test_matching_a_rendered_euroc_pair_recovers_plane_depth(euroc) -> None:  # type: ignore[no-untyped-def]
    """Render the raw (distorted) EuRoC pair of a slanted textured plane, rectify with our tables,
    match, and compare with the ray-plane intersection of each left keypoint."""
    cam0, T_b_c0, cam1, T_b_c1, rs = euroc
    rng = np.random.default_rng(8)
    centre = np.array([0.0, 0.0, 3.0])
    world, normal = plane_world(rng, centre, 25.0)
    T_w_c0 = np.eye(4)  # world = cam0 frame
    T_w_c1 = se3_inverse(T_b_c0) @ T_b_c1
    img0 = CameraRenderer(cam0).render(world, T_w_c0).image
    img1 = CameraRenderer(cam1).render(world, T_w_c1).image
    left, right = rs.rectify(img0, img1)
    fl, fr = _detector().detect(left), _detector().detect(right)
    m = match_stereo(left, right, fl, fr, rs.camera.fu, rs.baseline, scale_factor=SCALE)
    assert m.valid.sum() > 300
    uv = fl.uv[m.valid]
    rays_rect = np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(rs.camera.K).T
    rays_c0 = rays_rect @ rs.R_rect_c0  # R_rect_c0^T applied to each ray
    s = float(normal @ centre) / (rays_c0 @ normal)
    z_true = ((rays_c0 * s[:, None]) @ rs.R_rect_c0.T)[:, 2]
    rel = np.abs(m.depth[m.valid] / z_true - 1.0)
    assert np.median(rel) < 0.02
    assert np.mean(rel > 0.05) < 0.02


def test_matching_inputs_are_checked() -> None:
    img = np.zeros((100, 100), np.uint8)
    empty = Features(
        np.zeros((0, 2)),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0, np.int64),
        np.zeros((0, 32), np.uint8),
    )
    assert len(match_stereo(img, img, empty, empty, 500.0, 0.1, scale_factor=SCALE)) == 0
    with pytest.raises(StereoError, match="baseline"):
        match_stereo(img, img, empty, empty, 500.0, -0.1, scale_factor=SCALE)
    with pytest.raises(StereoError, match="differ in size"):
        match_stereo(img, np.zeros((50, 100), np.uint8), empty, empty, 500.0, 0.1, scale_factor=SCALE)
    sift = Features(
        np.zeros((0, 2)),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0),
        np.zeros(0, np.int64),
        np.zeros((0, 128), np.float32),
    )
    assert (
        len(match_stereo(img, img, sift, sift, 500.0, 0.1, scale_factor=SCALE)) == 0
    )  # float descriptors are matched too
    with pytest.raises(StereoError, match="same descriptors on both sides, got 32 binary and 128 float"):
        match_stereo(img, img, empty, sift, 500.0, 0.1, scale_factor=SCALE)
    with pytest.raises(StereoError, match="scale_factor"):
        match_stereo(img, img, empty, empty, 500.0, 0.1, scale_factor=0.5)
    with pytest.raises(ValidationError, match="ratio"):
        StereoMatchConfig(ratio=0.0)
    with pytest.raises(ValidationError, match="max_disparity_px"):
        StereoMatchConfig(min_disparity_px=5.0, max_disparity_px=2.0)
    with pytest.raises(StereoError, match="uint8"):
        match_stereo(img.astype(np.float32), img, empty, empty, 500.0, 0.1, scale_factor=SCALE)


# --- KLT along the rows ---------------------------------------------------------------------------------


@pytest.mark.parametrize("d", [7.3, 12.75, 41.5])
def test_klt_disparity_of_an_exact_shift(d: float) -> None:
    """right(u, v) = left(u + d, v): Lucas-Kanade from each left keypoint finds disparity d (cv2.warpAffine
    is the oracle); 41.5 px needs the pyramid (the window alone reaches ~7 px)."""
    rng = np.random.default_rng(5)
    left = _textured(rng, (480, 640))
    right = cv2.warpAffine(
        left, np.array([[1.0, 0.0, -d], [0.0, 1.0, 0.0]]), (640, 480), flags=cv2.INTER_CUBIC
    )
    fl = _detector().detect(left)
    m = match_stereo_klt(left, right, fl.uv, fu=500.0, baseline=0.1)
    ok = m.valid & (fl.uv[:, 0] > d + 20) & (fl.uv[:, 0] < 620)
    assert ok.sum() > 0.8 * np.count_nonzero((fl.uv[:, 0] > d + 20) & (fl.uv[:, 0] < 620))
    err = m.disparity[ok] - d
    assert np.median(np.abs(err)) < 0.05
    assert np.mean(np.abs(err) > 0.5) < 0.01
    np.testing.assert_allclose(m.depth[m.valid], 500.0 * 0.1 / m.disparity[m.valid])
    np.testing.assert_allclose(m.u_right[m.valid], fl.uv[m.valid, 0] - m.disparity[m.valid])
    assert np.all(m.right_index == -1) and np.all(np.isnan(m.depth[~m.valid]))


def test_klt_rejects_rows_outside_the_tolerance_and_negative_disparity() -> None:
    rng = np.random.default_rng(6)
    left = _textured(rng, (480, 640))
    fl = _detector().detect(left)
    off_row = cv2.warpAffine(
        left, np.array([[1.0, 0.0, -9.0], [0.0, 1.0, 2.5]]), (640, 480), flags=cv2.INTER_CUBIC
    )
    assert match_stereo_klt(left, off_row, fl.uv, 500.0, 0.1).valid.mean() < 0.02
    # the right camera sees points to the left: a shift the other way is no stereo pair
    wrong_way = cv2.warpAffine(
        left, np.array([[1.0, 0.0, 9.0], [0.0, 1.0, 0.0]]), (640, 480), flags=cv2.INTER_CUBIC
    )
    assert match_stereo_klt(left, wrong_way, fl.uv, 500.0, 0.1).valid.mean() < 0.02
    with pytest.raises(StereoError, match="baseline"):
        match_stereo_klt(left, left, fl.uv, 500.0, 0.0)
    with pytest.raises(ValidationError, match="window_px must be odd"):
        StereoKltConfig(window_px=16)
    assert len(match_stereo_klt(left, left, np.zeros((0, 2)), 500.0, 0.1)) == 0


@pytest.mark.shared_data
def test_klt_on_a_rendered_euroc_pair_recovers_plane_depth(euroc) -> None:  # type: ignore[no-untyped-def]
    """As the descriptor matcher's test: raw EuRoC pair of a slanted plane, rectified, ray-plane depth."""
    cam0, T_b_c0, cam1, T_b_c1, rs = euroc
    rng = np.random.default_rng(8)
    centre = np.array([0.0, 0.0, 3.0])
    world, normal = plane_world(rng, centre, 25.0)
    img0 = CameraRenderer(cam0).render(world, np.eye(4)).image
    img1 = CameraRenderer(cam1).render(world, se3_inverse(T_b_c0) @ T_b_c1).image
    left, right = rs.rectify(img0, img1)
    fl = _detector().detect(left)
    m = match_stereo_klt(left, right, fl.uv, rs.camera.fu, rs.baseline)
    assert m.valid.sum() > 500
    uv = fl.uv[m.valid]
    rays_c0 = (np.column_stack([uv, np.ones(len(uv))]) @ np.linalg.inv(rs.camera.K).T) @ rs.R_rect_c0
    s = float(normal @ centre) / (rays_c0 @ normal)
    z_true = ((rays_c0 * s[:, None]) @ rs.R_rect_c0.T)[:, 2]
    rel = np.abs(m.depth[m.valid] / z_true - 1.0)
    assert np.median(rel) < 0.01
    assert np.mean(rel > 0.05) < 0.01
