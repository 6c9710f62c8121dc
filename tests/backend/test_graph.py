"""Batch and FactorLedger: the names, keys and smoother indices of the factors given to iSAM2."""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import pose_sigmas
from slam_service.backend.factors.priors import (
    DistanceMeasurement,
    LandmarkPrior,
    PointMeasurement,
    PoseMeasurement,
    PosePrior,
    ScalePrior,
)
from slam_service.backend.graph import Batch, FactorLedger


def _batch() -> Batch:
    b = Batch()
    b.add(PosePrior(), PoseMeasurement(1, np.eye(4), pose_sigmas(0.1, 0.1)))
    b.add(LandmarkPrior(), PointMeasurement(7, np.zeros(3), 1.0))
    b.add(PosePrior(), PoseMeasurement(2, np.eye(4), pose_sigmas(0.1, 0.1)))
    return b


def test_batch_keeps_factors_names_and_keys_in_order() -> None:
    b = _batch()
    assert b.graph.size() == 3
    assert b.names == [("prior", 1, 0), ("lmprior", 7, 0), ("prior", 2, 0)]
    assert b.keys == [(X(1),), (L(7),), (X(2),)]
    assert [list(b.graph.at(i).keys()) for i in range(3)] == [list(k) for k in b.keys]


def test_ledger_through_a_real_isam2() -> None:
    b = _batch()
    isam = gtsam.ISAM2()
    b.values.insert(X(1), gtsam.Pose3())
    b.values.insert(X(2), gtsam.Pose3())
    b.values.insert(L(7), np.zeros(3))
    result = isam.update(b.graph, b.values)
    ledger = FactorLedger()
    ledger.record(b, list(result.getNewFactorsIndices()))
    assert len(ledger) == 3 and ("lmprior", 7, 0) in ledger
    # The indices are those iSAM2 gave: the factor at each one is the batch's.
    factors = isam.getFactorsUnsafe()
    assert ledger.names_on(X(2)) == [("prior", 2, 0)]
    i = ledger.pop_on(X(2))
    assert len(i) == 1 and list(factors.at(i[0]).keys()) == [X(2)]
    assert ledger.pop(("prior", 2, 0)) is None and ledger.pop_on(X(2)) == []
    assert ledger.pop(("lmprior", 7, 0)) is not None and ledger.names_on(L(7)) == []
    assert len(ledger) == 1


def test_a_factor_on_two_variables_leaves_with_either() -> None:
    b = Batch()
    b.add(ScalePrior(), DistanceMeasurement(1, 2, 1.0, 0.1))
    b.add(PosePrior(), PoseMeasurement(1, np.eye(4), pose_sigmas(0.1, 0.1)))
    ledger = FactorLedger()
    ledger.record(b, [10, 11])
    assert ledger.names_on(X(2)) == [("range", 1, 2)]
    assert ledger.pop_on(X(1)) == [10, 11]  # oldest first
    assert ledger.names_on(X(2)) == [] and len(ledger) == 0
