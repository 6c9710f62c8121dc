"""The sliding window of the smoother: which keyframes and landmarks are in the active problem, the
factors on them, and the anchors that stand for the keyframes that left (DESIGN.md, "Data flow").

A keyframe leaves once its time (its index, or its seconds since the first keyframe) falls below the
newest time minus the lag; every factor on it goes with it, and a landmark leaves with its last observer
(iSAM2 deletes a variable once no factor is left on it). Once the first keyframe (the gauge) has left,
the oldest keyframe of the window (mono: the two oldest, which also keep the scale) is held at its
current estimate by a tight prior, as ORB-SLAM's local bundle adjustment keeps the keyframes outside
its window fixed: the active problem stays the window's, whatever the length of the run. With the IMU
initialised (``inertial``), V(k) and B(k) leave with their keyframe and the oldest keyframe is anchored
in velocity and bias as well.
"""

from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X
from numpy.typing import NDArray

from slam_service.backend.factors import FactorBuilder
from slam_service.backend.factors.priors import PoseMeasurement
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import Batch, FactorLedger
from slam_service.backend.inertial import InertialWindow

FloatArray = NDArray[np.float64]


class Window:
    """The active keyframes and landmarks, which of their observations have a factor, and the ledger."""

    def __init__(self, lag: float, in_keyframes: bool, mono: bool) -> None:
        # Keyframes with a time below (newest - lag) leave; with integer keyframe times a lag of n - 0.5
        # keeps exactly the n newest keyframes.
        self.lag = lag - 0.5 if in_keyframes else lag
        self.in_keyframes = in_keyframes
        self.n_anchored = 2 if mono else 1  # mono: two keyframes also keep the scale
        self.times: dict[int, float] = {}  # every keyframe's smoother time
        self.keyframes: dict[int, None] = {}  # in the window, oldest first
        self.landmarks: dict[int, None] = {}  # in the graph, in the order they entered
        self.seen: dict[int, dict[int, None]] = {}  # kf -> landmarks with a factor on it
        self.observers: dict[int, dict[int, None]] = {}  # landmark -> keyframes with a factor on it
        self.anchors: dict[int, FloatArray] = {}  # kf -> the pose it is held at
        self.ledger = FactorLedger()
        self.first_kf: int | None = None  # the gauge: the world frame
        self.inertial: InertialWindow | None = None  # V(k), B(k) and IMU factors (inertial rigs)
        self._t0_ns = 0
        self._newest = 0.0

    # --- time --------------------------------------------------------------------------------------------

    def add_keyframe(self, kf_id: int, t_ns: int) -> float:
        """Keyframe ``kf_id`` enters (the first one is the gauge); its smoother time."""
        if self.first_kf is None:
            self.first_kf, self._t0_ns = kf_id, t_ns
        t = float(len(self.times)) if self.in_keyframes else (t_ns - self._t0_ns) * 1e-9
        self.times[kf_id] = self._newest = t
        self.keyframes[kf_id] = None
        self.seen[kf_id] = {}
        return t

    @property
    def horizon(self) -> float:
        """A keyframe with a time below this leaves the window in this update."""
        return self._newest - self.lag

    def staying(self) -> set[int]:
        """The keyframes of the window that stay in this update."""
        h = self.horizon
        return {k for k in self.keyframes if self.times[k] >= h}

    # --- factors on observations ---------------------------------------------------------------------------

    def add_observation(self, kf_id: int, landmark_id: int) -> None:
        """The observation of ``landmark_id`` in ``kf_id`` has a factor in the graph."""
        self.observers.setdefault(landmark_id, {})[kf_id] = None
        self.seen[kf_id][landmark_id] = None

    def enter(self, landmark_id: int) -> None:
        self.landmarks[landmark_id] = None

    def drop_landmark(self, landmark_id: int) -> list[int]:
        """Landmark ``landmark_id`` leaves the graph; the smoother indices of the factors on it."""
        for k in self.observers.pop(landmark_id, {}):
            self.seen[k].pop(landmark_id, None)
        self.landmarks.pop(landmark_id, None)
        return self.ledger.pop_on(L(landmark_id))

    # --- sliding -------------------------------------------------------------------------------------------

    def slide(self, batch: Batch, builder: FactorBuilder, global_map: GlobalMap) -> list[int]:
        """The keyframes older than the lag leave (with the factors on them, and the landmarks they were
        the last to observe: returned, to be marked dormant); the oldest ones left are anchored."""
        left: list[int] = []
        h = self.horizon
        for k in [k for k in self.keyframes if self.times[k] < h]:
            batch.remove.extend(self.ledger.pop_on(X(k)))
            if self.inertial is not None:
                # the IMU factors went with X(k); the velocity and bias priors are on V(k), B(k) only
                batch.remove.extend(self.ledger.pop_on(V(k)) + self.ledger.pop_on(B(k)))
                self.inertial.forget(k)
            for j in self.seen[k]:
                observers = self.observers[j]
                observers.pop(k, None)
                if not observers and j in self.landmarks:
                    batch.remove.extend(self.drop_landmark(j))
                    left.append(j)
            self.seen[k] = {}
            self.anchors.pop(k, None)
            self.keyframes.pop(k, None)
        self.anchor_oldest(batch, builder, global_map)
        return left

    def anchor_oldest(self, batch: Batch, builder: FactorBuilder, global_map: GlobalMap) -> None:
        """Once the first keyframe (the gauge) has left, hold the oldest keyframe(s) of the window at their
        estimate with the gauge's tight prior (and, inertial, at their velocity and bias)."""
        if self.first_kf is None or self.first_kf in self.keyframes:
            return
        kfs = list(self.keyframes)
        for k in kfs[: min(max(len(kfs) - 1, 1), self.n_anchored)]:
            if k not in self.anchors:
                self.anchors[k] = global_map.keyframes[k].T_w_c.copy()
                batch.add(builder.anchor_kind, PoseMeasurement(k, self.anchors[k], builder.gauge_sigmas))
                if self.inertial is not None:
                    self.inertial.anchor(batch, k)

    def ordering_groups(self) -> gtsam.KeyGroupMap:
        """The ordering constraint: the window's landmarks first, its poses (and velocities and biases)
        last."""
        groups = gtsam.KeyGroupMap()
        for j in self.landmarks:
            groups.insert2(L(j), 0)
        for k in self.keyframes:
            groups.insert2(X(k), 1)
        if self.inertial is not None:
            for key in self.inertial.keys():
                groups.insert2(key, 1)
        return groups
