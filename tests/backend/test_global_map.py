"""GlobalMap: every keyframe, landmark and observation, and its covisibility queries against brute force."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from slam_service.backend.global_map import GlobalMap, LandmarkState


def _random_map(seed: int) -> tuple[GlobalMap, dict[int, set[int]], dict[int, LandmarkState]]:
    """A map of 8 keyframes and 60 landmarks, each seen by a random subset; (map, kf -> landmarks, states)."""
    rng = np.random.default_rng(seed)
    gm = GlobalMap()
    seen: dict[int, set[int]] = {}
    states: dict[int, LandmarkState] = {}
    for j in range(60):
        gm.add_landmark(j, rng.normal(size=3))
        states[j] = rng.choice(["pending", "active", "dormant", "removed"])  # type: ignore[assignment]
    for k in range(10, 18):
        gm.add_keyframe(k, 1000 * k, np.eye(4))
        seen[k] = set(rng.choice(60, size=rng.integers(5, 30), replace=False).tolist())
        for j in sorted(seen[k]):
            gm.observe(k, j, (1.0, 2.0, np.nan))
    for j, s in states.items():
        gm.landmarks[j].state = s
    return gm, seen, states


@pytest.mark.parametrize("seed", range(4))
def test_covisibility_counts_the_shared_map_landmarks(seed: int) -> None:
    gm, seen, states = _random_map(seed)
    in_map = {j for j, s in states.items() if s in ("active", "dormant")}
    for a in seen:
        expected = {b: len(seen[a] & seen[b] & in_map) for b in seen if b != a}
        expected = {b: n for b, n in expected.items() if n}
        got = gm.covisible(a)
        assert got == expected
        assert list(got.values()) == sorted(got.values(), reverse=True)
        assert sorted(gm.landmarks_of(a).tolist()) == sorted(seen[a] & in_map)
    # Covisibility is symmetric.
    for a, b in itertools.permutations(seen, 2):
        assert gm.covisible(a).get(b, 0) == gm.covisible(b).get(a, 0)


def test_states_and_estimates() -> None:
    gm = GlobalMap()
    gm.add_keyframe(1, 10, np.eye(4))
    gm.add_keyframe(0, 20, np.eye(4))
    for j in (5, 3, 4):
        gm.add_landmark(j, np.full(3, float(j)))
    gm.landmarks[5].state = "active"
    gm.landmarks[3].state = "dormant"
    gm.landmarks[4].state = "removed"
    T = np.eye(4)
    T[0, 3] = 2.0
    gm.set_estimate([0], [T], [5, 3], np.zeros((2, 3)))
    ids, poses = gm.keyframe_poses()
    assert ids.tolist() == [1, 0] and poses[1, 0, 3] == 2.0  # in the order they were added
    ids, p = gm.map_landmarks()
    assert ids.tolist() == [3, 5]  # active and dormant, by id
    # The dormant landmark keeps the point it had when it left the window; the active one moves.
    np.testing.assert_array_equal(p, [[3.0, 3.0, 3.0], [0.0, 0.0, 0.0]])
    assert gm.removed_landmark_ids().tolist() == [4]


def test_add_landmark_copies_its_guess() -> None:
    gm = GlobalMap()
    p = np.zeros(3)
    gm.add_landmark(1, p)
    p[0] = 5.0
    assert gm.landmarks[1].p_w[0] == 0.0
