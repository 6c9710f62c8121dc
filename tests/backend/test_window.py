"""Window: which keyframes stay, what leaves with a keyframe, the anchors, and the ordering groups."""

from __future__ import annotations

import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import FactorBuilder
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.priors import PointMeasurement, PoseMeasurement
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import Batch
from slam_service.backend.window import Window
from slam_service.config import BackendConfig
from slam_service.geometry.camera import CameraModel
from slam_service.messages import Rig

BUILDER = FactorBuilder(
    Rig("stereo", CameraModel(640, 480, 450.0, 450.0, 320.0, 240.0), 0.1), BackendConfig()
)


def _pose(x: float) -> np.ndarray:
    T = np.eye(4)
    T[0, 3] = x
    return T


class _Run:
    """A window over keyframes 0, 1, ... and a map, with the factors a backend would give them."""

    def __init__(self, lag: float, mono: bool = False) -> None:
        self.window = Window(lag, in_keyframes=True, mono=mono)
        self.map = GlobalMap()
        self.next_index = 0

    def commit(self, batch: Batch) -> None:
        n = len(batch.names)
        self.window.ledger.record(batch, list(range(self.next_index, self.next_index + n)))
        self.next_index += n

    def keyframe(self, k: int, sees: list[int]) -> tuple[Batch, list[int]]:
        w, b = self.window, Batch()
        w.add_keyframe(k, 1_000 + k)
        self.map.add_keyframe(k, 1_000 + k, _pose(0.1 * k))
        if k == w.first_kf:
            b.add(BUILDER.pose_prior_kind, PoseMeasurement(k, _pose(0.0), BUILDER.gauge_sigmas))
        for j in sees:
            if j not in self.map.landmarks:
                self.map.add_landmark(j, np.array([0.0, 0.0, 5.0]))
                b.add(BUILDER.landmark_prior_kind, PointMeasurement(j, np.zeros(3), 5.0))
                w.enter(j)
            self.map.observe(k, j, (320.0, 240.0, 310.0))
            m = PixelObservation(k, j, 320.0, 240.0, 310.0)
            b.add(BUILDER.observation_kind(m), m)
            w.add_observation(k, j)
        left = w.slide(b, BUILDER, self.map)
        return b, left


def test_a_lag_in_keyframes_keeps_the_newest_ones() -> None:
    w = Window(3, in_keyframes=True, mono=False)
    assert [w.add_keyframe(k, 10 * k) for k in (7, 8, 9, 10, 11)] == [0.0, 1.0, 2.0, 3.0, 4.0]
    assert w.staying() == {9, 10, 11}
    assert w.first_kf == 7


def test_a_lag_in_seconds() -> None:
    w = Window(0.9, in_keyframes=False, mono=False)
    for k, t_s in enumerate([2.0, 2.3, 2.6, 2.95, 3.2]):
        w.add_keyframe(k, int(t_s * 1e9))
    assert w.times[4] == pytest.approx(1.2)
    assert w.staying() == {2, 3, 4}  # times >= 1.2 - 0.9


def test_what_leaves_with_a_keyframe() -> None:
    run = _Run(lag=2)
    b0, _ = run.keyframe(0, [1, 2])
    run.commit(b0)  # indices 0: gauge, 1: lmprior 1, 2: obs(0, 1), 3: lmprior 2, 4: obs(0, 2)
    b1, _ = run.keyframe(1, [2, 3])
    run.commit(b1)  # 5: obs(1, 2), 6: lmprior 3, 7: obs(1, 3)
    b2, left = run.keyframe(2, [3])
    # Keyframe 0 leaves with every factor on it, and landmark 1, which only it saw, with its prior.
    assert sorted(b2.remove) == [0, 1, 2, 4]
    assert left == [1]
    assert list(run.window.keyframes) == [1, 2]
    assert list(run.window.landmarks) == [2, 3]
    assert run.window.observers[2] == {1: None}
    assert run.window.seen[0] == {}
    # The first keyframe (the gauge) left: the oldest one left is held at its estimate, in this batch.
    assert b2.names[-1] == ("anchor", 1, 0)
    np.testing.assert_array_equal(run.window.anchors[1], _pose(0.1))
    run.commit(b2)
    b3, left = run.keyframe(3, [3])
    # Keyframe 1 leaves with its anchor, and landmark 2 with its last observer; keyframe 2 is anchored.
    assert sorted(b3.remove) == [3, 5, 7, run.next_index - 1]
    assert left == [2] and 1 not in run.window.anchors and ("anchor", 2, 0) in b3.names


@pytest.mark.parametrize(("mono", "anchored"), [(False, [2]), (True, [2, 3])])
def test_mono_anchors_two_keyframes(mono: bool, anchored: list[int]) -> None:
    run = _Run(lag=3, mono=mono)
    for k in range(5):
        b, _ = run.keyframe(k, [k, k + 1])
        run.commit(b)
    assert list(run.window.keyframes) == [2, 3, 4]
    assert sorted(run.window.anchors) == anchored


def test_ordering_groups_put_landmarks_first() -> None:
    run = _Run(lag=3)
    for k in range(2):
        run.commit(run.keyframe(k, [10 + k, 20])[0])
    groups = run.window.ordering_groups()
    assert groups.size() == 5
    assert [groups.at(L(j)) for j in (10, 20, 11)] == [0, 0, 0]
    assert [groups.at(X(k)) for k in (0, 1)] == [1, 1]
