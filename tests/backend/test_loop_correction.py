"""The loop correction: the essential graph against ground truth, covisibility against a brute-force
count, and the map moved and fused as the correction says."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial.transform import Rotation

from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import GraphPriors
from slam_service.backend.loop_correction import (
    LoopEdge,
    correct_map,
    covisibility_pairs,
    fuse_landmarks,
    optimise_essential_graph,
)
from slam_service.backend.window import Window
from slam_service.geometry.lie import se3_inverse


def _pose(yaw: float, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = t
    return T


def _circle(n: int) -> list[np.ndarray]:
    """Keyframes on a circle of radius 3 m, facing along it; the last one back at the first."""
    a = np.linspace(0.0, 2.0 * np.pi, n)
    return [_pose(x + np.pi / 2, 3.0 * np.array([np.cos(x), np.sin(x), 0.0])) for x in a]


def _drifted(truth: list[np.ndarray], yaw_per_step: float, scale_err: float) -> list[np.ndarray]:
    """Odometry integrated with a yaw bias and a length error: the estimate a drifting tracker gives."""
    out = [truth[0].copy()]
    for a, b in itertools.pairwise(truth):
        rel = se3_inverse(a) @ b
        rel[:3, 3] *= 1.0 + scale_err
        out.append(out[-1] @ _pose(yaw_per_step, np.zeros(3)) @ rel)
    return out


def _map(poses: list[np.ndarray]) -> GlobalMap:
    gm = GlobalMap()
    for k, T in enumerate(poses):
        gm.add_keyframe(k, k * 10**8, T.copy())
    return gm


def test_the_essential_graph_takes_a_drifted_circle_back_to_the_truth():
    truth = _circle(60)
    gm = _map(_drifted(truth, 0.004, 0.01))
    n = len(truth) - 1
    before = max(np.linalg.norm(gm.keyframes[k].T_w_c[:3, 3] - truth[k][:3, 3]) for k in range(n + 1))
    # the loop measures the last keyframe in the first one's frame, exactly
    loop = LoopEdge(0, n, se3_inverse(truth[0]) @ truth[n])
    res = optimise_essential_graph(gm, [loop], fixed_kf=0, initial={}, min_covisible=100)
    after = max(np.linalg.norm(res.T_w_c[k][:3, 3] - truth[k][:3, 3]) for k in range(n + 1))
    assert before > 0.5
    assert after < 0.1 * before
    # the loop's two ends meet
    assert np.linalg.norm(res.T_w_c[n][:3, 3] - res.T_w_c[0][:3, 3]) < 0.01
    assert res.error_after < res.error_before
    np.testing.assert_allclose(res.T_w_c[0], gm.keyframes[0].T_w_c, atol=1e-6)  # the fixed one


def test_covisibility_pairs_count_shared_map_landmarks():
    rng = np.random.default_rng(3)
    gm = _map([np.eye(4)] * 6)
    seen: dict[int, set[int]] = {k: set() for k in range(6)}
    for j in range(400):
        gm.add_landmark(j, rng.normal(size=3))
        gm.landmarks[j].state = "removed" if j % 7 == 0 else "dormant"
        for k in rng.choice(6, size=rng.integers(1, 4), replace=False).tolist():
            gm.observe(k, j, (1.0, 2.0, np.nan))
            if j % 7:
                seen[k].add(j)
    for m in (1, 30, 60):
        want = [(a, b) for a in range(6) for b in range(a + 1, 6) if len(seen[a] & seen[b]) >= m]
        assert covisibility_pairs(gm, m) == want


def test_correct_map_moves_landmarks_with_their_first_observer_and_fuse_moves_observations():
    gm = _map([np.eye(4), _pose(0.1, np.array([1.0, 0, 0])), _pose(0.2, np.array([2.0, 0, 0]))])
    for j, p in enumerate(([0.0, 0.0, 5.0], [1.0, 0.0, 5.0], [2.0, 1.0, 5.0])):
        gm.add_landmark(j, np.array(p))
        gm.landmarks[j].state = "dormant"
    gm.observe(0, 0, (1.0, 1.0, np.nan))
    gm.observe(1, 1, (2.0, 2.0, np.nan))
    gm.observe(2, 1, (3.0, 3.0, np.nan))
    gm.observe(2, 2, (4.0, 4.0, np.nan))
    window = Window(lag=3, in_keyframes=True, mono=False)
    for k in range(3):
        window.add_keyframe(k, k)
    priors = GraphPriors()
    priors.keyframes[0] = (np.eye(4), np.ones(6))
    dT = _pose(0.3, np.array([0.5, -0.2, 0.1]))
    corrected = {0: gm.keyframes[0].T_w_c, 1: dT @ gm.keyframes[1].T_w_c, 2: dT @ gm.keyframes[2].T_w_c}
    correct_map(corrected, gm, window, priors)
    np.testing.assert_allclose(gm.landmarks[0].p_w, [0.0, 0.0, 5.0])  # its keyframe did not move
    np.testing.assert_allclose(gm.landmarks[1].p_w, dT[:3, :3] @ [1.0, 0.0, 5.0] + dT[:3, 3])
    np.testing.assert_allclose(gm.keyframes[2].T_w_c, corrected[2])
    # landmark 2 (new, seen by keyframe 2) is landmark 0 (old)
    removed = fuse_landmarks({2: 0}, gm, window, priors)
    assert removed == [2]
    assert gm.landmarks[2].state == "removed" and not gm.landmarks[2].obs
    assert gm.landmarks[0].obs == {0: (1.0, 1.0, np.nan), 2: (4.0, 4.0, np.nan)} or list(
        gm.landmarks[0].obs
    ) == [0, 2]
    assert 0 in gm.keyframes[2].observed and 2 not in gm.keyframes[2].observed
    assert gm.landmarks[0].state == "active" and 0 in window.landmarks and 0 in window.seen[2]
