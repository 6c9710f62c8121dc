"""The inertial part of the window: V(k), B(k) and the IMU factor of each keyframe, once the IMU is
initialised (DESIGN.md, "Sensor fusion"; ORB-SLAM3's visual-inertial start).

Vision only first: the keyframes' IMU samples are kept. Once the keyframes span ``init_time_s`` and
number ``init_min_keyframes``, an inertial-only estimate with the visual trajectory fixed
(``inertial_init``) gives gravity, velocities and the bias; a failed one is retried ``init_retry_s``
later, never fatal. On success every keyframe of the window gets V(k), B(k) and the IMU factor from the
previous keyframe, the oldest a prior on its velocity and bias; each new keyframe then brings its own.
When keyframes leave, the window's new oldest keyframe is anchored in velocity and bias too
(``Window.anchor_oldest``).

Mono (``estimate_scale``): the estimate also measures the map's unit in metres (``inertial_scale``), over
the keyframes after the last gap (the map's reference view may be seconds before the others), once they
span ``mono_init_time_s`` and number ``mono_init_min_keyframes``; the backend then scales its map by it
and rebuilds the smoother (``rescale``). Refined as ORB-SLAM3 does, once the keyframes since then span
each of ``refine_at_s``: the estimate again over all of them at their current poses (their IMU samples
are kept until then), gravity, velocities and bias taken from it and the map scaled by its scale.
Stereo and RGB-D have no separate refinement: gravity and biases are variables of the window.

Why gravity is a variable of the window, G = R_w_g (the rotation of a z-up gravity frame into W), and
the map is not rotated to be gravity-aligned: the map's W is the first keyframe's camera, as in the
visual modes, and every pose of the run is held in it (the tracker's map and the frames it recorded
relative to keyframes, the global map, the window's anchors and priors); rotating W at initialisation
means rotating all of them in one step, in the frontend too. The IMU factor needs gravity only in the
frame of its poses and velocities, so it takes R_w_g as one more variable (``ImuFactor(gravity_key)``).
A variable, not a fixed transform: the anchored keyframes hold the map's tilt as vision left it, and
vision's rotation drift moves W's tilt away from the initialisation's gravity; a fixed gravity a fraction
of a degree off then fights the anchors (the commit that made it a variable has the figures). The window
re-estimates it; a prior at the initialisation's estimate (tilt sigma ``gravity_prior_sigma_deg`` at
least) and a tight one on the unobservable rotation about gravity keep it determinate. The report gives
R_w_g for a gravity-aligned export.
"""

from __future__ import annotations

import bisect
import itertools
from typing import Any

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, V
from numpy.typing import ArrayLike, NDArray

from slam_service.backend.factors import FactorBuilder
from slam_service.backend.factors.imu import (
    GRAVITY_KEY,
    BiasMeasurement,
    GravityMeasurement,
    GravityPrior,
    ImuFactor,
    ImuInterval,
    VelocityMeasurement,
    imu_params,
    imu_params_no_bias_walk,
    predict,
    preintegrate,
)
from slam_service.backend.factors.kind import FactorError
from slam_service.backend.graph import Batch
from slam_service.backend.inertial_init import InertialInit, initialise_inertial
from slam_service.backend.inertial_scale import initialise_inertial_scaled
from slam_service.config import ImuConfig
from slam_service.geometry.lie import se3_inverse
from slam_service.messages import ImuSample, TimedSample

FloatArray = NDArray[np.float64]


class InertialWindow:
    """IMU samples, the initialisation, and the inertial variables and factors of the window."""

    def __init__(
        self, builder: FactorBuilder, config: ImuConfig, T_b_c: ArrayLike, estimate_scale: bool = False
    ) -> None:
        """``estimate_scale``: a mono map, whose unit the initialisation measures (``inertial_scale``) and
        the backend then takes to metres (``rescale``)."""
        if builder.imu_kind is None:
            raise ValueError("InertialWindow: the factor builder has no IMU kind (no T_b_c)")
        self.builder, self.config = builder, config
        self.estimate_scale = estimate_scale
        self.refinements: list[dict[str, Any]] = []  # the accepted refinements, as in the report
        self._refine_at = sorted(config.refine_at_s)  # still to come [s since _t0_ns]
        self._t0_ns = 0  # mono: the first keyframe of the initialisation's span
        self.kind = ImuFactor(T_b_c, gravity_key=GRAVITY_KEY)
        self.params = imu_params(config)  # gtsam's z-up G: gravity enters through R_w_g
        self.gravity_kind = GravityPrior()
        self.gravity_prior: GravityMeasurement | None = None
        self.R_w_g: FloatArray | None = None  # the estimate of G
        self.T_b_c = np.asarray(T_b_c, dtype=np.float64)
        self.T_c_b = se3_inverse(self.T_b_c)
        self._t: list[int] = []  # IMU sample times, in order
        self._samples: list[ImuSample] = []
        self.kf_t_ns: dict[int, int] = {}  # every keyframe's time, in arrival order
        self.init: InertialInit | None = None  # the accepted initialisation
        self.init_kf: int | None = None
        self.init_t_ns: int | None = None
        self.attempts: list[dict[str, Any]] = []
        self._next_attempt_ns: int | None = None
        self._v_init: dict[int, FloatArray] = {}  # the last estimate's velocities, by keyframe
        self.velocity: dict[int, FloatArray] = {}  # kf -> estimate of V(kf)
        self.bias: dict[int, gtsam.imuBias.ConstantBias] = {}  # kf -> estimate of B(kf)
        self.intervals: dict[int, ImuInterval] = {}  # kf_j -> the IMU factor's interval i -> j
        self.priors: dict[int, tuple[VelocityMeasurement, BiasMeasurement]] = {}  # V/B priors by kf
        self.anchors: dict[int, tuple[VelocityMeasurement, BiasMeasurement]] = {}  # V/B anchors by kf

    @property
    def active(self) -> bool:
        """True once the IMU is initialised: keyframes get V(k), B(k) and IMU factors."""
        return self.init is not None

    # --- samples -----------------------------------------------------------------------------------------

    def record(self, kf: int, t_ns: int, samples: tuple[TimedSample, ...]) -> None:
        """Keep keyframe ``kf``'s time and the IMU samples of its interval."""
        self.kf_t_ns[kf] = t_ns
        for s in samples:
            if isinstance(s, ImuSample) and (not self._t or s.t_ns > self._t[-1]):
                self._t.append(s.t_ns)
                self._samples.append(s)

    def samples_between(self, t_i_ns: int, t_j_ns: int) -> list[ImuSample]:
        """The samples of [t_i, t_j], from the last one at or before t_i (``preintegrate``)."""
        a = max(bisect.bisect_right(self._t, t_i_ns) - 1, 0)
        b = bisect.bisect_right(self._t, t_j_ns)
        return self._samples[a:b]

    def forget_before(self, t_ns: int) -> None:
        """Drop the samples no interval from ``t_ns`` on needs (all but the last one before it)."""
        a = max(bisect.bisect_right(self._t, t_ns) - 1, 0)
        del self._t[:a], self._samples[:a]

    # --- the initialisation ------------------------------------------------------------------------------

    def due(self, t_ns: int) -> bool:
        """Whether to try the initialisation at keyframe time ``t_ns``."""
        if self.active or not self.kf_t_ns:
            return False
        if self.estimate_scale:
            # mono: the span counts from the first keyframe after the last gap (``_since_last_gap``)
            kfs = self._since_last_gap(list(self.kf_t_ns))
            t0 = self._t0_ns = self.kf_t_ns[kfs[0]]
            return len(kfs) >= self.config.mono_init_min_keyframes and t_ns >= max(
                t0 + int(self.config.mono_init_time_s * 1e9), self._next_attempt_ns or 0
            )
        if len(self.kf_t_ns) < self.config.init_min_keyframes:
            return False
        if self._next_attempt_ns is None:
            self._next_attempt_ns = next(iter(self.kf_t_ns.values())) + int(self.config.init_time_s * 1e9)
        return t_ns >= self._next_attempt_ns

    def refine_due(self, t_ns: int) -> bool:
        """Whether to estimate the initialisation again (mono: scale, gravity, velocities, bias over every
        keyframe since the initialisation's first) at keyframe time ``t_ns``: once they span each of
        ``refine_at_s``."""
        if not (self.active and self.estimate_scale and self._refine_at):
            return False
        return (t_ns - self._t0_ns) * 1e-9 >= self._refine_at[0]

    @property
    def keep_from_ns(self) -> int | None:
        """Samples before this time are not needed by a later initialisation (None: all)."""
        if not self.kf_t_ns:
            return None
        t_new = next(reversed(self.kf_t_ns.values()))
        if self.active and self.estimate_scale and self._refine_at:
            return self._t0_ns  # the refinements use every keyframe since the initialisation's first
        return t_new if self.active else t_new - int(self.config.init_span_s * 1e9)

    def _estimate(
        self, window_kfs: list[int], T_w_c: dict[int, FloatArray], span_s: float
    ) -> InertialInit | None:
        """The inertial-only estimate over the keyframes of the last ``span_s`` (and all of the window) at
        their poses ``T_w_c``, recorded in ``attempts``; None when it fails."""
        c = self.config
        t_new = max(self.kf_t_ns[k] for k in window_kfs)
        t_from = min(t_new - int(span_s * 1e9), min(self.kf_t_ns[k] for k in window_kfs))
        kfs = [k for k, t in self.kf_t_ns.items() if t >= t_from and k in T_w_c]
        if self.estimate_scale:
            kfs = self._since_last_gap(kfs)
        attempt: dict[str, Any] = {"t_ns": t_new, "kf": kfs[-1], "keyframes": len(kfs)}
        self.attempts.append(attempt)
        ts = [self.kf_t_ns[k] for k in kfs]
        gaps = np.diff(np.array(ts, dtype=np.int64)).astype(np.float64) * 1e-9
        if len(kfs) < 3 or np.any(gaps > c.max_interval_s):
            attempt.update(ok=False, reason=f"{len(kfs)} keyframes, longest gap {gaps.max(initial=0):.2f} s")
            return None
        params = imu_params_no_bias_walk(c)
        zero = gtsam.imuBias.ConstantBias()
        try:
            pims = [
                preintegrate(self.samples_between(ti, tj), ti, tj, params, zero)
                for ti, tj in itertools.pairwise(ts)
            ]
        except FactorError as e:
            attempt.update(ok=False, reason=str(e))
            return None
        if self.estimate_scale:
            res = initialise_inertial_scaled(ts, np.stack([T_w_c[k] for k in kfs]), self.T_c_b, pims, c)
        else:
            res = initialise_inertial(ts, np.stack([T_w_c[k] @ self.T_c_b for k in kfs]), pims, c)
        attempt.update(
            ok=res.ok,
            reason=res.reason,
            gravity_w=res.g_w.tolist(),
            accel_bias=res.accel_bias.tolist(),
            gyro_bias=res.gyro_bias.tolist(),
            iterations=res.iterations,
            error=res.error,
            tilt_sigma_deg=res.tilt_sigma_deg,
        )
        if self.estimate_scale:
            attempt.update(scale=res.scale, scale_sigma=res.scale_sigma)
        if not res.ok:
            return None
        self._v_init = dict(zip(kfs, res.v_w, strict=True))
        return res

    def _since_last_gap(self, kfs: list[int]) -> list[int]:
        """The keyframes after the last gap over ``max_interval_s`` (a mono map's first keyframe is often
        its reference view, seconds before the second one while the camera gains parallax)."""
        ts = np.array([self.kf_t_ns[k] for k in kfs], dtype=np.int64)
        gaps = np.flatnonzero(np.diff(ts) * 1e-9 > self.config.max_interval_s)
        return kfs[int(gaps[-1]) + 1 :] if gaps.size else kfs

    def initialise(self, window_kfs: list[int], T_w_c: dict[int, FloatArray]) -> Batch | None:
        """Try the inertial-only estimate (``_estimate`` over ``init_span_s``); on success the batch that
        adds the window's V, B and IMU factors, else None (retried ``init_retry_s`` later)."""
        c = self.config
        res = self._estimate(window_kfs, T_w_c, c.init_span_s)
        if res is None:
            t_new = max(self.kf_t_ns[k] for k in window_kfs)
            self._next_attempt_ns = t_new + int(c.init_retry_s * 1e9)
            return None
        return self.start(res, window_kfs, self._v_init)

    def refine(self, window_kfs: list[int], T_w_c: dict[int, FloatArray]) -> InertialInit | None:
        """The refinement due (``refine_due``): the estimate over every keyframe since the first at their
        current poses; on success gravity, the window's velocities and biases take it (the caller rescales
        the map by its scale), else None (tried again at the next keyframe)."""
        t_new = max(self.kf_t_ns[k] for k in window_kfs)
        res = self._estimate(window_kfs, T_w_c, (t_new - self._t0_ns) * 1e-9)
        self.attempts[-1]["refinement"] = self._refine_at[0]
        if res is None:
            return None
        self._refine_at.pop(0)
        self.refinements.append(dict(self.attempts[-1]))
        self.R_w_g = res.R_w_g.copy()
        tilt = np.radians(max(res.tilt_sigma_deg, self.config.gravity_prior_sigma_deg))
        self.gravity_prior = GravityMeasurement(res.R_w_g.copy(), float(tilt), 1e-6)
        bias = gtsam.imuBias.ConstantBias(res.accel_bias, res.gyro_bias)
        for k in self.velocity:
            if k in self._v_init:
                self.velocity[k], self.bias[k] = self._v_init[k].copy(), bias
        c = self.config
        for k, (vm, _) in list(self.priors.items()):
            self.priors[k] = (
                VelocityMeasurement(k, self.velocity[k].copy(), vm.sigma),
                BiasMeasurement(
                    k,
                    bias.accelerometer(),
                    bias.gyroscope(),
                    c.prior_accel_bias_sigma,
                    c.prior_gyro_bias_sigma,
                ),
            )
        return res

    def start(self, res: InertialInit, window_kfs: list[int], v_w: dict[int, FloatArray]) -> Batch:
        """Switch the IMU on with the estimate ``res``: the batch of the window's V (at ``v_w``, by
        keyframe), B, IMU factors, gravity and the oldest keyframe's priors."""
        self.init, self.init_kf = res, window_kfs[-1]
        self.init_t_ns = self.kf_t_ns[window_kfs[-1]]
        bias = gtsam.imuBias.ConstantBias(res.accel_bias, res.gyro_bias)
        batch = Batch()
        self.R_w_g = res.R_w_g.copy()
        batch.values.insert(GRAVITY_KEY, gtsam.Rot3(self.R_w_g))
        # the yaw gauge as tight as the estimate's (inertial_init); the tilt no tighter than configured
        tilt = np.radians(max(res.tilt_sigma_deg, self.config.gravity_prior_sigma_deg))
        self.gravity_prior = GravityMeasurement(res.R_w_g.copy(), float(tilt), 1e-6)
        batch.add(self.gravity_kind, self.gravity_prior)
        prev: int | None = None
        for k in window_kfs:
            self._insert(batch, k, v_w.get(k, np.zeros(3)), bias)
            if prev is None:
                self._prior(batch, k)
            else:
                self._interval(batch, prev, k)
            prev = k
        return batch

    # --- keyframes ---------------------------------------------------------------------------------------

    def _insert(self, batch: Batch, kf: int, v_w: FloatArray, bias: gtsam.imuBias.ConstantBias) -> None:
        self.velocity[kf], self.bias[kf] = np.asarray(v_w, dtype=np.float64).copy(), bias
        batch.values.insert(V(kf), self.velocity[kf])
        batch.values.insert(B(kf), bias)

    def _prior(self, batch: Batch, kf: int) -> None:
        """The first inertial keyframe's (or one after a gap's) velocity and bias prior, at its estimate."""
        c, b = self.config, self.builder
        bias = self.bias[kf]
        vm = VelocityMeasurement(kf, self.velocity[kf].copy(), c.prior_velocity_sigma)
        bm = BiasMeasurement(
            kf, bias.accelerometer(), bias.gyroscope(), c.prior_accel_bias_sigma, c.prior_gyro_bias_sigma
        )
        self.priors[kf] = (vm, bm)
        batch.add(b.velocity_prior_kind, vm)
        batch.add(b.bias_prior_kind, bm)

    def _interval(self, batch: Batch, kf_i: int, kf_j: int) -> bool:
        """The IMU factor of kf_i -> kf_j, preintegrated with kf_i's bias estimate; False (and no factor)
        when the keyframes are too far apart or no sample covers the interval."""
        ti, tj = self.kf_t_ns[kf_i], self.kf_t_ns[kf_j]
        if (tj - ti) * 1e-9 > self.config.max_interval_s:
            return False
        try:
            pim = preintegrate(self.samples_between(ti, tj), ti, tj, self.params, self.bias[kf_i])
        except FactorError:
            return False
        m = ImuInterval(kf_i, kf_j, pim)
        self.intervals[kf_j] = m
        batch.add(self.kind, m)
        return True

    def add_keyframe(self, batch: Batch, kf: int, prev: int | None, T_w_c_prev: FloatArray | None) -> None:
        """A new keyframe of an initialised window: V(kf), B(kf) predicted by the IMU from ``prev`` (the
        previous keyframe of the window, at ``T_w_c_prev``) and the IMU factor between them; without one
        (a gap, no samples), a prior at the newest estimate."""
        if prev is not None and prev in self.velocity and T_w_c_prev is not None:
            bias = self.bias[prev]
            if self._interval(batch, prev, kf):
                # the velocity guess; the pose guess stays the tracker's
                assert self.R_w_g is not None
                T_g_w = np.eye(4)
                T_g_w[:3, :3] = self.R_w_g.T
                v_g = self.R_w_g.T @ self.velocity[prev]
                _, v = predict(self.intervals[kf].pim, T_g_w @ T_w_c_prev, v_g, bias, self.T_b_c)
                self._insert(batch, kf, self.R_w_g @ v, bias)
                return
        self._insert(batch, kf, self._newest_velocity(), self._newest_bias())
        self._prior(batch, kf)

    # --- the window --------------------------------------------------------------------------------------

    def anchor(self, batch: Batch, kf: int) -> None:
        """Hold keyframe ``kf`` (the window's oldest) at its velocity and bias estimate."""
        if kf not in self.velocity or kf in self.anchors:
            return
        c, b, bias = self.config, self.builder, self.bias[kf]
        vm = VelocityMeasurement(kf, self.velocity[kf].copy(), c.anchor_velocity_sigma)
        bm = BiasMeasurement(
            kf, bias.accelerometer(), bias.gyroscope(), c.anchor_accel_bias_sigma, c.anchor_gyro_bias_sigma
        )
        self.anchors[kf] = (vm, bm)
        batch.add(b.velocity_anchor_kind, vm)
        batch.add(b.bias_anchor_kind, bm)

    def forget(self, kf: int) -> None:
        """Keyframe ``kf`` left the window (its factors went with X(kf), V(kf), B(kf))."""
        self.velocity.pop(kf, None)
        self.bias.pop(kf, None)
        self.priors.pop(kf, None)
        self.anchors.pop(kf, None)
        self.intervals.pop(kf, None)
        nxt = [j for j, m in self.intervals.items() if m.kf_i == kf]
        for j in nxt:
            self.intervals.pop(j)

    def keys(self) -> list[int]:
        """The inertial variables in the smoother."""
        g = [GRAVITY_KEY] if self.active else []
        return [V(k) for k in self.velocity] + [B(k) for k in self.velocity] + g

    def set_estimate(self, values: gtsam.Values) -> None:
        """Read the window's velocities and biases from the smoother's estimate."""
        if values.exists(GRAVITY_KEY):
            self.R_w_g = values.atRot3(GRAVITY_KEY).matrix()
        for k in self.velocity:
            if values.exists(V(k)):
                self.velocity[k] = np.asarray(values.atVector(V(k)), dtype=np.float64)
                self.bias[k] = values.atConstantBias(B(k))

    def rotate(self, dR: dict[int, FloatArray]) -> None:
        """A loop's correction turned keyframe k by ``dR[k]`` (about gravity, ``loop_correction``): so do
        its velocity and its velocity prior (biases are in the body and gravity did not move)."""
        for k, R in dR.items():
            if k in self.velocity:
                self.velocity[k] = R @ self.velocity[k]
            if k in self.priors:
                vm, bm = self.priors[k]
                self.priors[k] = (VelocityMeasurement(k, R @ np.asarray(vm.v_w, np.float64), vm.sigma), bm)

    def rebuild(self, batch: Batch, window_kfs: list[int], anchored: list[int]) -> None:
        """Recovery: the window's inertial variables at their estimates, its IMU factors and priors, and
        the anchored keyframes held at their current velocity and bias."""
        b = self.builder
        inside = set(window_kfs)
        assert self.R_w_g is not None and self.gravity_prior is not None
        batch.values.insert(GRAVITY_KEY, gtsam.Rot3(self.R_w_g))
        batch.add(self.gravity_kind, self.gravity_prior)
        for k in window_kfs:
            if k not in self.velocity:
                continue
            batch.values.insert(V(k), self.velocity[k])
            batch.values.insert(B(k), self.bias[k])
            m = self.intervals.get(k)
            if m is not None and m.kf_i in inside:
                batch.add(self.kind, m)
            if k in self.priors:
                batch.add(b.velocity_prior_kind, self.priors[k][0])
                batch.add(b.bias_prior_kind, self.priors[k][1])
        self.anchors = {}
        for k in anchored:
            self.anchor(batch, k)

    def _newest_bias(self) -> gtsam.imuBias.ConstantBias:
        if self.bias:
            return list(self.bias.values())[-1]
        assert self.init is not None
        return gtsam.imuBias.ConstantBias(self.init.accel_bias, self.init.gyro_bias)

    def _newest_velocity(self) -> FloatArray:
        return list(self.velocity.values())[-1].copy() if self.velocity else np.zeros(3)

    def report(self) -> dict[str, Any]:
        """When the IMU was initialised, its gravity and biases, the attempts, and the latest bias."""
        out: dict[str, Any] = {"initialised": self.active, "attempts": self.attempts}
        if self.estimate_scale:
            out["refinements"] = self.refinements
        if self.init is not None and self.init_t_ns is not None:
            out["init_after_s"] = (self.init_t_ns - next(iter(self.kf_t_ns.values()))) * 1e-9
            if self.estimate_scale:
                out.update(
                    init_scale=self.init.scale,
                    init_scale_sigma=self.init.scale_sigma,
                    # since the first keyframe after the last gap: the map's start (``_since_last_gap``)
                    init_after_map_start_s=(self.init_t_ns - self._t0_ns) * 1e-9,
                )
            out.update(
                init_t_ns=self.init_t_ns,
                init_kf=self.init_kf,
                gravity_w=self.init.g_w.tolist(),
                R_w_g=self.init.R_w_g.tolist(),
                init_accel_bias=self.init.accel_bias.tolist(),
                init_gyro_bias=self.init.gyro_bias.tolist(),
            )
        if self.R_w_g is not None:
            out["gravity_w_window"] = (self.R_w_g @ np.array([0.0, 0.0, -self.config.gravity])).tolist()
        if self.bias:
            last = list(self.bias.values())[-1]
            out.update(
                accel_bias=np.asarray(last.accelerometer()).tolist(),
                gyro_bias=np.asarray(last.gyroscope()).tolist(),
            )
        return out
