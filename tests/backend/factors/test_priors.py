"""The prior kinds against closed forms of their errors (one sigma away gives an error of 0.5)."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors.priors import (
    Anchor,
    DistanceMeasurement,
    LandmarkPrior,
    PointMeasurement,
    PoseMeasurement,
    PosePrior,
    ScalePrior,
)
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp


def test_pose_prior_and_anchor() -> None:
    T = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]))
    sig = np.array([1e-3] * 3 + [2e-3] * 3)
    v = gtsam.Values()
    v.insert(X(1), pose_to_gtsam(T @ se3_exp(np.array([0.0, 1e-3, 0.0, 0.0, 0.0, 0.0]))))
    for kind in (PosePrior(), Anchor()):
        m = PoseMeasurement(1, T, sig)
        assert kind.factor(m).error(v) == pytest.approx(0.5, rel=1e-6)
    assert PosePrior().name(PoseMeasurement(1, T, sig)) != Anchor().name(PoseMeasurement(1, T, sig))


def test_scale_and_landmark_priors() -> None:
    v = gtsam.Values()
    v.insert(X(1), pose_to_gtsam(np.eye(4)))
    T = np.eye(4)
    T[:3, 3] = [0.3, 0.4, 0.0]  # 0.5 m away
    v.insert(X(2), pose_to_gtsam(T))
    v.insert(L(3), np.array([1.0, 2.0, 3.0]))
    assert ScalePrior().factor(DistanceMeasurement(1, 2, 0.52, 0.02)).error(v) == pytest.approx(0.5, rel=1e-9)
    assert LandmarkPrior().factor(PointMeasurement(3, [1.0, 2.0, 2.5], 0.5)).error(v) == pytest.approx(
        0.5, rel=1e-9
    )
