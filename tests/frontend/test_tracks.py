"""The monocular track set (frontend/tracks.py): uids, the feature at a pixel and the free features
against brute force, the KLT prediction against the camera's projection, the median depth."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from slam_service.frontend.features import Features
from slam_service.frontend.tracks import Tracks, features_at, free_features, median_depth, predict_pixels
from slam_service.geometry.camera import CameraModel
from slam_service.geometry.lie import se3_exp

CAM = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)


def _features(uv: np.ndarray) -> Features:
    n = len(uv)
    z = np.zeros(n)
    return Features(
        uv, z + 7.0, z, z, np.zeros(n, np.int64), np.arange(32 * n, dtype=np.uint8).reshape(n, 32)
    )


def _tracks(uv: np.ndarray, lm: np.ndarray) -> Tracks:
    n = len(uv)
    return Tracks.empty(32, np.uint8).append(uv, lm, np.zeros(n), uv, np.zeros((n, 32), np.uint8), 0)


def test_appended_tracks_are_numbered_on_and_rows_stay_together() -> None:
    tr = _tracks(np.array([[1.0, 2.0], [3.0, 4.0]]), np.array([5, -1]))
    tr = tr.append(
        np.array([[5.0, 6.0]]), np.array([-1]), np.array([3]), np.array([[0.0, 0.0]]), np.ones((1, 32)), 2
    )
    np.testing.assert_array_equal(tr.uid, [0, 1, 2])
    sub = tr.take(np.array([2, 0]))
    np.testing.assert_array_equal(sub.uv, [[5.0, 6.0], [1.0, 2.0]])
    np.testing.assert_array_equal(sub.lm, [-1, 5])
    np.testing.assert_array_equal(sub.kf0, [3, 0])
    assert len(sub) == 2 and sub.uv.dtype == np.float64 and sub.lm.dtype == np.int64


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), radius=st.floats(1.0, 40.0))
def test_feature_at_a_pixel_is_the_nearest_within_the_radius(seed: int, radius: float) -> None:
    rng = np.random.default_rng(seed)
    feats = _features(rng.uniform(0, 200, (40, 2)))
    uv = rng.uniform(0, 200, (30, 2))
    got = features_at(feats, uv, radius)
    d = np.linalg.norm(uv[:, None] - feats.uv[None], axis=2)
    want = np.where(d.min(axis=1) < radius, d.argmin(axis=1), -1)
    np.testing.assert_array_equal(got, want)
    assert len(features_at(feats, np.zeros((0, 2)), radius)) == 0


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), room=st.integers(1, 60))
def test_free_features_are_the_greedy_choice_away_from_tracks_and_each_other(seed: int, room: int) -> None:
    rng = np.random.default_rng(seed)
    feats = _features(rng.uniform(0, 100, (60, 2)))
    tracks = _tracks(rng.uniform(0, 100, (5, 2)), np.full(5, -1))
    spacing = 8.0
    got = free_features(feats, tracks, spacing, room)
    # the oracle: walk the features in order, take one when it is far from every track and every taken one
    want: list[int] = []
    for i, p in enumerate(feats.uv):
        if len(want) >= room:
            break
        if np.linalg.norm(tracks.uv - p, axis=1).min() <= spacing:
            continue
        if want and np.linalg.norm(feats.uv[want] - p, axis=1).min() <= spacing:
            continue
        want.append(i)
    np.testing.assert_array_equal(got, want)


def test_prediction_projects_landmarks_and_moves_candidates_at_the_median_depth() -> None:
    p_w_map = np.array([[0.5, -0.2, 4.0], [-1.0, 0.3, 6.0]])
    T_w_prev = np.eye(4)
    T_w_pred = se3_exp(np.array([0.01, -0.02, 0.0, 0.1, 0.0, 0.2]))
    cand_uv = np.array([[300.0, 200.0]])
    lm_uv = np.array([[1.0, 1.0], [2.0, 2.0]])  # where they were: the prediction does not use it
    tr = _tracks(np.concatenate([lm_uv, cand_uv]), np.array([1, 0, -1]))
    got = predict_pixels(tr, p_w_map, CAM, 5.0, T_w_prev, T_w_pred)
    T_c_w = np.linalg.inv(T_w_pred)
    ray = np.array([(300.0 - 320.0) / 500.0, (200.0 - 240.0) / 500.0, 1.0]) * 5.0
    pts = np.stack([p_w_map[1], p_w_map[0], ray])
    want, _ = CAM.project(pts @ T_c_w[:3, :3].T + T_c_w[:3, 3])
    np.testing.assert_allclose(got, want, atol=1e-9)


def test_a_track_whose_prediction_leaves_the_image_keeps_its_pixel() -> None:
    tr = _tracks(np.array([[10.0, 10.0]]), np.array([0]))
    got = predict_pixels(tr, np.array([[0.0, 0.0, -3.0]]), CAM, 1.0, np.eye(4), np.eye(4))
    np.testing.assert_array_equal(got, [[10.0, 10.0]])


def test_median_depth_counts_only_points_in_front() -> None:
    T_w_c = np.eye(4)
    T_w_c[:3, 3] = [0.0, 0.0, -1.0]
    p_w = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 2.0], [0.0, 0.0, 5.0], [0.0, 0.0, -4.0]])
    assert median_depth(p_w, T_w_c) == 3.0
    assert median_depth(p_w[3:], T_w_c) is None
    assert median_depth(np.zeros((0, 3)), T_w_c) is None
