"""Recovery from a RuntimeError of gtsam in an update (IndeterminantLinearSystem, say).

The smoother is rebuilt from the current estimate, anchored at the window's oldest keyframe(s) in
place of what the old smoother held; while gtsam still raises, the landmark it names is dropped (and
reported as removed) or the keyframe it names is held by a weak prior; last, the window is kept with
its poses only and the landmarks re-enter with their next observations. An initialised IMU's velocities,
biases and factors are rebuilt with the window (``InertialWindow.rebuild``). It never ends a run; the
update's status says what happened.
"""

from __future__ import annotations

import re
from collections.abc import Callable

import gtsam
from gtsam.symbol_shorthand import L, X

from slam_service.backend.factors import FactorBuilder
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.priors import DistanceMeasurement, PointMeasurement, PoseMeasurement
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import Batch, FactorLedger, GraphPriors
from slam_service.backend.isam import L_CHR, X_CHR, Isam
from slam_service.backend.landmark_policy import constrained
from slam_service.backend.window import Window
from slam_service.config import BackendConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam

# Rebuilds tried after a RuntimeError before the window is kept with its poses only.
MAX_REBUILDS = 6
_NEAR_VARIABLE = re.compile(r"near variable (\d+)")


def reason(error: RuntimeError) -> str:
    """The first line of a gtsam exception's message (and the variable it names, if any)."""
    lines = [ln.strip() for ln in str(error).strip().splitlines() if ln.strip()]
    if not lines:
        return type(error).__name__
    if len(lines) > 1 and lines[0].endswith("variable"):
        return f"{lines[0]} {lines[1]}"
    return lines[0]


def culprit(error: RuntimeError) -> int | None:
    """The gtsam key an IndeterminantLinearSystem message names ("near variable <key>"), if any."""
    m = _NEAR_VARIABLE.search(" ".join(str(error).split()))
    return int(m.group(1)) if m else None


class Recovery:
    """Rebuilds the smoother of a backend from its window, map and priors (module docstring)."""

    def __init__(
        self,
        isam: Isam,
        window: Window,
        global_map: GlobalMap,
        priors: GraphPriors,
        builder: FactorBuilder,
        config: BackendConfig,
    ) -> None:
        self.isam, self.window, self.map, self.priors = isam, window, global_map, priors
        self.builder, self.config = builder, config
        # other parts of the window that rebuild their variables and factors (odometry, GPS)
        self.rebuilders: list[Callable[[Batch, list[int]], None]] = []

    def recover(self, error: RuntimeError, removed: list[int]) -> str:
        """Rebuild after ``error``; landmarks dropped on the way are appended to ``removed``. The status."""
        # The bookkeeping already holds the failed update (keyframes that left, factors added): rebuild it.
        first = reason(error)
        actions: list[str] = []
        w = self.window
        for _attempt in range(MAX_REBUILDS):
            try:
                self.rebuild(poses_only=False)
                return f"gtsam raised '{first}'; rebuilt from the current estimate" + "".join(actions)
            except RuntimeError as e:
                error = e
            key = culprit(error)
            symbol = gtsam.Symbol(key) if key is not None else None
            if symbol is not None and symbol.chr() == L_CHR and symbol.index() in w.landmarks:
                j = int(symbol.index())
                w.drop_landmark(j)
                self.map.landmarks[j].state = "removed"
                removed.append(j)
                actions.append(f", without landmark {j}")
            elif symbol is not None and symbol.chr() == X_CHR and symbol.index() in w.keyframes:
                k = int(symbol.index())
                if k in self.priors.keyframes:
                    break  # a prior did not help: give up on the landmarks
                self.priors.keyframes[k] = (
                    self.map.keyframes[k].T_w_c.copy(),
                    self.builder.keyframe_prior_sigmas.copy(),
                )
                actions.append(f", keyframe {k} held by a weak prior")
            else:
                break
        self.rebuild(poses_only=True)
        return f"gtsam raised '{first}'; rebuilt with the window's poses only"

    def rebuild(self, poses_only: bool) -> None:
        """A new smoother over the window's keyframes and landmarks at their current estimates, anchored at
        the oldest keyframe(s): they stand for what the keyframes before them held. ``poses_only``: without
        the landmarks, every keyframe but the newest held at its estimate."""
        c, b, w, lms, kfs_ = self.config, self.builder, self.window, self.map.landmarks, self.map.keyframes
        if poses_only:
            for j in list(w.landmarks):
                w.drop_landmark(j)
                lms[j].state = "dormant"
        # Landmarks left with too few constraints in the window wait for new observations.
        for j in list(w.landmarks):
            if not constrained(j, w, self.map, b, c):
                w.drop_landmark(j)
                lms[j].state = "dormant"
        kfs = list(w.keyframes)
        # Anchor the oldest keyframe(s) at their estimate, never the new keyframe, whose pose is a guess
        # (unless it is alone); with poses only, every keyframe but the new one: the window's past is kept.
        n_anchor = max(1, len(kfs) - 1 if poses_only else min(len(kfs) - 1, w.n_anchored))
        for k in kfs[:n_anchor]:
            if k != w.first_kf:
                w.anchors[k] = kfs_[k].T_w_c.copy()
        # A keyframe left with too few landmarks (with poses only: the new one) keeps its estimate, loosely.
        for k in kfs:
            few = len(w.seen[k]) < c.keyframe_prior_min_observations
            if (
                k != w.first_kf
                and k not in w.anchors
                and k not in self.priors.keyframes
                and (few or poses_only)
            ):
                self.priors.keyframes[k] = (kfs_[k].T_w_c.copy(), b.keyframe_prior_sigmas.copy())
        batch = Batch()
        for k in kfs:
            batch.values.insert(X(k), pose_to_gtsam(kfs_[k].T_w_c))
            if k in self.priors.keyframes:
                T, sig = self.priors.keyframes[k]
                batch.add(b.pose_prior_kind, PoseMeasurement(k, T, sig))
            if k in w.anchors:
                batch.add(b.anchor_kind, PoseMeasurement(k, w.anchors[k], b.gauge_sigmas))
        scale = self.priors.scale
        if scale is not None and all(k in w.keyframes for k in scale[:2]):
            batch.add(b.scale_prior_kind, DistanceMeasurement(*scale))
        for j in w.landmarks:
            lm = lms[j]
            batch.values.insert(L(j), lm.p_w.copy())
            if self.priors.landmarks.get(j):
                batch.add(b.landmark_prior_kind, PointMeasurement(j, *self.priors.landmarks[j][-1]))
            for k in w.observers[j]:
                m = PixelObservation(k, j, *lm.obs[k])
                batch.add(b.observation_kind(m), m)
        if w.inertial is not None and w.inertial.active:
            w.inertial.rebuild(batch, kfs, [k for k in kfs if k in w.anchors])
        for rebuild in self.rebuilders:
            rebuild(batch, kfs)
        self.isam.reset()
        w.ledger = FactorLedger()
        # Each update builds the ordering groups anew: the window does not change between them.
        result = self.isam.update(batch.graph, batch.values, [], w.ordering_groups())
        w.ledger.record(batch, list(result.getNewFactorsIndices()))
        for _ in range(c.iterations_per_keyframe - 1):
            self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], w.ordering_groups())
