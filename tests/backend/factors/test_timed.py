"""Steps between keyframe stamps: readings linear between samples, held outside them, midpoints."""

from __future__ import annotations

import numpy as np
import pytest

from slam_service.backend.factors.kind import FactorError
from slam_service.backend.factors.timed import node_weights, step_weights


def test_a_linear_signal_is_read_exactly_between_samples_and_held_outside() -> None:
    t = np.array([10, 20, 40], dtype=np.int64)
    r = 3.0 * t - 7.0  # linear in time
    W = node_weights(t, [5, 10, 15, 25, 40, 50])
    np.testing.assert_allclose(W.sum(axis=1), 1.0)
    np.testing.assert_allclose(W @ r, [r[0], r[0], 3.0 * 15 - 7.0, 3.0 * 25 - 7.0, r[2], r[2]])


def test_steps_cut_at_the_samples_inside_with_midpoint_readings() -> None:
    t = np.array([0, 10, 20, 30], dtype=np.int64)
    r = np.array([0.0, 1.0, 4.0, 9.0])
    dt, M = step_weights(t, 5, 27)
    np.testing.assert_allclose(dt, [5e-9, 10e-9, 7e-9])
    # readings at the nodes 5, 10, 20, 27: 0.5, 1, 4, 7.5; each step takes the mean of its two ends
    np.testing.assert_allclose(M @ r, [0.75, 2.5, 5.75])
    # a stamp past the last sample holds its reading
    dt, M = step_weights(t, 25, 38)
    np.testing.assert_allclose(dt, [5e-9, 8e-9])
    np.testing.assert_allclose(M @ r, [(6.5 + 9.0) / 2, 9.0])
    with pytest.raises(FactorError, match="at least one"):
        step_weights(np.zeros(0, dtype=np.int64), 0, 1)
