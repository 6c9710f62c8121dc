"""Landmark admission and the outlier policy on hand-made windows with exact geometry."""

from __future__ import annotations

import math

import numpy as np
import pytest

from slam_service.backend.factors import FactorBuilder
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.landmark_policy import OutlierPolicy, admissions, constrained
from slam_service.backend.window import Window
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel
from slam_service.messages import Rig

CAM = CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0)
B = 0.1


def _at(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


def _seen(T: np.ndarray, p: np.ndarray, stereo: bool, shift: float = 0.0) -> tuple[float, float, float]:
    """The exact (u, v, u_right) of p from camera T (u_right NaN unless stereo), u moved by ``shift``."""
    p_c = T[:3, :3].T @ (p - T[:3, 3])
    u = CAM.fu * p_c[0] / p_c[2] + CAM.cu + shift
    v = CAM.fv * p_c[1] / p_c[2] + CAM.cv
    return u, v, (u - CAM.fu * B / p_c[2]) if stereo else math.nan


def _map(xs: list[float], points: list[np.ndarray], stereo: bool) -> GlobalMap:
    gm = GlobalMap()
    for k, x in enumerate(xs):
        gm.add_keyframe(k, k, _at(x))
    for j, p in enumerate(points):
        gm.add_landmark(j, p)
        for k, x in enumerate(xs):
            gm.observe(k, j, _seen(_at(x), p, stereo))
    return gm


def _parallax_deg(x0: float, x1: float, p: np.ndarray) -> float:
    a, b = p - np.array([x0, 0, 0]), p - np.array([x1, 0, 0])
    return math.degrees(math.acos(a @ b / np.linalg.norm(a) / np.linalg.norm(b)))


def test_one_stereo_observation_admits_and_behind_rejects() -> None:
    config = BackendConfig()
    b = FactorBuilder(Rig("stereo", CAM, B), config)
    gm = _map([0.0], [np.array([0.2, 0.1, 4.0]), np.array([0.0, 0.0, 3.0])], stereo=True)
    gm.landmarks[1].p_w = np.array([0.0, 0.0, -3.0])  # the guess behind the camera: a mismatch
    assert admissions([0, 1], {0}, gm, b, config) == [("enter", [0]), ("reject", [0])]
    # Observed only by keyframes that are not in the window: it waits.
    assert admissions([0], set(), gm, b, config) == [("wait", [])]
    assert admissions([], {0}, gm, b, config) == []


@pytest.mark.parametrize("baseline", [0.01, 0.05, 0.3])
def test_mono_needs_two_rays_with_parallax(baseline: float) -> None:
    config = BackendConfig(min_parallax_deg=1.0)
    b = FactorBuilder(Rig("mono", CAM), config)
    p = np.array([0.3, -0.2, 5.0])
    gm = _map([0.0, baseline], [p], stereo=False)
    assert admissions([0], {0}, gm, b, config) == [("wait", [0])]  # one ray: depth is free
    expected = "enter" if _parallax_deg(0.0, baseline, p) >= 1.0 else "wait"
    assert admissions([0], {0, 1}, gm, b, config) == [(expected, [0, 1])]


def _window(gm: GlobalMap) -> Window:
    w = Window(10, in_keyframes=True, mono=False)
    for k in gm.keyframes:
        w.add_keyframe(k, k)
    for j, lm in gm.landmarks.items():
        w.enter(j)
        for k in lm.obs:
            w.add_observation(k, j)
    return w


def test_outliers_need_patience_unless_behind() -> None:
    config = BackendConfig(outlier_patience=2, pixel_sigma=1.0)
    b = FactorBuilder(Rig("stereo", CAM, B), config)
    points = [np.array([0.2, 0.1, 4.0]), np.array([-0.3, 0.2, 6.0]), np.array([0.1, -0.1, 5.0])]
    gm = _map([0.0, 0.2], points, stereo=True)
    # Landmark 1 is mismatched by 10 px in both keyframes: chi2 = 100 + 100 per observation, far over the
    # bound (the two columns move together, the disparity is right).
    for k in (0, 1):
        gm.landmarks[1].obs[k] = _seen(_at(0.2 * k), points[1], True, shift=10.0)
    policy = OutlierPolicy(b, config)
    w = _window(gm)
    assert policy.outliers(w, gm) == []
    assert policy.strikes == {0: 0, 1: 1, 2: 0}
    assert policy.outliers(w, gm) == [1]
    policy.reset(1)
    assert policy.outliers(w, gm) == []
    # A landmark that falls behind one of its cameras leaves at once.
    gm.landmarks[2].p_w = np.array([0.1, -0.1, -5.0])
    assert policy.outliers(w, gm) == [1, 2]


def test_constrained_after_a_rebuild() -> None:
    config = BackendConfig(min_parallax_deg=1.0)
    mono = FactorBuilder(Rig("mono", CAM), config)
    p = np.array([0.0, 0.0, 5.0])
    gm = _map([0.0, 0.5], [p], stereo=False)
    w = _window(gm)
    assert constrained(0, w, gm, mono, config)
    w.observers[0].pop(1)
    assert not constrained(0, w, gm, mono, config)  # one ray left
