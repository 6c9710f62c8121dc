"""The online visual backend: iSAM2 over a sliding window of keyframe poses and landmarks (DESIGN.md,
"Data flow"; notes 6).

The graph, in the words of gtsam's VisualISAM2Example: X(k) is keyframe k's pose ``T_w_c``, L(j)
landmark j; each observation is a projection or stereo factor (``factors/``). Priors fix what the images
cannot: the gauge (a tight prior on the first keyframe, the world frame; mono also the scale, a prior on
the distance between the first keyframe and the first one that moved away from it, at the frontend's
value), a weak prior on each landmark's guess (sigma = ``landmark_prior_depth_ratio`` x depth, so a
low-parallax point's depth is determinate), and a weak prior on the tracking guess of a keyframe that
sees fewer than ``keyframe_prior_min_observations`` landmarks of the graph.

Per keyframe: the new values (its pose guess, the landmarks that enter), the new factors, one
``isam.update``, the estimate. Around it: ``validation`` refuses a message the graph cannot take,
``landmark_policy`` decides which landmarks enter and which leave as outliers, ``window`` slides and
anchors the window, ``recovery`` rebuilds the smoother when gtsam raises, and ``global_map`` keeps every
keyframe, landmark and observation of the run.

Inertial rigs (``T_b_c`` given): vision only until the IMU is initialised, then each keyframe also has
V(k), B(k) and the IMU factor from the previous keyframe (``inertial``); a visual rig builds exactly the
graph it did before. Mono-inertial: the initialisation measures the map's scale, the map is scaled to
metres and the smoother rebuilt (``rescale``); the update says by how much (``BackendUpdate.scale``).

Why a window with anchors, not marginalisation (gtsam's ``IncrementalFixedLagSmoother``)? Its ordering
eliminates a leaving keyframe first, and iSAM2's default ordering puts the keys of new factors last: both
fill in dense cliques among the hundreds of landmarks a stereo keyframe sees. Eliminating landmarks
before poses keeps every clique one landmark over the poses that see it.
"""

from __future__ import annotations

import time
from typing import Final

import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.aiding import Aiding, AidingSetup
from slam_service.backend.bundle_adjustment import MapProblem
from slam_service.backend.covariance import KeyframeCovariances, image_variance_factor
from slam_service.backend.factors import FactorBuilder
from slam_service.backend.factors.observation import PixelObservation
from slam_service.backend.factors.priors import DistanceMeasurement, PointMeasurement, PoseMeasurement
from slam_service.backend.global_map import GlobalMap
from slam_service.backend.graph import Batch, GraphPriors
from slam_service.backend.inertial import InertialWindow
from slam_service.backend.isam import Isam
from slam_service.backend.landmark_policy import OutlierPolicy, admissions
from slam_service.backend.loop_correction import (
    EssentialGraphResult,
    LoopEdge,
    correct_map,
    fuse_landmarks,
    optimise_essential_graph,
)
from slam_service.backend.recovery import Recovery
from slam_service.backend.rescale import rescale_map
from slam_service.backend.validation import BackendError, check_keyframe
from slam_service.backend.window import Window
from slam_service.config import BackendConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.messages import BackendUpdate, KeyframeMsg, Rig

__all__ = ["DEPTH_LANDMARK_RELINEARIZE_M", "BackendError", "VisualBackend"]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

# A landmark seen in stereo or RGB-D is fixed by each observation (its depth is measured), so it can be
# relinearized at gtsam's default threshold instead of the poses' finer one, which would re-eliminate most
# of the window each update. A mono landmark's depth comes from parallax and keeps moving as keyframes
# arrive: it keeps the poses' threshold.
DEPTH_LANDMARK_RELINEARIZE_M: Final = 0.1


class VisualBackend:
    """iSAM2 over a sliding window of keyframes and their landmarks; one instance per map (module docstring)."""

    def __init__(
        self,
        rig: Rig,
        config: BackendConfig | None = None,
        T_b_c: ArrayLike | None = None,
        aiding: AidingSetup | None = None,
    ) -> None:
        """``T_b_c``: the pose of the rig's camera (stereo: the rectified left one) in the IMU's body frame,
        for an inertial rig; None: visual only. ``aiding``: wheel odometry and GPS (``aiding.py``)."""
        self.rig = rig
        self.config = c = config if config is not None else BackendConfig()
        self.builder = FactorBuilder(rig, c, T_b_c)
        self.global_map = GlobalMap()
        self.window = Window(self.window_lag, c.lag_unit == "keyframes", mono=rig.kind == "mono")
        mono = rig.kind == "mono"
        self.inertial = (
            InertialWindow(self.builder, c.imu, T_b_c, estimate_scale=mono) if T_b_c is not None else None
        )
        self.window.inertial = self.inertial
        self.priors = GraphPriors()
        self.isam = Isam(
            c.relinearize_threshold,
            self.landmark_relinearize_threshold,
            c.relinearize_skip,
            c.imu.relinearize_threshold if self.inertial is not None else None,
        )
        self.outlier_policy = OutlierPolicy(self.builder, c)
        self.recovery = Recovery(self.isam, self.window, self.global_map, self.priors, self.builder, c)
        self.aiding = Aiding(aiding, c) if aiding is not None else None
        if self.aiding is not None:
            self.recovery.rebuilders.append(self.aiding.rebuild)
        self._last_t_ns: int | None = None
        self.covariances = KeyframeCovariances()  # on demand only (``keyframe_covariances``)

        self._scale = 1.0  # the map's scaling in this update (mono-inertial: map units to metres)
        self.loops: list[LoopEdge] = []  # every loop closed, for the next loop's essential graph

    @property
    def window_lag(self) -> float:
        """The window's length in ``lag_unit``: ``lag``, times ``mono_lag_factor`` for a mono rig (mono scale
        lives only in the window, and drifts less in a longer one)."""
        c = self.config
        if self.rig.kind != "mono":
            return c.lag
        return (
            float(round(c.lag * c.mono_lag_factor))
            if c.lag_unit == "keyframes"
            else c.lag * c.mono_lag_factor
        )

    @property
    def landmark_relinearize_threshold(self) -> float:
        """iSAM2's relinearization threshold of a landmark [m] (``relinearize_threshold_landmark``; by default
        ``DEPTH_LANDMARK_RELINEARIZE_M`` when every observation measures depth, else the poses')."""
        c = self.config
        if c.relinearize_threshold_landmark is not None:
            return c.relinearize_threshold_landmark
        return DEPTH_LANDMARK_RELINEARIZE_M if self.rig.kind == "stereo" else c.relinearize_threshold

    # --- the update ----------------------------------------------------------------------------------------

    def add_keyframe(self, msg: KeyframeMsg) -> BackendUpdate:
        """Add a keyframe, its observations and new landmarks; one smoother update (module docstring)."""
        t_start = time.perf_counter()
        self._check(msg)
        kf, t_ns, T_guess = int(msg.kf_id), int(msg.t_ns), np.array(msg.T_w_c, dtype=np.float64)
        self._last_t_ns = t_ns
        batch, removed = Batch(), list[int]()
        prev = next(reversed(self.window.keyframes), None)
        # New values: the keyframe's pose guess (the landmarks that enter bring theirs).
        self.window.add_keyframe(kf, t_ns)
        self.global_map.add_keyframe(kf, t_ns, T_guess)
        batch.values.insert(X(kf), pose_to_gtsam(T_guess))
        if self.inertial is not None:
            self._add_inertial(batch, msg, prev)
        if self.aiding is not None:
            poses = {k: r.T_w_c for k, r in self.global_map.keyframes.items()}
            self.aiding.add_keyframe(batch, msg, prev, self.window.staying(), poses)
        # New factors: gauge or scale, observations of the graph's landmarks, landmarks that enter.
        self._add_gauge_or_scale(batch, kf, T_guess)
        in_graph, pending = self._record_observations(msg)
        self._observe(batch, kf, T_guess, in_graph, removed)
        self._admit(batch, pending, removed)
        self._hold_if_weak(batch, kf, T_guess)
        # Keyframes older than the lag leave after the new observations went in, so that a landmark the new
        # keyframe sees stays.
        for j in self.window.slide(batch, self.builder, self.global_map):
            self.global_map.landmarks[j].state = "dormant"
        if self.aiding is not None:
            poses = {k: r.T_w_c for k, r in self.global_map.keyframes.items()}
            self.aiding.forget(batch, self.window.ledger, set(self.window.keyframes), poses)
        # isam.update and the estimate; the outliers it reveals leave in a second update.
        statuses = [self._commit(batch, self.config.iterations_per_keyframe, removed)]
        statuses += self._remove_outliers(removed)
        statuses += self._initialise_inertial(t_ns, removed)
        return self._update_message(statuses, removed, t_start)

    # --- loops ---------------------------------------------------------------------------------------------

    def close_loop(
        self,
        edges: list[LoopEdge],
        loop_kf: int,
        initial: dict[int, FloatArray],
        fused: dict[int, int],
        min_covisible: int,
    ) -> tuple[BackendUpdate, EssentialGraphResult]:
        """Correct the whole map for a verified loop (``loop_correction``): the essential graph with every
        loop edge so far (``edges``: this loop's, from its older keyframe ``loop_kf``, held fixed), every pose and point moved with its keyframe, the loop's landmarks fused (``fused``:
        new id -> old id), and the smoother rebuilt from the corrected window. The update holds every
        keyframe and landmark of the map (they all moved) and, as removed, the fused newer landmarks."""
        t_start = time.perf_counter()
        phase_ms: dict[str, float] = {}

        def timed(phase: str, t0: float) -> float:
            t1 = time.perf_counter()
            phase_ms[phase] = (t1 - t0) * 1e3
            return t1

        self.loops.extend(edges)
        graph = optimise_essential_graph(self.global_map, self.loops, loop_kf, initial, min_covisible)
        t = timed("essential_graph", t_start)
        if self.inertial is not None and self.inertial.active:
            kfs = self.global_map.keyframes
            self.inertial.rotate(
                {k: graph.T_w_c[k][:3, :3] @ kfs[k].T_w_c[:3, :3].T for k in self.inertial.velocity}
            )
        correct_map(graph.T_w_c, self.global_map, self.window, self.priors)
        removed = fuse_landmarks(fused, self.global_map, self.window, self.priors)
        for j in self.window.landmarks:
            self.outlier_policy.reset(j)
        t = timed("move_and_fuse", t)
        status = self._rebuild_from_map(removed)
        if self.inertial is not None:
            self.inertial.set_estimate(self.isam.values)
        timed("rebuild", t)
        graph.phase_ms.update(phase_ms)
        if self.aiding is not None:
            self.aiding.set_estimate(self.isam.values, list(self.window.keyframes))
        gm = self.global_map
        kf_ids, T = gm.keyframe_poses()
        lm_ids = np.array(sorted(j for j, lm in gm.landmarks.items() if lm.state != "removed"), np.int64)
        update = BackendUpdate(
            kf_ids=kf_ids,
            T_w_c=T,
            landmark_ids=lm_ids,
            landmark_p_w=np.array([gm.landmarks[j].p_w for j in lm_ids.tolist()]).reshape(-1, 3),
            removed_landmark_ids=np.array(removed, dtype=np.int64),
            update_ms=(time.perf_counter() - t_start) * 1e3,
            status=status,
        )
        return update, graph

    # --- inertial ------------------------------------------------------------------------------------------

    def _add_inertial(self, batch: Batch, msg: KeyframeMsg, prev: int | None) -> None:
        """Keep the keyframe's IMU samples; once initialised, its V, B and IMU factor from ``prev``."""
        assert self.inertial is not None
        kf, t_ns = int(msg.kf_id), int(msg.t_ns)
        self.inertial.record(kf, t_ns, msg.samples)
        if self.inertial.active:
            T_prev = self.global_map.keyframes[prev].T_w_c if prev is not None else None
            self.inertial.add_keyframe(batch, kf, prev, T_prev)
        oldest = self.inertial.kf_t_ns[next(iter(self.window.keyframes))]
        keep = self.inertial.keep_from_ns
        self.inertial.forget_before(oldest if keep is None else min(oldest, keep))

    def _initialise_inertial(self, t_ns: int, removed: list[int]) -> list[str]:
        """Vision only until due: then the inertial-only estimate, and its variables and factors enter."""
        ine = self.inertial
        if ine is not None and ine.refine_due(t_ns):
            poses = {k: kf.T_w_c for k, kf in self.global_map.keyframes.items() if k in ine.kf_t_ns}
            res = ine.refine(list(self.window.keyframes), poses)
            return [] if res is None else [self._rescale(res.scale, removed)]
        if ine is None or not ine.due(t_ns):
            return []
        poses = {k: kf.T_w_c for k, kf in self.global_map.keyframes.items() if k in ine.kf_t_ns}
        kfs = list(self.window.keyframes)
        batch = ine.initialise(kfs, poses)
        if batch is None:
            return []
        if ine.estimate_scale and ine.init is not None:
            # the batch is in metres, the smoother in map units: rebuilt from the scaled map instead
            return [self._rescale(ine.init.scale, removed)]
        return [self._commit(batch, self.config.iterations_per_keyframe, removed)]

    def _rescale(self, s: float, removed: list[int]) -> str:
        """Mono-inertial: the map scaled by ``s`` (``rescale``), the smoother rebuilt from it with the IMU."""
        assert self.inertial is not None
        rescale_map(s, self.global_map, self.window, self.priors)
        self._scale *= s
        status = self._rebuild_from_map(removed)
        self.inertial.set_estimate(self.isam.values)
        return status

    def _rebuild_from_map(self, removed: list[int]) -> str:
        """A new smoother from the map after it was changed outside the smoother (scaled, corrected for a
        loop), and the map takes its estimate; the status (``recovery`` when gtsam raises)."""
        try:
            self.recovery.rebuild(poses_only=False)
            status = "ok"
        except RuntimeError as e:
            status = self.recovery.recover(e, removed)
        self.global_map.set_estimate(*self.isam.estimate())
        return status

    def inertial_report(self) -> dict[str, object] | None:
        """The IMU's initialisation (when, gravity, biases, attempts) and latest bias; None if visual."""
        return self.inertial.report() if self.inertial is not None else None

    def velocities_biases(self) -> tuple[IntArray, FloatArray, FloatArray]:
        """(kf_ids, v_w (K, 3), biases (K, 6): accelerometer then gyroscope) of the window's inertial
        keyframes."""
        ine = self.inertial
        if ine is None or not ine.velocity:
            return np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 6))
        ks = list(ine.velocity)
        b = [np.concatenate([ine.bias[k].accelerometer(), ine.bias[k].gyroscope()]) for k in ks]
        return np.array(ks, dtype=np.int64), np.stack([ine.velocity[k] for k in ks]), np.stack(b)

    def gravity_rotation(self) -> FloatArray | None:
        """The window's estimate of R_w_g (the z-up gravity frame in the map's W); None before the IMU is
        initialised or for a visual rig."""
        ine = self.inertial
        if ine is None or not ine.active or ine.R_w_g is None:
            return None
        return np.array(ine.R_w_g, dtype=np.float64)

    def _check(self, msg: KeyframeMsg) -> None:
        gm = self.global_map
        mono = self.rig.kind == "mono"
        check_keyframe(
            msg, keyframes=gm.keyframes, landmarks=gm.landmarks, last_t_ns=self._last_t_ns, mono=mono
        )

    def _hold_if_weak(self, batch: Batch, kf: int, T_guess: FloatArray) -> None:
        """A keyframe that sees too few landmarks of the graph keeps its tracking guess, loosely."""
        if (
            kf != self.window.first_kf
            and len(self.window.seen[kf]) < self.config.keyframe_prior_min_observations
        ):
            self._add_pose_prior(batch, kf, T_guess, self.builder.keyframe_prior_sigmas)

    def _add_gauge_or_scale(self, batch: Batch, kf: int, T_guess: FloatArray) -> None:
        w = self.window
        if kf == w.first_kf:
            # The first keyframe is the world frame: a tight prior on it fixes the gauge.
            self._add_pose_prior(batch, kf, T_guess, self.builder.gauge_sigmas)
        elif (
            self.rig.kind == "mono"
            and self.priors.scale is None
            and w.first_kf is not None
            and (self.inertial is None or not self.inertial.active)  # the IMU holds the scale
        ):
            # Mono: the images fix the map only up to scale; keep the frontend's scale as the length of the
            # first baseline (between the first keyframe and the first one that moved away from it) --
            # unless odometry measures the baselines: then the map is metric.
            if self.aiding is not None and self.aiding.metric:
                return
            first = w.first_kf
            d = float(np.linalg.norm(T_guess[:3, 3] - self.global_map.keyframes[first].T_w_c[:3, 3]))
            if d > 1e-9 and first in w.keyframes and w.times[first] >= w.horizon:
                self.priors.scale = (first, kf, d, self.config.scale_sigma_ratio * d)
                batch.add(self.builder.scale_prior_kind, DistanceMeasurement(*self.priors.scale))

    def _add_pose_prior(self, batch: Batch, kf: int, T_w_c: FloatArray, sigmas: FloatArray) -> None:
        self.priors.keyframes[kf] = (T_w_c.copy(), sigmas.copy())
        batch.add(self.builder.pose_prior_kind, PoseMeasurement(kf, T_w_c, sigmas))

    def _record_observations(self, msg: KeyframeMsg) -> tuple[list[int], list[int]]:
        """Put the message's new landmarks and observations in the map; (landmarks it sees that are in the
        graph, the others that may enter now)."""
        gm, kf = self.global_map, int(msg.kf_id)
        p_new = np.asarray(msg.new_landmark_p_w, dtype=np.float64).reshape(-1, 3)
        for j, p in zip(np.asarray(msg.new_landmark_ids, dtype=np.int64).tolist(), p_new, strict=True):
            gm.add_landmark(j, p)
        for ekf, eids, euv, eur in msg.earlier_observations:
            e_uv = np.asarray(euv, dtype=np.float64).reshape(-1, 2)
            e_ur = np.asarray(eur, dtype=np.float64).reshape(-1)
            for j, (u, v), r in zip(
                np.asarray(eids, dtype=np.int64).tolist(), e_uv.tolist(), e_ur.tolist(), strict=True
            ):
                gm.observe(int(ekf), j, (u, v, r))
        ids = np.asarray(msg.landmark_ids, dtype=np.int64).tolist()
        uv = np.asarray(msg.uv, dtype=np.float64).reshape(-1, 2)
        ur = np.asarray(msg.u_right, dtype=np.float64).reshape(-1)
        in_graph: list[int] = []
        pending: list[int] = []
        for j, (u, v), r in zip(ids, uv.tolist(), ur.tolist(), strict=True):
            state = gm.landmarks[j].state
            if state == "removed":
                continue  # the frontend has not yet applied our removal
            gm.observe(kf, j, (u, v, r))
            (in_graph if state == "active" else pending).append(j)
        return in_graph, pending

    def _observe(self, batch: Batch, kf: int, T_guess: FloatArray, js: list[int], removed: list[int]) -> None:
        """Factors of the new keyframe's observations of landmarks in the graph. One behind the new camera
        is a mismatch (errata 5) whose factor would have zero Jacobians: it is removed instead."""
        if not js:
            return
        P = np.stack([self.global_map.landmarks[j].p_w for j in js])
        depth = ((P - T_guess[:3, 3]) @ T_guess[:3, :3])[:, 2]
        for j, z in zip(js, depth.tolist(), strict=True):
            if z < self.config.min_depth:
                self._remove_landmark(batch, j)
                removed.append(j)
            else:
                self._add_observation(batch, kf, j)

    def _add_observation(self, batch: Batch, kf: int, j: int) -> None:
        m = PixelObservation(kf, j, *self.global_map.landmarks[j].obs[kf])
        batch.add(self.builder.observation_kind(m), m)
        self.window.add_observation(kf, j)

    def _admit(self, batch: Batch, js: list[int], removed: list[int]) -> None:
        """Pending (new or re-observed) landmarks enter once they are constrained (``landmark_policy``)."""
        gm, c = self.global_map, self.config
        for j, (verdict, kfs) in zip(
            js, admissions(js, self.window.staying(), gm, self.builder, c), strict=True
        ):
            if verdict == "reject":
                gm.landmarks[j].state = "removed"
                removed.append(j)
            if verdict != "enter":
                continue
            lm = gm.landmarks[j]
            batch.values.insert(L(j), lm.p_w.copy())
            if c.landmark_prior_depth_ratio > 0.0:
                T = gm.keyframes[kfs[-1]].T_w_c
                sigma = c.landmark_prior_depth_ratio * float(((lm.p_w - T[:3, 3]) @ T[:3, :3])[2])
                self.priors.landmarks.setdefault(j, []).append((lm.p_w.copy(), sigma))
                batch.add(self.builder.landmark_prior_kind, PointMeasurement(j, lm.p_w, sigma))
            for k in kfs:
                self._add_observation(batch, k, j)
            lm.state = "active"
            self.outlier_policy.reset(j)
            self.window.enter(j)

    def _remove_landmark(self, batch: Batch, j: int) -> None:
        # With no factor left on it, iSAM2 deletes the variable in this update.
        batch.remove.extend(self.window.drop_landmark(j))
        self.global_map.landmarks[j].state = "removed"

    def _commit(self, batch: Batch, iterations: int, removed: list[int]) -> str:
        """One smoother update (and iterations - 1 more), then the estimate; on a RuntimeError, recover."""
        try:
            self.isam.commit(batch, self.window.ledger, self.window.ordering_groups(), iterations)
            status = "ok"
        except RuntimeError as e:
            status = self.recovery.recover(e, removed)
        self.global_map.set_estimate(*self.isam.estimate())
        if self.inertial is not None:
            self.inertial.set_estimate(self.isam.values)
        if self.aiding is not None:
            self.aiding.set_estimate(self.isam.values, list(self.window.keyframes))
        return status

    def _remove_outliers(self, removed: list[int]) -> list[str]:
        outliers = self.outlier_policy.outliers(self.window, self.global_map)
        if not outliers:
            return []
        batch = Batch()
        for j in outliers:
            self._remove_landmark(batch, j)
        removed.extend(outliers)
        return [self._commit(batch, 1, removed)]

    def _update_message(self, statuses: list[str], removed: list[int], t_start: float) -> BackendUpdate:
        gm = self.global_map
        kf_ids = np.array(list(self.window.keyframes), dtype=np.int64)
        lm_ids = np.array(sorted(self.window.landmarks), dtype=np.int64)
        return BackendUpdate(
            kf_ids=kf_ids,
            T_w_c=np.array([gm.keyframes[k].T_w_c for k in kf_ids.tolist()]).reshape(-1, 4, 4),
            landmark_ids=lm_ids,
            landmark_p_w=np.array([gm.landmarks[j].p_w for j in lm_ids.tolist()]).reshape(-1, 3),
            removed_landmark_ids=np.array(removed, dtype=np.int64),
            update_ms=(time.perf_counter() - t_start) * 1e3,
            status="; ".join(s for s in statuses if s != "ok") or "ok",
            scale=self._take_scale(),
        )

    def _take_scale(self) -> float:
        s, self._scale = self._scale, 1.0
        return s

    # --- queries ---------------------------------------------------------------------------------------------

    def keyframe_poses(self) -> tuple[IntArray, FloatArray]:
        """(kf_ids (K,), T_w_c (K, 4, 4)) of every keyframe: the window's current estimate, older ones as
        they were when they left the window."""
        return self.global_map.keyframe_poses()

    def landmarks(self) -> tuple[IntArray, FloatArray]:
        """(ids (L,), p_w (L, 3)) of the map: every landmark that entered the graph and was not removed."""
        return self.global_map.map_landmarks()

    def removed_landmark_ids(self) -> IntArray:
        """Every landmark removed so far (outliers and rejected guesses), sorted."""
        return self.global_map.removed_landmark_ids()

    def estimate(self) -> BackendUpdate:
        """The whole map as a BackendUpdate: all keyframes, all map landmarks, all removed landmarks."""
        kf_ids, T = self.keyframe_poses()
        lm_ids, P = self.landmarks()
        return BackendUpdate(
            kf_ids=kf_ids,
            T_w_c=T,
            landmark_ids=lm_ids,
            landmark_p_w=P,
            removed_landmark_ids=self.removed_landmark_ids(),
            update_ms=0.0,
        )

    def keyframe_covariances(self, latest_only: bool = False) -> dict[int, FloatArray]:
        """Marginal covariances (6x6, rx ry rz tx ty tz, right perturbation as gtsam's Pose3) of the window's
        keyframes, or of the latest one, computed now; relative to ``reference_keyframe`` (covariance.py)."""
        kfs = list(self.window.keyframes)
        return self.covariances.compute(self.isam.smoother, kfs[-1:] if latest_only else kfs)

    def image_variance_factor(self) -> tuple[float, int]:
        """(variance factor, redundancy) of the window's image factors: how well ``pixel_sigma`` fits."""
        return image_variance_factor(self.isam.smoother)

    def reference_keyframe(self) -> int | None:
        """The keyframe the window's covariances are relative to: the first one (the world) while it is in the
        window, else the oldest anchored one."""
        w = self.window
        if w.first_kf is not None and w.first_kf in w.keyframes:
            return w.first_kf
        return next((k for k in w.keyframes if k in w.anchors), None)

    def T_out_w(self) -> FloatArray:
        """The output frame from W: with GPS the fixes' frame once aligned (``gps_window``), else W
        (identity)."""
        return self.aiding.T_out_w() if self.aiding is not None else np.eye(4)

    def aiding_report(self) -> dict[str, object] | None:
        """Odometry intervals used and GPS fixes used and rejected, the alignment; None without them."""
        return self.aiding.report() if self.aiding is not None else None

    def window_size(self) -> tuple[int, int]:
        """(variables, factors) in the smoother's active problem."""
        return self.isam.size()

    def window_error(self) -> float:
        """gtsam's error (0.5 sum of robust whitened squares) of the active graph at the current estimate."""
        return self.isam.error()

    def map_problem(self) -> MapProblem:
        """The whole map as a bundle-adjustment problem with the graph's factors and priors, at the current
        estimate: every observation of every map landmark, also those whose keyframe left the window
        before the landmark entered (observations behind their camera are left out)."""
        kf_ids, T = self.keyframe_poses()
        lm_ids, P = self.landmarks()
        kf_pos = {k: i for i, k in enumerate(kf_ids.tolist())}
        o_kf: list[int] = []
        o_lm: list[int] = []
        o_val: list[tuple[float, float, float]] = []
        lp_ids: list[int] = []
        lp_p: list[FloatArray] = []
        lp_s: list[float] = []
        for j in lm_ids.tolist():
            for k, o in self.global_map.landmarks[j].obs.items():
                o_kf.append(k)
                o_lm.append(j)
                o_val.append(o)
            for p, s in self.priors.landmarks.get(j, []):
                lp_ids.append(j)
                lp_p.append(p)
                lp_s.append(s)
        obs = np.array(o_val, dtype=np.float64).reshape(-1, 3)
        ki = np.array([kf_pos[k] for k in o_kf], dtype=np.int64)
        li = np.searchsorted(lm_ids, np.array(o_lm, dtype=np.int64))
        depth = np.einsum("nji,nj->ni", T[ki, :3, :3], P[li] - T[ki, :3, 3])[:, 2] if ki.size else np.zeros(0)
        keep = depth >= self.config.min_depth
        priors = list(self.priors.keyframes.items())
        scale = [self.priors.scale] if self.priors.scale is not None else []
        return MapProblem(
            kf_ids=kf_ids,
            T_w_c=T,
            landmark_ids=lm_ids,
            landmark_p_w=P,
            obs_kf_ids=np.array(o_kf, dtype=np.int64)[keep],
            obs_landmark_ids=np.array(o_lm, dtype=np.int64)[keep],
            obs_uv=obs[keep, :2],
            obs_u_right=obs[keep, 2],
            prior_kf_ids=np.array([k for k, _ in priors], dtype=np.int64),
            prior_T_w_c=np.array([T_ for _, (T_, _s) in priors]).reshape(-1, 4, 4),
            prior_sigmas=np.array([s for _, (_T, s) in priors]).reshape(-1, 6),
            range_kf_ids=np.array([r[:2] for r in scale], dtype=np.int64).reshape(-1, 2),
            range_m=np.array([r[2] for r in scale], dtype=np.float64),
            range_sigma=np.array([r[3] for r in scale], dtype=np.float64),
            landmark_prior_ids=np.array(lp_ids, dtype=np.int64),
            landmark_prior_p_w=np.array(lp_p).reshape(-1, 3),
            landmark_prior_sigma=np.array(lp_s, dtype=np.float64),
        )
