"""The online visual backend: iSAM2 over keyframe poses and landmarks in a fixed lag (issue 4, "Backend").

The graph, in the words of gtsam's VisualISAM2Example: X(k) is keyframe k's pose ``T_w_c``, L(j) landmark
j; each observation is a projection or stereo factor (``factors.py``). Three kinds of prior fix what the
images cannot:

- the gauge: a tight prior on the first keyframe (it is the world frame); for mono also the scale: a
  prior on the distance between the first keyframe and the first one that moved away from it, at the
  frontend's value (its initialisation fixed the scale, we keep it);
- a weak prior on each landmark's guess (sigma = ``landmark_prior_depth_ratio`` x depth): a low-parallax
  point's depth is then determinate, instead of stopping gtsam's Cholesky. Measured on synthetic mono
  runs: without it iSAM2 raised IndeterminantLinearSystem at the third keyframe (Huber weights, two-view
  landmarks of 1-2 degrees, pose guesses ~2 degrees off); with it no 200-keyframe run raised, and the
  mono test scene's mean position error fell from 0.050 to 0.024 m (the prior damps the first
  Gauss-Newton steps of weak landmarks; at sigma = depth it barely moves the optimum);
- a weak prior on a keyframe's tracking guess when it sees fewer than ``keyframe_prior_min_observations``
  landmarks of the graph, so that the pose is determinate.

Bounded cost: one ``gtsam.ISAM2`` over a sliding window of keyframes (the last ``lag`` keyframes, or
those of the last ``lag`` seconds). When a keyframe leaves the window its factors are removed, and a
landmark leaves with its last observer (iSAM2 deletes a variable once no factor is left on it); the
oldest keyframe of the window (mono: the two oldest, which also keep the scale) is then anchored at its
current estimate by a tight prior, as ORB-SLAM's local bundle adjustment keeps the keyframes outside
its window fixed. The active problem is the window's keyframes and the landmarks they see, whatever the
length of the run. Each update constrains the ordering to eliminate landmarks before poses, so every
clique is one landmark over the poses that see it and the root holds the window's poses.

Why not marginalise (gtsam's ``IncrementalFixedLagSmoother``)? Its ordering eliminates a leaving
keyframe first, and iSAM2's default ordering puts the keys of new factors last: both fill in dense
cliques among the landmarks a keyframe sees. Measured on the rendered EuRoC V1_02 stereo sequence
(150 new landmarks per keyframe): the largest clique held 434 variables and updates took 0.1-1.4 s,
growing with the window; with landmarks first they take tens of milliseconds (benchmarks/RESULTS.md).

A landmark enters the graph once it is constrained: one stereo observation, or (mono) two observations
whose rays differ by ``min_parallax_deg`` -- with one ray its depth is free. It is removed when its mean
chi2 / bound over its observations in the window stays over 1 for ``outlier_patience`` updates (or at
once when it falls behind a camera): its factors go through the smoother's ``factorsToRemove`` and a
loose prior keeps the now isolated variable determinate until the window drops it.

A RuntimeError from gtsam in an update (IndeterminantLinearSystem, say) is caught there and recovered
from: the smoother is rebuilt from the current estimate, anchored at the window's oldest keyframe(s) in
place of the marginal information it had; while gtsam still raises, the landmark it names is dropped
(and reported as removed) or the keyframe it names is held by a weak prior; last, the window is kept
with its poses only and the landmarks re-enter with their next observations. It never ends a run; the
BackendUpdate's status says what happened.
"""

from __future__ import annotations

import re
import time
from dataclasses import dataclass, field
from typing import Any, Final

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X
from numpy.typing import NDArray

from slam_service.backend.bundle_adjustment import MapProblem
from slam_service.backend.factors import MAX_ID, FactorBuilder, max_parallax_deg
from slam_service.config import BackendConfig
from slam_service.geometry.gtsam_interop import pose_to_gtsam
from slam_service.messages import BackendUpdate, KeyframeMsg, Rig

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

_L_CHR = ord("l")
# A landmark seen in stereo or RGB-D is fixed by each observation (its depth measured): relinearizing it
# whenever it moves 1 cm re-eliminated most of the window each update, 0.1 m (gtsam's default threshold)
# made the EuRoC-class stereo backend 1.3-1.4x faster per keyframe (ATE 16 -> 23 mm there, 14 -> 16 and
# 17 -> 15 mm on two simulated sequences, 7-Scenes RGB-D 29.5 -> 27.8 mm). A mono landmark's depth comes
# from parallax and keeps moving as keyframes arrive: there the same threshold took 7-Scenes mono from
# 22 to 38 mm, so mono keeps the poses' threshold. benchmarks/RESULTS.md has the measurements.
DEPTH_LANDMARK_RELINEARIZE_M: Final = 0.1
# A keyframe pose given to the backend must be rigid to this tolerance (as gtsam_interop checks).
_RIGID_TOL = 1e-6

FactorName = tuple[str, int, int]
# Rebuilds tried after a RuntimeError before the window is kept with its poses only.
_MAX_REBUILDS = 6
_NEAR_VARIABLE = re.compile(r"near variable (\d+)")


class BackendError(ValueError):
    """A keyframe message the backend cannot take (the message names the field)."""


@dataclass
class _Keyframe:
    t_ns: int
    time: float  # smoother timestamp
    T_w_c: FloatArray  # latest estimate (the guess until the first update)
    active: bool = True  # still in the smoother's window
    landmarks: dict[int, None] = field(default_factory=dict)  # landmarks with a factor on this keyframe


@dataclass
class _Landmark:
    p_w: FloatArray  # latest estimate (the guess while pending)
    state: str = "pending"  # pending | active | dormant (left the window with its last observer) | removed
    obs: dict[int, tuple[float, float, float]] = field(default_factory=dict)  # kf -> (u, v, u_right)
    in_graph: dict[int, None] = field(default_factory=dict)  # keyframes whose factor is in the smoother
    strikes: int = 0
    priors: list[tuple[FloatArray, float]] = field(default_factory=list)  # weak priors given on entering


@dataclass
class _Batch:
    """Factors and values of one iSAM2 update, with the names of the factors, and the factors to remove."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    names: list[FactorName | None] = field(default_factory=list)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    remove: list[int] = field(default_factory=list)

    def add(self, name: FactorName | None, factor: gtsam.NonlinearFactor) -> None:
        self.graph.add(factor)
        self.names.append(name)


def _reason(error: RuntimeError) -> str:
    """The first line of a gtsam exception's message (and the variable it names, if any)."""
    lines = [ln.strip() for ln in str(error).strip().splitlines() if ln.strip()]
    if not lines:
        return type(error).__name__
    if len(lines) > 1 and lines[0].endswith("variable"):
        return f"{lines[0]} {lines[1]}"
    return lines[0]


def _culprit(error: RuntimeError) -> int | None:
    """The gtsam key an IndeterminantLinearSystem message names ("near variable <key>"), if any."""
    m = _NEAR_VARIABLE.search(" ".join(str(error).split()))
    return int(m.group(1)) if m else None


def _as(arr: object, dtype: type, shape: tuple[int | None, ...], name: str) -> np.ndarray:
    a = np.asarray(arr)
    if dtype is np.int64 and a.size and not np.issubdtype(a.dtype, np.integer):
        raise BackendError(f"KeyframeMsg.{name} must be integers, got dtype {a.dtype}")
    a = a.astype(dtype, copy=False)
    if a.ndim != len(shape) or any(s is not None and s != n for s, n in zip(shape, a.shape, strict=True)):
        want = ", ".join("N" if s is None else str(s) for s in shape)
        raise BackendError(f"KeyframeMsg.{name} must have shape ({want}), got {a.shape}")
    return a


class VisualBackend:
    """iSAM2 over a sliding window of keyframes and their landmarks; one instance per map (module docstring)."""

    def __init__(self, rig: Rig, config: BackendConfig | None = None) -> None:
        self.rig = rig
        self.config = config if config is not None else BackendConfig()
        self.builder = FactorBuilder(rig, self.config)
        c = self.config
        # Keyframes with a time below (newest - lag) leave the window; with integer keyframe times, a lag
        # of n - 0.5 keeps exactly the n newest keyframes.
        self._lag = self.window_lag - 0.5 if c.lag_unit == "keyframes" else self.window_lag
        self._smoother = self._new_smoother()
        self._kfs: dict[int, _Keyframe] = {}
        self._lms: dict[int, _Landmark] = {}
        self._active_kfs: dict[int, None] = {}
        self._active_lms: dict[int, None] = {}
        self._index: dict[FactorName, int] = {}  # smoother factor index of each named factor
        self._kf_priors: dict[int, tuple[FloatArray, FloatArray]] = {}  # kf -> (T_w_c, sigmas)
        self._anchors: dict[int, FloatArray] = {}  # rebuild anchors (not part of the map problem)
        self._range: tuple[int, int, float, float] | None = None  # mono scale prior (a, b, d, sigma)
        self._first_kf: int | None = None
        self._t0_ns = 0
        self._last_t_ns: int | None = None

    def _new_smoother(self) -> gtsam.ISAM2:
        params = gtsam.ISAM2Params()
        thresholds = gtsam.ISAM2ThresholdMap()  # per variable kind: the symbol's character
        thresholds.insert(("x", np.full(6, self.config.relinearize_threshold)))
        thresholds.insert(("l", np.full(3, self.landmark_relinearize_threshold)))
        params.setRelinearizeThreshold(thresholds)
        params.relinearizeSkip = self.config.relinearize_skip
        return gtsam.ISAM2(params)

    @property
    def window_lag(self) -> float:
        """The window's length in ``lag_unit``: ``lag``, times ``mono_lag_factor`` for a mono rig. Mono scale
        lives only in the window, and it drifted less with a longer one: on 7-Scenes mono over 8 RANSAC
        seeds, ATE 29.5-45.3 mm (mean 38.3) with 10 keyframes, 28.8-37.3 mm (mean 33.8) with 15; KITTI
        54.8 -> 29.1 mm, at the same speed (benchmarks/RESULTS.md)."""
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

    def _ordering_groups(self) -> gtsam.KeyGroupMap:
        """The ordering constraint: the window's landmarks first, its poses last (module docstring)."""
        groups = gtsam.KeyGroupMap()
        for j in self._active_lms:
            groups.insert2(L(j), 0)
        for k in self._active_kfs:
            groups.insert2(X(k), 1)
        return groups

    def _update(
        self,
        graph: gtsam.NonlinearFactorGraph,
        values: gtsam.Values,
        remove: list[int],
        groups: gtsam.KeyGroupMap | None = None,
    ) -> Any:
        """One iSAM2 update with the ordering constrained (``groups``: the window's, built once per batch
        of updates that do not change it)."""
        params = gtsam.ISAM2UpdateParams()
        params.constrainedKeys = self._ordering_groups() if groups is None else groups
        params.removeFactorIndices = remove
        return self._smoother.update(graph, values, params)

    # --- input checks ------------------------------------------------------------------------------------

    def _check(self, msg: KeyframeMsg) -> None:
        kf = msg.kf_id
        if isinstance(kf, bool) or not isinstance(kf, int | np.integer) or not 0 <= int(kf) <= MAX_ID:
            raise BackendError(f"KeyframeMsg.kf_id must be an int in [0, {MAX_ID}], got {kf!r}")
        if int(kf) in self._kfs:
            raise BackendError(f"KeyframeMsg.kf_id {kf} was already added (duplicate keyframe)")
        if self._last_t_ns is not None and int(msg.t_ns) <= self._last_t_ns:
            raise BackendError(
                f"KeyframeMsg.t_ns {msg.t_ns} must be after the previous keyframe's {self._last_t_ns}"
            )
        T = _as(msg.T_w_c, np.float64, (4, 4), "T_w_c")
        if not np.all(np.isfinite(T)):
            raise BackendError(f"KeyframeMsg.T_w_c of keyframe {kf} has non-finite entries")
        R = T[:3, :3]
        if (
            np.abs(R.T @ R - np.eye(3)).max() > _RIGID_TOL
            or abs(np.linalg.det(R) - 1.0) > _RIGID_TOL
            or np.any(T[3] != [0.0, 0.0, 0.0, 1.0])
        ):
            raise BackendError(
                f"KeyframeMsg.T_w_c of keyframe {kf} is not a rigid transform (tol {_RIGID_TOL})"
            )
        ids = _as(msg.landmark_ids, np.int64, (None,), "landmark_ids")
        n = ids.shape[0]
        uv = _as(msg.uv, np.float64, (n, 2), "uv")
        ur = _as(msg.u_right, np.float64, (n,), "u_right")
        self._check_observations(f"keyframe {kf}", ids, uv, ur, "landmark_ids", "uv", "u_right")
        new = _as(msg.new_landmark_ids, np.int64, (None,), "new_landmark_ids")
        p_new = _as(msg.new_landmark_p_w, np.float64, (new.shape[0], 3), "new_landmark_p_w")
        if np.unique(new).size != new.size:
            raise BackendError(f"KeyframeMsg.new_landmark_ids of keyframe {kf} has duplicates")
        if not np.all(np.isfinite(p_new)):
            raise BackendError(f"KeyframeMsg.new_landmark_p_w of keyframe {kf} has non-finite entries")
        if np.setdiff1d(new, ids).size:
            raise BackendError(
                f"KeyframeMsg.new_landmark_ids of keyframe {kf} must be a subset of landmark_ids"
            )
        new_set = set(new.tolist())
        known = [j for j in new_set if j in self._lms]
        if known:
            raise BackendError(
                f"KeyframeMsg.new_landmark_ids: landmark {min(known)} already exists (duplicate)"
            )
        unknown = [j for j in ids.tolist() if j not in self._lms and j not in new_set]
        if unknown:
            raise BackendError(
                f"KeyframeMsg.landmark_ids: landmark {unknown[0]} is neither known nor in new_landmark_ids"
            )
        for i, entry in enumerate(msg.earlier_observations):
            if len(entry) != 4:
                raise BackendError(f"KeyframeMsg.earlier_observations[{i}] must be (kf_id, ids, uv, u_right)")
            ekf, eids, euv, eur = entry
            if int(ekf) not in self._kfs:
                raise BackendError(f"KeyframeMsg.earlier_observations[{i}]: keyframe {ekf} is unknown")
            e_ids = _as(eids, np.int64, (None,), f"earlier_observations[{i}].ids")
            e_uv = _as(euv, np.float64, (e_ids.shape[0], 2), f"earlier_observations[{i}].uv")
            e_ur = _as(eur, np.float64, (e_ids.shape[0],), f"earlier_observations[{i}].u_right")
            where = f"earlier_observations[{i}]"
            self._check_observations(
                where, e_ids, e_uv, e_ur, f"{where}.ids", f"{where}.uv", f"{where}.u_right"
            )
            stray = [j for j in e_ids.tolist() if j not in new_set]
            if stray:
                raise BackendError(f"KeyframeMsg.{where}: landmark {stray[0]} is not in new_landmark_ids")

    def _check_observations(
        self, where: str, ids: IntArray, uv: FloatArray, ur: FloatArray, f_ids: str, f_uv: str, f_ur: str
    ) -> None:
        if ids.size and (ids.min() < 0 or ids.max() > MAX_ID):
            raise BackendError(f"KeyframeMsg.{f_ids} of {where} must lie in [0, {MAX_ID}]")
        if np.unique(ids).size != ids.size:
            raise BackendError(f"KeyframeMsg.{f_ids} of {where} has duplicates")
        if not np.all(np.isfinite(uv)):
            raise BackendError(f"KeyframeMsg.{f_uv} of {where} has non-finite entries")
        if np.any(np.isinf(ur)):
            raise BackendError(f"KeyframeMsg.{f_ur} of {where} must be finite or NaN")
        if self.rig.kind == "mono" and not np.all(np.isnan(ur)):
            raise BackendError(f"KeyframeMsg.{f_ur} of {where} must be NaN for a mono rig")

    # --- the update ----------------------------------------------------------------------------------------

    def add_keyframe(self, msg: KeyframeMsg) -> BackendUpdate:
        """Add a keyframe, its observations and new landmarks; one smoother update (module docstring)."""
        t_start = time.perf_counter()
        self._check(msg)
        c, b = self.config, self.builder
        kf = int(msg.kf_id)
        if self._first_kf is None:
            self._t0_ns = int(msg.t_ns)
        self._last_t_ns = int(msg.t_ns)
        t = float(len(self._kfs)) if c.lag_unit == "keyframes" else (int(msg.t_ns) - self._t0_ns) * 1e-9
        horizon = t - self._lag  # a variable older than this leaves the window in this update
        T_guess = np.array(msg.T_w_c, dtype=np.float64)
        batch = _Batch()
        removed: list[int] = []

        self._kfs[kf] = _Keyframe(t_ns=int(msg.t_ns), time=t, T_w_c=T_guess)
        self._active_kfs[kf] = None
        batch.values.insert(X(kf), pose_to_gtsam(T_guess))
        if self._first_kf is None:
            # The first keyframe is the world frame: a tight prior on it fixes the gauge.
            self._first_kf = kf
            self._add_pose_prior(batch, kf, T_guess, b.gauge_sigmas)
        elif self.rig.kind == "mono" and self._range is None:
            # Mono: the images fix the map only up to scale; keep the frontend's scale as the length of the
            # first baseline (between the first keyframe and the first one that moved away from it).
            first = self._kfs[self._first_kf]
            d = float(np.linalg.norm(T_guess[:3, 3] - first.T_w_c[:3, 3]))
            if d > 1e-9 and first.active and first.time >= horizon:
                self._range = (self._first_kf, kf, d, c.scale_sigma_ratio * d)
                batch.add(("range", self._first_kf, kf), b.scale_prior(*self._range))

        ids = np.asarray(msg.landmark_ids, dtype=np.int64).tolist()
        uv = np.asarray(msg.uv, dtype=np.float64).reshape(-1, 2)
        ur = np.asarray(msg.u_right, dtype=np.float64).reshape(-1)
        p_new = np.asarray(msg.new_landmark_p_w, dtype=np.float64).reshape(-1, 3)
        for j, p in zip(np.asarray(msg.new_landmark_ids, dtype=np.int64).tolist(), p_new, strict=True):
            self._lms[j] = _Landmark(p_w=p.copy())
        for ekf, eids, euv, eur in msg.earlier_observations:
            e_uv = np.asarray(euv, dtype=np.float64).reshape(-1, 2)
            e_ur = np.asarray(eur, dtype=np.float64).reshape(-1)
            for j, (u, v), r in zip(
                np.asarray(eids, dtype=np.int64).tolist(), e_uv.tolist(), e_ur.tolist(), strict=True
            ):
                self._lms[j].obs[int(ekf)] = (u, v, r)

        observed_active: list[int] = []
        observed_other: list[int] = []
        for j, (u, v), r in zip(ids, uv.tolist(), ur.tolist(), strict=True):
            lm = self._lms[j]
            if lm.state == "removed":
                continue  # the frontend has not yet applied our removal
            lm.obs[kf] = (u, v, r)
            (observed_active if lm.state == "active" else observed_other).append(j)

        # Landmarks already in the graph: one behind the new camera is a mismatch (errata 5), and its factor
        # would have zero Jacobians; it is removed instead.
        if observed_active:
            P = np.stack([self._lms[j].p_w for j in observed_active])
            depth = ((P - T_guess[:3, 3]) @ T_guess[:3, :3])[:, 2]
            for j, z in zip(observed_active, depth.tolist(), strict=True):
                if z < c.min_depth:
                    self._remove_landmark(batch, j)
                    removed.append(j)
                    continue
                lm = self._lms[j]
                batch.add(("obs", kf, j), b.observation(kf, j, *lm.obs[kf]))
                lm.in_graph[kf] = None
                self._kfs[kf].landmarks[j] = None

        # Pending (new or re-observed) landmarks enter once they are constrained.
        for j, (verdict, kfs) in zip(observed_other, self._admissions(observed_other, horizon), strict=True):
            if verdict == "enter":
                self._enter(batch, j, kfs, t)
            elif verdict == "reject":
                self._lms[j].state = "removed"
                removed.append(j)

        if kf != self._first_kf and len(self._kfs[kf].landmarks) < c.keyframe_prior_min_observations:
            self._add_pose_prior(batch, kf, T_guess, b.keyframe_prior_sigmas)

        # Keyframes older than the lag leave the window (after the new observations went in, so that a
        # landmark the new keyframe sees stays); the oldest ones left are anchored in their place.
        for k in [k for k in self._active_kfs if self._kfs[k].time < horizon]:
            batch.remove.extend(self._deactivate_kf(k))
        self._anchor_oldest(batch)

        statuses = [self._commit(batch, c.iterations_per_keyframe, removed)]
        self._after_update()

        outliers = self._outliers()
        if outliers:
            batch = _Batch()
            for j in outliers:
                self._remove_landmark(batch, j)
            removed.extend(outliers)
            statuses.append(self._commit(batch, 1, removed))
            self._after_update()

        status = "; ".join(s for s in statuses if s != "ok") or "ok"
        kf_ids = np.array(list(self._active_kfs), dtype=np.int64)
        lm_ids = np.array(sorted(self._active_lms), dtype=np.int64)
        return BackendUpdate(
            kf_ids=kf_ids,
            T_w_c=np.array([self._kfs[k].T_w_c for k in kf_ids.tolist()]).reshape(-1, 4, 4),
            landmark_ids=lm_ids,
            landmark_p_w=np.array([self._lms[j].p_w for j in lm_ids.tolist()]).reshape(-1, 3),
            removed_landmark_ids=np.array(removed, dtype=np.int64),
            update_ms=(time.perf_counter() - t_start) * 1e3,
            status=status,
        )

    def _add_pose_prior(self, batch: _Batch, kf: int, T_w_c: FloatArray, sigmas: FloatArray) -> None:
        self._kf_priors[kf] = (T_w_c.copy(), sigmas.copy())
        batch.add(("prior", kf, 0), self.builder.pose_prior(kf, T_w_c, sigmas))

    def _admissions(self, js: list[int], horizon: float) -> list[tuple[str, list[int]]]:
        """For each landmark j of ``js``: ("enter" | "wait" | "reject", keyframes of the window that observe
        it). A landmark behind one of them is rejected (a mismatch, errata 5); one stereo observation, or two
        rays that differ enough, let it enter. The depth and stereo tests run over all the landmarks' window
        observations at once (a stereo keyframe brings hundreds of new landmarks)."""
        c = self.config
        window = {k for k in self._active_kfs if self._kfs[k].time >= horizon}
        lms = [self._lms[j] for j in js]
        kfs_of = [[k for k in lm.obs if k in window] for lm in lms]
        counts = np.array([len(kfs) for kfs in kfs_of], dtype=np.int64)
        if not counts.any():
            return [("wait", kfs) for kfs in kfs_of]
        owner = np.repeat(np.arange(len(js)), counts)  # the landmark of each window observation
        T = np.stack([self._kfs[k].T_w_c for kfs in kfs_of for k in kfs])
        P = np.stack([lm.p_w for lm in lms])[owner]
        obs = np.array(
            [lm.obs[k] for lm, kfs in zip(lms, kfs_of, strict=True) for k in kfs], dtype=np.float64
        )
        depth = np.einsum("kji,kj->ki", T[:, :3, :3], P - T[:, :3, 3])[:, 2]
        behind = np.bincount(owner, weights=depth < c.min_depth, minlength=len(js)) > 0
        stereo = (
            np.bincount(owner, weights=self.builder.is_stereo(obs[:, :2], obs[:, 2]), minlength=len(js)) > 0
        )
        starts = np.concatenate([[0], np.cumsum(counts)]).tolist()
        out: list[tuple[str, list[int]]] = []
        for i, kfs in enumerate(kfs_of):
            if not kfs:
                out.append(("wait", kfs))
            elif behind[i]:
                out.append(("reject", kfs))
            elif stereo[i]:
                out.append(("enter", kfs))
            else:
                span = slice(starts[i], starts[i + 1])
                rays, ok = self.builder.bearings_w(T[span], obs[span, :2])
                two_rays = np.count_nonzero(ok) >= 2 and max_parallax_deg(rays[ok]) >= c.min_parallax_deg
                out.append(("enter" if two_rays else "wait", kfs))
        return out

    def _enter(self, batch: _Batch, j: int, kfs: list[int], t: float) -> None:
        lm, b, c = self._lms[j], self.builder, self.config
        batch.values.insert(L(j), lm.p_w.copy())
        if c.landmark_prior_depth_ratio > 0.0:
            T = self._kfs[kfs[-1]].T_w_c
            depth = float(((lm.p_w - T[:3, 3]) @ T[:3, :3])[2])
            sigma = c.landmark_prior_depth_ratio * depth
            lm.priors.append((lm.p_w.copy(), sigma))
            batch.add(("lmprior", j, 0), b.landmark_prior(j, lm.p_w, sigma))
        for k in kfs:
            batch.add(("obs", k, j), b.observation(k, j, *lm.obs[k]))
            lm.in_graph[k] = None
            self._kfs[k].landmarks[j] = None
        lm.state, lm.strikes = "active", 0
        self._active_lms[j] = None

    def _drop_factors(self, j: int) -> list[int]:
        """Forget landmark j's factors (bookkeeping); the smoother indices of those it had."""
        lm = self._lms[j]
        idx = [self._index.pop(("obs", k, j)) for k in lm.in_graph if ("obs", k, j) in self._index]
        for k in lm.in_graph:
            self._kfs[k].landmarks.pop(j, None)
        lm.in_graph.clear()
        if ("lmprior", j, 0) in self._index:
            idx.append(self._index.pop(("lmprior", j, 0)))
        self._active_lms.pop(j, None)
        return idx

    def _remove_landmark(self, batch: _Batch, j: int) -> None:
        # With no factor left on it, iSAM2 deletes the variable in this update.
        batch.remove.extend(self._drop_factors(j))
        self._lms[j].state = "removed"

    def _anchor_oldest(self, batch: _Batch) -> None:
        """Once the first keyframe (the gauge) has left, hold the oldest keyframe of the window (mono: the
        two oldest: they also keep the scale) at its estimate with the gauge's tight prior."""
        if self._first_kf is None or self._first_kf in self._active_kfs:
            return
        kfs = list(self._active_kfs)
        n_anchor = min(max(len(kfs) - 1, 1), 2 if self.rig.kind == "mono" else 1)
        for k in kfs[:n_anchor]:
            if k not in self._anchors:
                self._anchors[k] = self._kfs[k].T_w_c.copy()
                batch.add(
                    ("anchor", k, 0), self.builder.pose_prior(k, self._anchors[k], self.builder.gauge_sigmas)
                )

    def _commit(self, batch: _Batch, iterations: int, removed: list[int]) -> str:
        """One smoother update (and iterations - 1 more); on a RuntimeError, recover (module docstring)."""
        try:
            groups = self._ordering_groups()  # the iterations below change neither the window nor its keys
            result = self._update(batch.graph, batch.values, batch.remove, groups)
            indices = list(result.getNewFactorsIndices())
            for name, i in zip(batch.names, indices, strict=True):
                if name is not None:
                    self._index[name] = int(i)
            for _ in range(iterations - 1):
                self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [], groups)
            return "ok"
        except RuntimeError as e:
            return self._recover(e, removed)

    # --- recovery ------------------------------------------------------------------------------------------

    def _recover(self, error: RuntimeError, removed: list[int]) -> str:
        """Rebuild the smoother; while gtsam still raises, drop the landmark it names (reported as removed)
        or hold the keyframe it names with a weak prior; last, keep only the window's poses."""
        # The bookkeeping already holds the failed update (keyframes that left, factors added): rebuild it.
        first = _reason(error)
        actions: list[str] = []
        for _attempt in range(_MAX_REBUILDS):
            try:
                self._rebuild(poses_only=False)
                return f"gtsam raised '{first}'; rebuilt from the current estimate" + "".join(actions)
            except RuntimeError as e:
                error = e
            key = _culprit(error)
            if (
                key is not None
                and gtsam.Symbol(key).chr() == _L_CHR
                and gtsam.Symbol(key).index() in self._active_lms
            ):
                j = int(gtsam.Symbol(key).index())
                self._drop_factors(j)
                self._lms[j].state = "removed"
                removed.append(j)
                actions.append(f", without landmark {j}")
            elif (
                key is not None
                and gtsam.Symbol(key).chr() == ord("x")
                and gtsam.Symbol(key).index() in self._active_kfs
            ):
                k = int(gtsam.Symbol(key).index())
                if k in self._kf_priors:
                    break  # a prior did not help: give up on the landmarks
                self._kf_priors[k] = (self._kfs[k].T_w_c.copy(), self.builder.keyframe_prior_sigmas.copy())
                actions.append(f", keyframe {k} held by a weak prior")
            else:
                break
        self._rebuild(poses_only=True)
        return f"gtsam raised '{first}'; rebuilt with the window's poses only"

    def _rebuild(self, poses_only: bool) -> None:
        """A new smoother over the window's keyframes and landmarks at their current estimates, anchored at
        the oldest keyframe(s): they stand for what the keyframes before them held."""
        c, b = self.config, self.builder
        if poses_only:
            for j in list(self._active_lms):
                self._drop_factors(j)
                self._lms[j].state = "dormant"
        # Landmarks left with too few constraints in the window wait for new observations.
        for j in list(self._active_lms):
            lm = self._lms[j]
            obs = np.array([lm.obs[k] for k in lm.in_graph], dtype=np.float64).reshape(-1, 3)
            T = np.array([self._kfs[k].T_w_c for k in lm.in_graph]).reshape(-1, 4, 4)
            rays, ok = b.bearings_w(T, obs[:, :2])
            stereo = np.any(b.is_stereo(obs[:, :2], obs[:, 2]))
            if not (
                stereo or (np.count_nonzero(ok) >= 2 and max_parallax_deg(rays[ok]) >= c.min_parallax_deg)
            ):
                self._drop_factors(j)
                lm.state = "dormant"
        kfs = list(self._active_kfs)
        # Anchor the oldest keyframe (mono: the two oldest, which also keeps the scale) at its estimate, in
        # place of what the old smoother held; never the new keyframe, whose pose is a guess (unless it is
        # alone).
        # With poses only, every keyframe but the new one keeps its estimate: the window's past is kept.
        n_anchor = max(
            1, len(kfs) - 1 if poses_only else min(len(kfs) - 1, 2 if self.rig.kind == "mono" else 1)
        )
        for k in kfs[:n_anchor]:
            if k != self._first_kf:
                self._anchors[k] = self._kfs[k].T_w_c.copy()
        # A keyframe left with too few landmarks (with poses only: the new one) keeps its estimate, loosely.
        for k in kfs:
            few = len(self._kfs[k].landmarks) < c.keyframe_prior_min_observations
            if (
                k != self._first_kf
                and k not in self._anchors
                and k not in self._kf_priors
                and (few or poses_only)
            ):
                self._kf_priors[k] = (self._kfs[k].T_w_c.copy(), b.keyframe_prior_sigmas.copy())
        batch = _Batch()
        for k in kfs:
            kf = self._kfs[k]
            batch.values.insert(X(k), pose_to_gtsam(kf.T_w_c))
            if k in self._kf_priors:
                T, sig = self._kf_priors[k]
                batch.add(("prior", k, 0), b.pose_prior(k, T, sig))
            if k in self._anchors:
                batch.add(("anchor", k, 0), b.pose_prior(k, self._anchors[k], b.gauge_sigmas))
        if self._range is not None and all(k in self._active_kfs for k in self._range[:2]):
            batch.add(("range", self._range[0], self._range[1]), b.scale_prior(*self._range))
        for j in self._active_lms:
            lm = self._lms[j]
            batch.values.insert(L(j), lm.p_w.copy())
            if lm.priors:
                batch.add(("lmprior", j, 0), b.landmark_prior(j, *lm.priors[-1]))
            for k in lm.in_graph:
                batch.add(("obs", k, j), b.observation(k, j, *lm.obs[k]))
        self._smoother = self._new_smoother()
        self._index = {}
        result = self._update(batch.graph, batch.values, [])
        indices = list(result.getNewFactorsIndices())
        for name, i in zip(batch.names, indices, strict=True):
            if name is not None:
                self._index[name] = int(i)
        for _ in range(self.config.iterations_per_keyframe - 1):
            self._update(gtsam.NonlinearFactorGraph(), gtsam.Values(), [])

    # --- after an update -------------------------------------------------------------------------------------

    def _deactivate_kf(self, k: int) -> list[int]:
        """Keyframe k leaves the window, with the landmarks it was the last to observe; returns the smoother
        indices of the factors that go with them."""
        kf = self._kfs[k]
        idx: list[int] = []

        def take(name: FactorName) -> None:
            i = self._index.pop(name, None)
            if i is not None:
                idx.append(i)

        for j in kf.landmarks:
            take(("obs", k, j))
            lm = self._lms[j]
            lm.in_graph.pop(k, None)
            if not lm.in_graph and lm.state == "active":
                idx.extend(self._drop_factors(j))
                lm.state = "dormant"
        kf.landmarks.clear()
        for name in (("prior", k, 0), ("anchor", k, 0)):
            take(name)
        self._anchors.pop(k, None)
        if self._range is not None and k in self._range[:2]:
            take(("range", self._range[0], self._range[1]))
        kf.active = False
        self._active_kfs.pop(k, None)
        return idx

    def _after_update(self) -> None:
        """Read the window's estimate into the keyframes and landmarks."""
        est = self._smoother.calculateEstimate()
        keys = np.array(est.keys(), dtype=np.uint64)
        is_l = (keys >> np.uint64(56)) == np.uint64(_L_CHR)
        l_keys = keys[is_l]
        if l_keys.size:
            points = gtsam.utilities.extractPoint3(est)
            for key, p in zip((l_keys - np.uint64(L(0))).tolist(), points, strict=True):
                lm = self._lms[key]
                if lm.state == "active":
                    lm.p_w = p.copy()
        poses = gtsam.utilities.extractPose3(est)
        for key, row in zip((keys[~is_l] - np.uint64(X(0))).tolist(), poses, strict=True):
            T = np.eye(4)
            T[:3, :3] = row[:9].reshape(3, 3)
            T[:3, 3] = row[9:]
            self._kfs[key].T_w_c = T

    def _outliers(self) -> list[int]:
        """Landmarks whose mean chi2 / bound over their observations in the window stayed over 1 for
        ``outlier_patience`` updates, or that lie behind one of their cameras now."""
        c = self.config
        kf_ids = list(self._active_kfs)
        seen = [list(self._kfs[k].landmarks) for k in kf_ids]  # the observations in the window, by keyframe
        counts = [len(js) for js in seen]
        if not sum(counts):
            return []
        lm_ids = list(self._active_lms)
        pos = {j: i for i, j in enumerate(lm_ids)}
        li = np.array([pos[j] for js in seen for j in js], dtype=np.int64)
        T = np.stack([self._kfs[k].T_w_c for k in kf_ids])[np.repeat(np.arange(len(kf_ids)), counts)]
        P = np.stack([self._lms[j].p_w for j in lm_ids])[li]
        obs = np.array(
            [self._lms[j].obs[k] for k, js in zip(kf_ids, seen, strict=True) for j in js], dtype=np.float64
        )
        chi2, bound, depth = self.builder.chi2(T, P, obs[:, :2], obs[:, 2])
        ratio = np.minimum(chi2 / bound, 1e12)  # +inf (behind) stays huge but summable
        mean = np.bincount(li, weights=ratio, minlength=len(lm_ids)) / np.maximum(
            np.bincount(li, minlength=len(lm_ids)), 1
        )
        behind = np.bincount(li, weights=(depth < c.min_depth).astype(np.float64), minlength=len(lm_ids)) > 0
        out: list[int] = []
        for j, m, bh in zip(lm_ids, mean.tolist(), behind.tolist(), strict=True):
            lm = self._lms[j]
            lm.strikes = lm.strikes + 1 if m > 1.0 else 0
            if bh or lm.strikes >= c.outlier_patience:
                out.append(j)
        return out

    # --- queries ---------------------------------------------------------------------------------------------

    def keyframe_poses(self) -> tuple[IntArray, FloatArray]:
        """(kf_ids (K,), T_w_c (K, 4, 4)) of every keyframe: the window's current estimate, older ones as
        they were when they left the window."""
        ids = list(self._kfs)
        return np.array(ids, dtype=np.int64), np.array([self._kfs[k].T_w_c for k in ids]).reshape(-1, 4, 4)

    def landmarks(self) -> tuple[IntArray, FloatArray]:
        """(ids (L,), p_w (L, 3)) of the map: every landmark that entered the graph and was not removed."""
        ids = sorted(j for j, lm in self._lms.items() if lm.state in ("active", "dormant"))
        return np.array(ids, dtype=np.int64), np.array([self._lms[j].p_w for j in ids]).reshape(-1, 3)

    def removed_landmark_ids(self) -> IntArray:
        """Every landmark removed so far (outliers and rejected guesses), sorted."""
        return np.array(sorted(j for j, lm in self._lms.items() if lm.state == "removed"), dtype=np.int64)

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

    def window_size(self) -> tuple[int, int]:
        """(variables, factors) in the smoother's active problem."""
        return int(self._smoother.getLinearizationPoint().size()), int(
            self._smoother.getFactorsUnsafe().nrFactors()
        )

    def window_error(self) -> float:
        """gtsam's error (0.5 sum of robust whitened squares) of the active graph at the current estimate."""
        return float(self._smoother.getFactorsUnsafe().error(self._smoother.calculateEstimate()))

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
            lm = self._lms[j]
            for k, o in lm.obs.items():
                o_kf.append(k)
                o_lm.append(j)
                o_val.append(o)
            for p, s in lm.priors:
                lp_ids.append(j)
                lp_p.append(p)
                lp_s.append(s)
        obs = np.array(o_val, dtype=np.float64).reshape(-1, 3)
        ki = np.array([kf_pos[k] for k in o_kf], dtype=np.int64)
        li = np.searchsorted(lm_ids, np.array(o_lm, dtype=np.int64))
        depth = np.einsum("nji,nj->ni", T[ki, :3, :3], P[li] - T[ki, :3, 3])[:, 2] if ki.size else np.zeros(0)
        keep = depth >= self.config.min_depth
        priors = list(self._kf_priors.items())
        rng = [self._range] if self._range is not None else []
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
            range_kf_ids=np.array([r[:2] for r in rng], dtype=np.int64).reshape(-1, 2),
            range_m=np.array([r[2] for r in rng], dtype=np.float64),
            range_sigma=np.array([r[3] for r in rng], dtype=np.float64),
            landmark_prior_ids=np.array(lp_ids, dtype=np.int64),
            landmark_prior_p_w=np.array(lp_p).reshape(-1, 3),
            landmark_prior_sigma=np.array(lp_s, dtype=np.float64),
        )
