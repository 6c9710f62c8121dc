"""The monocular initial map (frontend/initial_map.py): when a two-view attempt is repeated, which points
are kept, the scale after a loss, and the two keyframes with their landmarks in the world frame."""

from __future__ import annotations

import math

import numpy as np

from slam_service.frontend.features import Features
from slam_service.frontend.initial_map import (
    InitState,
    build_initial_map,
    initial_scale,
    next_attempt,
    strongest_points,
)
from slam_service.frontend.local_map import LocalMap
from slam_service.frontend.tracker import FrameObservation
from slam_service.geometry.lie import se3_exp, se3_inverse


def test_next_attempt_scales_the_frames_by_the_missing_parallax_within_1_1_and_2() -> None:
    assert next_attempt(10, 0.8, 1.0) == math.ceil(10 * 1.25)
    assert next_attempt(10, 0.1, 1.0) == 20
    assert next_attempt(10, 0.99, 1.0) == 11


def test_strongest_points_are_the_lowest_feature_indices_in_their_order() -> None:
    sel = np.array([9, 2, 7, 0, 5])
    points = np.arange(15.0).reshape(5, 3)
    s, p = strongest_points(sel, points, 3)
    np.testing.assert_array_equal(s, [2, 0, 5])
    np.testing.assert_array_equal(p, points[[1, 3, 4]])
    s, p = strongest_points(sel, points, 0)
    assert s is sel and p is points


def test_the_scale_is_one_then_the_motion_models_baseline() -> None:
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, 2.0]
    assert initial_scale(None, 5, T) == 1.0
    assert initial_scale(0.3, 5, T) == 0.3 * 5 / 2.0


def _obs(seq: int, uv: np.ndarray) -> FrameObservation:
    n = len(uv)
    desc = np.full((n, 32), seq, np.uint8)
    f = Features(uv, np.full(n, 7.0), np.zeros(n), np.zeros(n), np.zeros(n, np.int64), desc)
    return FrameObservation(seq, 1000 * seq, f, np.full(n, np.nan), np.full(n, np.nan))


def test_the_initial_map_is_the_two_view_geometry_scaled_in_the_world() -> None:
    rng = np.random.default_rng(3)
    n = 12
    points_c0 = rng.uniform([-1, -1, 3], [1, 1, 6], (n, 3))
    uv_ref, uv_now = rng.uniform(0, 600, (n, 2)), rng.uniform(0, 600, (n, 2))
    st = InitState(_obs(4, uv_ref), uv_now.copy())
    st.frames = [(5, 5000, uv_now.copy()), (6, 6000, uv_now.copy())]
    T_c1_c0 = se3_exp(np.array([0.0, 0.05, 0.0, -1.0, 0.0, 0.0]))
    T_w_c0 = se3_exp(np.array([0.1, 0.0, 0.0, 0.0, 2.0, 0.0]))
    sel = np.arange(0, n, 2)
    calls: list[int] = []

    def pnp(ids: np.ndarray, uv: np.ndarray) -> tuple[np.ndarray | None, np.ndarray]:
        calls.append(len(ids))
        return T_w_c0, np.ones(len(ids), bool)

    lmap = LocalMap()
    m = build_initial_map(lmap, st, _obs(6, uv_now), sel, points_c0[sel], T_c1_c0, T_w_c0, 2.0, 10, 1.0, pnp)
    np.testing.assert_allclose(lmap.p_w[m.ids], (2.0 * points_c0[sel]) @ T_w_c0[:3, :3].T + T_w_c0[:3, 3])
    T_c1_c0_scaled = T_c1_c0.copy()
    T_c1_c0_scaled[:3, 3] *= 2.0
    np.testing.assert_allclose(m.kf1.T_w_c, T_w_c0 @ se3_inverse(T_c1_c0_scaled), atol=1e-12)
    assert sorted(lmap.keyframes) == [10, 11] and m.kf1.kf_id == 11
    np.testing.assert_array_equal(lmap.keyframes[10].uv, uv_ref[sel])
    np.testing.assert_array_equal(m.uv1, uv_now[sel])
    np.testing.assert_array_equal(m.desc, 6)  # this frame's descriptors, where its features are
    np.testing.assert_array_equal(lmap.num_obs[m.ids], 2)
    np.testing.assert_array_equal(m.msg0.new_landmark_ids, m.ids)
    assert len(m.msg1.new_landmark_ids) == 0
    # the frame between the keyframes is localised (the last one of st.frames is keyframe 1 itself)
    assert calls == [len(sel)]
    assert [r[0] for r in m.recovered] == [4, 5] and m.last_seq == 5
