"""Renderer geometry against independent oracles: OpenCV corner refinement, cv2.undistortPoints depth,
phase correlation for stereo disparity; determinism; antialiasing; option validation."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.geometry.camera import CameraModel, Equidistant, RadTan
from slam_service.geometry.lie import so3_exp
from slam_service.sim.render import (
    CameraRenderer,
    PackedWorld,
    RenderError,
    RenderOptions,
    cast_rays,
    depth_to_png16,
    render_stereo,
)
from slam_service.sim.world import TexturedPlane, checker, make_room_world, surface_texture

W, H = 160, 120
EUROC_RADTAN = RadTan(-0.28340811, 0.07395907, 0.00019359, 1.76187114e-05)
FISHEYE = Equidistant(0.08, -0.02, 0.01, -0.002)


def small_camera(distortion: RadTan | Equidistant | None) -> CameraModel:
    """EuRoC cam0 scaled to 160 x 120 (strong barrel distortion in the corners)."""
    s = W / 752.0
    return CameraModel(W, H, 458.654 * s, 457.296 * s, s * 367.715 - 0.5, s * 248.875 - 0.5, 0.0, distortion)


FLIP = np.diag([1.0, -1.0, -1.0])  # turns a plane's normal from +z (away from the camera) to -z


def facing_plane(rotvec: list[float], centre: list[float], size: float, tex: np.ndarray) -> TexturedPlane:
    """A square plane about ``centre`` with axes (u, v) = columns 0, 1 of exp(rotvec) diag(1, -1, -1),
    facing a camera at the origin."""
    R = so3_exp(np.array(rotvec)) @ FLIP
    c = np.asarray(centre, dtype=float)
    u, v = R[:, 0], R[:, 1]
    assert np.cross(u, v) @ (-c) > 0
    return TexturedPlane(c - 0.5 * size * (u + v), u, v, (size, size), np.asarray(tex, dtype=np.float32))


@pytest.mark.parametrize(
    "distortion", [EUROC_RADTAN, FISHEYE, None], ids=["radtan", "equidistant", "pinhole"]
)
@pytest.mark.parametrize("supersample", [1, 3])
def test_checker_corners_appear_where_the_camera_projects_them(distortion, supersample):
    """Every inner checker corner, refined in the rendered image by cv2.cornerSubPix from a start
    offset by ~0.9 px, lies within 0.5 px (median < 0.15 px) of camera.project of its world point."""
    cam = small_camera(distortion)
    nsq, sq = 8, 8
    tex = 0.1 + 0.8 * checker((nsq * sq, nsq * sq), sq)
    plane = facing_plane([0.3, -0.4, 0.1], [0.0, 0.0, 2.0], 1.6, tex)
    view = CameraRenderer(cam, RenderOptions(supersample=supersample)).render([plane], np.eye(4))
    s = 1.6 / nsq
    ii, jj = np.mgrid[1:nsq, 1:nsq]
    pts = plane.point(ii.ravel() * s, jj.ravel() * s)
    px, ok = cam.project(pts)
    assert ok.sum() == 49
    start = (px + np.array([0.7, -0.6])).astype(np.float32).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-4)
    found = cv2.cornerSubPix(view.image, start, (3, 3), (-1, -1), crit).reshape(-1, 2)
    err = np.linalg.norm(found - px, axis=1)
    assert np.median(err) < 0.15
    assert err.max() < 0.5


def test_a_landmark_dot_is_rendered_at_its_projection():
    """A single dark Gaussian dot on a tilted wall: its intensity centroid in the distorted image lies
    within 0.5 px of camera.project of the dot's centre."""
    cam = small_camera(EUROC_RADTAN)
    n = 200
    yy, xx = np.mgrid[0:n, 0:n] + 0.5
    cx, cy = 130.0, 70.0  # texel coordinates of the dot centre
    tex = 0.9 - 0.8 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 3.0**2))
    plane = facing_plane([0.2, 0.35, 0.0], [0.1, -0.05, 1.5], 2.0, tex)
    dot = plane.point(cx / n * 2.0, cy / n * 2.0)  # texel centre (j + 0.5) s_u along u, rows along v
    (u, v), ok = cam.project(dot)
    assert ok
    img = CameraRenderer(cam, RenderOptions(supersample=3)).render([plane], np.eye(4)).image.astype(float)
    r = 6
    ui, vi = round(u), round(v)
    win = img[vi - r : vi + r + 1, ui - r : ui + r + 1]
    w = np.clip(win.max() - win, 0, None)
    gy, gx = np.mgrid[-r : r + 1, -r : r + 1]
    cu, cv_ = ui + (w * gx).sum() / w.sum(), vi + (w * gy).sum() / w.sum()
    assert np.hypot(cu - u, cv_ - v) < 0.5


@pytest.mark.parametrize("distortion", [EUROC_RADTAN, FISHEYE], ids=["radtan", "equidistant"])
def test_rgbd_depth_is_the_analytic_z_depth_of_the_plane(distortion):
    """z-depth at every pixel centre = d / (n . (x, y, 1)) with (x, y) from cv2.undistortPoints (or
    cv2.fisheye.undistortPoints) and the plane n . X = d in the camera frame; the 16-bit PNG holds it
    to half a unit of depth_scale."""
    cam = small_camera(distortion)
    plane = facing_plane([0.5, 0.2, 0.0], [0.0, 0.0, 2.5], 20.0, np.full((4, 4), 0.5))
    T_w_c = np.eye(4)
    view = CameraRenderer(cam).render([plane], T_w_c, depth=True)
    assert view.depth is not None and view.plane is not None
    vv, uu = np.mgrid[0:H, 0:W]
    px = np.stack([uu, vv], axis=-1).reshape(-1, 1, 2).astype(np.float64)
    K, dist = cam.to_opencv()
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    if isinstance(distortion, Equidistant):
        xy = cv2.fisheye.undistortPoints(px, K, dist[:4], criteria=crit).reshape(-1, 2)
    else:
        xy = cv2.undistortPoints(px, K, dist, criteria=crit).reshape(-1, 2)
    n = plane.normal
    d = float(n @ plane.origin)
    z = d / (xy @ n[:2] + n[2])
    hit = view.plane.reshape(-1) == 0
    assert hit.mean() > 0.95  # the plane fills the view (invalid fisheye corners aside)
    assert np.abs(view.depth.reshape(-1)[hit] - z[hit]).max() < 1e-9 * z.max()
    scale = 5000.0
    png = depth_to_png16(view.depth, scale).reshape(-1)
    assert np.all(png[~hit] == 0)
    assert np.abs(png[hit] / scale - z[hit]).max() <= 0.5 / scale + 1e-9


def test_stereo_disparity_on_a_fronto_parallel_plane():
    """Right image = left image shifted by fu b / z (cv2.phaseCorrelate to < 0.05 px), and the depth
    of both views is z."""
    cam = CameraModel(W, H, 100.0, 100.0, 79.5, 59.5)
    z, b = 2.0, 0.12
    rng = np.random.default_rng(5)
    tex = surface_texture((400, 400), rng, 0.01)
    # u x v = -z: the plane faces the cameras
    plane = TexturedPlane(
        np.array([-2.0, 2.0, z]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), (4.0, 4.0), tex
    )
    T_b_c1 = np.eye(4)
    T_b_c1[0, 3] = b
    r = CameraRenderer(cam, RenderOptions(supersample=2))
    v0, v1 = render_stereo(r, r, [plane], np.eye(4), np.eye(4), T_b_c1)
    shift, _resp = cv2.phaseCorrelate(v0.image.astype(np.float64), v1.image.astype(np.float64))
    expected = cam.fu * b / z
    assert shift[0] == pytest.approx(-expected, abs=0.05)
    assert shift[1] == pytest.approx(0.0, abs=0.05)
    d0 = r.render([plane], np.eye(4), depth=True).depth
    d1 = r.render([plane], T_b_c1, depth=True).depth
    assert d0 is not None and d1 is not None
    np.testing.assert_allclose(d0, z, rtol=1e-6)
    np.testing.assert_allclose(d1, z, rtol=1e-6)


@pytest.fixture(scope="module")
def room():
    return make_room_world(seed=4, room_size=(6.0, 5.0, 3.0), n_boxes=3, texel_size=0.02, n_landmarks=50)


def _look(eye, yaw, pitch=0.0) -> np.ndarray:
    """T_w_c of a camera at ``eye`` looking along yaw (about z) tilted down by pitch."""
    R_b_c = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = np.cos(yaw), np.sin(yaw)
    Rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    cp, sp = np.cos(pitch), np.sin(pitch)
    Ry = np.array([[cp, 0, sp], [0, 1.0, 0], [-sp, 0, cp]])
    T = np.eye(4)
    T[:3, :3] = Rz @ Ry @ R_b_c
    T[:3, 3] = eye
    return T


def test_room_is_closed_and_images_are_deterministic(room):
    cam = small_camera(EUROC_RADTAN)
    r = CameraRenderer(cam, RenderOptions(noise_sigma=2.0))
    T = _look([-1.0, 0.5, 1.4], 0.3, 0.2)
    a = r.render(room, T, depth=True, rng=np.random.default_rng(1))
    b = r.render(room, T, depth=True, rng=np.random.default_rng(1))
    c = r.render(room, T, depth=True, rng=np.random.default_rng(2))
    assert a.plane is not None and np.all(a.plane >= 0)  # every ray from inside hits a face
    assert np.array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    other = make_room_world(seed=5, room_size=(6.0, 5.0, 3.0), n_boxes=3, texel_size=0.02, n_landmarks=50)
    d = CameraRenderer(cam).render(other, T)
    e = CameraRenderer(cam).render(room, T)
    assert np.mean(np.abs(d.image.astype(int) - e.image.astype(int))) > 10
    # The textures have corners for a feature detector.
    assert len(cv2.goodFeaturesToTrack(e.image, 500, 0.01, 3)) > 100


def test_grey_is_the_luminance_of_the_colour_image(room):
    cam = small_camera(None)
    r = CameraRenderer(cam)
    T = _look([0.5, -0.5, 1.0], 2.0)
    grey = r.render(room, T).image.astype(int)
    bgr = r.render(room, T, colour=True).image
    assert bgr.shape == (H, W, 3) and bgr.dtype == np.uint8
    assert np.abs(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY).astype(int) - grey).max() <= 1


def test_cast_rays_matches_the_slab_method_in_an_empty_room():
    """Exit distance of rays from inside an axis-aligned box = min over axes of the slab distance."""
    world = make_room_world(seed=1, room_size=(4.0, 3.0, 2.5), n_boxes=0, texel_size=0.05, n_landmarks=0)
    assert world.room_lo is not None and world.room_hi is not None
    rng = np.random.default_rng(0)
    o = np.array([0.3, -0.4, 1.1])
    d = rng.normal(size=(2000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t, plane = cast_rays(world, o, d)
    with np.errstate(divide="ignore"):
        slab = np.where(d > 0, (world.room_hi - o) / d, (world.room_lo - o) / d)
    expected = slab.min(axis=1)
    assert np.all(plane >= 0)
    np.testing.assert_allclose(t, expected, rtol=1e-5)
    normals = np.array([p.normal for p in world.planes])
    axis = slab.argmin(axis=1)
    assert np.all(np.abs(normals[plane][np.arange(len(d)), axis]) == 1.0)  # the face crossed


@settings(max_examples=200, deadline=None)
@given(
    rotvec=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    centre=st.lists(st.floats(-2.0, 2.0), min_size=3, max_size=3),
    size=st.tuples(st.floats(0.1, 3.0), st.floats(0.1, 3.0)),
    origin=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
    seed=st.integers(0, 2**16),
)
def test_cast_rays_agrees_with_the_closed_form_ray_rectangle_intersection(rotvec, centre, size, origin, seed):
    """t = n . (p0 - o) / (n . d) when the hit lies inside the rectangle and in front (float64 oracle);
    rays near an edge (1e-4 m) or grazing the plane are left out of the comparison."""
    R = so3_exp(np.array(rotvec))
    u, v, n = R[:, 0], R[:, 1], R[:, 2]
    p0 = np.array(centre)
    plane = TexturedPlane(p0, u, v, size, np.zeros((2, 2)), two_sided=True)
    o = np.array(origin)
    d = np.random.default_rng(seed).normal(size=(64, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    # aim half of the rays at the rectangle
    aim = p0 + np.random.default_rng(seed + 1).random((32, 2)) @ np.stack([size[0] * u, size[1] * v])
    d[:32] = (aim - o) / np.linalg.norm(aim - o, axis=1, keepdims=True)
    t, pid = cast_rays([plane], o, d)
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ref = ((p0 - o) @ n) / denom
    hit = o + t_ref[:, None] * d
    a, b = (hit - p0) @ u, (hit - p0) @ v
    inside = (t_ref > 0) & (a >= 0) & (a <= size[0]) & (b >= 0) & (b <= size[1])
    margin = np.minimum.reduce([np.abs(a), np.abs(a - size[0]), np.abs(b), np.abs(b - size[1])])
    clear = (margin > 1e-4) & (np.abs(denom) > 1e-3) & (np.abs(t_ref) > 1e-4)
    np.testing.assert_array_equal(pid[clear] == 0, inside[clear])
    ok = clear & inside
    # cast_rays works in float32: its error in t grows as 1 / |n . d| towards grazing incidence
    bound = 1e-6 + 1e-5 * np.abs(t_ref[ok]) / np.maximum(np.abs(denom[ok]), 1e-3)
    assert np.all(np.abs(t[ok] - t_ref[ok]) <= bound)


def test_one_sided_planes_are_invisible_from_behind():
    cam = CameraModel(W, H, 100.0, 100.0, 79.5, 59.5)
    tex = np.full((2, 2), 1.0, dtype=np.float32)
    # u x v = +z: the plane faces away from the camera at the origin
    back = TexturedPlane(
        np.array([-10.0, -10.0, 2.0]), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (20.0, 20.0), tex
    )
    both = TexturedPlane(back.origin, back.axis_u, back.axis_v, back.size, tex, two_sided=True)
    r = CameraRenderer(cam)
    assert r.render([back], np.eye(4)).image.max() == 0
    assert r.render([both], np.eye(4)).image.min() == 255


def test_mipmapping_removes_aliasing_of_a_fine_distant_checker():
    """A 1-texel checker (2 mm) seen from 3 m averages to grey with MIP filtering; without it aliases."""
    cam = CameraModel(W, H, 100.0, 100.0, 79.5, 59.5)
    tex = checker((1000, 1000), 1)
    plane = TexturedPlane(
        np.array([-1.0, 1.0, 3.0]), np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), (2.0, 2.0), tex
    )
    crop = (slice(35, 85), slice(55, 105))  # inside the plane's +-33 px
    mip = CameraRenderer(cam).render([plane], np.eye(4)).image[crop].astype(float)
    raw = (
        CameraRenderer(cam, RenderOptions(mipmap=False)).render([plane], np.eye(4)).image[crop].astype(float)
    )
    assert abs(mip.mean() - 127.5) < 2.0 and mip.std() < 2.0
    assert raw.std() > 30.0


def test_packed_world_and_options_validation():
    with pytest.raises(RenderError, match="supersample"):
        RenderOptions(supersample=0)
    with pytest.raises(RenderError, match="vignetting"):
        RenderOptions(vignetting=1.5)
    cam = CameraModel(W, H, 100.0, 100.0, 79.5, 59.5)
    plane = TexturedPlane(
        np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (1.0, 1.0), np.zeros((2, 2))
    )
    r = CameraRenderer(cam, RenderOptions(noise_sigma=1.0))
    with pytest.raises(RenderError, match="rng"):
        r.render([plane], np.eye(4))
    with pytest.raises(RenderError, match="T_w_c"):
        CameraRenderer(cam).render([plane], np.diag([1.0, 1.0, 2.0, 1.0]))
    with pytest.raises(RenderError, match="textures=False"):
        CameraRenderer(cam).render(PackedWorld([plane], textures=False), np.eye(4))
    with pytest.raises(RenderError, match="dirs"):
        cast_rays([plane], np.zeros(3), np.zeros((3, 3)))


def test_depth_png16_encoding():
    d = np.array([[0.0, -1.0, np.nan, np.inf], [1.0, 0.5 / 5000, 13.107, 13.2]])
    png = depth_to_png16(d, 5000.0)
    assert png.dtype == np.uint16
    assert png.tolist() == [[0, 0, 0, 0], [5000, 0, 65535, 0]]  # 0.5 units rounds to 0 (even): invalid
    with pytest.raises(RenderError, match="depth_scale"):
        depth_to_png16(d, 0.0)
