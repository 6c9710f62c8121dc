"""Point observations: projections against cv2.projectPoints, noise against a chi-square bound, outlier
fraction against a binomial bound, occlusion against a closed-form segment/rectangle test."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import stats

from slam_service.geometry.camera import CameraModel, RadTan
from slam_service.sim.observations import (
    ObservationError,
    ObservationModel,
    observe_landmarks,
    observe_trajectory,
)
from slam_service.sim.world import TexturedPlane, World, make_room_world

CAM = CameraModel(320, 240, 250.0, 251.0, 160.2, 119.7, 0.0, RadTan(-0.2, 0.05, 1e-3, -5e-4))


def _T_w_c(eye, yaw) -> np.ndarray:
    R_b_c = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ R_b_c
    T[:3, 3] = eye
    return T


@pytest.fixture(scope="module")
def room() -> World:
    return make_room_world(seed=2, room_size=(8.0, 6.0, 3.0), n_boxes=3, texel_size=0.1, n_landmarks=20000)


@pytest.fixture(scope="module")
def poses() -> np.ndarray:
    return np.stack([_T_w_c([1.5 * np.cos(a), 1.0 * np.sin(a), 1.3], a + 1.2) for a in np.linspace(0, 6, 8)])


def test_true_pixels_are_the_projections_of_the_landmarks(room, poses):
    obs = observe_landmarks(CAM, poses[0], room, ObservationModel(sigma_px=0.0), np.random.default_rng(0))
    assert len(obs) > 200
    T_c_w = np.linalg.inv(poses[0])
    K, dist = CAM.to_opencv()
    rvec, _ = cv2.Rodrigues(T_c_w[:3, :3])
    ref, _ = cv2.projectPoints(obs.points_w, rvec, T_c_w[:3, 3], K, dist)
    np.testing.assert_allclose(obs.pixels_true, ref.reshape(-1, 2), atol=1e-6)
    np.testing.assert_array_equal(obs.pixels, obs.pixels_true)  # sigma 0, no outliers
    assert np.all(CAM.in_image(obs.pixels_true)) and np.all(obs.depth > 0)
    np.testing.assert_array_equal(obs.points_w, room.landmarks[obs.landmark_ids])
    np.testing.assert_allclose(obs.depth, (obs.points_w @ T_c_w[:3, :3].T + T_c_w[:3, 3])[:, 2])


def test_noise_statistics_match_sigma(room, poses):
    """sum of squared normalised residuals ~ chi2(2K) (two-sided 99.9 % bound); mean ~ 0."""
    sigma = 0.7
    model = ObservationModel(sigma_px=sigma, outlier_fraction=0.0)
    all_obs = observe_trajectory(
        CAM, poses, np.arange(len(poses)) * 50_000_000, room, model, np.random.default_rng(3)
    )
    res = np.concatenate([o.pixels - o.pixels_true for o in all_obs])
    k = res.size
    assert k > 2000
    s = float(((res / sigma) ** 2).sum())
    assert stats.chi2.ppf(0.0005, k) < s < stats.chi2.ppf(0.9995, k)
    assert np.abs(res.mean(axis=0)).max() < 4 * sigma / np.sqrt(k / 2)
    # a wrong sigma would fail: the same residuals against 1.1 sigma are far outside the bound
    s_wrong = float(((res / (1.1 * sigma)) ** 2).sum())
    assert not stats.chi2.ppf(0.0005, k) < s_wrong < stats.chi2.ppf(0.9995, k)
    assert [o.t_ns for o in all_obs] == [i * 50_000_000 for i in range(len(poses))]


def test_outlier_fraction_and_placement(room, poses):
    f = 0.2
    model = ObservationModel(sigma_px=0.5, outlier_fraction=f, outlier_min_px=15.0)
    all_obs = observe_trajectory(
        CAM, poses, np.zeros(len(poses), np.int64), room, model, np.random.default_rng(4)
    )
    n = sum(len(o) for o in all_obs)
    n_out = sum(int(o.is_outlier.sum()) for o in all_obs)
    assert stats.binom.ppf(0.0005, n, f) <= n_out <= stats.binom.ppf(0.9995, n, f)
    for o in all_obs:
        d = np.linalg.norm(o.pixels - o.pixels_true, axis=1)
        assert np.all(d[o.is_outlier] >= 15.0)
        assert np.all(CAM.in_image(o.pixels[o.is_outlier]))
        # inliers stay Gaussian: nothing beyond 6 sigma
        assert np.all(d[o.inliers] < 6 * 0.5 * np.sqrt(2))


def test_occlusion_by_a_plane_in_front():
    """Landmarks on a far wall behind a small near panel are hidden exactly where the segment from the
    camera to the landmark crosses the panel rectangle (closed form in the panel's frame)."""
    ex, ey = np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    tex = np.zeros((2, 2), np.float32)
    far = TexturedPlane(np.array([-3.0, 3.0, 5.0]), ex, -ey, (6.0, 6.0), tex)  # faces -z (the camera)
    near = TexturedPlane(np.array([-0.3, 0.4, 2.0]), ex, -ey, (0.6, 0.8), tex)
    rng = np.random.default_rng(0)
    lm = np.column_stack([rng.uniform(-2.5, 2.5, 3000), rng.uniform(-2.5, 2.5, 3000), np.full(3000, 5.0)])
    world = World((far, near), lm, np.arange(3000))
    cam = CameraModel(200, 200, 80.0, 80.0, 99.5, 99.5)
    obs = observe_landmarks(cam, np.eye(4), world, ObservationModel(sigma_px=0.0), np.random.default_rng(1))
    # closed form: the ray to the landmark crosses z = 2 at s = 2/5 of the way
    x, y = lm[:, 0] * 0.4, lm[:, 1] * 0.4
    behind = (x >= -0.3) & (x <= 0.3) & (y >= -0.4) & (y <= 0.4)
    _, in_view = cam.project(lm)
    expected = np.flatnonzero(in_view & ~behind)
    assert behind.sum() > 50
    np.testing.assert_array_equal(np.sort(obs.landmark_ids), expected)
    no_occ = observe_landmarks(cam, np.eye(4), world, ObservationModel(sigma_px=0.0, occlusion=False), rng)
    np.testing.assert_array_equal(np.sort(no_occ.landmark_ids), np.flatnonzero(in_view))
    ranged = observe_landmarks(
        cam, np.eye(4), world, ObservationModel(0.0, max_range=5.5, occlusion=False), rng
    )
    np.testing.assert_array_equal(
        np.sort(ranged.landmark_ids), np.flatnonzero(in_view & (np.linalg.norm(lm, axis=1) <= 5.5))
    )


def test_same_seed_same_observations(room, poses):
    model = ObservationModel(sigma_px=1.0, outlier_fraction=0.1)
    a = observe_landmarks(CAM, poses[1], room, model, np.random.default_rng(9))
    b = observe_landmarks(CAM, poses[1], room, model, np.random.default_rng(9))
    c = observe_landmarks(CAM, poses[1], room, model, np.random.default_rng(10))
    assert np.array_equal(a.pixels, b.pixels) and np.array_equal(a.is_outlier, b.is_outlier)
    assert np.array_equal(a.landmark_ids, c.landmark_ids) and not np.array_equal(a.pixels, c.pixels)


def test_model_validation():
    with pytest.raises(ObservationError, match="sigma_px"):
        ObservationModel(sigma_px=-1.0)
    with pytest.raises(ObservationError, match="outlier_fraction"):
        ObservationModel(outlier_fraction=1.5)
    with pytest.raises(ObservationError, match="max_range"):
        ObservationModel(max_range=0.0)
    plane = TexturedPlane(
        np.zeros(3), np.array([1.0, 0, 0]), np.array([0, 1.0, 0]), (1.0, 1.0), np.zeros((2, 2))
    )
    tiny = World((plane,), np.zeros((1, 3)), np.zeros(1, dtype=np.int64))
    with pytest.raises(ObservationError, match="T_w_c"):
        observe_trajectory(CAM, np.eye(4), [0], tiny, ObservationModel(), np.random.default_rng(0))
