"""Isam: the backend's ISAM2 parameters, committing a batch, and reading the estimate."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import pose_sigmas
from slam_service.backend.factors.priors import LandmarkPrior, PointMeasurement, PoseMeasurement, PosePrior
from slam_service.backend.graph import Batch, FactorLedger
from slam_service.backend.isam import Isam
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.geometry.lie import se3_exp


def test_thresholds_per_variable_kind() -> None:
    text = " ".join(str(Isam(0.02, 0.1, 3).smoother.params()).split())
    assert "'l' -> [0.1 0.1 0.1 ]" in text
    assert "'x' -> [0.02 0.02 0.02 0.02 0.02 0.02 ]" in text
    assert "relinearizeSkip: 3" in text


def test_commit_records_indices_and_reads_the_estimate() -> None:
    isam = Isam(0.01, 0.01, 1)
    T = se3_exp(np.array([0.1, -0.2, 0.3, 1.0, 2.0, 3.0]))
    p = np.array([4.0, 5.0, 6.0])
    b = Batch()
    b.values.insert(X(2), pose_to_gtsam(np.eye(4)))
    b.values.insert(L(9), np.zeros(3))
    b.add(PosePrior(), PoseMeasurement(2, T, pose_sigmas(1e-3, 1e-3)))
    b.add(LandmarkPrior(), PointMeasurement(9, p, 1e-3))
    groups = gtsam.KeyGroupMap()
    groups.insert2(L(9), 0)
    groups.insert2(X(2), 1)
    ledger = FactorLedger()
    isam.commit(b, ledger, groups, iterations=3)
    assert sorted(ledger.pop_on(X(2)) + ledger.pop_on(L(9))) == [0, 1]
    kf_ids, poses, lm_ids, points = isam.estimate()
    assert kf_ids == [2] and lm_ids == [9]
    np.testing.assert_allclose(poses[0], T, atol=1e-9)
    np.testing.assert_allclose(points[0], p, atol=1e-9)
    assert isam.size() == (2, 2) and isam.error() < 1e-12
    isam.reset()
    assert isam.size() == (0, 0)
