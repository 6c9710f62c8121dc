"""The seeded world: determinism, room and box geometry (closed forms), clearance from the path,
landmarks on the surfaces, texture statistics, validation."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from slam_service.sim.world import (
    Box,
    TexturedPlane,
    World,
    WorldError,
    blobs,
    box_planes,
    checker,
    make_room_world,
    surface_texture,
    value_noise,
)


def small_world(seed: int, path: np.ndarray) -> World:
    return make_room_world(
        seed=seed, room_size=(6.0, 5.0, 3.0), n_boxes=4, texel_size=0.02, n_landmarks=300, keep_out_xy=path,
        clearance=0.7,
    )  # fmt: skip


@pytest.fixture(scope="module")
def world():
    path = np.stack(
        [2.0 * np.cos(np.linspace(0, 2 * np.pi, 200)), 1.5 * np.sin(np.linspace(0, 2 * np.pi, 200))], 1
    )
    return small_world(7, path), path


def test_same_seed_same_world_and_different_seed_different(world):
    w, path = world
    again = small_world(7, path)
    other = small_world(8, path)
    assert len(w.planes) == len(again.planes) == 6 + 5 * 4
    for p, q in zip(w.planes, again.planes, strict=True):
        assert np.array_equal(p.texture, q.texture)
        assert np.array_equal(p.origin, q.origin) and np.array_equal(p.colour_hi, q.colour_hi)
    assert np.array_equal(w.landmarks, again.landmarks)
    assert w.boxes == again.boxes
    assert w.boxes != other.boxes
    assert not np.array_equal(w.planes[0].texture, other.planes[0].texture)
    assert not np.array_equal(w.landmarks, other.landmarks)


def test_room_faces_point_inwards_and_tile_the_box(world):
    w, _ = world
    assert w.room_lo is not None and w.room_hi is not None
    np.testing.assert_array_equal(w.room_lo, [-3.0, -2.5, 0.0])
    np.testing.assert_array_equal(w.room_hi, [3.0, 2.5, 3.0])
    centre = 0.5 * (w.room_lo + w.room_hi)
    for p in w.planes[:6]:
        c = p.corners()
        # every corner is a corner of the room box, and the normal points to the room centre
        assert np.all(np.isclose(c, w.room_lo) | np.isclose(c, w.room_hi))
        assert p.normal @ (centre - p.point(p.size[0] / 2, p.size[1] / 2)) > 0
    area = sum(p.area for p in w.planes[:6])
    L = w.room_hi - w.room_lo
    assert area == pytest.approx(2 * (L[0] * L[1] + L[0] * L[2] + L[1] * L[2]))


def test_box_faces_are_the_box_surface_facing_out():
    """Ray from far outside towards the box centre hits the nearest face at the slab-method distance
    (in the box's own frame), for random directions (from above too)."""
    box = Box((0.4, -0.3), (1.2, 0.7, 0.9), 0.6)
    planes = box_planes(box, 0.05, np.random.default_rng(0))
    from slam_service.sim.render import cast_rays

    mid = np.array([0.4, -0.3, 0.45])
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    d[:, 2] = -np.abs(d[:, 2])  # come from above: there is no bottom face
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    for k in range(50):
        origin = mid - 5.0 * d[k] + rng.normal(scale=0.1, size=3)
        t, pid = cast_rays(planes, origin, d[k : k + 1])
        c, s = math.cos(box.yaw), math.sin(box.yaw)
        R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
        o_b, d_b = R.T @ (origin - mid), R.T @ d[k]
        half = 0.5 * np.array(box.size)
        with np.errstate(divide="ignore"):
            t1, t2 = (-half - o_b) / d_b, (half - o_b) / d_b
        t_near, t_far = np.minimum(t1, t2).max(), np.maximum(t1, t2).min()
        if t_near < t_far:
            assert pid[0] >= 0
            assert t[0] == pytest.approx(t_near, rel=1e-5)
            assert planes[pid[0]].normal @ d[k] < 0  # a front face
        else:
            assert pid[0] == -1


def test_boxes_keep_clear_of_the_path_and_inside_the_room(world):
    w, path = world
    assert len(w.boxes) == 4
    for b in w.boxes:
        assert b.distance_xy(path).min() >= 0.7
        fp = b.footprint()
        assert np.all(fp >= w.room_lo[:2]) and np.all(fp <= w.room_hi[:2])
        assert 0 < b.size[2] <= 3.0
    with pytest.raises(WorldError, match="could not place"):
        make_room_world(seed=0, room_size=(3.0, 3.0, 2.0), n_boxes=20, texel_size=0.05, n_landmarks=0)


def test_landmarks_lie_on_the_surfaces(world):
    w, _ = world
    assert w.landmarks.shape == (300, 3) and np.array_equal(w.landmark_ids, np.arange(300))
    on_some_plane = np.zeros(300, dtype=bool)
    for p in w.planes:
        rel = w.landmarks - p.origin
        a, b, h = rel @ p.axis_u, rel @ p.axis_v, rel @ p.normal
        on = (np.abs(h) < 1e-9) & (a >= 0) & (a <= p.size[0]) & (b >= 0) & (b <= p.size[1])
        on_some_plane |= on
    assert np.all(on_some_plane)


def test_textures_have_corners_and_gradients_at_many_scales():
    rng = np.random.default_rng(3)
    tex = surface_texture((300, 500), rng, 0.01)
    assert tex.dtype == np.float32 and tex.min() >= 0.04 - 1e-6 and tex.max() <= 0.96 + 1e-6
    img = np.round(tex * 255).astype(np.uint8)
    corners = cv2.goodFeaturesToTrack(img, 2000, 0.01, 4)
    assert corners is not None and len(corners) > 300
    assert tex.std() > 0.12
    noise = value_noise((256, 256), np.random.default_rng(0), octaves=5, base_cells=4)
    assert noise.min() == 0.0 and noise.max() == 1.0
    # fractal: neighbouring texels are strongly correlated, distant ones are not
    a = noise - noise.mean()
    corr = lambda dx: float((a[:, dx:] * a[:, : 256 - dx]).mean() / (a * a).mean())
    assert corr(1) > 0.9 and corr(128) < 0.5


def test_checker_and_blobs():
    c = checker((4, 6), 2)
    assert c.tolist() == [[1, 1, 0, 0, 1, 1], [1, 1, 0, 0, 1, 1], [0, 0, 1, 1, 0, 0], [0, 0, 1, 1, 0, 0]]
    b1 = blobs((64, 64), np.random.default_rng(2), 50, (2.0, 10.0))
    b2 = blobs((64, 64), np.random.default_rng(2), 50, (2.0, 10.0))
    assert np.array_equal(b1, b2) and len(np.unique(b1)) > 20
    with pytest.raises(WorldError, match="radius"):
        blobs((8, 8), np.random.default_rng(0), 3, (5.0, 1.0))
    with pytest.raises(WorldError, match="square"):
        checker((8, 8), 0)


def test_plane_validation():
    tex = np.zeros((2, 2), dtype=np.float32)
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    with pytest.raises(WorldError, match="unit"):
        TexturedPlane(np.zeros(3), 2 * ex, ey, (1.0, 1.0), tex)
    with pytest.raises(WorldError, match="orthogonal"):
        TexturedPlane(np.zeros(3), ex, (ex + ey) / np.sqrt(2), (1.0, 1.0), tex)
    with pytest.raises(WorldError, match="size"):
        TexturedPlane(np.zeros(3), ex, ey, (0.0, 1.0), tex)
    with pytest.raises(WorldError, match=r"\[0, 1\]"):
        TexturedPlane(np.zeros(3), ex, ey, (1.0, 1.0), tex + 2)
    with pytest.raises(WorldError, match="origin"):
        TexturedPlane(np.array([np.nan, 0, 0]), ex, ey, (1.0, 1.0), tex)
    p = TexturedPlane(np.zeros(3), ex, ey, (2.0, 1.0), np.zeros((10, 40)))
    assert p.texel_size == (0.05, 0.1)
    np.testing.assert_array_equal(p.normal, [0, 0, 1])
    with pytest.raises(WorldError, match="room_size"):
        make_room_world(room_size=(0.0, 1.0, 1.0))
