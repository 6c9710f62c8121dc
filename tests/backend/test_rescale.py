"""rescale_map (backend/rescale.py): every position of the backend's map and priors times s, rotations
and pixels as they were; the mono scale prior gone and one anchor left, so the IMU holds the scale."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import GraphPriors
from slam_service.backend.rescale import rescale_map
from slam_service.backend.window import Window
from slam_service.geometry.lie import so3_exp


def _pose(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3))
    T[:3, 3] = rng.normal(size=3)
    return T


def _state() -> tuple[GlobalMap, Window, GraphPriors]:
    rng = np.random.default_rng(0)
    gm, w, priors = GlobalMap(), Window(15.0, True, mono=True), GraphPriors()
    for k in range(4):
        gm.add_keyframe(k, 1000 * k, _pose(rng))
        w.add_keyframe(k, 1000 * k)
    for j in range(5):
        gm.add_landmark(j, rng.normal(size=3))
        gm.observe(0, j, (10.0 + j, 20.0, float("nan")))
    w.anchors = {1: gm.keyframes[1].T_w_c.copy(), 2: gm.keyframes[2].T_w_c.copy()}
    w.keyframes.pop(0)  # the first keyframe left: 1 and 2 are the window's anchors
    priors.keyframes[3] = (gm.keyframes[3].T_w_c.copy(), np.array([0.3, 0.3, 0.3, 1.0, 1.0, 1.0]))
    priors.landmarks[2] = [(gm.landmarks[2].p_w.copy(), 0.5)]
    priors.scale = (0, 1, 1.0, 0.01)
    return gm, w, priors


def test_positions_scale_rotations_and_pixels_stay() -> None:
    gm, w, priors = _state()
    before = {k: kf.T_w_c.copy() for k, kf in gm.keyframes.items()}
    p_before = {j: lm.p_w.copy() for j, lm in gm.landmarks.items()}
    rescale_map(2.5, gm, w, priors)
    for k, T in before.items():
        np.testing.assert_array_equal(gm.keyframes[k].T_w_c[:3, :3], T[:3, :3])
        np.testing.assert_allclose(gm.keyframes[k].T_w_c[:3, 3], 2.5 * T[:3, 3], rtol=1e-15)
    for j, p in p_before.items():
        np.testing.assert_allclose(gm.landmarks[j].p_w, 2.5 * p, rtol=1e-15)
    assert gm.landmarks[0].obs[0][:2] == (10.0, 20.0)
    T3, sig = priors.keyframes[3]
    np.testing.assert_allclose(T3[:3, 3], 2.5 * before[3][:3, 3], rtol=1e-15)
    np.testing.assert_allclose(sig, [0.3, 0.3, 0.3, 2.5, 2.5, 2.5])
    ((p2, s2),) = priors.landmarks[2]
    np.testing.assert_allclose(p2, 2.5 * p_before[2], rtol=1e-15)
    assert s2 == pytest.approx(1.25)


def test_the_imu_holds_the_scale_afterwards() -> None:
    gm, w, priors = _state()
    rescale_map(0.4, gm, w, priors)
    assert priors.scale is None
    assert list(w.anchors) == [1] and w.n_anchored == 1  # one anchor, the window's oldest
    np.testing.assert_allclose(w.anchors[1], gm.keyframes[1].T_w_c)


@pytest.mark.parametrize("s", [0.0, -1.0, float("nan"), float("inf")])
def test_a_bad_scale_is_refused(s: float) -> None:
    gm, w, priors = _state()
    with pytest.raises(ValueError, match="positive and finite"):
        rescale_map(s, gm, w, priors)
