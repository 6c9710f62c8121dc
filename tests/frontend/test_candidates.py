"""Candidate tracks (frontend/candidates.py): the epipolar check keeps a candidate on its line and drops
one off it, triangulation at a keyframe recovers synthetic points and hands their earlier rays over."""

from __future__ import annotations

import numpy as np

from slam_service.frontend.candidates import check_candidates, triangulate_candidates
from slam_service.frontend.features import Features
from slam_service.frontend.local_map import KeyframeRecord, LocalMap
from slam_service.frontend.tracks import Tracks
from slam_service.geometry.camera import CameraModel

CAM = CameraModel(640, 480, 500.0, 500.0, 320.0, 240.0)


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _project(p_w: np.ndarray, T_w_c: np.ndarray) -> np.ndarray:
    T_c_w = np.linalg.inv(T_w_c)
    uv, ok = CAM.project(p_w @ T_c_w[:3, :3].T + T_c_w[:3, 3])
    assert ok.all()
    return uv


def _points(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n), rng.uniform(4.0, 8.0, n)])


def _candidates(uv0: np.ndarray, uv: np.ndarray, kf0: int) -> Tracks:
    n = len(uv)
    desc = np.arange(32 * n, dtype=np.uint8).reshape(n, 32)
    return Tracks.empty(32, np.uint8).append(uv, np.full(n, -1), np.full(n, kf0), uv0, desc, 100)


def test_a_candidate_off_its_epipolar_line_is_dropped() -> None:
    p_w = _points(6)
    kfs = {0: KeyframeRecord(0, 0, 0, _pose(0.0), np.zeros(0, np.int64), np.zeros((0, 2)))}
    T_w_c = _pose(0.5)  # a sideways baseline: the epipolar lines are the image rows
    uv = _project(p_w, T_w_c)
    uv[1, 1] += 3.0  # off its row
    uv[2, 0] += 30.0  # along its row: still on the line
    tr = _candidates(_project(p_w, _pose(0.0)), uv, 0)
    tr.kf0[3] = 7  # its first keyframe is gone
    kept = check_candidates(tr, T_w_c, kfs, CAM, 1.0)
    np.testing.assert_array_equal(kept.uid, [100, 102, 104, 105])


def test_triangulated_candidates_are_the_points_and_observed_by_the_keyframes_their_track_passed() -> None:
    p_w = _points(8, seed=1)
    lmap = LocalMap()
    T0, T1, T2 = _pose(0.0), _pose(0.05), _pose(0.6)
    uv0, uv1, uv2 = (_project(p_w, T) for T in (T0, T1, T2))
    for k, T in enumerate([T0, T1]):
        lmap.keyframes[k] = KeyframeRecord(k, k, k, T, np.zeros(0, np.int64), np.zeros((0, 2)))
    tr = _candidates(uv0, uv2, 0)
    # the tracks passed keyframe 1 (all but the last, which it did not see)
    cand_obs = {0: (tr.uid.copy(), uv0.copy()), 1: (tr.uid[:-1].copy(), uv1[:-1].copy())}
    kf = KeyframeRecord(2, 2, 2, T2, np.zeros(0, np.int64), np.zeros((0, 2)))
    lmap.keyframes[2] = kf
    n = len(p_w)
    feats = Features(
        uv2, np.full(n, 7.0), np.zeros(n), np.zeros(n), np.zeros(n, np.int64), np.zeros((n, 32), np.uint8)
    )
    tr, new = triangulate_candidates(
        tr, kf, lmap, CAM, cand_obs, feats, None, frame_seq=2,
        min_parallax_deg=1.0, max_error_px=2.0, descriptor_radius_px=3.0,
    )  # fmt: skip
    assert len(new.ids) == n
    np.testing.assert_allclose(new.p_w, p_w, atol=1e-6)
    np.testing.assert_allclose(lmap.p_w[new.ids], p_w, atol=1e-6)
    np.testing.assert_array_equal(tr.lm, new.ids)  # landmark tracks now
    np.testing.assert_array_equal(new.uv, uv2)
    np.testing.assert_array_equal(lmap.descriptors[new.ids], 0)  # this frame's descriptor (the feature)
    assert [k for k, *_ in new.earlier] == [0, 1]
    np.testing.assert_array_equal(new.earlier[1][1], new.ids[:-1])
    np.testing.assert_array_equal(lmap.num_obs[new.ids], [3] * (n - 1) + [2])
    np.testing.assert_array_equal(lmap.keyframes[0].landmark_ids, new.ids)


def test_candidates_without_enough_parallax_wait() -> None:
    p_w = _points(4)
    lmap = LocalMap()
    lmap.keyframes[0] = KeyframeRecord(0, 0, 0, _pose(0.0), np.zeros(0, np.int64), np.zeros((0, 2)))
    kf = KeyframeRecord(1, 1, 1, _pose(0.01), np.zeros(0, np.int64), np.zeros((0, 2)))
    lmap.keyframes[1] = kf
    tr = _candidates(_project(p_w, _pose(0.0)), _project(p_w, _pose(0.01)), 0)
    feats = Features(
        np.zeros((0, 2)), *(np.zeros(0),) * 3, np.zeros(0, np.int64), np.zeros((0, 32), np.uint8)
    )
    tr2, new = triangulate_candidates(
        tr, kf, lmap, CAM, {}, feats, None, frame_seq=1,
        min_parallax_deg=1.0, max_error_px=2.0, descriptor_radius_px=3.0,
    )  # fmt: skip
    assert len(new.ids) == 0 and len(lmap) == 0
    np.testing.assert_array_equal(tr2.lm, -1)
