"""Camera models against OpenCV (projectPoints, undistortPoints, fisheye), finite differences and closed
forms (notes 2.1, 2.2; errata 5)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.geometry.camera import CameraError, CameraModel, Equidistant, RadTan, project_world
from tests.support.cameras import EUROC_CAM0

# TUM-VI cam0 (equidistant, 512x512): a real fisheye calibration.
TUMVI_CAM0 = CameraModel(
    width=512,
    height=512,
    fu=190.97847715128717,
    fv=190.9733070521226,
    cu=254.93170605935475,
    cv=256.8974428996504,
    distortion=Equidistant(
        0.0034823894022493434, 0.0007150348452162257, -0.0020532361418706202, 0.00020293673591811182
    ),
)
TIGHT = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)


def all_pixels(cam: CameraModel) -> np.ndarray:
    u, v = np.meshgrid(np.arange(cam.width, dtype=float), np.arange(cam.height, dtype=float))
    return np.stack([u, v], axis=-1).reshape(-1, 2)


@pytest.fixture(scope="module")
def euroc_grid() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    px = all_pixels(EUROC_CAM0)
    rays, ok = EUROC_CAM0.unproject(px)
    return px, rays, ok


# --- EuRoC cam0 over every pixel ----------------------------------------------------------------------


def test_euroc_valid_region_covers_image(euroc_grid: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    assert isinstance(EUROC_CAM0.distortion, RadTan)
    # 1 + 3 k1 s + 5 k2 s^2 has no real root (discriminant 9 k1^2 - 20 k2 < 0): the map is monotonic.
    assert 9 * EUROC_CAM0.distortion.k1**2 - 20 * EUROC_CAM0.distortion.k2 < 0
    assert EUROC_CAM0.distortion.r_max == math.inf
    _px, _rays, ok = euroc_grid
    assert ok.all()


def test_euroc_round_trip_every_pixel(euroc_grid: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    px, rays, _ok = euroc_grid
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-15)
    back, valid = EUROC_CAM0.project(rays)
    assert valid.all()
    assert np.abs(back - px).max() < 1e-6


def test_euroc_project_matches_opencv(euroc_grid: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    _px, rays, _ok = euroc_grid
    K, dist = EUROC_CAM0.to_opencv()
    ours, _ = EUROC_CAM0.project(rays)
    theirs, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    assert np.abs(ours - theirs.reshape(-1, 2)).max() < 1e-6


def test_euroc_unproject_matches_opencv(euroc_grid: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    px, rays, _ok = euroc_grid
    K, dist = EUROC_CAM0.to_opencv()
    theirs = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist, None, None, None, TIGHT).reshape(-1, 2)
    ours = rays[:, :2] / rays[:, 2:]
    assert np.abs(ours - theirs).max() < 1e-6
    # OpenCV's default (5 fixed iterations) is visibly off in the corners: the tight criteria matter.
    default = cv2.undistortPoints(px.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    assert np.abs(ours - default).max() > 1e-5


# --- fisheye over every pixel -------------------------------------------------------------------------


def test_fisheye_every_pixel_against_opencv() -> None:
    cam = TUMVI_CAM0
    assert isinstance(cam.distortion, Equidistant)
    px = all_pixels(cam)
    rays, ok = cam.unproject(px)
    # TUM-VI's lens sees 195 degrees: the image corners look behind the camera's z = 0 plane, which the
    # model cannot represent (errata 5). Exactly the pixels with theta_d >= theta_d(pi / 2) are invalid.
    (td_max,), _ = cam.distortion.theta_d(np.array([math.pi / 2]))
    theta_d = np.hypot((px[:, 0] - cam.cu) / cam.fu, (px[:, 1] - cam.cv) / cam.fv)
    np.testing.assert_array_equal(ok, theta_d < td_max)
    assert 0.8 < ok.mean() < 1.0
    px, rays = px[ok], rays[ok]
    back, valid = cam.project(rays)
    assert valid.all()
    assert np.abs(back - px).max() < 1e-6
    K, dist = cam.to_opencv()
    theirs, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    assert np.abs(back - theirs.reshape(-1, 2)).max() < 1e-6
    und = cv2.fisheye.undistortPoints(px.reshape(-1, 1, 2), K, dist, criteria=(3, 100, 1e-14)).reshape(-1, 2)
    assert np.abs(rays[:, :2] / rays[:, 2:] - und).max() < 1e-6


def test_fisheye_wide_angles_against_opencv() -> None:
    """Rays up to 85 degrees off axis (beyond the image) still agree with OpenCV's fisheye model."""
    rng = np.random.default_rng(3)
    theta = rng.uniform(0.0, np.radians(85.0), 2000)
    phi = rng.uniform(-np.pi, np.pi, 2000)
    rays = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)
    cam = TUMVI_CAM0
    px, _valid = cam.project(rays)
    assert np.isfinite(px).all()
    K, dist = cam.to_opencv()
    theirs, _ = cv2.fisheye.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(px, theirs.reshape(-1, 2), atol=1e-6)
    back, ok = cam.unproject(px)
    assert ok.all()
    np.testing.assert_allclose(back, rays, atol=1e-10)


# --- random radtan models against OpenCV ---------------------------------------------------------------


@settings(max_examples=100, deadline=None)
@given(
    k1=st.floats(-0.4, 0.4),
    k2=st.floats(-0.1, 0.1),
    p1=st.floats(-0.01, 0.01),
    p2=st.floats(-0.01, 0.01),
    k3=st.floats(-0.05, 0.05),
    seed=st.integers(0, 2**32 - 1),
)
def test_radtan_random_models_against_opencv(
    k1: float, k2: float, p1: float, p2: float, k3: float, seed: int
) -> None:
    cam = CameraModel(640, 480, 500.0, 490.0, 320.0, 240.0, distortion=RadTan(k1, k2, p1, p2, k3))
    rng = np.random.default_rng(seed)
    pts = np.column_stack([rng.uniform(-0.6, 0.6, (200, 2)), np.ones(200)]) * rng.uniform(0.5, 20.0, (200, 1))
    px, _valid = cam.project(pts)
    inside = np.isfinite(px).all(axis=1)
    K, dist = cam.to_opencv()
    theirs, _ = cv2.projectPoints(pts[inside].reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, dist)
    np.testing.assert_allclose(px[inside], theirs.reshape(-1, 2), atol=1e-6)
    rays, ok = cam.unproject(px[inside])
    # Every point projected inside the valid region comes back to its own ray.
    assert ok.all()
    np.testing.assert_allclose(
        rays, pts[inside] / np.linalg.norm(pts[inside], axis=1, keepdims=True), atol=1e-9
    )


# --- Jacobians against central finite differences ---------------------------------------------------


def numeric_jacobian(cam: CameraModel, p: np.ndarray, h: float = 1e-6) -> np.ndarray:
    J = np.zeros((*p.shape[:-1], 2, 3))
    for i in range(3):
        dp = np.zeros(3)
        dp[i] = h
        plus, _ = cam.project(p + dp)
        minus, _ = cam.project(p - dp)
        J[..., :, i] = (plus - minus) / (2 * h)
    return J


CAMERAS = {
    "pinhole-skew": CameraModel(640, 480, 500.0, 480.0, 320.0, 240.0, skew=3.5),
    "radtan-skew": CameraModel(
        640, 480, 500.0, 480.0, 320.0, 240.0, skew=-2.0, distortion=RadTan(-0.3, 0.1, 1e-3, -2e-3, 0.02)
    ),
    "euroc": EUROC_CAM0,
    "equidistant-skew": CameraModel(
        512, 512, 190.0, 191.0, 255.0, 256.0, skew=1.5, distortion=Equidistant(0.01, -0.02, 0.003, -0.001)
    ),
}


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_project_jacobian_matches_finite_differences(name: str) -> None:
    cam = CAMERAS[name]
    rng = np.random.default_rng(11)
    p = np.column_stack([rng.uniform(-0.7, 0.7, (300, 2)), np.ones(300)]) * rng.uniform(0.3, 10.0, (300, 1))
    px, J = cam.project_jacobian(p)
    ref, _ = cam.project(p)
    np.testing.assert_array_equal(px, ref)
    Jn = numeric_jacobian(cam, p)
    scale = np.abs(Jn).max(axis=(-1, -2), keepdims=True)
    assert np.abs(J - Jn).max() / scale.min() < 1e-6
    np.testing.assert_allclose(J, Jn, rtol=1e-6, atol=1e-6 * scale.max())


def test_equidistant_jacobian_near_axis() -> None:
    """The series branch of the fisheye Jacobian at r -> 0 agrees with finite differences."""
    cam = CAMERAS["equidistant-skew"]
    p = np.array([[0.0, 0.0, 1.0], [1e-7, -2e-7, 1.0], [3e-6, 1e-6, 2.0], [2e-5, 0.0, 1.0]])
    _px, J = cam.project_jacobian(p)
    np.testing.assert_allclose(J, numeric_jacobian(cam, p, h=1e-7), rtol=1e-6, atol=1e-5)


# --- validity ------------------------------------------------------------------------------------------


def test_points_behind_camera_are_invalid() -> None:
    pts = np.array([[0.1, 0.1, 0.0], [0.1, 0.1, -1.0], [0.0, 0.0, -1e-12], [0.0, 0.0, 1.0]])
    px, valid = EUROC_CAM0.project(pts)
    np.testing.assert_array_equal(valid, [False, False, False, True])
    assert np.isnan(px[:3]).all()
    _px, J = EUROC_CAM0.project_jacobian(pts)
    assert np.isnan(J[:3]).all() and np.isfinite(J[3]).all()


def test_in_image_uses_pixel_centres() -> None:
    cam = CameraModel(10, 8, 100.0, 100.0, 4.5, 3.5)
    px = np.array([[-0.5, -0.5], [-0.5001, 0.0], [9.4999, 7.4999], [9.5, 0.0], [0.0, 7.5], [np.nan, 1.0]])
    np.testing.assert_array_equal(cam.in_image(px), [True, False, True, False, False, False])
    # A point in front of the camera that lands outside the image keeps its pixel but is not valid.
    out_px, valid = cam.project(np.array([[1.0, 0.0, 1.0]]))
    np.testing.assert_allclose(out_px, [[104.5, 3.5]])
    assert not valid[0]


def test_radtan_valid_region_limit() -> None:
    """k1 = -0.5: d/dr r (1 - 0.5 r^2) = 1 - 1.5 r^2 vanishes at r_max = sqrt(2/3) (closed form)."""
    d = RadTan(k1=-0.5)
    assert d.r_max == pytest.approx(math.sqrt(2.0 / 3.0), rel=1e-12)
    cam = CameraModel(4000, 4000, 500.0, 500.0, 2000.0, 2000.0, distortion=d)
    r = np.array([0.5, 0.8, 0.81, 0.82, 0.9, 1.2])
    pts = np.column_stack([r, np.zeros_like(r), np.ones_like(r)])
    px, valid = cam.project(pts)
    np.testing.assert_array_equal(valid, r < d.r_max)
    assert np.isnan(px[~valid]).all()
    # The distorted radius peaks at r_max: beyond that peak there is no inverse at all, and below it
    # the inverse inside the valid region is the only one reported.
    rd_max = d.r_max * (1 - 0.5 * d.r_max**2)
    rd = np.array([0.3, rd_max * 0.999, rd_max * 1.001, 0.7])
    xy, ok = cam.undistort(np.column_stack([rd, np.zeros_like(rd)]))
    np.testing.assert_array_equal(ok, [True, True, False, False])
    assert np.isnan(xy[~ok]).all()
    assert (np.hypot(xy[ok, 0], xy[ok, 1]) < d.r_max).all()
    np.testing.assert_allclose(cam.distort(xy[ok]), np.column_stack([rd[ok], [0.0, 0.0]]), atol=1e-12)


def test_radtan_r_max_with_k2_k3() -> None:
    d = RadTan(k1=0.1, k2=-0.3, k3=0.01)
    s = d.r_max**2
    assert 1 + 3 * d.k1 * s + 5 * d.k2 * s**2 + 7 * d.k3 * s**3 == pytest.approx(0.0, abs=1e-12)
    ss = np.linspace(0, s, 1000, endpoint=False)
    assert (1 + 3 * d.k1 * ss + 5 * d.k2 * ss**2 + 7 * d.k3 * ss**3 > 0).all()
    assert RadTan().r_max == math.inf
    assert RadTan(k1=0.2, k2=0.1).r_max == math.inf


def test_equidistant_valid_region_limit() -> None:
    d = Equidistant(k1=-0.2)
    # 1 - 0.6 t^2 = 0 at t = sqrt(1/0.6) = 1.29 < pi/2
    assert d.theta_max == pytest.approx(math.sqrt(1 / 0.6), rel=1e-12)
    assert Equidistant().theta_max == pytest.approx(math.pi / 2)
    cam = CameraModel(2000, 2000, 300.0, 300.0, 1000.0, 1000.0, distortion=d)
    theta = np.array([0.5, 1.2, 1.28, 1.3, 1.4])
    pts = np.column_stack([np.sin(theta), np.zeros(5), np.cos(theta)])
    _px, valid = cam.project(pts)
    np.testing.assert_array_equal(valid, theta < d.theta_max)
    td_max = d.theta_max * (1 - 0.2 * d.theta_max**2)
    _xy, ok = cam.undistort(np.array([[0.9 * td_max, 0.0], [1.01 * td_max, 0.0]]))
    np.testing.assert_array_equal(ok, [True, False])


def test_unproject_reports_non_finite_input() -> None:
    rays, ok = EUROC_CAM0.unproject(np.array([[np.nan, 1.0], [np.inf, 0.0], [10.0, 10.0]]))
    np.testing.assert_array_equal(ok, [False, False, True])
    assert np.isnan(rays[:2]).all()


# --- distortion in normalised coordinates ---------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-1.0, 1.0), y=st.floats(-0.7, 0.7))
def test_undistort_inverts_distort(x: float, y: float) -> None:
    for cam in (EUROC_CAM0, TUMVI_CAM0, CAMERAS["radtan-skew"]):
        xy = np.array([x, y])
        back, ok = cam.undistort(cam.distort(xy))
        assert ok
        np.testing.assert_allclose(back, xy, atol=1e-10)


def test_distort_closed_form() -> None:
    d = RadTan(k1=-0.2, k2=0.05, p1=0.001, p2=-0.002, k3=0.01)
    cam = CameraModel(100, 100, 50.0, 50.0, 50.0, 50.0, distortion=d)
    x, y = 0.3, -0.2
    r2 = x * x + y * y
    radial = 1 + d.k1 * r2 + d.k2 * r2**2 + d.k3 * r2**3
    expected = [
        x * radial + 2 * d.p1 * x * y + d.p2 * (r2 + 2 * x * x),
        y * radial + d.p1 * (r2 + 2 * y * y) + 2 * d.p2 * x * y,
    ]
    np.testing.assert_allclose(cam.distort([x, y]), expected, rtol=1e-15)
    fe = CameraModel(100, 100, 50.0, 50.0, 50.0, 50.0, distortion=Equidistant(0.1, 0.01, 0.001, 1e-4))
    theta = math.atan(math.hypot(x, y))
    td = theta * (1 + 0.1 * theta**2 + 0.01 * theta**4 + 0.001 * theta**6 + 1e-4 * theta**8)
    np.testing.assert_allclose(fe.distort([x, y]), np.array([x, y]) * td / math.hypot(x, y), rtol=1e-15)
    np.testing.assert_allclose(fe.distort([0.0, 0.0]), [0.0, 0.0])


def test_skewed_pixels_closed_form() -> None:
    cam = CameraModel(640, 480, 500.0, 480.0, 320.0, 240.0, skew=4.0)
    px, valid = cam.project(np.array([0.2, -0.1, 2.0]))
    np.testing.assert_allclose(px, [500 * 0.1 + 4.0 * -0.05 + 320, 480 * -0.05 + 240])
    assert valid
    ray, ok = cam.unproject(px)
    assert ok
    np.testing.assert_allclose(ray, np.array([0.2, -0.1, 2.0]) / np.linalg.norm([0.2, -0.1, 2.0]), atol=1e-15)
    np.testing.assert_allclose(cam.K, [[500, 4, 320], [0, 480, 240], [0, 0, 1]])


def test_vectorised_over_leading_dimensions() -> None:
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, (24, 2)), rng.uniform(1, 5, 24)]).reshape(2, 3, 4, 3)
    px, valid = EUROC_CAM0.project(pts)
    assert px.shape == (2, 3, 4, 2) and valid.shape == (2, 3, 4)
    flat, _ = EUROC_CAM0.project(pts.reshape(-1, 3))
    np.testing.assert_array_equal(px.reshape(-1, 2), flat)
    _, J = EUROC_CAM0.project_jacobian(pts)
    assert J.shape == (2, 3, 4, 2, 3)
    rays, ok = EUROC_CAM0.unproject(px)
    assert rays.shape == (2, 3, 4, 3) and ok.shape == (2, 3, 4)
    single, ok1 = EUROC_CAM0.project(pts[0, 0, 0])
    assert single.shape == (2,) and ok1.shape == ()


# --- conversions ------------------------------------------------------------------------------------


def test_opencv_round_trip() -> None:
    for cam in (EUROC_CAM0, TUMVI_CAM0, CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)):
        K, dist = cam.to_opencv()
        back = CameraModel.from_opencv(
            K, dist, cam.width, cam.height, fisheye=isinstance(cam.distortion, Equidistant)
        )
        if cam.distortion is None:
            assert back.distortion == RadTan()
            assert back.distortion is not None and back.distortion.as_array().tolist() == [0.0] * 5
        else:
            assert back == cam


def test_from_opencv_variants_and_errors() -> None:
    K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
    assert CameraModel.from_opencv(K, None, 640, 480).distortion is None
    assert CameraModel.from_opencv(K, [0.1, 0.01, 0.0, 0.0], 640, 480).distortion == RadTan(0.1, 0.01)
    eight = [0.1, 0.01, 0.001, 0.002, 0.003, 0.0, 0.0, 0.0]
    assert CameraModel.from_opencv(K, eight, 640, 480).distortion == RadTan(0.1, 0.01, 0.001, 0.002, 0.003)
    with pytest.raises(CameraError, match=r"dist\[5:\]"):
        CameraModel.from_opencv(K, [0.1, 0.01, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0], 640, 480)
    with pytest.raises(CameraError, match="4, 5, 8, 12 or 14"):
        CameraModel.from_opencv(K, [0.1, 0.2, 0.3], 640, 480)
    with pytest.raises(CameraError, match="fisheye dist"):
        CameraModel.from_opencv(K, [0.1, 0.2, 0.3, 0.0, 0.0], 640, 480, fisheye=True)
    with pytest.raises(CameraError, match="3x3"):
        CameraModel.from_opencv(np.eye(4), None, 640, 480)
    with pytest.raises(CameraError, match="skew"):
        CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0, skew=1.0).to_opencv()


@pytest.mark.parametrize(
    "kwargs",
    [
        {"width": 0},
        {"height": -3},
        {"width": 640.0},
        {"fu": 0.0},
        {"fv": -1.0},
        {"cu": math.nan},
        {"skew": math.inf},
        {"distortion": (0.1, 0.2)},
    ],
)
def test_invalid_parameters_raise(kwargs: dict[str, object]) -> None:
    base: dict[str, object] = {
        "width": 640,
        "height": 480,
        "fu": 500.0,
        "fv": 500.0,
        "cu": 320.0,
        "cv": 240.0,
    }
    base.update(kwargs)
    with pytest.raises(CameraError):
        CameraModel(**base)  # type: ignore[arg-type]
    with pytest.raises(CameraError, match="k1"):
        RadTan(k1=math.nan)


def test_bad_shapes_raise() -> None:
    with pytest.raises(CameraError, match=r"\(\.\.\., 3\)"):
        EUROC_CAM0.project(np.zeros((5, 2)))
    with pytest.raises(CameraError, match=r"\(\.\.\., 2\)"):
        EUROC_CAM0.unproject(np.zeros((5, 3)))
    with pytest.raises(CameraError, match="T_c_w"):
        project_world(EUROC_CAM0, np.eye(3), np.zeros((5, 3)))


def test_scaled_for_pyramids() -> None:
    cam = EUROC_CAM0
    half = cam.scaled(0.5)
    assert (half.width, half.height) == (376, 240)
    rng = np.random.default_rng(2)
    pts = np.column_stack([rng.uniform(-0.5, 0.5, (50, 2)), rng.uniform(1, 5, 50)])
    px, _ = cam.project(pts)
    px_half, _ = half.project(pts)
    # Pixel corners scale by s: with (0, 0) at the centre of the top-left pixel, u' = s (u + 0.5) - 0.5.
    np.testing.assert_allclose(px_half, 0.5 * (px + 0.5) - 0.5, atol=1e-12)
    assert half.in_image(np.array([-0.5, -0.5])) and not half.in_image(np.array([375.5, 0.0]))
    back = half.scaled(2.0)
    for name in ("fu", "fv", "cu", "cv", "skew"):
        assert getattr(back, name) == pytest.approx(getattr(cam, name), rel=1e-15)
    assert half.distortion == cam.distortion
    with pytest.raises(CameraError):
        cam.scaled(0.0)


def test_scaled_matches_resized_image() -> None:
    """A bright dot rendered at a projected pixel stays at the scaled camera's pixel after cv2.resize."""
    cam = CameraModel(64, 48, 60.0, 60.0, 31.5, 23.5)
    image = np.zeros((48, 64), np.float32)
    image[20:22, 40:42] = 1.0  # centroid at pixel (40.5, 20.5)
    small = cv2.resize(image, (32, 24), interpolation=cv2.INTER_AREA)
    v, u = np.nonzero(small)
    weights = small[v, u]
    centroid = np.array([np.sum(u * weights), np.sum(v * weights)]) / weights.sum()
    half = cam.scaled(0.5)
    p = np.array([(40.5 - cam.cu) / cam.fu, (20.5 - cam.cv) / cam.fv, 1.0])
    px_half, _ = half.project(p)
    np.testing.assert_allclose(px_half, centroid, atol=1e-6)


def test_project_world_matches_opencv() -> None:
    rng = np.random.default_rng(9)
    rvec = np.array([0.1, -0.2, 0.05])
    tvec = np.array([0.3, -0.1, 4.0])
    R, _ = cv2.Rodrigues(rvec)
    T_c_w = np.eye(4)
    T_c_w[:3, :3], T_c_w[:3, 3] = R, tvec
    pts_w = rng.uniform(-1.0, 1.0, (100, 3))
    px, valid = project_world(EUROC_CAM0, T_c_w, pts_w)
    assert valid.all()
    K, dist = EUROC_CAM0.to_opencv()
    theirs, _ = cv2.projectPoints(pts_w.reshape(-1, 1, 3), rvec, tvec, K, dist)
    np.testing.assert_allclose(px, theirs.reshape(-1, 2), atol=1e-8)
    # Broadcasting: one pose per point.
    px2, _ = project_world(EUROC_CAM0, np.broadcast_to(T_c_w, (100, 4, 4)), pts_w)
    np.testing.assert_allclose(px2, px, atol=1e-12)


def test_tiny_coefficients_do_not_break_the_valid_region() -> None:
    assert RadTan(k3=2.2e-311).r_max == math.inf
    assert RadTan(k3=-2.2e-311).r_max == math.inf
    assert Equidistant(k4=-5e-324).theta_max == pytest.approx(math.pi / 2)
    assert math.isfinite(RadTan(k1=-1e-200).r_max)
