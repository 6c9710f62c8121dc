"""The backend's ``gtsam.ISAM2``: its parameters, and updates with the ordering constrained.

Each update constrains the ordering to eliminate landmarks before poses (``Window.ordering_groups``),
so every clique is one landmark over the poses that see it and the root holds the window's poses.
Each variable kind has its own relinearization threshold (the symbol's character); velocities and
biases (inertial rigs) have theirs.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray

from slam_service.backend.graph import Batch, FactorLedger

FloatArray = NDArray[np.float64]

L_CHR = ord("l")
X_CHR = ord("x")


class Isam:
    """One ``gtsam.ISAM2`` at a time (``reset`` starts a new one with the same parameters)."""

    def __init__(
        self,
        pose_threshold: float,
        landmark_threshold: float,
        relinearize_skip: int,
        inertial_threshold: float | None = None,
    ) -> None:
        self.pose_threshold = pose_threshold
        self.landmark_threshold = landmark_threshold
        self.relinearize_skip = relinearize_skip
        self.inertial_threshold = inertial_threshold
        self.values = gtsam.Values()  # the last ``estimate``
        self.smoother = self.new_smoother()

    def new_smoother(self) -> gtsam.ISAM2:
        """A gtsam.ISAM2 with the backend's parameters."""
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()  # per variable kind: the symbol's character
        thresholds.insert(("x", np.full(6, self.pose_threshold)))
        thresholds.insert(("l", np.full(3, self.landmark_threshold)))
        thresholds.insert(("e", np.full(6, self.pose_threshold)))  # the GPS alignment (a Pose3)
        if self.inertial_threshold is not None:
            thresholds.insert(("v", np.full(3, self.inertial_threshold)))
            thresholds.insert(("b", np.full(6, self.inertial_threshold)))
            thresholds.insert(("g", np.full(3, self.inertial_threshold)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = self.relinearize_skip
        return gtsam.ISAM2(params)

    def reset(self) -> None:
        self.smoother = self.new_smoother()

    def update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        groups: gtsam.KeyGroupMap,
    ) -> Any:
        """One iSAM2 update with the ordering constrained to ``groups``."""
        params = gtsam.ISAM2UpdateParams()
        params.constrainedKeys = groups
        params.removeFactorIndices = remove
        return self.smoother.update(graph, values, params)

    def commit(self, batch: Batch, ledger: FactorLedger, groups: gtsam.KeyGroupMap, iterations: int) -> None:
        """Update with ``batch`` (recording its factors' indices in ``ledger``), then ``iterations - 1``
        more updates without new factors (each update is one Gauss-Newton step). Raises gtsam's
        RuntimeError."""
        result = self.update(batch.graph, batch.values, batch.remove, groups)
        ledger.record(batch, list(result.getNewFactorsIndices()))
        for _ in range(iterations - 1):
            self.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], groups)

    def estimate(self) -> tuple[list[int], list[FloatArray], list[int], FloatArray]:
        """(keyframe ids, their T_w_c, landmark ids, their points (n, 3)) of the current estimate; the whole
        estimate stays in ``values``."""
        est = self.values = self.smoother.calculateEstimate()
        keys = np.array(est.keys(), dtype=np.uint64)
        chars = keys >> np.uint64(56)  # a key is the symbol's character over its 56-bit index
        l_keys, x_keys = keys[chars == np.uint64(L_CHR)], keys[chars == np.uint64(X_CHR)]
        # extractPoint3 also takes the velocities (a Point3 is a Vector3), in key order: 'l' < 'v'
        points = gtsam.utilities.extractPoint3(est)[: l_keys.size] if l_keys.size else np.zeros((0, 3))
        poses = gtsam.utilities.extractPose3(est)  # every Pose3 in key order: 'e' (GPS alignment) < 'x'
        poses = poses[poses.shape[0] - x_keys.size :]
        Ts = []
        for row in poses:
            T = np.eye(4)
            T[:3, :3] = row[:9].reshape(3, 3)
            T[:3, 3] = row[9:]
            Ts.append(T)
        return (x_keys - np.uint64(X(0))).tolist(), Ts, (l_keys - np.uint64(L(0))).tolist(), points

    def size(self) -> tuple[int, int]:
        """(variables, factors) in the smoother's active problem."""
        return int(self.smoother.getLinearizationPoint().size()), int(
            self.smoother.getFactorsUnsafe().nrFactors()
        )

    def error(self) -> float:
        """gtsam's error (0.5 sum of robust whitened squares) of the active graph at the current estimate."""
        return float(self.smoother.getFactorsUnsafe().error(self.smoother.calculateEstimate()))
